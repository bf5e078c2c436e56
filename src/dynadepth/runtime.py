"""Where a run executes: the machine, the threads it uses, and the precision each network trains in.

bf16 autocast is 2.5-4.5x faster than fp32 for the scene-flow MLP on CPUs with AMX or AVX512-BF16, and
16-18x SLOWER on CPUs with AVX2 only (most AMD machines, most laptops and desktops): oneDNN has no bf16
kernels for them. So the precision is not a preset's constant: with ``bf16=auto`` it is measured, per
machine, on the run's own networks at the run's own batch shape (:func:`choose_precision`), and the
choice is cached per machine (CPU model, instruction set, torch version, cores, shapes) under
:func:`cache_dir`, so that later runs skip the measurement.

Threads: torch and OpenCV use the cores this process may run on (``os.sched_getaffinity``), COLMAP one
thread (its runs then repeat exactly); :func:`set_threads` (``--threads N``) sets all three. Without
``--threads``, a CPU run measures its own step at one thread and at all cores and keeps the faster: on
small matrices two threads are not always faster than one.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import platform
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from dynadepth.io.atomic import atomic_write_json
from dynadepth.io.errors import UsageError

log = logging.getLogger(__name__)

CACHE_ENV = "DYNADEPTH_CACHE_DIR"
"""Environment variable naming the folder of dynadepth's per-machine cache (default: the user's cache)."""

PRECISION_CHOICES = ("auto", "true", "false")

BF16_WIN = 0.9
"""bf16 is chosen when it measures at most this fraction of fp32's time (a clear win, not noise)."""

PROBE_FRACTION = 1 / 16
"""bf16 is first timed on this fraction of the run's batch; a clear loss there (extrapolated, over
PROBE_LOSS x fp32) decides without timing the full batch (on an AVX2-only CPU that takes seconds)."""

PROBE_LOSS = 3.0

WARM_FRACTION = 1 / 64
"""The untimed first call that builds a precision's kernels runs on this fraction of the batch."""

CACHE_VERSION = 3
"""Part of every cache key: bumped when the measurement changes (2: a warm call at full size before the
thread counts are timed; 3: the thread counts timed in THREAD_ROUNDS alternating rounds; choices
measured before are measured again)."""

THREAD_ROUNDS = 3
"""The thread counts are timed in turn this many times, the order reversed each round, each count's
time the fastest of its rounds: a single timing each let one slow moment of a shared virtual machine
decide (a 2-core EPYC timed 2 threads at 735 ms against 610 ms for 1 and kept 1 thread, where 2 run
its steps about 1.5x faster)."""

STEAL_LIMIT = 0.1
"""A choice measured while the hypervisor gave more than this share of the CPU time to other guests
(:func:`steal_share`) serves that run only and is not cached."""

_explicit_threads: int | None = None


def resolve_device(name: str) -> torch.device:
    """The one place a device is chosen (training, flow and prior networks alike): "auto" -> CUDA when
    available, else the CPU; otherwise the named device, with a clear error when CUDA is asked for and
    absent."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise UsageError(f"device {name!r} requested but CUDA is not available here; use `device=cpu`")
    try:
        device = torch.device(name)
    except RuntimeError as exc:
        raise UsageError(f"device {name!r}: {exc}; use auto, cpu, cuda or cuda:N") from None
    if device.type == "cuda":
        _deterministic_cuda()
    return device


def _deterministic_cuda() -> None:
    """CUDA's deterministic kernels wherever they exist (cuBLAS with a fixed workspace, cuDNN without its
    autotuner), so that a resumed run repeats the uninterrupted one as far as the GPU allows: grid_sample's
    backward has no deterministic CUDA kernel (torch warns once), so on a GPU a resume is close, not bit for
    bit; on a CPU it is exact."""
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    torch.backends.cudnn.deterministic = True
    torch.backends.cudnn.benchmark = False
    torch.use_deterministic_algorithms(True, warn_only=True)


def available_cores() -> int:
    """CPU cores this process may run on (its affinity mask: a container's or a job scheduler's share)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def set_threads(threads: int | None) -> int:
    """Threads for torch's intra-op pool and OpenCV: ``threads`` (an explicit choice, which COLMAP follows
    too and which the automatic measurement then respects), or None: every available core, COLMAP one."""
    global _explicit_threads
    if threads is not None and threads < 1:
        raise UsageError(f"`threads={threads}`: give 1 or more")
    _explicit_threads = threads
    count = threads or available_cores()
    torch.set_num_threads(count)
    with contextlib.suppress(ImportError):
        import cv2

        cv2.setNumThreads(count)
    return count


