"""From a video file to consistent depth: the acceptance numbers of the pre-processing, measured.

    python benchmarks/bench_video.py [--seeds 0 1] [--skip room tum lady phone] [--flow dis|gmflow:FILE|...]
                                     [--flow-size PX] [--flow-refine auto|dis|none]
                                     [--phone native upscaled portrait] [--workdir DIR] [--json OUT]

- room: a synthetic `room` clip handed over only as video.mp4 (plus --prior folder:DIR/prior, and --gt
  for scoring): registered frames, camera-centre RMSE after a similarity alignment as a fraction of the
  path length, rotation errors, the focal length found; final depth L1 rel against the same run with
  ground-truth cameras and flow. ``--flow`` picks the room run's flow estimator (default dis, the CPU
  default; e.g. ``gmflow:FILE``, or ``raft`` / ``raft:FILE`` where RAFT's pretrained weights can be had;
  ``--flow-size`` the short side GMFlow runs at, ``--flow-refine`` what refines a learned flow); a
  non-default estimator gets its own workspace, ``ws_room_SEED_video_FLOW[_SIZE][_refine-R]``.
- phone: footage as a phone gives it. The room rendered at 270x480 (16:9) is run from its own mp4
  ("native"), from the same frames upscaled to a 1920x1080 H.264 mp4 ("upscaled"), and rendered at
  480x270 and stored as a phone stores portrait video: 1920x1080 pixels turned, with a display rotation
  of -90 degrees ("portrait"). Each works at 448x252 (or 252x448), a side that is not a multiple of 8,
  with SfM cameras and the simulated prior, scored against the exact ground truth at the working size:
  focal length on each axis (<= 1%), camera rotation (<= 1 degree max), centres (<= 2% of the path),
  and depth L1 rel within 10% of the native run's.
- tum: the real TUM fr2/desk frames: registered frames, ATE / path length and rotation errors against
  the motion-capture ground truth, with the published intrinsics (and distortion) and without any.
- lady: the real lady-running clip, fully offline (--flow dis --prior sfm): seconds per stage,
  registered frames, how much of each frame the automatic motion mask covers, and the temporal
  consistency of the static background (metrics.temporal) for the prior and for the final depth, with
  the preset as the CLI runs it with this prior (the sfm prior's registry adjustments) and, on the same
  pre-processing, without that adjustment (the preset's own depth rates) for comparison.

Prints JSON, then a Markdown table. Run on one machine in one go; the numbers in the README come from it.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from dynadepth.config import make_config
from dynadepth.io.flow_files import load_flow
from dynadepth.io.images import read_image
from dynadepth.io.sintel import read_cam
from dynadepth.io.video import write_video
from dynadepth.metrics.temporal import temporal_consistency
from dynadepth.optimize.train_config import prior_adjustment, requested_config
from dynadepth.pipeline import RunOptions, run
from dynadepth.prepare.cameras import load_json, load_tum, trajectory_errors
from dynadepth.prepare.flow_estimators import refinement
from dynadepth.prepare.masks import final_masks
from dynadepth.prepare.workspace import Workspace, cameras_path, share_preprocessing
from dynadepth.runtime import machine_info
from dynadepth.synthetic import make_scene, render_clip, write_sintel_folder
from shared_options import add_common_options, emit_json, print_checks, set_up

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
TUM_INTRINSICS = "520.9,521.0,325.1,249.7"
TUM_DISTORTION = "0.2312,-0.7849,-0.0033,-0.0001,0.9172"


def _camera_errors(ws: Path, truth: np.ndarray) -> dict:
    cams = load_json(cameras_path(ws))
    errors = trajectory_errors(cams.world_from_cam, truth)
    return errors | {"registered": int(cams.registered.sum()), "frames": len(cams),
                     "registered_fraction": float(cams.registered.mean()), "focal": float(cams.K[0, 0, 0])}


def _sintel_poses(folder: Path) -> tuple[np.ndarray, float]:
    poses, focal = [], 0.0
    for path in sorted((folder / "camdata_left").glob("*.cam")):
        K, cam_from_world = read_cam(path)
        full = np.eye(4)
        full[:3] = cam_from_world
        poses.append(np.linalg.inv(full))
        focal = float(K[0, 0])
    return np.array(poses), focal


def bench_room(root: Path, seed: int, preset: str, flow: str = "dis", flow_size: int | None = None,
               flow_refine: str = "auto") -> dict:
    folder = root / f"room_{seed}"
    if not (folder / "meta.json").is_file():
        write_sintel_folder(render_clip(make_scene("room", seed=seed)), folder)
    truth, focal = _sintel_poses(folder)
    config = make_config(preset)
    start = time.perf_counter()
    suffix = "" if flow == "dis" else "_" + "".join(c if c.isalnum() or c in "-." else "_" for c in flow)
    suffix += f"_{flow_size}" if flow_size else ""
    suffix += f"_refine-{flow_refine}" if flow_refine != "auto" else ""
    ws = root / f"ws_room_{seed}_video{suffix}"
    video = run(folder / "video.mp4", ws, config, preset,
                options=RunOptions(prior=f"folder:{folder / 'prior'}", gt=str(folder), flow=flow, flow_size=flow_size,
                                       flow_refine=flow_refine))
    video_seconds = time.perf_counter() - start
    reference = run(folder, root / f"ws_room_{seed}_gt", config, preset)
    cams = _camera_errors(ws, truth)
    ratio = video["final"]["full"]["l1_rel"] / reference["final"]["full"]["l1_rel"]
    stage_seconds = Workspace(ws).seconds()
    return {"flow": flow, "flow_size": flow_size, "flow_refine": refinement(flow, flow_refine),
            "cameras": cams | {"true_focal": focal, "focal_error": cams["focal"] / focal - 1},
            "video": {r: video["final"][r]["l1_rel"] for r in ("full", "dynamic", "static")},
            "prior": {r: video["init"][r]["l1_rel"] for r in ("full", "dynamic", "static")},
            "gt_cameras_gt_flow": {r: reference["final"][r]["l1_rel"] for r in ("full", "dynamic", "static")},
            "l1_ratio_video_over_gt": ratio, "stage_seconds": stage_seconds,
            "seconds": sum(stage_seconds.values()) or video_seconds,
            "checks": {"registered >= 95%": cams["registered_fraction"] >= 0.95,
                       "centre RMSE <= 2% of path": cams["ate_fraction_of_path"] <= 0.02,
                       "rotation error <= 1 deg": cams["rotation_error_deg_max"] <= 1.0,
                       "L1 rel <= 1.15 x GT-input run": ratio <= 1.15}}


PHONE_SIZE = (270, 480)
"""The phone benchmark's landscape render size (16:9); the portrait clip is rendered at its transpose."""


