"""Benchmark: a 60-frame clip from an mp4 through every stage, timed stage by stage.

The synthetic `room` rendered at 224x384 (60 frames) and handed over only as its video.mp4, with its
simulated prior as a folder prior (``--prior folder:``) and its ground truth for scoring: frames (decode),
flow (DIS, gaps 1-8 both ways), prior, masks (automatic), cameras (pycolmap SfM, two passes, refinement),
scale, optimize (fast preset, precision chosen per machine), dense outputs.

Target: <= 600 s on 2 CPU cores, either kind of CPU; <= 120 s on one H100 (benchmarks/gpu_check.sh).
``--flow gmflow:FILE`` (with ``--flow-size``) runs the flow stage with GMFlow, refined by DIS, instead;
the target is DIS's.
Prints JSON (with the machine and the precision chosen) and a Markdown table; ``--json PATH`` writes it.

    python benchmarks/bench_clip.py [--frames 60] [--size 224x384] [--flow dis|gmflow:FILE] [--flow-size PX]
                                    [--workdir DIR] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
import time
from pathlib import Path

from dynadepth.config import make_config
from dynadepth.pipeline import RunOptions, run
from dynadepth.prepare.workspace import Workspace
from dynadepth.runtime import cpu_times, describe_machine, machine_info, steal_share
from dynadepth.synthetic import make_scene, render_clip, write_sintel_folder

CPU_TARGET_S, GPU_TARGET_S = 600.0, 120.0


def measure(root: Path, frames: int, size: tuple[int, int], preset: str, seed: int, flow: str = "dis",
            flow_size: int | None = None, device: str = "auto") -> dict:
    folder = root / f"room_{frames}_{size[0]}x{size[1]}_{seed}"
    if not (folder / "meta.json").is_file():
        write_sintel_folder(render_clip(make_scene("room", frames=frames, height=size[0], width=size[1], seed=seed)),
                            folder)
    ws = root / "ws"
    start = time.perf_counter()
    metrics = run(folder / "video.mp4", ws, make_config(preset, device=device), preset, resume=False,
                  options=RunOptions(prior=f"folder:{folder / 'prior'}", gt=str(folder), flow=flow,
                                       flow_size=flow_size))
    seconds = time.perf_counter() - start
    runtime = json.loads((ws / "runtime.json").read_text())
    return {"seconds": seconds, "stage_seconds": Workspace(ws).seconds(), "precision": runtime["precision"],
            "l1_rel": {stage: metrics[stage]["full"]["l1_rel"] for stage in ("init", "final")}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--size", default="224x384", help="HxW")
    parser.add_argument("--preset", default="fast")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workdir", type=Path, help="keep the clip and workspace here (default: a temp folder)")
    parser.add_argument("--flow", default="dis", help="dis (default) | gmflow:FILE | raft[:FILE] (as dynadepth run)")
    parser.add_argument("--flow-size", type=int, metavar="PX", help="gmflow: the short side it runs at")
    parser.add_argument("--device", default="auto", help="auto (CUDA when there), cpu, cuda")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    size = tuple(int(x) for x in args.size.lower().split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        root = args.workdir or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        before = cpu_times()
        result = measure(root, args.frames, size, args.preset, args.seed, args.flow, args.flow_size, args.device)
        result["cpu_steal"] = steal_share(before)
    machine = machine_info(None if args.device == "auto" else args.device)
    target = GPU_TARGET_S if machine.get("gpu") and args.device != "cpu" else CPU_TARGET_S
    result = {"benchmark": "clip", "machine": machine, "frames": args.frames, "size": list(size),
              "preset": args.preset, "flow": args.flow, "flow_size": args.flow_size, **result, "target_s": target,
              "meets_target": result["seconds"] <= target}
    print(json.dumps(result, indent=2))
    print(f"\n{args.frames} frames {size[0]}x{size[1]} from video.mp4, --flow {args.flow}, "
          f"on {describe_machine(machine)}\n")
    print("| stage | seconds |\n|---|---|")
    for stage, seconds in result["stage_seconds"].items():
        print(f"| {stage} | {seconds:.1f} |")
    print(f"| **total** (target {target:.0f}) | **{result['seconds']:.1f}** |")
    print(f"\nL1 rel prior {result['l1_rel']['init']:.4f} -> ours {result['l1_rel']['final']:.4f}")
    if result["cpu_steal"] is not None:  # a shared virtual machine's CPU time taken by other guests
        print(f"CPU steal during the run: {100 * result['cpu_steal']:.1f}% of the machine's CPU time")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
