"""Clips that pan: a turning, barely translating camera with a burnt-in logo, from the video file alone.

    python benchmarks/bench_pan.py [--seeds 0] [--skip pan nearpan translating timing] [--workdir DIR]
                                   [--json OUT] [--data DIR]

- pan / nearpan: the synthetic ``pan`` (pure rotation about the optical centre, 30 degree field of view,
  an animal followed across a field, a bird, a logo in the top-right corner) and ``nearpan`` (the same
  with a translation of about 1% of the scene's median depth), 48 frames 128x224, each run from its
  video.mp4 with the simulated prior (``--prior folder:``), DIS flow and every default (``--camera-motion
  auto``, ``--overlay-mask auto``). Scored against the exact ground truth: the camera-motion class, frames
  with a camera, rotation error (max), focal length, the logo's pixels masked and other pixels masked,
  depth L1 rel (Full, one median scale per sequence) of the final depth against the prior's, and the
  temporal error along the exact flow (metrics.temporal.temporal_error) against the prior's.
  Targets: every frame; rotation <= 1 degree max; focal within 3%; >= 90% of the logo and <= 2% of the
  other pixels; L1 rel (Full) not above the prior's; temporal error at most half the prior's.
- translating: the clips the SfM path is for must still be called translating, with no overlay found:
  the synthetic room from its mp4 and the real TUM fr2/desk frames (the masks stage only).
- timing: an 86-frame 854x480 pan (the synthetic ``pan``, rendered without supersampling) from its mp4,
  ``--until cameras``: the seconds to the cameras with the rotation path (auto), and with SfM forced
  (``--camera-motion translating``), which tries focal starts and a second pass: once with the feature
  database computed once and reused by every try, once with it recomputed for every try.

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
from dynadepth.evaluate.scoring import score_workspace
from dynadepth.io.images import read_mask
from dynadepth.pipeline import RunOptions, run
from dynadepth.prepare import sfm
from dynadepth.prepare.cameras import load_json, load_sintel_cameras, trajectory_errors
from dynadepth.prepare.workspace import Workspace, cameras_path, share_preprocessing
from dynadepth.runtime import machine_info
from dynadepth.synthetic import make_scene, render_clip, write_sintel_folder
from shared_options import add_common_options, emit_json, print_checks, set_up

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _folder(root: Path, name: str, seed: int, frames: int = 48, size: tuple[int, int] = (128, 224),
            supersample: int = 3) -> Path:
    folder = root / f"{name}_{seed}_{frames}x{size[1]}"
    if not (folder / "meta.json").is_file():
        scene = make_scene(name, frames=frames, height=size[0], width=size[1], seed=seed)
        scene.supersample = supersample
        write_sintel_folder(render_clip(scene), folder)
    return folder


def _overlay_scores(ws: Path, folder: Path) -> dict:
    import cv2

    found = read_mask(ws / "masks" / "overlay.png")
    truth = read_mask(folder / "overlay_mask.png")
    truth = cv2.resize(truth.astype(np.uint8), found.shape[::-1], interpolation=cv2.INTER_NEAREST).astype(bool)
    return {"logo_masked": float((found & truth).sum() / max(truth.sum(), 1)),
            "other_masked": float((found & ~truth).sum() / max((~truth).sum(), 1))}


def bench_pan(root: Path, name: str, seed: int, preset: str) -> dict:
    folder = _folder(root, name, seed)
    ws = root / f"ws_{name}_{seed}"
    start = time.perf_counter()
    run(folder / "video.mp4", ws, make_config(preset), preset,
        options=RunOptions(prior=f"folder:{folder / 'prior'}", gt=str(folder)))
    seconds = time.perf_counter() - start
    cams = load_json(cameras_path(ws))
    truth = load_sintel_cameras(folder, [f"frame_{i + 1:04d}" for i in range(len(cams))])
    errors = trajectory_errors(cams.world_from_cam, truth.world_from_cam)
    focal_error = float(cams.K[0, 0, 0] / truth.K[0, 0, 0] - 1)
    final = score_workspace(ws, folder, "median")
    prior = score_workspace(ws, folder, "median", prior_only=True)
    motion = cams.extra["camera_motion"]
    overlay = _overlay_scores(ws, folder)
    fit = motion.get("fit", {}).get("depth_aware", {})
    out = {"camera_motion": motion["kind"], "parallax_deg": motion.get("parallax_deg"),
           "cameras_source": cams.source, "registered": int(cams.registered.sum()), "frames": len(cams),
           "rotation_error_deg_max": errors["rotation_error_deg_max"],
           "rotation_error_deg_mean": errors["rotation_error_deg_mean"], "focal_error": focal_error,
           "translation_kept": fit.get("translation_kept"),
           "true_path_over_median_depth": float(errors["path_length"] / np.median(
               [np.median(np.load(ws / "prior" / f"{n}.npy")) for n in cams.names])),
           "estimated_path_over_median_depth": (fit.get("path_over_median_depth")
                                                if fit.get("translation_kept") else 0.0),
           "overlay": overlay,
           "l1_rel": {r: final[r]["l1_rel"] for r in ("full", "dynamic", "static")},
           "prior_l1_rel": {r: prior[r]["l1_rel"] for r in ("full", "dynamic", "static")},
           "temporal": {r: final[r]["temporal"] for r in ("full", "dynamic", "static")},
           "prior_temporal": {r: prior[r]["temporal"] for r in ("full", "dynamic", "static")},
           "stage_seconds": Workspace(ws).seconds(), "seconds": seconds}
    out["checks"] = {
        "every frame has a camera": out["registered"] == out["frames"] and cams.source == "rotation",
        "rotation error <= 1 deg max": errors["rotation_error_deg_max"] <= 1.0,
        "focal within 3%": abs(focal_error) <= 0.03,
        ">= 90% of the logo masked": overlay["logo_masked"] >= 0.9,
        "<= 2% of other pixels masked as overlay": overlay["other_masked"] <= 0.02,
        "L1 rel (Full) not above the prior's": out["l1_rel"]["full"] <= out["prior_l1_rel"]["full"],
        "temporal error (Full) <= half the prior's": out["temporal"]["full"] <= 0.5 * out["prior_temporal"]["full"],
    }
    return out


def bench_translating(root: Path, seed: int, data: Path) -> dict:
    out = {}
    room = root / f"room_{seed}"
    if not (room / "meta.json").is_file():
        write_sintel_folder(render_clip(make_scene("room", seed=seed)), room)
    clips = {f"room seed {seed} (mp4)": (room / "video.mp4", RunOptions(prior=f"folder:{room / 'prior'}",
                                                                         until="masks"))}
    if (data / "tum-fr2-desk" / "rgb").is_dir():
        clips["TUM fr2/desk"] = (data / "tum-fr2-desk" / "rgb", RunOptions(prior="sfm", until="masks"))
    for label, (source, options) in clips.items():
        ws = root / f"ws_class_{len(out)}"
        run(source, ws, make_config("fast"), options=options)
        record = json.loads((ws / "masks" / "camera_motion.json").read_text())
        motion = record["camera_motion"]
        out[label] = {"kind": motion["kind"], "parallax_deg": motion.get("parallax_deg"),
                      "homography_wins": motion.get("homography_wins"), "judged_pairs": motion.get("judged_pairs"),
                      "overlay_fraction": record["overlay"]["fraction"]}
    out["checks"] = {"all called translating, no overlay": all(v["kind"] == "translating" and v["overlay_fraction"] == 0
                                                               for v in out.values())}
    return out


def _timed_cameras(folder: Path, ws: Path, options: RunOptions) -> dict:
    """Seconds of the cameras stage alone (the stages before it run first, untimed)."""
    import dataclasses

    run(folder / "video.mp4", ws, make_config("fast"), options=dataclasses.replace(options, until="masks",
                                                                                    force=None))
    start = time.perf_counter()
    error = None
    try:
        run(folder / "video.mp4", ws, make_config("fast"), options=options)
    except (sfm.SfMError, ValueError) as exc:
        error = str(exc).split(" (")[0]
    seconds = time.perf_counter() - start
    registered = None
    if error is None:
        c = load_json(cameras_path(ws))
        registered = f"{int(c.registered.sum())}/{len(c)}"
    before = {k: v for k, v in Workspace(ws).seconds().items() if k in ("frames", "flow", "prior", "masks")}
    return {"cameras_seconds": seconds, "stages_before_seconds": before, "registered": registered, "error": error}


def bench_timing(root: Path, seed: int) -> dict:
    folder = _folder(root, "pan", seed, frames=86, size=(480, 854), supersample=1)
    base = root / f"ws_timing_{seed}"
    out = {"clip": "pan, 86 frames 854x480"}
    out["rotation path (auto)"] = _timed_cameras(folder, base, RunOptions(prior=f"folder:{folder / 'prior'}",
                                                                         until="cameras"))
    forced = RunOptions(prior=f"folder:{folder / 'prior'}", camera_motion="translating", until="cameras")
    shared = root / f"ws_timing_{seed}_sfm"
    share_preprocessing(base, shared)  # frames, flow and prior reused; the masks stage reruns (forced class)
    out["SfM forced, feature database reused"] = _timed_cameras(folder, shared, forced)
    original = sfm.database.feature_database

    def recompute_every_time(frames_dir, image_names, masks, work, *rest):
        (work / "features.json").unlink(missing_ok=True)
        return original(frames_dir, image_names, masks, work, *rest)

    sfm.database.feature_database = recompute_every_time
    try:
        forced.force = "cameras"
        out["SfM forced, features recomputed for every try"] = _timed_cameras(folder, shared, forced)
    finally:
        sfm.database.feature_database = original
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--preset", default="fast")
    parser.add_argument("--skip", nargs="*", default=[], choices=["pan", "nearpan", "translating", "timing"])
    add_common_options(parser, data=DATA)
    args = parser.parse_args(argv)
    set_up(args)
    with tempfile.TemporaryDirectory() as tmp:
        root = args.workdir or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        result: dict = {"benchmark": "pan", "machine": machine_info(), "preset": args.preset}
        for name in ("pan", "nearpan"):
            if name not in args.skip:
                result[name] = {str(s): bench_pan(root, name, s, args.preset) for s in args.seeds}
        if "translating" not in args.skip:
            result["translating"] = bench_translating(root, args.seeds[0], args.data)
        if "timing" not in args.skip:
            result["timing"] = bench_timing(root, args.seeds[0])
    emit_json(result, args.json)
    print_tables(result)
    return 0


def print_tables(result: dict) -> None:
    for name in ("pan", "nearpan"):
        for seed, r in result.get(name, {}).items():
            print(f"\n### {name}, seed {seed}, 48 frames 128x224 from video.mp4\n")
            print("| class | cameras | rotation err max | focal err | translation (true / found, of median depth) "
                  "| logo masked | other masked | L1 rel Full: prior / final | temporal Full: prior / final |")
            print("|---|---|---|---|---|---|---|---|---|")
            print(f"| {r['camera_motion']} | {r['registered']}/{r['frames']} | {r['rotation_error_deg_max']:.2f} deg | "
                  f"{100 * r['focal_error']:+.2f}% | {100 * r['true_path_over_median_depth']:.2f}% / "
                  f"{100 * r['estimated_path_over_median_depth']:.2f}% | {100 * r['overlay']['logo_masked']:.1f}% | "
                  f"{100 * r['overlay']['other_masked']:.2f}% | {r['prior_l1_rel']['full']:.3f} / "
                  f"{r['l1_rel']['full']:.3f} | {r['prior_temporal']['full']:.4f} / {r['temporal']['full']:.4f} |")
            print_checks(r["checks"])
    if "translating" in result:
        print("\n### translating clips: the classifier\n")
        print("| clip | class | homography wins | parallax over the clip | overlay |\n|---|---|---|---|---|")
        for label, r in result["translating"].items():
            if label == "checks":
                continue
            print(f"| {label} | {r['kind']} | {r['homography_wins']}/{r['judged_pairs']} | "
                  f"{r['parallax_deg']:.1f} deg | {100 * r['overlay_fraction']:.2f}% |")
        print_checks(result["translating"]["checks"])
    if "timing" in result:
        t = result["timing"]
        print(f"\n### time to the cameras, {t['clip']}\n")
        print("| path | cameras stage | stages before it (frames, flow, prior, masks) | cameras | note |")
        print("|---|---|---|---|---|")
        for label, r in t.items():
            if label == "clip":
                continue
            before = r["stages_before_seconds"]
            print(f"| {label} | {r['cameras_seconds']:.0f} s | {sum(before.values()):.0f} s ("
                  + ", ".join(f"{k} {v:.0f}" for k, v in before.items()) + f") | {r['registered'] or 'none'} | "
                  f"{'stopped: ' + r['error'].split(': ', 1)[-1] if r['error'] else ''} |")


if __name__ == "__main__":
    sys.exit(main())
