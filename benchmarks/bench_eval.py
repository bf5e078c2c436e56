"""The evaluation harness on the default suite: the table, its acceptance checks and its wall time.

    python benchmarks/bench_eval.py [--seed 1] [--jobs 2] [--workdir DIR] [--json OUT] [--preset fast] [--flow dis]

Renders `dynadepth synth-suite --seed S` (six sequences, 32 frames, 112x192), runs `dynadepth eval`
with every method (input flow from the flow stage, DIS by default; cameras from the .cam files) and
prints the JSON, the table and its acceptance checks on the mean over sequences:

- ours reduces L1 rel against prior by at least 40% over Full, and improves Dynamic and Static;
- ours-noprior is worse than ours; ours-mask is at least as good as ours on Static;
- cvd is worse than ours on Dynamic;
- the whole table (rendering included) regenerates in under 60 minutes.

The default seed 1 was never used to tune anything (development used seeds 0 and 5). Run on one
machine in one go; the README's table comes from it.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from pathlib import Path

from dynadepth.evaluate.harness import EvalSettings, evaluate_all
from dynadepth.runtime import machine_info
from dynadepth.synthetic.suite import write_suite


def checks(results: dict, seconds: float) -> dict[str, bool]:
    def l1(method: str, region: str = "full") -> float:
        value = results["methods"][method]["mean"][region]["l1_rel"]
        return float("nan") if value is None else value

    return {
        "ours >= 40% better than prior (Full)": l1("ours") <= 0.6 * l1("prior"),
        "ours better than prior on Dynamic": l1("ours", "dynamic") < l1("prior", "dynamic"),
        "ours better than prior on Static": l1("ours", "static") < l1("prior", "static"),
        "ours-noprior worse than ours (Full)": l1("ours-noprior") > l1("ours"),
        "ours-mask at least as good as ours on Static": l1("ours-mask", "static") <= l1("ours", "static"),
        "cvd worse than ours on Dynamic": l1("cvd", "dynamic") > l1("ours", "dynamic"),
        "under 60 minutes": seconds < 3600,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--preset", default="fast")
    parser.add_argument("--flow", default="dis")
    parser.add_argument("--jobs", type=int, default=2, help="runs trained at once (default 2: on 2 cores, two "
                        "one-thread runs side by side; 1 runs them one after the other)")
    parser.add_argument("--workdir", type=Path, help="keep the suite and the runs here (default: a temp folder)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    with tempfile.TemporaryDirectory() as tmp:
        root = args.workdir or Path(tmp)
        start = time.perf_counter()
        folders = write_suite(root / "suite", seed=args.seed)
        render = time.perf_counter() - start
        results = evaluate_all(folders, root / "eval", EvalSettings(flow=args.flow, preset=args.preset),
                               jobs=args.jobs)
        seconds = time.perf_counter() - start
        table = (root / "eval" / "table.md").read_text()
    result = {"benchmark": "eval", "machine": machine_info(), "seed": args.seed, "jobs": args.jobs, "seconds": seconds,
              "render_seconds": render,
              "results": results, "checks": checks(results, seconds)}
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    print("\n" + table)
    print(f"\nsuite seed {args.seed}: {seconds / 60:.1f} min in all ({render:.0f} s rendering)\n")
    for name, ok in result["checks"].items():
        print(f"- [{'x' if ok else ' '}] {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