def explicit_threads() -> int | None:
    """The thread count set with ``--threads`` (None: chosen automatically)."""
    return _explicit_threads


def cpu_workers() -> int:
    """How many single-threaded jobs run side by side (DIS flow on frame pairs): ``--threads`` when given,
    else every available core."""
    return _explicit_threads or available_cores()


def colmap_threads() -> int:
    """COLMAP's threads: ``--threads`` when given, else 1 (with several, its runs differ from run to run)."""
    return _explicit_threads or 1


def colmap_workers() -> int:
    """How many COLMAP mappings run side by side: the available cores over COLMAP's threads (each
    mapping repeats exactly on one thread, and side by side they give what they give one after another)."""
    return max(1, available_cores() // colmap_threads())


@functools.cache
def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux), else what ``platform`` knows."""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine() or "unknown CPU"


@functools.cache
def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags (Linux; empty elsewhere)."""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("flags"):
                return frozenset(line.split(":", 1)[1].split())
    return frozenset()


def cpu_has_bf16() -> bool | None:
    """True when the CPU has bf16 matrix instructions (AMX-BF16 or AVX512-BF16), False when its flags say
    it has not, None when unknown (no flags to read)."""
    flags = cpu_flags()
    if not flags:
        return None
    return bool(flags & {"amx_bf16", "avx512_bf16"})


def machine_info(device: torch.device | str | None = None) -> dict:
    """What a timing depends on: CPU model and instruction set, cores, torch threads and version, GPU."""
    info = {"cpu_model": cpu_model(), "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "cpu_bf16_instructions": cpu_has_bf16(), "cores": available_cores(),
            "torch_threads": torch.get_num_threads(), "torch": torch.__version__, "python": platform.python_version()}
    if torch.cuda.is_available() and (device is None or torch.device(device).type == "cuda"):
        index = torch.device(device).index if device is not None and torch.device(device).index is not None else 0
        info["gpu"] = torch.cuda.get_device_name(index)
    return info


def describe_machine(info: dict | None = None) -> str:
    """One line naming the machine, for logs and benchmark tables."""
    info = info or machine_info()
    text = (f"{info['cpu_model']} ({info['cpu_capability']}, {info['cores']} cores, "
            f"{info['torch_threads']} torch threads), torch {info['torch']}")
    return text + (f", GPU {info['gpu']}" if info.get("gpu") else "")


def cache_dir() -> Path:
    """dynadepth's per-machine cache: $DYNADEPTH_CACHE_DIR, else $XDG_CACHE_HOME/dynadepth, else
    ~/.cache/dynadepth."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "dynadepth"


def parse_precision(value: object, name: str) -> str:
    """A precision setting as one of auto / true / false (booleans and 1/0/yes/no accepted)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    text = str(value).lower()
    text = {"1": "true", "yes": "true", "0": "false", "no": "false"}.get(text, text)
    if text not in PRECISION_CHOICES:
        raise UsageError(f"{name}={value!r}: use auto (measured per machine), true (bf16) or false (fp32)")
    return text


@dataclass
class Precision:
    """The precision and threads a training runs with, and why."""

    mlp_bf16: bool = False
    depth_bf16: bool = False
    threads: int = 1
    device: str = "cpu"
    source: str = "forced"
    """forced (both set true / false), measured (timed now), cached (timed by an earlier run on this
    machine), cuda (what the GPU supports)."""
    timings_ms: dict = field(default_factory=dict)
    """Forward + backward of each network at the run's batch shape, e.g. mlp_fp32, mlp_bf16, depth_fp32
    ("_est": extrapolated from PROBE_FRACTION of the batch), at the chosen threads; threads_N: fp32 step
    parts summed at N threads."""

    def to_dict(self) -> dict:
        return asdict(self)

    def describe(self) -> str:
        def one(name: str, bf16: bool) -> str:
            fp32, low = self.timings_ms.get(f"{name}_fp32"), self.timings_ms.get(f"{name}_bf16",
                                                                                  self.timings_ms.get(f"{name}_bf16_est"))
            timing = f" (fp32 {fp32:.0f} ms, bf16 {low:.0f} ms)" if fp32 is not None and low is not None else ""
            return f"{name} {'bf16' if bf16 else 'fp32'}{timing}"

        return (f"{one('mlp', self.mlp_bf16)}, {one('depth', self.depth_bf16)}; {self.threads} thread(s) "
                f"on {self.device} [{self.source}]")


