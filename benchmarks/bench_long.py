"""Long clips: peak memory, seconds per frame, accuracy and seam flicker of the same synthetic scene at
several lengths.

    python benchmarks/bench_long.py [--lengths 48,300,1000] [--scene room] [--size 128x224]
                                    [--one-model 300] [--set KEY=VALUE ...] [--threads 1] [--workdir DIR]
                                    [--json OUT]

For each length N, renders the scene with ``dynadepth synth --frames N`` (the same scene and motion,
sampled N times) and runs ``dynadepth run`` on it (preset fast, its ground-truth cameras and flow and
the simulated prior; the scene flow not scored, 2 s a frame of evaluation) as a child process whose peak
resident memory (``ru_maxrss``) is measured. The
schedule is fast's per-frame one cut down (``--set``, default below) so that the longest clip runs in
about a quarter of an hour; every length gets the same visits per frame, so seconds per frame and the
error compare across lengths. Clips longer than ``segment_frames`` run in segments (fast: 150 frames,
overlap 16); ``--one-model N`` also runs length N as one segment (one scene-flow MLP over the clip).

Seam flicker: the temporal error (dynadepth.metrics.temporal.temporal_error, against the ground truth)
of the frame pairs (i, i + 1) inside a segment overlap against that of the other pairs.
Prints JSON, then a Markdown table and the targets.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from dynadepth.io.images import read_mask
from dynadepth.io.sintel import read_dpt, read_flo
from dynadepth.metrics.temporal import temporal_error
from dynadepth.runtime import describe_machine, machine_info
from shared_options import add_common_options, emit_json, print_checks

SCHEDULE = ["warmup_epochs=4", "joint_epochs=4", "pairs_per_frame=3", "pairs_per_epoch=0"]
"""fast's schedule cut down for the benchmark: 8 epochs of 3 pairs per frame, no floor (fast: 28 of 10, >= 600)."""


def _child(command: list[str], log: Path) -> tuple[float, float, int]:
    """Run ``command``; (seconds, peak RSS in MB, exit status)."""
    start = time.perf_counter()
    with open(log, "w") as out:
        process = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(process.pid, 0)
    return time.perf_counter() - start, usage.ru_maxrss / 1024, os.waitstatus_to_exitcode(status)


def _dynadepth(*args: str) -> list[str]:
    return [sys.executable, "-m", "dynadepth.cli", *args]


