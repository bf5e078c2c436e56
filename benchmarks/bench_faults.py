"""Crash anywhere, rerun, same result: SIGKILLs at moments spread over every stage of a run from an mp4.

    python benchmarks/bench_faults.py [--kills 40] [--frames 16] [--prior auto|sfm|onnx:FILE] [--seed 0]
                                      [--workdir DIR] [--json OUT]

A synthetic `room` clip is handed over as its video.mp4 and run as a user runs it (`dynadepth run video.mp4
--prior P --flow dis --preset smoke --threads 1`: SfM cameras, DIS flow, a network prior where one is
there: `auto` takes the FastDepth ONNX file of the shared models, else `--prior sfm`). An uninterrupted
run is made twice (the result must repeat to the bit) and timed stage by stage. Then each trial starts
the same command on an empty workspace and kills its whole process group with SIGKILL, as a crash or a
power cut would, at one of these moments, in turn:

- ``time``: a random moment inside one stage (the stages taken in turn, and the start-up before them): once
  the workspace's record shows that stage running, after a random part of its length in the uninterrupted
  run;
- ``write``: the moment a temporary file of an atomic write appears (an output or a checkpoint being
  written), after a random number of earlier ones;
- ``mapping``: while a COLMAP mapping process runs (WS/sfm/mapping_*);
- ``checkpoint``: while a training checkpoint is being written.

The same command is then run again to the end, and its depth maps, scene flow, cameras, scale and
metrics are compared with the uninterrupted run's, array by array (bit for bit), and every file of the
workspace is read back (no partial file may pass as complete). Prints JSON, then a table: kills /
identical / differed / failed, per moment and per stage.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

from dynadepth.io.atomic import is_temporary
from dynadepth.prepare.workspace import STAGES
from dynadepth.runtime import machine_info
from dynadepth.synthetic import make_scene, render_clip, write_sintel_folder
from shared_options import emit_json

MODELS = Path(__file__).resolve().parents[2] / "shared" / "models"
TRIGGERS = ("time", "write", "mapping", "checkpoint")
COMPARED = ("depth", "scene_flow", "disparity", "preview")  # folders compared: arrays bit for bit, images byte for byte
COMPARED_FILES = ("cameras.json", "scale.json")
POLL = 0.002  # s between looks at the workspace while waiting for a moment


def command(video: Path, ws: Path, prior: str) -> list[str]:
    """The user's command line, as a child process runs it."""
    return [sys.executable, "-c", "import sys; from dynadepth.cli import main; sys.exit(main())", "run",
            str(video), "-o", str(ws), "--prior", prior, "--flow", "dis", "--preset", "smoke", "--threads", "1"]


def _start(cmd: list[str], log: Path) -> subprocess.Popen:
    with open(log, "ab") as out:
        return subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)  # its own process group: the kill takes COLMAP's too


def _stage_now(ws: Path) -> str:
    """The stage a workspace's record says is running (or 'start-up' before the first)."""
    try:
        record = json.loads((ws / "stages.json").read_text())
    except (OSError, ValueError):
        return "start-up"
    running = [name for name in STAGES if name in record and not record[name].get("finished")]
    return running[0] if running else ("start-up" if not record else "between stages")


def timed_reference(cmd: list[str], ws: Path, log: Path) -> tuple[float, dict[str, tuple[float, float]]]:
    """Run ``cmd`` to the end, watching WS/stages.json: (seconds in all, each stage's (start, end) seconds)."""
    start = time.monotonic()
    process = _start(cmd, log)
    windows: dict[str, list[float]] = {}
    while process.poll() is None:
        now = time.monotonic() - start
        try:
            record = json.loads((ws / "stages.json").read_text())
        except (OSError, ValueError):
            record = {}
        for name, entry in record.items():
            window = windows.setdefault(name, [now, now])
            if not entry.get("finished"):
                window[1] = now
        time.sleep(0.01)
    if process.returncode != 0:
        raise RuntimeError(f"the uninterrupted run failed (exit {process.returncode}); see {log}")
    total = time.monotonic() - start
    first = min((w[0] for w in windows.values()), default=total)
    return total, {"start-up": (0.0, first), **{k: (a, b) for k, (a, b) in windows.items()}}


def _temporary_files(ws: Path, only: str | None = None) -> list[Path]:
    found = []
    for dirpath, _, names in os.walk(ws):
        for name in names:
            if name.startswith(".") and is_temporary(Path(name)) and (only is None or only in dirpath):
                found.append(Path(dirpath, name))
    return found


