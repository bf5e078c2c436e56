"""The method with a REAL network's prior on exact ground truth: how much better than the prior it gets.

    python benchmarks/bench_prior.py [--scenes room cube] [--seeds 11 12 13] [--prior onnx:FILE]
                                     [--set KEY=VALUE ...] [--threads N] [--workdir DIR] [--json OUT]

Each scene (48 frames, 128x224) is rendered at each seed and run through the pipeline with ground-truth
cameras and flow and the given prior (default FastDepth, ``shared/models/fastdepth_7.onnx`` beside the
checkout: trained on NYU, metric, blurry, with a domain gap), ``fast`` preset: L1 rel Full / Dynamic /
Static of the prior and of the final depth (one median scale per sequence), the relative change, and
the scene flow's 3D end-point error against the exact one (gaps 1 and 8, static pixels in scene units,
moving pixels relative to the true motion). Targets: ours at least 30% better than the prior on Full,
and on Dynamic never worse than it. Beside the prior's own Dynamic score, the same prior at the static
scene's scale (median truth / prior over the static pixels): what moving objects held exactly where the
prior put them score once the static scene is right, the reference a run that corrects the static scene
starts from (the prior's own score fits its one scale to the objects' pixels too). Prints JSON, then a
Markdown table.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from dynadepth.metrics import evaluate_sequence
from dynadepth.metrics.errors import scene_flow_cell
from dynadepth.optimize.inputs import load_ground_truth
from dynadepth.optimize.train_config import requested_config
from dynadepth.pipeline import RunOptions, run
from dynadepth.runtime import describe_machine, machine_info
from dynadepth.synthetic import make_scene, render_clip, write_sintel_folder
from shared_options import add_common_options, set_up

SHARED = Path(__file__).resolve().parents[2] / "shared"


def prior_at_static_scale(folder: Path, ws: Path) -> float:
    """Dynamic L1 rel of the workspace's prior scaled by median(truth / prior) over the static pixels."""
    meta = json.loads((ws / "frames" / "frames.json").read_text())
    names = [record["name"] for record in meta["frames"]]
    truth, moving = load_ground_truth(folder, meta, list(range(len(names))), tuple(meta["size"]))
    prior = np.stack([np.load(ws / "prior" / f"{name}.npy") for name in names]).reshape(truth.shape)
    static = ~moving & np.isfinite(truth) & (truth > 0) & (truth <= 80.0) & (prior > 0)  # the metrics' valid pixels
    scale = float(np.median(truth[static] / prior[static]))
    return evaluate_sequence(prior, truth, moving, scale=scale)["dynamic"]["l1_rel"]


def one(scene: str, seed: int, args, root: Path) -> dict:
    folder = root / f"{scene}_{seed}"
    if not (folder / "meta.json").is_file():
        write_sintel_folder(render_clip(make_scene(scene, seed=seed)), folder)
    ws = root / f"ws_{scene}_{seed}"
    config = requested_config("fast", args.set, prior=args.prior)
    metrics = run(folder, ws, config, options=RunOptions(prior=args.prior))
    row = {"scene": scene, "seed": seed}
    for key in ("init", "final"):
        row[key] = {region: metrics[key][region]["l1_rel"] for region in ("full", "dynamic", "static")}
    row["change"] = {r: row["final"][r] / row["init"][r] - 1 for r in row["init"] if row["init"][r]}
    row["prior_dynamic_at_static_scale"] = prior_at_static_scale(folder, ws)
    row["scene_flow"] = metrics.get("scene_flow", {})
    row["seconds"] = metrics.get("seconds")
    return row


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", nargs="+", default=["room", "cube"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[11, 12, 13])
    parser.add_argument("--prior", default=f"onnx:{SHARED / 'models' / 'fastdepth_7.onnx'}")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    add_common_options(parser)
    args = parser.parse_args()
    set_up(args, verbose=True)
    root = args.workdir or Path(tempfile.mkdtemp(prefix="bench_prior_"))
    rows = [one(scene, seed, args, root) for scene in args.scenes for seed in args.seeds]
    result = {"benchmark": "prior", "machine": machine_info(), "prior": args.prior, "overrides": args.set,
              "rows": rows}
    text = json.dumps(result, indent=1)
    print(text)
    if args.json:
        args.json.write_text(text)
    print(f"\n{args.prior} {' '.join(args.set)} on {describe_machine(result['machine'])}\n")
    print("| scene | seed | prior Full / Dynamic / Static | prior Dynamic at the static scale | ours Full / Dynamic / "
          "Static | change Full / Dynamic | scene flow gap 1: static, moving (of motion) | gap 8 |\n"
          "|---|---|---|---|---|---|---|---|")
    for r in rows:
        a, b, c = r["init"], r["final"], r["change"]
        flow = [scene_flow_cell(r["scene_flow"].get(g, {})) for g in ("gap_1", "gap_8")]
        print(f"| {r['scene']} | {r['seed']} | {a['full']:.3f} / {a['dynamic']:.3f} / {a['static']:.3f} | "
              f"{r['prior_dynamic_at_static_scale']:.3f} | {b['full']:.3f} / {b['dynamic']:.3f} / {b['static']:.3f} | "
              f"{c['full']:+.0%} / {c['dynamic']:+.0%} | "
              f"{flow[0]} | {flow[1]} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