def _seam_flicker(folder: Path, ws: Path, segments: list[list[int]]) -> dict:
    """Temporal error of the pairs (i, i + 1) with both frames in a segment overlap, and of the others."""
    names = sorted(p.stem for p in (ws / "depth").glob("*.npz"))
    depth = np.stack([np.load(ws / "depth" / f"{n}.npz")["depth"] for n in names])
    gt = np.stack([read_dpt(folder / "depth" / f"{n}.dpt") for n in names])
    seam = np.zeros(len(names), dtype=bool)
    for a, b in itertools.pairwise(segments):
        seam[b[0]:a[1] - 1] = True  # pairs (i, i + 1) inside the overlap b[0] .. a[1] - 1
    flows = []
    for n in names[:-1]:
        flow = read_flo(folder / "flow" / f"{n}.flo")
        flows.append((flow, ~read_mask(folder / "occlusions" / f"{n}.png")))
    shape = depth.shape
    regions = {"seam": np.broadcast_to(seam[:, None, None], shape),
               "within": np.broadcast_to(~seam[:, None, None], shape)}
    return temporal_error(depth, gt, flows, regions) | {"seam_pairs": int(seam[:-1].sum())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--lengths", default="48,300,1000")
    parser.add_argument("--scene", default="room")
    parser.add_argument("--size", default="128x224")
    parser.add_argument("--one-model", type=int, default=0, metavar="N",
                        help="also run length N as one segment (segment_frames=0)")
    parser.add_argument("--set", action="append", default=None, metavar="KEY=VALUE",
                        help=f"schedule overrides (default: {' '.join(SCHEDULE)})")
    add_common_options(parser)
    args = parser.parse_args()
    threads = args.threads or 1
    root = args.workdir or Path(tempfile.mkdtemp(prefix="bench_long_"))
    root.mkdir(parents=True, exist_ok=True)
    overrides = args.set if args.set is not None else SCHEDULE
    env_note = describe_machine(machine_info("cpu") | {"torch_threads": threads})
    runs = [(int(n), None) for n in args.lengths.split(",")]
    if args.one_model:
        runs.append((args.one_model, 0))
    rows = []
    for frames, segment_frames in runs:
        folder = root / f"{args.scene}_{frames}"
        if not (folder / "meta.json").is_file():
            _child(_dynadepth("synth", args.scene, "-o", str(folder), "--frames", str(frames), "--size", args.size),
                   root / f"synth_{frames}.log")
        name = f"{frames}" + ("" if segment_frames is None else "_one_model")
        ws = root / f"ws_{name}"
        sets = [*overrides] + ([] if segment_frames is None else [f"segment_frames={segment_frames}"])
        command = _dynadepth("run", str(folder), "-o", str(ws), "--preset", "fast", "--threads", str(threads),
                             "--no-scene-flow-score",
                             *[a for s in sets for a in ("--set", s)])
        seconds, rss, status = _child(command, root / f"run_{name}.log")
        row = {"frames": frames, "one_model": segment_frames == 0, "status": status, "seconds": seconds,
               "peak_rss_mb": rss}
        if status == 0:
            metrics = json.loads((ws / "metrics.json").read_text())
            stages = json.loads((ws / "stages.json").read_text())
            optimize = stages["optimize"]["seconds"]
            row |= {"s_per_frame": seconds / frames, "optimize_s_per_frame": optimize / frames,
                    "stage_seconds": {k: v.get("seconds") for k, v in stages.items()},
                    "segments": metrics["segments"], "steps": len(json.loads((ws / "loss_curves.json").read_text())),
                    "l1_rel": {r: metrics["final"][r]["l1_rel"] for r in ("full", "dynamic", "static")},
                    "prior_l1_rel": metrics["init"]["full"]["l1_rel"]}
            if len(metrics["segments"]) > 1:
                row["flicker"] = _seam_flicker(folder, ws, metrics["segments"])
        rows.append(row)
        print(f"{name}: {json.dumps(row)}", file=sys.stderr)
    ok = [r for r in rows if r["status"] == 0 and not r["one_model"]]
    base = min(ok, key=lambda r: r["frames"]) if ok else None
    top = max(ok, key=lambda r: r["frames"]) if ok else None
    result = {"machine": env_note, "scene": args.scene, "size": args.size, "schedule": overrides, "runs": rows}
    checks = {}
    if base and top and top is not base:
        growth = (top["peak_rss_mb"] - base["peak_rss_mb"]) / (top["frames"] - base["frames"]) * 100
        result["summary"] = {
            "rss_growth_mb_per_100_frames": growth,
            "s_per_frame_ratio": top["s_per_frame"] / base["s_per_frame"],
            "optimize_s_per_frame_ratio": top["optimize_s_per_frame"] / base["optimize_s_per_frame"],
            "l1_rel_ratio": top["l1_rel"]["full"] / base["l1_rel"]["full"]}
        s = result["summary"]
        peak = top["peak_rss_mb"]
        checks = {f"peak RSS at {top['frames']} frames <= 3 GB ({peak:.0f} MB)": peak <= 3072,
                  f"RSS growth <= 100 MB per 100 frames ({growth:.0f})": growth <= 100,
                  f"seconds per frame within 1.3x of {base['frames']} frames ({s['s_per_frame_ratio']:.2f}x)":
                      s["s_per_frame_ratio"] <= 1.3,
                  f"L1 rel within 10% of {base['frames']} frames ({s['l1_rel_ratio']:.3f}x)":
                      abs(s["l1_rel_ratio"] - 1) <= 0.10}
        flicker = [r["flicker"] for r in ok if "flicker" in r and r["flicker"]["seam"] is not None]
        if flicker:
            checks["seam flicker no worse than within segments (" + ", ".join(
                f"{f['seam']:.4f} vs {f['within']:.4f}" for f in flicker) + ")"] = all(
                f["seam"] <= f["within"] * 1.05 for f in flicker)
    emit_json(result, args.json)
    print(f"\nMachine: {env_note}; scene {args.scene} {args.size}; schedule {' '.join(overrides)}\n")
    print("| frames | segments | peak RSS MB | s/frame (all) | s/frame (optimize) | steps | L1 rel full / dynamic / "
          "static | prior | flicker seam / within |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if r["status"] != 0:
            print(f"| {r['frames']} | failed ({r['status']}) | {r['peak_rss_mb']:.0f} | | | | | | |")
            continue
        f = r.get("flicker")
        label = f"{len(r['segments'])}" + (" (one model)" if r["one_model"] else "")
        print(f"| {r['frames']} | {label} | {r['peak_rss_mb']:.0f} | {r['s_per_frame']:.2f} | "
              f"{r['optimize_s_per_frame']:.2f} | {r['steps']} | "
              + " / ".join(f"{r['l1_rel'][k]:.4f}" for k in ("full", "dynamic", "static"))
              + f" | {r['prior_l1_rel']:.4f} | " + (f"{f['seam']:.4f} / {f['within']:.4f}" if f else "-") + " |")
    print_checks(checks)


if __name__ == "__main__":
    main()
