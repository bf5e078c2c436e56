"""The editing effects on a synthetic room workspace, against the same effects with ground-truth depth.

    python benchmarks/bench_apps.py [--seed 0] [--workdir DIR] [--json OUT]

Renders `room` (48 frames, 128x224), runs `dynadepth run` (fast preset; the folder's GT cameras and
flow, simulated prior) and measures, in the workspace's units (cameras scaled by the calibration s):

- insertion: a textured box placed behind the path of the crossing sphere; its visibility composited
  with our depth against the same composite with ground-truth depth (target: agreement on >= 98% of the
  box's pixels) and flicker (share of box pixels whose visibility flips between consecutive frames
  where ground truth's does not), ours vs the prior's (target: ours flickers less);
- proxy segmentation: one box proxy per moving object, keyframed every 4 frames from the objects'
  true trajectories (a sphere's radius or a box's half-diagonal plus 3 cm, and along the camera ray
  plus 20% of the distance each way for the depth's own error), against the true object masks
  (target: IoU >= 0.9).

Prints JSON, then a table.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from dynadepth.apps.insert import InsertedObject, flicker, insert, visibility_agreement
from dynadepth.apps.segment import Proxy, segment
from dynadepth.config import make_config
from dynadepth.export import clean_results, load_results
from dynadepth.pipeline import run
from dynadepth.synthetic import make_scene, render_clip, write_sintel_folder


def _object_boxes(scene, s: float, frames: int, every: int = 4) -> list[Proxy]:
    """Box proxies around the moving objects, in the workspace's units (world times s)."""
    proxies = []
    for k, obj in enumerate(scene.objects):
        if not obj.moving:
            continue
        # A sphere's radius, a box's half-diagonal: the proxy holds the object whatever its rotation.
        radius = float(np.linalg.norm(obj.size[:3])) if obj.kind == "box" else float(obj.size[0])
        keys = []
        for t in [*range(0, frames, every), frames - 1]:
            centre = obj.trajectory.pose(t)[:3, 3]
            camera = scene.world_from_cam(t)[:3, 3]
            ray = centre - camera
            distance = float(np.linalg.norm(ray))
            # Box axes: z along the camera ray (depth errors move points along it), x, y across.
            z = ray / distance
            x = np.cross([0.0, 1.0, 0.0], z)
            x /= np.linalg.norm(x)
            rotation = Rotation.from_matrix(np.stack([x, np.cross(z, x), z], axis=1)).as_rotvec()
            across = 2 * (radius + 0.03)
            along = 2 * (radius + 0.03 + 0.2 * distance)
            keys.append({"frame": t, "position": (centre * s).tolist(), "rotation": rotation.tolist(),
                         "size": [across * s, across * s, along * s]})
        proxies.append(Proxy(obj.name, "box", keys, extra={"object_index": k}))
    return proxies


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frames", type=int, default=48)
    parser.add_argument("--workdir", type=Path)
    parser.add_argument("--json", type=Path)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a field of the fast preset, as dynadepth run --set")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    with tempfile.TemporaryDirectory() as tmp:
        root = args.workdir or Path(tmp)
        scene = make_scene("room", frames=args.frames, height=128, width=224, seed=args.seed)
        folder = root / "room"
        clip = render_clip(scene)
        if not (folder / "meta.json").is_file():
            write_sintel_folder(clip, folder)
        ws = root / "ws"
        run(folder, ws, make_config("fast", args.set), preset="fast")
        results = load_results(ws)
        s = json.loads((ws / "scale.json").read_text())["scale"]
        truth = clip.depth * s
        prior = clip.prior * s
        sphere = next(o for o in scene.objects if o.name == "crossing_sphere")
        path = np.array([sphere.trajectory.pose(t)[:3, 3] for t in range(args.frames)])
        anchor = path[len(path) // 2] + np.array([0.0, 0.0, 1.3])  # behind the sphere's path, mid-clip
        box = InsertedObject("box", (0.3 * s, 0.3 * s, 0.3 * s),
                             [{"frame": 0, "position": (anchor * s).tolist(), "rotation": [0.0, 0.5, 0.0]}])
        cleaned = clean_results(results)
        ours, gt, from_prior = (insert(results, box, depth) for depth in (results.depth, truth, prior))
        ours_clean = insert(results, box, cleaned.depth)
        insertion = {
            "box_pixels": int(gt["coverage"].sum()),
            "hidden_in_ground_truth": float(1 - gt["visible"][gt["coverage"]].mean()),
            "agreement_ours": visibility_agreement(ours["visible"], gt["visible"], gt["coverage"]),
            "agreement_prior": visibility_agreement(from_prior["visible"], gt["visible"], gt["coverage"]),
            "flicker_ours": flicker(ours["visible"], gt["visible"], gt["coverage"]),
            "flicker_prior": flicker(from_prior["visible"], gt["visible"], gt["coverage"]),
            "agreement_ours_clean_edges": visibility_agreement(ours_clean["visible"], gt["visible"], gt["coverage"]),
            "flicker_ours_clean_edges": flicker(ours_clean["visible"], gt["visible"], gt["coverage"]),
        }
        proxies = _object_boxes(scene, s, args.frames)
        labels = {"ours": segment(results, proxies), "ours, --clean-edges": segment(cleaned, proxies),
                  "ground truth": segment(results, proxies, truth)}
        iou = {}
        for which, lab in labels.items():
            iou[which] = {}
            for k, proxy in enumerate(proxies):
                true_mask = clip.object_index == proxy.extra["object_index"]
                mask = lab == k
                iou[which][proxy.name] = float((mask & true_mask).sum() / max((mask | true_mask).sum(), 1))
            union_true = np.isin(clip.object_index, [p.extra["object_index"] for p in proxies])
            union = lab >= 0
            iou[which]["all moving objects"] = float((union & union_true).sum() / max((union | union_true).sum(), 1))
        metrics = json.loads((ws / "metrics.json").read_text())
    result = {"benchmark": "apps", "seed": args.seed, "frames": args.frames,
              "overrides": args.set, "scale": s, "insertion": insertion,
              "segmentation_iou": iou, "depth_l1_rel": {k: metrics["final"][k]["l1_rel"] for k in ("full", "dynamic")},
              "checks": {"insertion agreement >= 98%": insertion["agreement_ours"] >= 0.98,
                         "flickers less than the prior": insertion["flicker_ours"] < insertion["flicker_prior"],
                         "proxy IoU >= 0.9 (all moving objects)": iou["ours"]["all moving objects"] >= 0.9,
                         "proxy IoU >= 0.9 with --clean-edges":
                             iou["ours, --clean-edges"]["all moving objects"] >= 0.9}}
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    print(f"\n| insertion (seed {args.seed}) | ours | prior |\n|---|---|---|")
    print(f"| visibility agrees with GT | {insertion['agreement_ours']:.2%} | {insertion['agreement_prior']:.2%} |")
    print(f"| flicker | {insertion['flicker_ours']:.3%} | {insertion['flicker_prior']:.3%} |")
    print("\n| proxy | IoU with our depth | with --clean-edges | with GT depth |\n|---|---|---|---|")
    for name in iou["ours"]:
        print(f"| {name} | {iou['ours'][name]:.3f} | {iou['ours, --clean-edges'][name]:.3f} "
              f"| {iou['ground truth'][name]:.3f} |")
    print()
    for name, ok in result["checks"].items():
        print(f"- [{'x' if ok else ' '}] {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