def kill_at(cmd: list[str], ws: Path, log: Path, trigger: str, at: float, count: int, limit: float,
            stage: str = "start-up") -> dict:
    """Start ``cmd`` on ``ws`` and SIGKILL its process group at the moment (``trigger``: ``at`` s after
    ``stage`` began; the ``count``-th temporary file; a COLMAP mapping; a checkpoint write). Returns what
    happened."""
    start = time.monotonic()
    process = _start(cmd, log)
    seen: set[Path] = set()
    began = start if stage == "start-up" else None
    while process.poll() is None:
        elapsed = time.monotonic() - start
        fire = elapsed > limit
        if trigger == "time":
            if began is None and _stage_now(ws) == stage:
                began = time.monotonic()
            fire = fire or (began is not None and time.monotonic() - began >= at)
        elif trigger == "write":
            seen.update(_temporary_files(ws))
            fire = fire or len(seen) >= count
        elif trigger == "mapping":
            fire = fire or (any((ws / "sfm").rglob("mapping_*/task.pkl")) and elapsed >= at)
        elif trigger == "checkpoint":
            fire = fire or bool(_temporary_files(ws, only="checkpoints"))
        if fire:
            stage = _stage_now(ws)
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
            return {"killed": True, "after_s": round(elapsed, 3), "stage": stage}
        time.sleep(POLL)
    return {"killed": False, "after_s": round(time.monotonic() - start, 3), "stage": "finished first",
            "exit": process.returncode}


def read_back(ws: Path) -> list[str]:
    """Every file a reader would take as complete, read in full: the names of those that fail."""
    bad = []
    for path in ws.rglob("*"):
        if not path.is_file() or path.name.startswith("."):
            continue
        try:
            if path.suffix == ".npz":
                with np.load(path) as data:
                    for key in data.files:
                        np.asarray(data[key])  # reads the member whole (zip checks its CRC)
            elif path.suffix == ".json":
                json.loads(path.read_text())
        except Exception as exc:
            bad.append(f"{path.relative_to(ws)} ({type(exc).__name__})")
    return bad


def differences(reference: Path, ws: Path) -> list[str]:
    """What differs between two finished workspaces' results (arrays bit for bit; JSON as parsed)."""
    out = []
    for folder in COMPARED:
        names = sorted(p.name for p in (reference / folder).iterdir() if not p.name.startswith("."))
        if not names or names != sorted(p.name for p in (ws / folder).iterdir() if not p.name.startswith(".")):
            out.append(f"{folder}/: other files")
            continue
        for name in names:
            if not name.endswith(".npz"):
                if (reference / folder / name).read_bytes() != (ws / folder / name).read_bytes():
                    out.append(f"{folder}/{name}")
                continue
            with np.load(reference / folder / name) as a, np.load(ws / folder / name) as b:
                if a.files != b.files or any(not np.array_equal(a[k], b[k]) for k in a.files):
                    out.append(f"{folder}/{name}")
    for name in COMPARED_FILES:
        if json.loads((reference / name).read_text()) != json.loads((ws / name).read_text()):
            out.append(name)
    a, b = (json.loads((w / "loss_curves.json").read_text()) for w in (reference, ws))
    if a != b:
        out.append("loss_curves.json")
    return out


def make_clip(folder: Path, frames: int, seed: int) -> Path:
    clip_dir = folder / f"room_{frames}_{seed}"
    if not (clip_dir / "video.mp4").is_file():
        write_sintel_folder(render_clip(make_scene("room", frames=frames, seed=seed)), clip_dir)
    return clip_dir / "video.mp4"


def plan(kills: int, windows: dict[str, tuple[float, float]], rng: random.Random,
         triggers: tuple[str, ...] = TRIGGERS) -> list[tuple[str, str, float, int]]:
    """(trigger, stage, seconds into it, count) of each trial: the triggers in turn, a time trigger's stage in
    turn (start-up first, then the stages in the order they ran)."""
    stages = ["start-up", *sorted((k for k in windows if k != "start-up"), key=lambda k: windows[k][0])]
    out, timed = [], 0
    for k in range(kills):
        trigger = triggers[k % len(triggers)]
        if trigger == "time":
            stage = stages[timed % len(stages)]
            a, b = windows[stage]
            timed += 1
            out.append((trigger, stage, rng.uniform(0.0, max(b - a, 0.0)), 0))
        elif trigger == "mapping":
            out.append((trigger, "cameras", rng.uniform(0.0, 0.5), 0))
        else:
            out.append((trigger, "", 0.0, rng.randint(1, 60)))
    return out


