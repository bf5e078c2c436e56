"""The photoreal suite: how long it takes to render, and whether a real depth network can read it.

    python benchmarks/bench_photoreal.py [--suite DIR] [--seed 0] [--scenes living kitchen ...] [--jobs 2]
                                         [--prior onnx:FILE] [--workdir DIR] [--json OUT]

Renders the physically based suite (``dynadepth synth-suite --kind photoreal``: eight 48-frame 256x448
sequences) into DIR (a rerun reuses finished sequences; a fresh render is timed), then runs a real
network's prior on every frame (default FastDepth, ``shared/models/fastdepth_7.onnx`` beside the checkout:
trained on NYU Depth v2, metric) and scores it against the exact depth: L1 rel Full / Dynamic / Static
with one median scale per sequence (the paper's protocol), and the per-frame rank correlation (Spearman)
between the prior and the truth, mean and worst frame. The same is measured on the analytic room (seed 0,
48 frames, 128x224), the scenes a real network could not read. Targets: the prior's L1 rel at most 0.40
on every photoreal sequence and its Spearman at least 0.6 on average. Prints JSON, then a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

from dynadepth.io.images import read_image, read_mask
from dynadepth.io.sintel import read_dpt
from dynadepth.metrics import evaluate_sequence
from dynadepth.model.onnx_depth import OnnxDepth
from dynadepth.runtime import describe_machine, machine_info
from dynadepth.synthetic import make_scene, render_clip, write_sintel_folder
from dynadepth.synthetic.suite import SUITES, write_suite
from shared_options import add_common_options, emit_json, print_checks, set_up

SHARED = Path(__file__).resolve().parents[2] / "shared"
MAX_DEPTH = 80.0


def read_prior(folder: Path, network: OnnxDepth) -> dict:
    """The network's depth on every frame of a Sintel-layout folder, scored against its exact depth."""
    names = sorted(p.stem for p in (folder / "clean").glob("*.png"))
    truth = np.stack([read_dpt(folder / "depth" / f"{n}.dpt") for n in names])
    moving = np.stack([read_mask(folder / "dynamic_mask" / f"{n}.png") for n in names])
    started = time.perf_counter()
    prior = np.stack([network(read_image(folder / "clean" / f"{n}.png")) for n in names])
    seconds = time.perf_counter() - started
    scores = evaluate_sequence(prior, truth, moving, scale="median", max_depth=MAX_DEPTH)
    rank = []
    for p, g in zip(prior, truth, strict=True):
        valid = np.isfinite(g) & (g > 0) & (g <= MAX_DEPTH)
        rank.append(float(spearmanr(p[valid], g[valid]).statistic))
    return {"sequence": folder.name, "frames": len(names), "size": list(truth.shape[1:]),
            "l1_rel": {r: scores[r]["l1_rel"] for r in ("full", "dynamic", "static")},
            "spearman_mean": float(np.mean(rank)), "spearman_min": float(np.min(rank)),
            "network_seconds_per_frame": seconds / len(names)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", type=Path, help="the photoreal suite's folder (rendered there when missing)")
    parser.add_argument("--seed", type=int, default=0, help="the suite's seed (default 0)")
    parser.add_argument("--scenes", nargs="+", help="a subset of the suite")
    parser.add_argument("--jobs", type=int, default=2, help="sequences rendered at once (default 2)")
    parser.add_argument("--prior", default=f"onnx:{SHARED / 'models' / 'fastdepth_7.onnx'}")
    add_common_options(parser)
    args = parser.parse_args()
    set_up(args, verbose=True)
    root = args.workdir or Path(tempfile.mkdtemp(prefix="bench_photoreal_"))
    suite = args.suite or root / "photoreal"
    scenes = tuple(args.scenes or SUITES["photoreal"][0])
    missing = [s for s in scenes if not (suite / s / "meta.json").is_file()]
    started = time.perf_counter()
    folders = write_suite(suite, seed=args.seed, scenes=scenes, kind="photoreal", jobs=args.jobs)
    render_seconds = time.perf_counter() - started if missing else None
    network = OnnxDepth(args.prior.removeprefix("onnx:"))
    rows = [read_prior(folder, network) | {"kind": "photoreal"} for folder in folders]
    room = root / "analytic_room_0"
    if not (room / "meta.json").is_file():
        write_sintel_folder(render_clip(make_scene("room", frames=48, height=128, width=224, seed=0)), room)
    rows.append(read_prior(room, network) | {"kind": "analytic"})
    photoreal = [r for r in rows if r["kind"] == "photoreal"]
    result = {"benchmark": "photoreal", "machine": machine_info(), "prior": args.prior, "suite": str(suite),
              "seed": args.seed, "rendered": missing, "render_seconds": render_seconds,
              "render": json.loads((folders[0] / "meta.json").read_text()).get("render"), "rows": rows}
    emit_json(result, args.json)
    print(f"\n{args.prior} on {describe_machine(result['machine'])}")
    if render_seconds is not None:
        print(f"rendered {len(missing)} sequences in {render_seconds:.0f} s ({args.jobs} at once)")
    print("\n| sequence | kind | size | prior L1 rel Full / Dynamic / Static | Spearman mean / worst frame |\n"
          "|---|---|---|---|---|")
    for r in rows:
        e = r["l1_rel"]
        print(f"| {r['sequence']} | {r['kind']} | {r['size'][0]}x{r['size'][1]} | {e['full']:.3f} / "
              f"{e['dynamic']:.3f} / {e['static']:.3f} | {r['spearman_mean']:.2f} / {r['spearman_min']:.2f} |")
    checks = {"prior L1 rel <= 0.40 on every photoreal sequence": all(r["l1_rel"]["full"] <= 0.40 for r in photoreal),
              "prior Spearman >= 0.6 on average over the photoreal suite":
                  float(np.mean([r["spearman_mean"] for r in photoreal])) >= 0.6}
    if render_seconds is not None and len(missing) == len(SUITES["photoreal"][0]):
        checks["the whole suite rendered in <= 30 minutes"] = render_seconds <= 1800
    print_checks(checks)
    return 0


if __name__ == "__main__":
    sys.exit(main())
