"""Benchmark: the cost model of a training run against the clip's length.

Seconds per training step (joint phase, the preset's window and pixels), per dense prediction of one
frame, and per run and per frame (steps x step + prediction) at 48, 120 and 300 frames of one size. The
step's work does not depend on what the frames show, so the clips are random images with a plane's
depth, identity-ish cameras and zero flow: only the sizes matter. The check: a run's cost grows no faster
than linearly with the frame count (per-frame cost at 300 frames <= 1.1 x at 48).

    python benchmarks/bench_cost.py [--frames 48 120 300] [--size 128x224] [--preset fast] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from dynadepth.config import make_config
from dynadepth.optimize.inputs import ClipInputs
from dynadepth.optimize.trainer import Trainer
from dynadepth.runtime import describe_machine, machine_info


def random_clip(frames: int, size: tuple[int, int], gaps: tuple[int, ...]) -> ClipInputs:
    height, width = size
    generator = torch.Generator().manual_seed(frames)
    K = torch.tensor([[0.8 * width, 0, width / 2], [0, 0.8 * width, height / 2], [0, 0, 1]]).expand(frames, 3, 3)
    poses = torch.eye(4).repeat(frames, 1, 1)
    poses[:, 0, 3] = torch.linspace(0, 0.5, frames)  # a sideways camera path
    flows, valid = {}, {}
    zero, ones = torch.zeros(height, width, 2), torch.ones(height, width, dtype=torch.bool)
    for k in gaps:
        for i in range(frames - k):
            flows[(i, i + k)], valid[(i, i + k)] = zero, ones  # shared tensors: the memory of one
    return ClipInputs(images=torch.rand(frames, 3, height, width, generator=generator),
                      prior=2.0 + torch.rand(frames, 1, height, width, generator=generator),
                      K=K.clone(), world_from_cam=poses, flows=flows, valid=valid)


def measure(frames: int, size: tuple[int, int], preset: str, repeats: int) -> dict:
    config = make_config(preset)
    trainer = Trainer(random_clip(frames, size, config.schedule.gaps), config)
    starts = torch.randint(0, max(frames - config.schedule.window, 0) + 1, (repeats + 1,), generator=torch.Generator()
                           .manual_seed(0)).tolist()
    times = []
    for n, start in enumerate(starts):
        begin = time.perf_counter()
        trainer.window_losses(start, train_depth=True, beta=config.losses.beta)["total"].backward()
        if n:  # the first builds the kernels
            times.append(time.perf_counter() - begin)
    step = statistics.median(times)
    begin = time.perf_counter()
    depth = trainer.predict_depth()
    trainer.predict_scene_flow(depth)
    predict = time.perf_counter() - begin
    run = trainer.total_steps * step + predict
    return {"frames": frames, "steps": trainer.total_steps, "step_s": step, "predict_s_per_frame": predict / frames,
            "run_s": run, "run_s_per_frame": run / frames, "precision": trainer.precision.to_dict()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, nargs="+", default=[48, 120, 300])
    parser.add_argument("--size", default="128x224", help="HxW")
    parser.add_argument("--preset", default="fast")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json")
    args = parser.parse_args()
    size = tuple(int(x) for x in args.size.lower().split("x"))
    rows = [measure(n, size, args.preset, args.repeats) for n in args.frames]
    growth = rows[-1]["run_s_per_frame"] / rows[0]["run_s_per_frame"]
    result = {"benchmark": "cost", "machine": machine_info(), "size": list(size), "preset": args.preset, "rows": rows,
              "per_frame_growth": growth, "at_most_linear": growth <= 1.1}
    print(json.dumps(result, indent=2))
    print(f"\n{args.preset} preset, {size[0]}x{size[1]}, on {describe_machine(result['machine'])}\n")
    print("| frames | steps | s / step | prediction s / frame | run s | run s / frame |\n|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['frames']} | {r['steps']} | {r['step_s']:.3f} | {r['predict_s_per_frame']:.3f} | {r['run_s']:.0f} "
              f"| {r['run_s_per_frame']:.2f} |")
    print(f"\nper-frame cost at {rows[-1]['frames']} frames / at {rows[0]['frames']}: {growth:.2f} "
          f"({'no faster than linear' if result['at_most_linear'] else 'FASTER than linear'})")
    if args.json:
        with open(args.json, "w") as handle:
            handle.write(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
