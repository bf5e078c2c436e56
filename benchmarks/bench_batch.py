"""dynadepth batch on this machine's CPUs: clips side by side against one after the other, a broken clip,
and a worker killed mid-clip.

    python benchmarks/bench_batch.py [--clips 4] [--frames 24] [--size 64x112] [--cpus 2] [--workdir DIR]
                                     [--json OUT]

Renders ``--clips`` small synthetic clips (room, cube, walker, traffic, ... at seed 0) and runs them with
the ``smoke`` preset (GT cameras and flow, the simulated prior):
1. one after the other, each with every CPU (``dynadepth batch --cpus-per-video CPUS`` runs one at a time);
2. side by side, one CPU each (``--cpus-per-video 1``), plus a broken clip (an unreadable frame), which must
   fail alone with its message;
3. one clip again, its Ray worker killed with SIGKILL once its optimisation has written a checkpoint: the
   clip must still finish, resumed from that checkpoint.
Prints JSON, then a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from dynadepth import engine
from dynadepth.batch import batch
from dynadepth.runtime import describe_machine, machine_info
from dynadepth.synthetic import make_scene, render_clip, write_sintel_folder

SCENES = ("room", "cube", "walker", "traffic", "orbit", "follow")
RUN = ["--preset", "smoke", "--set", "joint_epochs=8"]


def _clips(root: Path, count: int, frames: int, size: tuple[int, int]) -> list[Path]:
    out = []
    for scene in (SCENES * count)[:count]:
        folder = root / f"{scene}_{len(out)}"
        if not (folder / "meta.json").is_file():
            write_sintel_folder(render_clip(make_scene(scene, frames=frames, height=size[0], width=size[1], seed=0)),
                                folder)
        out.append(folder)
    return out


def _timed(clips, out: Path, cpus: float, run=RUN) -> tuple[float, list[dict]]:
    start = time.perf_counter()
    rows = batch([str(c) for c in clips], out, list(run), cpus=cpus)
    return time.perf_counter() - start, rows


def _killed(clip: Path, out: Path) -> dict:
    result: dict = {}
    run = ["--preset", "smoke", "--set", "joint_epochs=40", "--set", "checkpoint_minutes=0.02"]
    worker = threading.Thread(target=lambda: result.update(rows=batch([str(clip)], out, run, retries=2)))
    worker.start()
    checkpoint = out / clip.name / "checkpoints" / "last.pt"
    while not checkpoint.is_file() and worker.is_alive():
        time.sleep(0.2)
    pids = subprocess.run(["pgrep", "-f", "ray::_call"], capture_output=True, text=True).stdout.split()
    for pid in pids:
        os.kill(int(pid), signal.SIGKILL)
    worker.join()
    log_text = (out / clip.name / "run.log").read_text()
    return {"killed_workers": len(pids), "status": result["rows"][0]["status"],
            "resumed_from_checkpoint": "resuming from" in log_text}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", type=int, default=4)
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--size", default="64x112")
    parser.add_argument("--cpus", type=int, default=2)
    parser.add_argument("--workdir", type=Path)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    root = args.workdir or Path(tempfile.mkdtemp(prefix="bench_batch_"))
    size = tuple(int(v) for v in args.size.split("x"))
    clips = _clips(root / "clips", args.clips, args.frames, size)
    broken = root / "clips" / "broken"
    (broken / "clean").mkdir(parents=True, exist_ok=True)
    (broken / "clean" / "frame_0001.png").write_bytes(b"not a png")
    engine.start(cpus=args.cpus)
    try:
        serial_seconds, serial = _timed(clips, root / "serial", float(args.cpus))
        parallel_seconds, parallel = _timed([*clips, broken], root / "parallel", 1.0)
        killed = _killed(clips[0], root / "killed")
    finally:
        engine.stop()
    result = {"benchmark": "batch", "machine": machine_info(), "clips": len(clips), "frames": args.frames,
              "size": args.size, "cpus": args.cpus, "serial_seconds": serial_seconds,
              "parallel_seconds": parallel_seconds, "speed_up": serial_seconds / parallel_seconds,
              "serial": serial, "parallel": parallel, "killed": killed}
    text = json.dumps(result, indent=1, default=str)
    print(text)
    if args.json:
        args.json.write_text(text)
    done = [r for r in parallel if r["status"] == "done"]
    failed = [r for r in parallel if r["status"] != "done"]
    print(f"\n{len(clips)} clips of {args.frames} frames at {args.size}, smoke preset, on "
          f"{describe_machine(result['machine'])}, Ray with {args.cpus} CPUs\n")
    print("| run | seconds | clips done | failed |\n|---|---|---|---|")
    print(f"| one after the other, {args.cpus} CPUs each | {serial_seconds:.0f} | "
          f"{sum(r['status'] == 'done' for r in serial)} | 0 |")
    print(f"| side by side, 1 CPU each (+ a broken clip) | {parallel_seconds:.0f} | {len(done)} | "
          + ", ".join(f"{Path(r['clip']).name}: {r.get('error', '')[:60]}" for r in failed) + " |")
    print(f"\nspeed-up {result['speed_up']:.2f}x; killed worker: {killed}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
