"""The command line, measurements: `dynadepth eval` and `dynadepth bench`."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
from pathlib import Path

from dynadepth.cli.common import _size, add_flow_options, add_threads, render_flags
from dynadepth.config import make_config
from dynadepth.evaluate import bench
from dynadepth.evaluate.harness import METHODS, EvalSettings, evaluate_all
from dynadepth.prepare.flow_estimators import flow_choices
from dynadepth.runtime import cpu_times, machine_info, steal_share

log = logging.getLogger("dynadepth")


def add_bench(sub) -> None:
    bench = sub.add_parser("bench", help="benchmarks that print JSON and a Markdown table")
    bench.add_argument("what", choices=["method"], help="method: the method's accuracy and speed criteria")
    bench.add_argument("--seeds", type=int, nargs="+", default=[0], help="scene seeds (default 0)")
    bench.add_argument("--preset", default="fast")
    bench.add_argument("--frames", type=int, default=48)
    bench.add_argument("--size", type=_size, default=(128, 224))
    bench.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    bench.add_argument("--workdir", type=Path, help="keep scenes and workspaces here (default: a temp folder)")
    bench.add_argument("--skip", nargs="*", default=[], choices=["accuracy", "cost", "batching"])
    bench.add_argument("--json", type=Path, help="also write the JSON here")
    bench.add_argument("--paper-epochs", type=int, nargs=2, default=[1, 1], metavar=("WARMUP", "JOINT"),
                       help="epochs of the paper's schedule (one pair per step, every pixel) in the batching "
                       "comparison (default 1 1; the paper's 5 20 take days on a CPU)")
    bench.add_argument("--paper-pairs", type=int,
                       help="pairs per epoch of the paper's schedule (default: the preset's)")
    add_threads(bench)


def add_eval(sub) -> None:
    ev = sub.add_parser("eval", help="the paper's Table 1 protocol: every method on every sequence, tables and JSON")
    ev.add_argument("data", type=Path, nargs="+", help="Sintel-layout sequence folders (e.g. from synth-suite: "
                    "give the suite folder's sequences, DIR/*) or an MPI Sintel split (MPI-Sintel/training)")
    ev.add_argument("-o", "--output", type=Path, required=True, help="where table.md, table.csv, results.json "
                    "and the runs go")
    ev.add_argument("--methods", help="comma-separated subset of prior,cvd,analytic,ours-noprior,ours,ours-mask "
                    "(default all)")
    ev.add_argument("--flow", default="dis", help=f"{flow_choices()} (default dis)")
    add_flow_options(ev)
    ev.add_argument("--cameras", default="gt", choices=["gt", "sfm"], help="default gt (the data's .cam files)")
    ev.add_argument("--preset", default="fast", help="paper | fast | smoke (default fast)")
    ev.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config field")
    ev.add_argument("--prior", help="prior SPEC (default: the data's simulated prior when present, else "
                    "hf:depth-anything/Depth-Anything-V2-Small-hf)")
    ev.add_argument("--frames", default="clean", choices=["clean", "final", "video"],
                    help="MPI Sintel pass (default clean), or video: each sequence's video.mp4 alone (the data's "
                    "motion masks unread; give --cameras sfm and an estimated --flow)")
    ev.add_argument("--scale", default="calibration", choices=["calibration", "median"],
                    help="one scale per sequence: the pre-processing calibration (default, the paper) or the "
                    "median ratio to ground truth")
    ev.add_argument("--max-size", type=int, default=448, help="longest side of the working resolution (default 448)")
    ev.add_argument("--jobs", type=int, default=1, help="(sequence, method) runs trained at once, each in its own "
                    "process (default 1; on a CPU, 2 one-thread runs side by side finish sooner than one "
                    "after the other)")
    ev.add_argument("--threads", type=int, help="torch threads per run (default: all cores with --jobs 1, "
                    "else cores / jobs)")


def cmd_eval(args: argparse.Namespace) -> int:
    methods = tuple(m.strip() for m in args.methods.split(",")) if args.methods else tuple(METHODS)
    settings = EvalSettings(methods=methods, flow=args.flow, cameras=args.cameras, preset=args.preset,
                            overrides=args.set, prior=args.prior, frames=args.frames, scale=args.scale,
                            max_size=args.max_size, flow_refine=args.flow_refine, flow_size=args.flow_size)
    results = evaluate_all(args.data, args.output, settings, jobs=args.jobs, threads=args.threads)
    print((args.output / "table.md").read_text())
    failed = [(m, s) for m, v in results["methods"].items() for s, r in v["sequences"].items() if "error" in r]
    for method, seq in failed:
        error = render_flags(args, results["methods"][method]["sequences"][seq]["error"])
        print(f"failed: {seq} / {method}: {error}", file=sys.stderr)
    print(f"wrote {args.output}/table.md, table.csv, results.json ({results['settings']['seconds']:.0f} s)")
    return 1 if failed else 0


def cmd_bench(args: argparse.Namespace) -> int:
    before = cpu_times()
    with tempfile.TemporaryDirectory() as tmp:
        root = args.workdir or Path(tmp)
        result: dict = {"benchmark": "method", "machine": machine_info(), "preset": args.preset,
                        "frames": args.frames, "size": list(args.size), "overrides": args.set, "seeds": {}}
        if "accuracy" not in args.skip:
            for seed in args.seeds:
                accuracy = bench.accuracy(root, seed, args.preset, args.frames, args.size, args.set)
                result["seeds"][str(seed)] = {"accuracy": accuracy, "checks": bench.checks(accuracy)}
        room = bench._scene_folder(root, "room", args.seeds[0], args.frames, args.size)
        if "cost" not in args.skip:
            result["step_cost"] = bench.step_cost(room, make_config(args.preset, args.set))
        if "batching" not in args.skip:
            paper = {"warmup_epochs": args.paper_epochs[0], "joint_epochs": args.paper_epochs[1]}
            if args.paper_pairs:
                paper["pairs_per_epoch"] = args.paper_pairs
            result["batching"] = bench.batching(room, args.preset, args.set, paper)
    result["cpu_steal"] = steal_share(before)  # other guests' share of a shared virtual machine's CPU time
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    print(bench.report(result))
    return 0
