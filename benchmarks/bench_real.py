"""Real clips end to end with real networks: a depth network's prior (ONNX) and learned flow (GMFlow).

    python benchmarks/bench_real.py [--clips tum lady] [--prior onnx:FILE] [--flow gmflow:FILE]
                                    [--flow-size 384] [--flow-refine auto|dis|none] [--max-size 448]
                                    [--workdir DIR] [--json OUT]

- tum: the TUM fr2/desk frames (static scene, motion-capture ground truth) with the published intrinsics
  and distortion: the cameras' ATE / path length and rotation errors, and the temporal consistency of the
  depth (metrics.temporal, every pixel static) for the prior and the final depth.
- lady: lady-running (a runner followed by a panning camera, no ground truth): registered frames, the
  temporal consistency of the static background (outside the motion masks) for the prior and the final
  depth, and seconds per stage.

For both, as `dynadepth viz` writes them into consistency.json: the temporal alignment error (TAE) along the
run's own cameras and flow, both ways, and the spatial noise of log depth where the image is flat
(:mod:`dynadepth.metrics.roughness`; at the pixels and on 4- and 8-pixel blocks, where blotches show), each
for the prior and the final depth (lower is better).

Defaults: FastDepth (``shared/models/fastdepth_7.onnx`` beside the checkout) and GMFlow with refinement
(``shared/models/gmflow-with-refine.pkl``), fast preset. GMFlow is slow on a CPU (README, Flow): the
stage seconds are part of the output. Prints JSON, then a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from dynadepth.io.flow_files import load_flow
from dynadepth.metrics.temporal import temporal_consistency
from dynadepth.optimize.train_config import requested_config
from dynadepth.pipeline import RunOptions, run
from dynadepth.prepare.cameras import load_json, load_tum, trajectory_errors
from dynadepth.prepare.masks import final_masks
from dynadepth.prepare.workspace import Workspace, cameras_path
from dynadepth.runtime import describe_machine, machine_info
from dynadepth.viz.outputs import workspace_consistency
from shared_options import add_common_options, set_up

SHARED = Path(__file__).resolve().parents[2] / "shared"
TUM_CAMERA = "520.9,521.0,325.1,249.7,0.2312,-0.7849,-0.0033,-0.0001,0.9172"


def consistency(ws: Path, masks: np.ndarray | None) -> dict:
    cams = load_json(cameras_path(ws))
    names = cams.names
    flows = {(i, i + 1): p for i in range(len(names) - 1) if (p := load_flow(ws / "flow", i, i + 1)) is not None}
    prior = np.stack([np.load(ws / "prior" / f"{n}.npy") for n in names])
    depth = np.stack([np.load(ws / "depth" / f"{n}.npz")["depth"] for n in names])
    masks = np.zeros(depth.shape, bool) if masks is None else masks
    before = temporal_consistency(prior, cams.K, cams.world_from_cam, flows, masks)
    after = temporal_consistency(depth, cams.K, cams.world_from_cam, flows, masks)
    viz = workspace_consistency(ws)  # the prior training started from, the trained range, the run's masks
    return {"temporal_prior": before, "temporal_final": after, "tae": viz["tae"], "roughness": viz["roughness"],
            "roughness_blocks": viz["roughness_blocks"]}


def bench(clip: str, root: Path, args) -> dict:
    ws = root / f"ws_{clip}"
    folder = SHARED / "data" / ("tum-fr2-desk/rgb" if clip == "tum" else "lady-running")
    options = RunOptions(prior=args.prior, flow=args.flow, flow_size=args.flow_size, flow_refine=args.flow_refine,
                         intrinsics=TUM_CAMERA if clip == "tum" else None)
    options.selection.max_size = args.max_size
    run(folder, ws, requested_config(args.preset, prior=args.prior), args.preset, options=options)
    out = {"workspace": str(ws), "stage_seconds": Workspace(ws).seconds()}
    cams = load_json(cameras_path(ws))
    out["registered"], out["frames"] = int(cams.registered.sum()), len(cams)
    if clip == "tum":
        meta = json.loads((ws / "frames" / "frames.json").read_text())
        times = [float(Path(r["source_file"]).stem) for r in meta["frames"]]
        truth = load_tum(folder.parent / "groundtruth_interp_20frames.txt", cams.names, times, np.eye(3), (480, 640))
        out["cameras"] = trajectory_errors(cams.world_from_cam, truth.world_from_cam)
        out |= consistency(ws, None)
    else:
        out |= consistency(ws, final_masks(Path(ws), cams.names))
    return out


def _pair(values: dict) -> str:
    """'prior -> ours' of a consistency.json entry, '-' for a missing side."""
    return " -> ".join("-" if values.get(k) is None else f"{values[k]:.4f}" for k in ("prior", "ours"))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", nargs="+", default=["tum", "lady"], choices=["tum", "lady"])
    parser.add_argument("--prior", default=f"onnx:{SHARED / 'models' / 'fastdepth_7.onnx'}")
    parser.add_argument("--flow", default=f"gmflow:{SHARED / 'models' / 'gmflow-with-refine.pkl'}")
    parser.add_argument("--flow-size", type=int)
    parser.add_argument("--flow-refine", choices=["auto", "dis", "none"], default="auto")
    parser.add_argument("--max-size", type=int, default=448)
    parser.add_argument("--preset", default="fast")
    add_common_options(parser)
    args = parser.parse_args()
    set_up(args, verbose=True)
    root = args.workdir or Path(tempfile.mkdtemp(prefix="bench_real_"))
    result = {"benchmark": "real", "machine": machine_info(), "prior": args.prior, "flow": args.flow,
              "flow_size": args.flow_size, "flow_refine": args.flow_refine, "max_size": args.max_size,
              "clips": {clip: bench(clip, root, args) for clip in args.clips}}
    text = json.dumps(result, indent=1)
    print(text)
    if args.json:
        args.json.write_text(text)
    print(f"\nreal clips with {args.prior} and {args.flow} on {describe_machine(result['machine'])}\n")
    print("| clip | registered | cameras ATE / path, rotation | temporal prior -> final (median, share > 5%) | "
          "TAE prior -> final | roughness prior -> final (pixels; 8-px blocks) | seconds (flow, optimize) |\n"
          "|---|---|---|---|---|---|---|")
    for clip, r in result["clips"].items():
        c = r.get("cameras")
        cam = f"{c['ate_fraction_of_path']:.2%}, {c['rotation_error_deg_mean']:.2f} deg" if c else "-"
        tp, tf = r["temporal_prior"], r["temporal_final"]
        print(f"| {clip} | {r['registered']}/{r['frames']} | {cam} | {tp['median']:.4f} / {tp['above_5pct']:.3f} -> "
              f"{tf['median']:.4f} / {tf['above_5pct']:.3f} | {_pair(r['tae'])} | {_pair(r['roughness'])}; "
              f"{_pair(r['roughness_blocks']['8'])} | "
              f"{r['stage_seconds'].get('flow', 0):.0f}, "
              f"{r['stage_seconds'].get('optimize', 0):.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
