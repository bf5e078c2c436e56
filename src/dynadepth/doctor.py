"""``dynadepth doctor``: what a user needs to know before a long run, in one report.

Versions of the parts a run uses, the devices and what the CPU can do (and so the precision ``auto``
picks), threads, free disk, which priors and flow estimators can run here, which weights were found (the
Hugging Face and torch hub caches, files given on the command line), and what to install for the rest.
Nothing here downloads anything or starts a run.
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import platform
import shutil
import time
from pathlib import Path
from typing import Any

import torch

from dynadepth import __version__
from dynadepth.extras import EXTRAS, available, install_hint
from dynadepth.io.errors import FormatError
from dynadepth.model.onnx_torch import convert
from dynadepth.prepare.flow_estimators import FLOWS
from dynadepth.prepare.priors import PRIORS
from dynadepth.runtime import BF16_WIN, _read_cache, available_cores, cache_dir, cache_prefix, cpu_has_bf16, cpu_model

PACKAGES = ("torch", "torchvision", "numpy", "pycolmap", "av", "opencv-python-headless", "OpenEXR", "onnxruntime",
            "onnxruntime-gpu", "transformers", "timm", "rerun-sdk", "trimesh", "PyYAML", "ray")

MIN_FREE_GIB = 2.0
"""Below this much free space where the workspace goes, doctor warns (a 60-frame clip's workspace, with
its flow for every gap, is a few hundred MB; long clips take GBs)."""

PROBE_SHAPE = (4096, 256)
"""The bf16 probe: one matrix product of this many rows and width, the shape of the scene-flow MLP's layers."""


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def versions() -> dict[str, str | None]:
    """Installed versions of the packages a run can use (None: not installed), and FFmpeg's libraries as
    PyAV bundles them."""
    found = {dist: _version(dist) for dist in PACKAGES}
    if found.get("av"):
        import av

        libs = getattr(av, "library_versions", {})
        if "libavcodec" in libs:
            found["ffmpeg libavcodec"] = ".".join(str(v) for v in libs["libavcodec"])
    return found


def devices() -> dict:
    """The CPU (model, instruction set, bf16 instructions, cores, torch threads) and every CUDA GPU."""
    info: dict[str, Any] = {"cpu_model": cpu_model(), "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "cpu_bf16_instructions": cpu_has_bf16(), "cores": available_cores(),
            "torch_threads": torch.get_num_threads(), "gpus": []}
    if torch.cuda.is_available():
        for index in range(torch.cuda.device_count()):
            props = torch.cuda.get_device_properties(index)
            info["gpus"].append({"name": props.name, "memory_gib": round(props.total_memory / 2**30, 1),
                                 "bf16": bool(torch.cuda.is_bf16_supported())})
    return info


def _fastest(fn, repeats: int = 3) -> float:
    fn()
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def precision_probe() -> dict:
    """fp32 vs bf16 of one matrix product of the MLP's shape on the CPU (about 0.1 s on an AVX2 CPU), and
    what ``bf16=auto`` is expected to pick from it. A run measures its own networks at its own batch shape;
    this is the same question asked small."""
    rows, width = PROBE_SHAPE
    a, b = torch.randn(rows, width), torch.randn(width, width)
    fp32 = _fastest(lambda: a @ b)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        bf16 = _fastest(lambda: a @ b)
    return {"matmul": f"{rows}x{width} @ {width}x{width}", "fp32_ms": round(1000 * fp32, 2),
            "bf16_ms": round(1000 * bf16, 2), "auto_expected": "bf16" if bf16 <= BF16_WIN * fp32 else "fp32"}


def cached_precision() -> list[dict]:
    """The precision choices earlier runs measured on this CPU with this torch (dynadepth's cache)."""
    prefix = cache_prefix() + " | "
    return [{"key": key, "for": key[len(prefix):], "mlp_bf16": value.get("mlp_bf16"),
             "depth_bf16": value.get("depth_bf16"),
             "threads": value.get("threads")} for key, value in _read_cache().items() if key.startswith(prefix)]


def _weights_file(path: Path) -> dict:
    if not path.is_file():
        return {"path": str(path), "found": False, "use": None}
    suffix = path.suffix.lower()
    use = {".onnx": f"`prior=onnx:{path}`", ".pkl": f"`flow=gmflow:{path}`", ".pth": f"`flow=gmflow:{path}` "
           f"(GMFlow) or `flow=raft:{path}` (RAFT)", ".pt": f"`prior=midas:{path}`"}.get(suffix)
    out = {"path": str(path), "found": True, "size_mb": round(path.stat().st_size / 2**20, 1), "use": use}
    if suffix == ".onnx":
        out["finetune"] = _finetunable(path)
    return out


def _finetunable(path: Path) -> str:
    """Whether --depth-model finetune can train an ONNX file's network: the converter's verdict."""
    if not available("onnx"):
        return f"cannot tell: {install_hint('onnx')}"
    try:
        graph = convert(path)
    except FormatError as exc:
        return f"no: {exc}"
    return f"yes ({len(graph.nodes)} nodes, {sum(p.numel() for p in graph.parameters()):,} weights)"