Workload = Callable[[bool, float], None]
"""Runs one forward + backward of a network once: (bf16, fraction of the run's batch) -> None."""


def _time(workload: Workload, bf16: bool, fraction: float = 1.0, repeats: int = 2) -> float:
    """Seconds of ``workload`` (the fastest of ``repeats``, after one untimed call at a small size that
    builds the kernels)."""
    workload(bf16, WARM_FRACTION)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        workload(bf16, fraction)
        best = min(best, time.perf_counter() - start)
    return best


def choose_precision(requested: dict[str, str], workloads: dict[str, Workload], device: torch.device,
                     shape_key: str) -> Precision:
    """Decide bf16 or fp32 for each network (``requested[name]`` in auto / true / false) and, on a CPU
    without ``--threads``, the thread count; sets torch's threads to the choice.

    ``workloads[name]`` runs that network's forward + backward at the run's batch shape; ``shape_key``
    names the shapes (part of the cache key). Measured choices are cached per machine.
    """
    names = list(workloads)
    if device.type == "cuda":
        supported = torch.cuda.is_bf16_supported()
        torch.backends.cuda.matmul.allow_tf32 = True  # fp32 matrix work on tensor cores where bf16 is not chosen
        torch.backends.cudnn.allow_tf32 = True
        flags = {n: (requested[n] == "true") or (requested[n] == "auto" and supported) for n in names}
        choice = Precision(flags.get("mlp", False), flags.get("depth", False), torch.get_num_threads(),
                           str(device), "cuda", {})
        log.info("precision: %s (GPU bf16 support: %s)", choice.describe(), supported)
        return choice

    threads_fixed = explicit_threads() is not None or available_cores() == 1
    to_measure = [n for n in names if requested[n] == "auto" or (requested[n] == "true" and not cpu_has_bf16())]
    if not to_measure and threads_fixed:
        return Precision(requested.get("mlp") == "true", requested.get("depth") == "true", torch.get_num_threads(),
                         "cpu", "forced", {})
    info = machine_info("cpu")
    key = " | ".join([cache_prefix(info), f"threads {explicit_threads() or 'auto'}", shape_key,
                      ",".join(f"{n}={requested[n]}" for n in names)])
    cached = _read_cache().get(key)
    if cached is not None:
        choice = Precision(**cached)
        choice.source = "cached"
        torch.set_num_threads(choice.threads)
        log.info("precision: %s (measured earlier on this machine; cache %s)", choice.describe(), _cache_file())
    else:
        busy, before = machine_busy(), cpu_times()
        choice = _measure(requested, workloads, to_measure, threads_fixed)
        steal = steal_share(before) or 0.0
        if busy:  # timings taken beside other work (e.g. fewer threads looking faster) are not kept
            log.info("precision: %s (measured now on %s; not cached: the machine was busy, load average %.1f "
                     "on %d cores)", choice.describe(), describe_machine(machine_info("cpu")), busy,
                     available_cores())
        elif steal > STEAL_LIMIT:
            log.info("precision: %s (measured now on %s; not cached: the hypervisor took %.0f%% of the CPU time "
                     "meanwhile)", choice.describe(), describe_machine(machine_info("cpu")), 100 * steal)
        else:
            _write_cache(key, choice)
            log.info("precision: %s (measured now on %s)", choice.describe(), describe_machine(machine_info("cpu")))
    for n in names:
        if requested[n] == "true" and cpu_has_bf16() is False:
            fp32, bf16 = choice.timings_ms.get(f"{n}_fp32"), choice.timings_ms.get(f"{n}_bf16_est",
                                                                                 choice.timings_ms.get(f"{n}_bf16"))
            slower = f" (measured {bf16 / fp32:.1f}x slower than fp32 here)" if fp32 and bf16 else ""
            log.warning("%s bf16 forced on a CPU without bf16 instructions (%s, %s)%s: use bf16=auto",
                        n, info["cpu_model"], info["cpu_capability"], slower)
    return choice