def _phone_clip(root: Path, seed: int, variant: str) -> tuple[Path, Path]:
    """The Sintel folder of the scene a variant shows, and the video file to run."""
    portrait = variant == "portrait"
    height, width = PHONE_SIZE[::-1] if portrait else PHONE_SIZE
    folder = root / f"phone_{'portrait' if portrait else 'landscape'}_{seed}"
    if not (folder / "meta.json").is_file():
        write_sintel_folder(render_clip(make_scene("room", height=height, width=width, seed=seed)), folder)
    if variant == "native":
        return folder, folder / "video.mp4"
    video = folder / f"{variant}.mp4"
    if not video.is_file():
        import cv2

        frames = np.stack([read_image(p) for p in sorted((folder / "clean").glob("*.png"))])
        big = (1080, 1920) if portrait else (1920, 1080)  # (width, height) for cv2
        frames = np.stack([cv2.resize(f, big, interpolation=cv2.INTER_CUBIC) for f in frames])
        write_video(video, frames, rotation=-90 if portrait else 0)
    return folder, video


def bench_phone(root: Path, seed: int, preset: str, variants: list[str]) -> dict:
    out = {}
    for variant in variants:
        folder, video = _phone_clip(root, seed, variant)
        truth, true_focal = _sintel_poses(folder)
        ws = root / f"ws_phone_{variant}_{seed}"
        metrics = run(video, ws, make_config(preset), preset,
                      options=RunOptions(prior=f"folder:{folder / 'prior'}", gt=str(folder)))
        cams = load_json(cameras_path(ws))
        frames = json.loads((ws / "frames" / "frames.json").read_text())
        height, width = frames["size"]
        meta = json.loads((folder / "meta.json").read_text())
        render_height, render_width = meta["height"], meta["width"]
        fx, fy = true_focal * width / render_width, true_focal * height / render_height
        errors = trajectory_errors(cams.world_from_cam, truth)
        out[variant] = {
            "video": video.name, "working_size": [height, width], "stored_size": frames["original_size"],
            "registered": int(cams.registered.sum()), "frames": len(cams),
            "focal_error_x": float(cams.K[0, 0, 0] / fx - 1), "focal_error_y": float(cams.K[0, 1, 1] / fy - 1),
            "rotation_error_deg_max": errors["rotation_error_deg_max"],
            "rotation_error_deg_mean": errors["rotation_error_deg_mean"],
            "ate_fraction_of_path": errors["ate_fraction_of_path"],
            "l1_rel": {r: metrics["final"][r]["l1_rel"] for r in ("full", "dynamic", "static")},
            "prior_l1_rel": {r: metrics["init"][r]["l1_rel"] for r in ("full", "dynamic", "static")},
            "seconds": sum(Workspace(ws).seconds().values())}
    native = out.get("native", {}).get("l1_rel", {}).get("full")
    for r in out.values():
        r["l1_ratio_to_native"] = r["l1_rel"]["full"] / native if native else None
        r["checks"] = {"focal within 1% on each axis": max(abs(r["focal_error_x"]), abs(r["focal_error_y"])) <= 0.01,
                       "rotation error <= 1 deg (max)": r["rotation_error_deg_max"] <= 1.0,
                       "centres <= 2% of the path": r["ate_fraction_of_path"] <= 0.02,
                       "all frames registered": r["registered"] == r["frames"]}
        if r["l1_ratio_to_native"] is not None:
            r["checks"]["L1 rel within 10% of the native run"] = r["l1_ratio_to_native"] <= 1.10
    return out


