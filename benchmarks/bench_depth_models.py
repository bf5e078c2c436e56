"""Benchmark: what one training step costs with each depth model, in time and memory.

The ``residual`` model (a CNN correction over the prior) against ``finetune`` of a real ONNX network
(FastDepth, converted to torch and its own weights trained), at 128x224 and 256x448, the preset's window
and pixels, fp32 and bf16 for the depth model (the MLP as ``auto`` chooses it), and what ``auto`` picks.
A step is the joint phase's: the window's losses, backward, both optimisers' steps. Each case runs in a
fresh process, so that its peak resident memory is its own. The frames are random images over a
plane's depth with zero flow (bench_cost.py): a step's work depends on the sizes only. The check: a
fine-tuning step at 256x448 fits in 8 GiB.

    python benchmarks/bench_depth_models.py [--model PATH] [--sizes 128x224 256x448] [--preset fast] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

from dynadepth.config import make_config
from dynadepth.runtime import describe_machine, machine_info

MODELS = Path(__file__).resolve().parents[2] / "shared" / "models" / "fastdepth_7.onnx"


def _case(model: str, size: tuple[int, int], precision: str, preset: str, onnx_file: Path, repeats: int) -> dict:
    """One case in this process: seconds per step (median of ``repeats`` after one to warm up)."""
    from bench_cost import random_clip
    from dynadepth.model import FinetuneDepth
    from dynadepth.model.onnx_depth import OnnxDepth, OnnxNetwork
    from dynadepth.optimize.trainer import Trainer

    fields = [f"depth_model={model}", f"bf16_depth={precision}"]
    config = make_config(preset, fields)
    frames = max(24, config.schedule.window + 1)
    clip = random_clip(frames, size, config.schedule.gaps)
    depth_model = FinetuneDepth(OnnxNetwork(OnnxDepth(onnx_file))) if model == "finetune" else None
    begin = time.perf_counter()
    trainer = Trainer(clip, config, depth_model=depth_model)
    setup = time.perf_counter() - begin
    generator = torch.Generator().manual_seed(0)
    starts = torch.randint(0, frames - config.schedule.window + 1, (repeats + 1,), generator=generator).tolist()
    times = []
    for n, start in enumerate(starts):
        begin = time.perf_counter()
        values = trainer.window_losses(start, train_depth=True, beta=config.losses.beta)
        trainer.mlp_optimizer.zero_grad(set_to_none=True)
        trainer.depth_optimizer.zero_grad(set_to_none=True)
        values["total"].backward()
        trainer.mlp_optimizer.step()
        trainer.depth_optimizer.step()
        if n:
            times.append(time.perf_counter() - begin)
    parameters = sum(p.numel() for p in trainer.depth_model.parameters())
    return {"model": model, "size": list(size), "precision": precision, "step_s": statistics.median(times),
            "setup_s": setup, "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
            "depth_parameters": parameters, "chosen": trainer.precision.to_dict(), "window": config.schedule.window,
            "pixels": config.schedule.pixels}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, default=MODELS, help=f"the ONNX network to fine-tune (default {MODELS})")
    parser.add_argument("--sizes", nargs="+", default=["128x224", "256x448"], help="HxW")
    parser.add_argument("--preset", default="fast")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--json", type=Path)
    parser.add_argument("--case", help=argparse.SUPPRESS)  # model:HxW:precision, run in this process
    args = parser.parse_args()
    if args.case:
        model, size, precision = args.case.split(":")
        shape = tuple(int(x) for x in size.split("x"))
        print(json.dumps(_case(model, shape, precision, args.preset, args.model, args.repeats)))
        return
    if not args.model.is_file():
        sys.exit(f"{args.model}: no such file; give --model PATH of an ONNX depth network (e.g. FastDepth)")
    rows = []
    for size in args.sizes:
        for model in ("residual", "finetune"):
            for precision in ("false", "true", "auto"):
                command = [sys.executable, __file__, "--case", f"{model}:{size}:{precision}", "--model",
                           str(args.model), "--preset", args.preset, "--repeats", str(args.repeats)]
                done = subprocess.run(command, capture_output=True, text=True, check=False)
                if done.returncode:
                    sys.exit(f"case {model} {size} bf16_depth={precision} failed:\n{done.stderr[-3000:]}")
                rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
    machine = machine_info()

    def row(model, size, precision):
        return next(r for r in rows if r["model"] == model and r["size"] == size and r["precision"] == precision)

    ratios = {}
    for size in args.sizes:
        shape = [int(x) for x in size.split("x")]
        ratios[size] = row("finetune", shape, "auto")["step_s"] / row("residual", shape, "auto")["step_s"]
    largest = [int(x) for x in args.sizes[-1].split("x")]
    checks = {f"fine-tuning at {args.sizes[-1]} peaks under 8 GiB":
              max(r["peak_rss_gib"] for r in rows if r["model"] == "finetune" and r["size"] == largest) < 8}
    result = {"benchmark": "depth_models", "machine": machine, "preset": args.preset, "onnx": str(args.model),
              "rows": rows, "finetune_over_residual_auto": ratios, "checks": checks}
    print(json.dumps(result, indent=2))
    print(f"\n{args.preset} preset (window {rows[0]['window']}, {rows[0]['pixels']} pixels), "
          f"on {describe_machine(machine)}\n")
    print("| size | depth model | parameters | bf16_depth | chose | s / step | peak memory GiB |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        chose = "bf16" if r["chosen"].get("depth_bf16") else "fp32"
        print(f"| {r['size'][0]}x{r['size'][1]} | {r['model']} | {r['depth_parameters']:,} | {r['precision']} "
              f"| {chose} | {r['step_s']:.3f} | {r['peak_rss_gib']:.2f} |")
    print()
    for size, ratio in ratios.items():
        print(f"- {size}: a fine-tuning step costs {ratio:.2f}x a residual step (each at its auto precision)")
    for name, ok in checks.items():
        print(f"- [{'x' if ok else ' '}] {name}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