def _measure(requested: dict[str, str], workloads: dict[str, Workload], to_measure: list[str],
             threads_fixed: bool) -> Precision:
    timings: dict[str, float] = {}
    threads = torch.get_num_threads()
    fp32: dict[str, float] = {}
    if not threads_fixed:
        candidates = sorted({available_cores(), 1}, reverse=True)
        for workload in workloads.values():  # the first full-size call builds kernels and buffers (measured:
            workload(False, 1.0)  # 1.5x a warm one): untimed, so that it does not count against one thread count
        per_count: dict[int, dict[str, float]] = {count: {} for count in candidates}
        for round_ in range(THREAD_ROUNDS):
            for count in candidates if round_ % 2 == 0 else candidates[::-1]:
                torch.set_num_threads(count)
                for name, w in workloads.items():
                    seconds = _time(w, False, repeats=1)
                    per_count[count][name] = min(per_count[count].get(name, seconds), seconds)
        for count in candidates:
            timings[f"threads_{count}"] = 1000 * sum(per_count[count].values())
        threads = min(per_count, key=lambda c: (sum(per_count[c].values()), -c))  # ties: the more threads
        torch.set_num_threads(threads)
        fp32 = per_count[threads]
    flags = {}
    for name, workload in workloads.items():
        if requested[name] == "false":
            flags[name] = False
            continue
        if name not in to_measure:
            flags[name] = True
            continue
        full = fp32[name] if name in fp32 else _time(workload, False)
        timings[f"{name}_fp32"] = 1000 * full
        estimate = _time(workload, True, PROBE_FRACTION, repeats=1) / PROBE_FRACTION
        if estimate > PROBE_LOSS * full:  # a clear loss even allowing for the small batch's overheads
            timings[f"{name}_bf16_est"] = 1000 * estimate
            bf16 = estimate
        else:
            bf16 = _time(workload, True)
            timings[f"{name}_bf16"] = 1000 * bf16
        flags[name] = requested[name] == "true" or bf16 <= BF16_WIN * full
    return Precision(flags.get("mlp", False), flags.get("depth", False), threads, "cpu", "measured",
                     {k: round(v, 2) for k, v in timings.items()})


BUSY_LOAD = 0.5
"""Runnable processes beyond one per available core (the run's own threads) that make the machine busy."""


def machine_busy() -> float:
    """The 1-minute load average when it exceeds the available cores by BUSY_LOAD (other work running
    beside a run that uses every core), else 0."""
    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):  # not on every platform
        return 0.0
    return load if load > available_cores() + BUSY_LOAD else 0.0


def cpu_times(stat: Path = Path("/proc/stat")) -> tuple[int, int] | None:
    """(steal, total) CPU time of the whole machine so far, in clock ticks (Linux's /proc/stat), or None."""
    try:
        fields = [int(x) for x in stat.read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return None
    # user nice system idle iowait irq softirq steal guest guest_nice: guest time is counted in user already
    return (fields[7] if len(fields) > 7 else 0), sum(fields[:8])


def steal_share(since: tuple[int, int] | None, now: tuple[int, int] | None = None) -> float | None:
    """The share of the machine's CPU time between ``since`` and ``now`` (default: now; :func:`cpu_times`)
    that the hypervisor gave to other guests (steal): on a shared virtual machine, what makes one run's
    timings slower than another's."""
    now = now or cpu_times()
    if since is None or now is None or now[1] <= since[1]:
        return None
    return (now[0] - since[0]) / (now[1] - since[1])


def cache_prefix(info: dict | None = None) -> str:
    """What every precision cache key of this machine (``info``: :func:`machine_info`) starts with: the cache's
    version, the CPU and its capability, torch, the cores."""
    info = info or machine_info("cpu")
    return " | ".join([f"v{CACHE_VERSION}", info["cpu_model"], info["cpu_capability"], f"torch {info['torch']}",
                       f"cores {info['cores']}"])


def _cache_file() -> Path:
    return cache_dir() / "precision.json"


def _read_cache() -> dict:
    path = _cache_file()
    try:
        return json.loads(path.read_text()) if path.is_file() else {}
    except (OSError, ValueError):
        log.warning("%s: unreadable precision cache, measuring again (delete the file to silence this)", path)
        return {}


def _write_cache(key: str, choice: Precision) -> None:
    entries = _read_cache()
    entries[key] = choice.to_dict()
    try:
        atomic_write_json(_cache_file(), entries)
    except OSError as exc:  # a read-only home: the choice still holds for this run
        log.warning("could not write the precision cache %s (%s); later runs will measure again", _cache_file(), exc)


__all__ = ["CACHE_ENV", "Precision", "available_cores", "cache_dir", "choose_precision", "colmap_threads",
           "colmap_workers", "cpu_has_bf16", "cpu_model", "describe_machine", "explicit_threads", "machine_info",
           "parse_precision", "resolve_device", "set_threads"]


def bf16_autocast(device_type: str, enabled: bool):
    """bf16 autocast on ``device_type`` when ``enabled`` (the precision chosen for a network), else nothing."""
    return torch.autocast(device_type, dtype=torch.bfloat16) if enabled else contextlib.nullcontext()