def capabilities(weights: list[Path]) -> dict:
    """Which priors and flow estimators can run here (each registry entry's own readiness), with what is
    missing for the others."""
    given = [_weights_file(p) for p in weights]
    files = [Path(w["path"]) for w in given if w["found"]]

    def row(ok: bool, note: str) -> dict:
        return {"ready": ok, "note": note}

    priors = {kind.syntax: row(*kind.ready(files)) for kind in PRIORS.values() if kind.ready is not None}
    flows = {kind.syntax.partition("[")[0]: row(*(kind.ready(files) if kind.ready else (True, "needs no weights")))
             for kind in FLOWS.values() if not kind.from_input}
    return {"priors": priors, "flows": flows, "weights_given": given}


def missing_extras() -> dict[str, list[str]]:
    """Extras with a module that is not installed: {extra: [pip distributions]}."""
    out: dict[str, list[str]] = {}
    for extra, entries in EXTRAS.items():
        absent = [dist for module, dist, _ in entries if importlib.util.find_spec(module) is None]
        if absent:
            out[extra] = absent
    return out


def disk(folder: Path) -> dict:
    """Free space where the workspace goes (the nearest existing parent of ``folder``)."""
    probe = folder.resolve()
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    usage = shutil.disk_usage(probe)
    return {"folder": str(folder), "free_gib": round(usage.free / 2**30, 1), "low": usage.free / 2**30 < MIN_FREE_GIB}


def collect(workspace: Path | None = None, weights: list[Path] | None = None, probe: bool = True) -> dict:
    """Everything ``dynadepth doctor`` reports, as a dict (``--json`` prints it)."""
    return {"dynadepth": __version__, "python": platform.python_version(), "platform": platform.platform(),
            "versions": versions(), "devices": devices(),
            "precision": {"probe": precision_probe() if probe else None, "cached": cached_precision(),
                          "cache": str(cache_dir() / "precision.json")},
            "disk": disk(workspace or Path.cwd()), "cache_free": disk(cache_dir()),
            **capabilities(list(weights or [])), "missing_extras": missing_extras()}


def format_report(info: dict) -> str:
    """The report as text, a section a topic."""
    lines = [f"dynadepth {info['dynadepth']} on Python {info['python']} ({info['platform']})", "", "versions"]
    for name, version in info["versions"].items():
        if version is not None or name in ("onnxruntime", "transformers", "pycolmap", "torch"):
            lines.append(f"  {name:24s} {version or 'not installed'}")
    dev = info["devices"]
    bf16 = {True: "yes", False: "no", None: "unknown"}[dev["cpu_bf16_instructions"]]
    lines += ["", "devices",
              f"  CPU  {dev['cpu_model']}: {dev['cpu_capability']}, bf16 instructions (AMX / AVX512-BF16) {bf16}, "
              f"{dev['cores']} cores, torch threads {dev['torch_threads']}"]
    lines += [f"  GPU  {g['name']}: {g['memory_gib']} GiB, bf16 {'yes' if g['bf16'] else 'no'}" for g in dev["gpus"]]
    if not dev["gpus"]:
        lines.append("  GPU  none (CUDA not available to torch): runs use the CPU")
    lines += ["", "precision (bf16=auto)"]
    probe = info["precision"]["probe"]
    if probe:
        lines.append(f"  CPU probe {probe['matmul']}: fp32 {probe['fp32_ms']} ms, bf16 {probe['bf16_ms']} ms "
                     f"-> auto expected to pick {probe['auto_expected']} on the CPU")
    if dev["gpus"]:
        lines.append(f"  CUDA: auto picks {'bf16' if dev['gpus'][0]['bf16'] else 'fp32 (TF32)'}")
    for entry in info["precision"]["cached"]:
        lines.append(f"  measured by an earlier run: mlp {'bf16' if entry['mlp_bf16'] else 'fp32'}, depth "
                     f"{'bf16' if entry['depth_bf16'] else 'fp32'}, {entry['threads']} thread(s) ({entry['for']})")
    if not info["precision"]["cached"]:
        lines.append(f"  no earlier run's measurement on this machine ({info['precision']['cache']})")
    lines += ["", "disk"]
    for key in ("disk", "cache_free"):
        d = info[key]
        warn = f"  LOW: under {MIN_FREE_GIB} GiB" if d["low"] else ""
        lines.append(f"  {d['folder']}: {d['free_gib']} GiB free{warn}")
    for title, rows in (("priors (`prior`)", info["priors"]), ("flow (`flow`)", info["flows"])):
        lines += ["", title]
        lines += [f"  {'ready  ' if r['ready'] else 'missing'} {name:18s} {r['note']}" for name, r in rows.items()]
    if info["weights_given"]:
        lines += ["", "weights given"]
        for w in info["weights_given"]:
            lines.append(f"  {w['path']}: " + (f"{w['size_mb']} MB" + (f", use as {w['use']}" if w["use"] else "")
                                               if w["found"] else "NOT FOUND"))
            if w.get("finetune"):
                lines.append(f"    `depth_model=finetune`: {w['finetune']}")
    lines += ["", "to install"]
    if info["missing_extras"]:
        lines += [f"  {install_hint(extra)}  ({', '.join(dists)})" for extra, dists in info["missing_extras"].items()]
    else:
        lines.append("  nothing: every optional part is installed")
    return "\n".join(lines)