def run_trials(video: Path, prior: str, folder: Path, kills: int, seed: int, rerun_limit: float = 600.0,
               triggers: tuple[str, ...] = TRIGGERS, repeat_reference: bool = True) -> dict:
    """The whole benchmark in ``folder``; returns its result (see the module's docstring)."""
    logs = folder / "logs"
    shutil.rmtree(logs, ignore_errors=True)
    logs.mkdir(parents=True)
    reference = folder / "reference"
    shutil.rmtree(reference, ignore_errors=True)
    total, windows = timed_reference(command(video, reference, prior), reference, logs / "reference.log")
    repeatable = None
    if repeat_reference:
        again = folder / "reference_again"
        shutil.rmtree(again, ignore_errors=True)
        subprocess.run(command(video, again, prior), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
        repeatable = not differences(reference, again)
    rng = random.Random(seed)
    trials = []
    for k, (trigger, stage, at, count) in enumerate(plan(kills, windows, rng, triggers)):
        ws = folder / f"trial_{k:03d}"
        shutil.rmtree(ws, ignore_errors=True)
        log = logs / f"trial_{k:03d}.log"
        trial = {"trial": k, "trigger": trigger} | kill_at(command(video, ws, prior), ws, log, trigger, at, count,
                                                            limit=2 * total + 30, stage=stage)
        try:
            rerun = subprocess.run(command(video, ws, prior), stdout=open(log, "ab"), stderr=subprocess.STDOUT,
                                   timeout=rerun_limit, check=False)
            code = rerun.returncode
        except subprocess.TimeoutExpired:
            code = "hang"
        if code != 0:
            trial |= {"outcome": "failed", "rerun_exit": code, "log": str(log)}
        else:
            bad, diff = read_back(ws), differences(reference, ws)
            leftovers = [str(p.relative_to(ws)) for p in _temporary_files(ws)]
            trial |= {"outcome": "identical" if not (bad or diff or leftovers) else "differed",
                      "unreadable": bad, "differs": diff[:10], "temporary_files_left": leftovers}
        trials.append(trial)
        print(f"trial {k}: {trigger} -> killed in {trial['stage']} after {trial['after_s']} s: {trial['outcome']}",
              file=sys.stderr, flush=True)
        if trial["outcome"] == "identical":
            shutil.rmtree(ws, ignore_errors=True)
    outcomes = Counter(t["outcome"] for t in trials if t["killed"])
    return {"clip": str(video), "prior": prior, "seed": seed, "uninterrupted_s": round(total, 2),
            "stage_windows_s": {k: [round(a, 2), round(b, 2)] for k, (a, b) in windows.items()},
            "reference_repeats_bit_for_bit": repeatable,
            "kills": sum(t["killed"] for t in trials), "identical": outcomes["identical"],
            "differed": outcomes["differed"], "failed": outcomes["failed"],
            "finished_before_the_kill": sum(not t["killed"] for t in trials),
            "stages_hit": dict(Counter(t["stage"] for t in trials if t["killed"])), "trials": trials}


def table(result: dict) -> str:
    rows = ["| moment | kills | identical | differed | failed |", "|---|---|---|---|---|"]
    for trigger in TRIGGERS:
        group = [t for t in result["trials"] if t["trigger"] == trigger and t["killed"]]
        count = Counter(t["outcome"] for t in group)
        rows.append(f"| {trigger} | {len(group)} | {count['identical']} | {count['differed']} | {count['failed']} |")
    rows.append(f"| **all** | {result['kills']} | {result['identical']} | {result['differed']} | {result['failed']} |")
    stages = ", ".join(f"{k} {v}" for k, v in sorted(result["stages_hit"].items()))
    return "\n".join(rows) + f"\n\nkills by stage: {stages}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--kills", type=int, default=40)
    parser.add_argument("--frames", type=int, default=16)
    parser.add_argument("--seed", type=int, default=0, help="the clip's seed and the kill moments'")
    parser.add_argument("--prior", default="auto", help="auto (the FastDepth ONNX file when there), sfm, onnx:FILE")
    parser.add_argument("--workdir", type=Path, help="keep the clip, workspaces and logs here")
    parser.add_argument("--json", type=Path, help="also write the JSON result here")
    args = parser.parse_args()
    prior = args.prior
    if prior == "auto":
        onnx = MODELS / "fastdepth_7.onnx"
        prior = f"onnx:{onnx}" if onnx.is_file() else "sfm"
    folder = args.workdir or Path(tempfile.mkdtemp(prefix="dynadepth_faults_"))
    video = make_clip(folder, args.frames, args.seed)
    result = {"machine": machine_info("cpu")} | run_trials(video, prior, folder, args.kills, args.seed)
    emit_json(result, args.json)
    print()
    print(table(result))


if __name__ == "__main__":
    main()
