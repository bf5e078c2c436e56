"""Benchmark: wall time to render a synthetic scene with its ground truth and simulated prior.

Target (issue "Foundation"): the default ``room`` (48 frames, 128x224) in under 60 s on 2 CPU cores.
Prints a JSON object and a Markdown table; ``--json PATH`` also writes the JSON.

    .venv/bin/python benchmarks/bench_synth.py [--scene room] [--repeats 3] [--write]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

from dynadepth.runtime import machine_info
from dynadepth.synthetic import make_scene, render_clip, write_sintel_folder

TARGET_SECONDS = 60.0


def measure(scene_name: str, frames: int, height: int, width: int, seed: int, write: bool) -> dict:
    start = time.perf_counter()
    clip = render_clip(make_scene(scene_name, frames=frames, height=height, width=width, seed=seed))
    rendered = time.perf_counter()
    if write:
        with tempfile.TemporaryDirectory() as tmp:
            write_sintel_folder(clip, Path(tmp) / "scene")
    done = time.perf_counter()
    return {"render_s": rendered - start, "write_s": done - rendered, "total_s": done - start}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", default="room")
    parser.add_argument("--frames", type=int, default=48)
    parser.add_argument("--size", default="128x224")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--write", action="store_true", help="also time writing the Sintel folder")
    parser.add_argument("--json", type=Path, help="write the JSON result here too")
    args = parser.parse_args()
    height, width = (int(x) for x in args.size.split("x"))
    runs = [measure(args.scene, args.frames, height, width, seed, args.write) for seed in range(args.repeats)]
    median = {key: statistics.median(r[key] for r in runs) for key in runs[0]}
    result = {
        "benchmark": "synth_render", "scene": args.scene, "frames": args.frames, "size": [height, width],
        "repeats": args.repeats, "median": median, "runs": runs, "target_s": TARGET_SECONDS,
        "meets_target": median["render_s"] < TARGET_SECONDS,
        "machine": machine_info(),
    }
    print(json.dumps(result, indent=2))
    print("\n| scene | frames | size | median render (s) | median write (s) | target (s) | ok |")
    print("|---|---|---|---|---|---|---|")
    print(f"| {args.scene} | {args.frames} | {height}x{width} | {median['render_s']:.1f} | {median['write_s']:.1f} "
          f"| {TARGET_SECONDS:.0f} | {'yes' if result['meets_target'] else 'NO'} |")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
