"""The editing effects on a synthetic room workspace, against the same effects with ground-truth depth.

    python benchmarks/bench_apps.py [--seed 0] [--size 128 224] [--workdir DIR] [--json OUT] [--set K=V]

Renders `room` (48 frames, 128x224 or ``--size H W``; 256 448 is the CLI's default working width and
takes about 3x as long), runs `dynadepth run` (fast preset; the folder's GT cameras and
flow, simulated prior) and measures, in the workspace's units (cameras scaled by the calibration s):

- insertion: a textured box placed behind the path of the crossing sphere; its visibility composited
  with our depth against the same composite with ground-truth depth (target: agreement on >= 98% of the
  box's pixels) and flicker (share of box pixels whose visibility flips between consecutive frames
  where ground truth's does not), ours vs the prior's (target: ours flickers less);
- proxy segmentation: one box proxy per moving object, keyframed every 4 frames from the objects'
  true trajectories (a sphere's radius or a box's half-diagonal plus 3 cm, and along the camera ray
  plus 20% of the distance each way for the depth's own error), against the true object masks
  (target: IoU >= 0.9). This asks each object's absolute distance of the depth;
- proxy segmentation as the paper's users make it (Sec. 5.4: boxes placed around the objects as the
  reconstruction shows them, on a few keyframes): one box per moving object fitted by
  ``dynadepth apps segment --keyframe-masks`` (apps.segment.fit_box_proxies, its default margins) on
  each depth being scored, from the true object masks of every 6th frame (9 of 48 keyframes) and
  interpolated between them; scored over all frames, and over the frames between keyframes alone
  (target: IoU >= 0.9). This asks the depth to keep each object coherent over time, whatever its
  distance. The same boxes fitted on the true depth show what the fitting itself loses.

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
from dynadepth.apps.segment import Proxy, fit_box_proxies, segment
from dynadepth.config import make_config
from dynadepth.export import clean_results, load_results
from dynadepth.pipeline import run
from dynadepth.runtime import machine_info
from dynadepth.synthetic import make_scene, render_clip, write_sintel_folder

KEYFRAME_EVERY = 6  # the paper's 3D segmentation needed keyframes on 8 of 121 frames; this is 9 of 48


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


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frames", type=int, default=48)
    parser.add_argument("--size", type=int, nargs=2, default=(128, 224), metavar=("HEIGHT", "WIDTH"),
                        help="the clip's resolution (default 128 224; the CLI's default working size is 448 wide)")
    parser.add_argument("--workdir", type=Path)
    parser.add_argument("--json", type=Path)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a field of the fast preset, as dynadepth run --set")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    with tempfile.TemporaryDirectory() as tmp:
        root = args.workdir or Path(tmp)
        scene = make_scene("room", frames=args.frames, height=args.size[0], width=args.size[1], seed=args.seed)
        folder = root / "room"
        rendered = (folder / "meta.json").is_file()
        if rendered:
            meta = json.loads((folder / "meta.json").read_text())
            found = [meta.get(k) for k in ("seed", "frames", "height", "width")]
            if found != [args.seed, args.frames, *args.size]:
                parser.error(f"{folder} holds the room at seed, frames, height, width = {found}, not "
                             f"{[args.seed, args.frames, *args.size]}: use another --workdir or delete it")
        clip = render_clip(scene)
        if not rendered:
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
        moving = [p.extra["object_index"] for p in proxies]
        union_true = np.isin(clip.object_index, moving)

        def per_object(lab):
            return {p.name: _iou(lab == k, clip.object_index == p.extra["object_index"]) for k, p in enumerate(proxies)}

        iou = {which: {**per_object(lab), "all moving objects": _iou(lab >= 0, union_true)}
               for which, lab in labels.items()}
        keys = [*range(0, args.frames, KEYFRAME_EVERY), args.frames - 1]
        between = np.array([t not in keys for t in range(args.frames)])
        masks = {p.name: {t: clip.object_index[t] == p.extra["object_index"] for t in keys} for p in proxies}
        fitted = {}
        for which, depth in {"ours": results.depth, "ours, --clean-edges": cleaned.depth, "prior": prior,
                             "ground truth": truth}.items():
            lab = segment(results, fit_box_proxies(results, masks, depth), depth)
            inside = lab >= 0
            fitted[which] = {"all frames": _iou(inside, union_true),
                             "between keyframes": _iou(inside[between], union_true[between]),
                             "precision": float((inside & union_true).sum() / max(inside.sum(), 1)),
                             "recall": float((inside & union_true).sum() / max(union_true.sum(), 1)),
                             **per_object(lab)}
        metrics = json.loads((ws / "metrics.json").read_text())
    result = {"benchmark": "apps", "machine": machine_info(), "seed": args.seed, "frames": args.frames,
              "size": list(args.size),
              "overrides": args.set, "scale": s, "insertion": insertion,
              "segmentation_iou": iou, "fitted_proxies_keyframe_every": KEYFRAME_EVERY,
              "segmentation_iou_fitted_proxies": fitted,
              "depth_l1_rel": {k: metrics["final"][k]["l1_rel"] for k in ("full", "dynamic")},
              "checks": {"insertion agreement >= 98%": insertion["agreement_ours"] >= 0.98,
                         "flickers less than the prior": insertion["flicker_ours"] < insertion["flicker_prior"],
                         "insertion agreement >= 98% with --clean-edges":
                             insertion["agreement_ours_clean_edges"] >= 0.98,
                         "flickers less than the prior with --clean-edges":
                             insertion["flicker_ours_clean_edges"] < insertion["flicker_prior"],
                         "proxy IoU >= 0.9 (all moving objects)": iou["ours"]["all moving objects"] >= 0.9,
                         "proxy IoU >= 0.9 with --clean-edges":
                             iou["ours, --clean-edges"]["all moving objects"] >= 0.9,
                         "fitted proxies: IoU >= 0.9": fitted["ours"]["all frames"] >= 0.9,
                         "fitted proxies: IoU >= 0.9 with --clean-edges":
                             fitted["ours, --clean-edges"]["all frames"] >= 0.9}}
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
    print(f"\n| boxes fitted on every {KEYFRAME_EVERY}th frame's mask, IoU | all frames | between keyframes "
          "| precision | recall | per object |\n|---|---|---|---|---|---|")
    for which, row in fitted.items():
        per = " / ".join(f"{row[p.name]:.2f}" for p in proxies)
        print(f"| {which} | {row['all frames']:.3f} | {row['between keyframes']:.3f} | {row['precision']:.3f} "
              f"| {row['recall']:.3f} | {per} |")
    print()
    for name, ok in result["checks"].items():
        print(f"- [{'x' if ok else ' '}] {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
