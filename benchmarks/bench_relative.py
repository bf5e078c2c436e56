"""A relative prior (disparity up to a per-frame scale and shift), aligned by scale alone or by scale and shift.

    python benchmarks/bench_relative.py [--scenes room cube] [--seeds 0] [--alignments scale scale-shift]
                                        [--shift 0.1 0.3] [--threads N] [--workdir DIR] [--json OUT]

Each scene (48 frames, 128x224) is rendered at each seed; its simulated prior is turned into what a
relative network gives, disparity a_i / D + b_i with a per-frame scale a_i in [5, 50] and a shift b_i of
10-30% of the frame's median disparity (``--shift``), written as a ``--prior-kind disparity`` folder, and
run with ground-truth cameras and flow, ``fast`` preset, once per ``--prior-alignment``. Reports L1 rel
Full / Dynamic / Static (one median scale per sequence) of the prior as training starts from it and of
the final depth, and against the simulated prior itself (what a perfect alignment would start from).
Prints JSON, then a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from dynadepth.config import make_config
from dynadepth.io.atomic import save_npy
from dynadepth.metrics import evaluate_sequence
from dynadepth.pipeline import RunOptions, run
from dynadepth.runtime import describe_machine, machine_info
from dynadepth.synthetic import make_scene, render_clip, write_sintel_folder
from shared_options import add_common_options, set_up

REGIONS = ("full", "dynamic", "static")


def relative_folder(clip, folder: Path, rng: np.random.Generator, shift: tuple[float, float]) -> None:
    for i, depth in enumerate(clip.prior):
        a = rng.uniform(5, 50)
        disparity = a / depth.astype(np.float64)
        save_npy(folder / f"frame_{i + 1:04d}.npy", (disparity + rng.uniform(*shift) * np.median(disparity))
                 .astype(np.float32))


def one(scene: str, seed: int, alignment: str, args, root: Path) -> dict:
    folder, prior_dir = root / f"{scene}_{seed}", root / f"{scene}_{seed}_relative"
    clip = render_clip(make_scene(scene, seed=seed))
    if not (folder / "meta.json").is_file():
        write_sintel_folder(clip, folder)
    if not prior_dir.is_dir():
        relative_folder(clip, prior_dir, np.random.default_rng(seed), tuple(args.shift))
    ws = root / f"ws_{scene}_{seed}_{alignment}"
    options = RunOptions(prior=f"folder:{prior_dir}", prior_kind="disparity", prior_alignment=alignment)
    metrics = run(folder, ws, make_config("fast"), options=options)
    row = {"scene": scene, "seed": seed, "alignment": alignment}
    for key in ("init", "final"):
        row[key] = {r: metrics[key][r]["l1_rel"] for r in REGIONS}
    simulated = evaluate_sequence(clip.prior, clip.depth, clip.dynamic_mask, scale="median")
    row["simulated_prior"] = {r: simulated[r]["l1_rel"] for r in REGIONS}
    row["seconds"] = metrics.get("seconds")
    return row


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", nargs="+", default=["room"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--alignments", nargs="+", default=["scale", "scale-shift"])
    parser.add_argument("--shift", nargs=2, type=float, default=[0.1, 0.3])
    add_common_options(parser)
    args = parser.parse_args()
    set_up(args, verbose=True)
    root = args.workdir or Path(tempfile.mkdtemp(prefix="bench_relative_"))
    rows = [one(scene, seed, a, args, root) for scene in args.scenes for seed in args.seeds for a in args.alignments]
    result = {"benchmark": "relative prior", "machine": machine_info(), "shift": args.shift, "rows": rows}
    text = json.dumps(result, indent=1)
    print(text)
    if args.json:
        args.json.write_text(text)
    print(f"\nrelative prior, shift {args.shift[0]:.0%}-{args.shift[1]:.0%} of the median disparity, on "
          f"{describe_machine(result['machine'])}\n")
    print("| scene | seed | alignment | simulated prior | prior as aligned | ours | seconds |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        cells = [" / ".join(f"{r[k][g]:.3f}" for g in REGIONS) for k in ("simulated_prior", "init", "final")]
        print(f"| {r['scene']} | {r['seed']} | {r['alignment']} | {cells[0]} | {cells[1]} | {cells[2]} | "
              f"{r['seconds']:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