def bench_tum(root: Path, data: Path) -> dict:
    folder = data / "tum-fr2-desk"
    out = {}
    for label, intrinsics in (("given intrinsics + distortion", f"{TUM_INTRINSICS},{TUM_DISTORTION}"),
                              ("given intrinsics, no distortion", TUM_INTRINSICS), ("self-calibrated", None)):
        ws = root / f"ws_tum_{len(out)}"
        start = time.perf_counter()
        run(folder / "rgb", ws, make_config("fast"), options=RunOptions(intrinsics=intrinsics, prior="sfm",
                                                                        until="cameras"))
        seconds = time.perf_counter() - start
        meta = json.loads((ws / "frames" / "frames.json").read_text())
        times = [float(Path(r["source_file"]).stem) for r in meta["frames"]]
        names = [r["name"] for r in meta["frames"]]
        truth = load_tum(folder / "groundtruth_interp_20frames.txt", names, times, np.eye(3), (480, 640))
        out[label] = _camera_errors(ws, truth.world_from_cam) | {"seconds": sum(Workspace(ws).seconds().values())
                                                                 or seconds}
    out["checks"] = {"all 20 registered": all(v["registered"] == 20 for v in out.values()),
                     "ATE < 3% of path (given intrinsics)": out["given intrinsics + distortion"]
                     ["ate_fraction_of_path"] < 0.03}
    return out


def bench_lady(root: Path, preset: str, data: Path) -> dict:
    ws = root / "ws_lady"
    start = time.perf_counter()
    run(data / "lady-running", ws, requested_config(preset, prior="sfm"), preset,
        options=RunOptions(flow="dis", prior="sfm"))
    seconds = time.perf_counter() - start
    plain = root / "ws_lady_without_adjustment"  # the preset's own rates, for comparison
    share_preprocessing(ws, plain)
    run(data / "lady-running", plain, make_config(preset), preset, options=RunOptions(flow="dis", prior="sfm"))
    cams = load_json(cameras_path(ws))
    names = cams.names
    masks = final_masks(Path(ws), names)
    prior = np.stack([np.load(ws / "prior" / f"{n}.npy") for n in names])
    depth = np.stack([np.load(ws / "depth" / f"{n}.npz")["depth"] for n in names])
    depth_plain = np.stack([np.load(plain / "depth" / f"{n}.npz")["depth"] for n in names])
    flows = {}
    for i in range(len(names) - 1):
        pair = load_flow(ws / "flow", i, i + 1)
        if pair is not None:
            flows[(i, i + 1)] = pair
    before = temporal_consistency(prior, cams.K, cams.world_from_cam, flows, masks)
    after = temporal_consistency(depth, cams.K, cams.world_from_cam, flows, masks)
    after_plain = temporal_consistency(depth_plain, cams.K, cams.world_from_cam, flows, masks)
    coverage = masks.mean(axis=(1, 2))
    stage_seconds = Workspace(ws).seconds()  # as measured when each stage last ran (reruns skip them)
    return {"seconds": sum(stage_seconds.values()) or seconds, "stage_seconds": stage_seconds,
            "registered": int(cams.registered.sum()),
            "frames": len(names), "mask_fraction": {"min": float(coverage.min()), "median": float(np.median(coverage)),
                                                    "max": float(coverage.max())},
            "temporal_prior": before, "temporal_final": after,
            "temporal_improvement": {key: 1 - after[key] / before[key] for key in ("median", "mean", "above_5pct")},
            "adjustment_for_the_sfm_prior": prior_adjustment(preset, "sfm"),
            "temporal_final_without_the_adjustment": after_plain | {
                "optimize_seconds": Workspace(plain).seconds().get("optimize")},
            "checks": {"registered >= 90%": cams.registered.mean() >= 0.9,
                       "mask present in every frame": bool(coverage.min() > 0.01),
                       **{f"final more consistent than prior ({label})": after[key] < before[key]
                          for key, label in (("median", "median"), ("mean", "clipped mean"),
                                             ("above_5pct", "share above 5%"))}}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--preset", default="fast")
    parser.add_argument("--skip", nargs="*", default=[], choices=["room", "tum", "lady", "phone"])
    parser.add_argument("--phone", nargs="+", default=["native", "upscaled", "portrait"],
                        choices=["native", "upscaled", "portrait"], help="the phone benchmark's clips")
    parser.add_argument("--flow", default="dis", help="the room run's flow estimator: dis (default) | dis-medium | "
                        "raft | raft-small | raft:FILE | raft-small:FILE | gmflow:FILE (as dynadepth run --flow)")
    parser.add_argument("--flow-size", type=int, metavar="PX",
                        help="gmflow: the short side it runs at (as dynadepth run --flow-size; default 384)")
    parser.add_argument("--flow-refine", choices=["auto", "dis", "none"], default="auto",
                        help="what refines a learned flow (as dynadepth run --flow-refine)")
    add_common_options(parser, data=DATA)
    args = parser.parse_args(argv)
    set_up(args)
    with tempfile.TemporaryDirectory() as tmp:
        root = args.workdir or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        result: dict = {"benchmark": "video", "machine": machine_info(), "preset": args.preset}
        if "room" not in args.skip:
            result["room"] = {str(s): bench_room(root, s, args.preset, args.flow, args.flow_size, args.flow_refine)
                              for s in args.seeds}
        if "phone" not in args.skip:
            result["phone"] = {str(s): bench_phone(root, s, args.preset, args.phone) for s in args.seeds}
        if "tum" not in args.skip:
            result["tum"] = bench_tum(root, args.data)
        if "lady" not in args.skip:
            result["lady"] = bench_lady(root, args.preset, args.data)
    emit_json(result, args.json)
    print_tables(result)
    return 0


def print_tables(result: dict) -> None:
    for seed, r in result.get("room", {}).items():
        c = r["cameras"]
        size = f" --flow-size {r['flow_size']}" if r.get("flow_size") else ""
        size += f" (refined by {r['flow_refine']})" if r.get("flow_refine", "none") != "none" else ""
        print(f"\n### room from video.mp4, seed {seed}, --flow {r.get('flow', 'dis')}{size}\n")
        print("| registered | centre RMSE / path | rotation err mean / max | focal (true) | L1 rel prior | video | "
              "GT cameras + flow | ratio |\n|---|---|---|---|---|---|---|---|")
        print(f"| {c['registered']}/{c['frames']} | {100 * c['ate_fraction_of_path']:.2f}% | "
              f"{c['rotation_error_deg_mean']:.2f} / {c['rotation_error_deg_max']:.2f} deg | {c['focal']:.1f} "
              f"({c['true_focal']:.1f}) | {r['prior']['full']:.3f} | {r['video']['full']:.3f} | "
              f"{r['gt_cameras_gt_flow']['full']:.3f} | {r['l1_ratio_video_over_gt']:.2f} |")
        print_checks(r["checks"])
    for seed, variants in result.get("phone", {}).items():
        print(f"\n### phone-like clips, room seed {seed} (rendered 270x480 / 480x270)\n")
        print("| clip | decoded (upright) | working | registered | focal error x / y | rotation err mean / max | "
              "centres / path | L1 rel Full / Dynamic / Static | prior | ratio to native |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for name, r in variants.items():
            ratio = f"{r['l1_ratio_to_native']:.3f}" if r["l1_ratio_to_native"] is not None else "-"
            print(f"| {name} | {r['stored_size'][1]}x{r['stored_size'][0]} | {r['working_size'][1]}x"
                  f"{r['working_size'][0]} | {r['registered']}/{r['frames']} | {100 * r['focal_error_x']:+.2f}% / "
                  f"{100 * r['focal_error_y']:+.2f}% | {r['rotation_error_deg_mean']:.2f} / "
                  f"{r['rotation_error_deg_max']:.2f} deg | {100 * r['ate_fraction_of_path']:.2f}% | "
                  + " / ".join(f"{r['l1_rel'][g]:.3f}" for g in ("full", "dynamic", "static"))
                  + f" | {r['prior_l1_rel']['full']:.3f} | {ratio} |")
        for name, r in variants.items():
            print(f"\n{name}:", end="")
            print_checks(r["checks"])
    if "tum" in result:
        print("\n### TUM fr2/desk (20 real frames)\n")
        print("| intrinsics | registered | ATE / path | rotation err mean / max | relative rotation err | focal "
              "| time |\n|---|---|---|---|---|---|---|")
        for label, t in result["tum"].items():
            if label == "checks":
                continue
            print(f"| {label} | {t['registered']}/20 | {100 * t['ate_fraction_of_path']:.2f}% | "
                  f"{t['rotation_error_deg_mean']:.2f} / {t['rotation_error_deg_max']:.2f} deg | "
                  f"{t['relative_rotation_error_deg_mean']:.2f} deg | {t['focal']:.1f} | {t['seconds']:.0f} s |")
        print_checks(result["tum"]["checks"])
    if "lady" in result:
        r = result["lady"]
        print("\n### lady-running (65 real frames), --flow dis --prior sfm\n")
        stages = ", ".join(f"{k} {v:.0f} s" for k, v in r["stage_seconds"].items())
        print(f"- {r['registered']}/{r['frames']} registered; total {r['seconds']:.0f} s ({stages})")
        m = r["mask_fraction"]
        print(f"- motion mask per frame: {100 * m['min']:.1f}% - {100 * m['max']:.1f}% of the pixels "
              f"(median {100 * m['median']:.1f}%)")
        tp, tf = r["temporal_prior"], r["temporal_final"]
        print(f"- static background, relative disagreement with the next frame (median / clipped mean / share "
              f"above 5%): prior {tp['median']:.4f} / {tp['mean']:.4f} / {tp['above_5pct']:.3f}, final "
              f"{tf['median']:.4f} / {tf['mean']:.4f} / {tf['above_5pct']:.3f} (change against the prior "
              + " / ".join(f"{-100 * v:+.0f}%" for v in r["temporal_improvement"].values()) + ")")
        tr = r["temporal_final_without_the_adjustment"]
        adjusted = ", ".join(f"{k}={v}" for k, v in r["adjustment_for_the_sfm_prior"].items())
        print(f"- final without the preset's adjustment for this prior ({adjusted} not applied): "
              f"{tr['median']:.4f} / {tr['mean']:.4f} / {tr['above_5pct']:.3f}")
        print_checks(r["checks"])


if __name__ == "__main__":
    sys.exit(main())
