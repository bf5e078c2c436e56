"""The command line, `dynadepth run` and `dynadepth batch`."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from dynadepth.batch import add_arguments, batch, summarize
from dynadepth.cli.common import add_flow_options, add_threads, render_flags
from dynadepth.io.errors import UsageError
from dynadepth.model.motion import MOTION_MODELS
from dynadepth.optimize.depth_models import DEPTH_MODELS
from dynadepth.optimize.train_config import prior_adjustment, requested_config
from dynadepth.pipeline import RunOptions, run
from dynadepth.prepare.camera_sources import camera_help
from dynadepth.prepare.flow_estimators import flow_choices
from dynadepth.prepare.frames import Selection
from dynadepth.prepare.priors import DEFAULT_VIDEO_PRIOR, prior_choices
from dynadepth.prepare.workspace import STAGES
from dynadepth.stages.optimize import metrics_summary

log = logging.getLogger("dynadepth")


def add_run(sub) -> None:
    run = sub.add_parser("run", help="consistent depth and scene flow for a video file, an image folder or a "
                         "Sintel-layout folder")
    run.add_argument("input", type=Path, help="video file (mp4, mov, avi, mkv, ...), folder of images, or "
                     "Sintel-layout folder (e.g. written by `dynadepth synth`)")
    run.add_argument("-o", "--output", type=Path, required=True, help="workspace folder")
    run.add_argument("--preset", default="fast", help="paper | fast | smoke (default fast)")
    run.add_argument("--cameras", help=f"{camera_help()}; default gt for Sintel-layout input, else sfm; a COLMAP "
                     "model's lens distortion "
                     "(SIMPLE_RADIAL, RADIAL, OPENCV) is undistorted from the frames")
    run.add_argument("--intrinsics", metavar="FX,FY,CX,CY[,K1,K2,P1,P2[,K3]]",
                     help="pinhole intrinsics in the input's pixels, optionally OpenCV distortion coefficients "
                     "(frames are then undistorted first); default: SfM estimates a pinhole camera")
    run.add_argument("--no-camera-refinement", dest="refine_cameras", action="store_false",
                     help="keep COLMAP's poses as they are (default: refined by a bundle adjustment with the "
                     "flow's dense tracks on static pixels)")
    run.add_argument("--masks", help="folder of motion masks, white = moving (default: automatic)")
    run.add_argument("--camera-motion", choices=["auto", "translating", "rotating"], default="auto",
                     help="what the camera does: translating (SfM), rotating (a pan, tilt or tripod: focal length "
                     "and rotations from the flow's homographies, then any small translation with the depth prior "
                     "held); auto (default) decides from the flow and writes its evidence into cameras.json")
    run.add_argument("--overlay-mask", default="auto", metavar="auto|none|FILE",
                     help="logos, timestamps, subtitles and black borders burnt into the frames, kept out of SfM, "
                     "the scale and the losses: auto (default: found from zero flow and fixed colour while the "
                     "camera moves), none, or one image, white = overlay")
    run.add_argument("--flow", help=f"{flow_choices()} (default gt for Sintel-layout input, else dis)")
    add_flow_options(run)
    run.add_argument("--prior", help=f"{prior_choices()} (default simulated for synthetic input, else "
                     f"{DEFAULT_VIDEO_PRIOR})")
    run.add_argument("--prior-kind", choices=["depth", "disparity"],
                     help="what folder:DIR files hold or an onnx model predicts (default: the model's metadata, "
                     "else depth)")
    run.add_argument("--prior-size", type=int, metavar="PX",
                     help="onnx: short side of the network input when the model's size is dynamic (default 384)")
    run.add_argument("--prior-alignment", choices=["auto", "scale", "scale-shift"], default="auto",
                     help="how the prior is brought to the cameras: scale (one factor for the clip) or scale-shift "
                     "(each frame's disparity fitted to its static SfM points in scale and shift, then the scale); "
                     "auto (default): scale-shift for relative priors (hf and midas relative networks, disparity "
                     "given with --prior-kind disparity), scale for metric ones")
    run.add_argument("--prior-normalize", choices=["none", "imagenet"],
                     help="onnx: input values, RGB in [0, 1] as they are or ImageNet mean/std (default: the "
                     "model's metadata, else none)")
    run.add_argument("--gt", help="Sintel-layout folder to score against (writes WS/metrics.json)")
    run.add_argument("--no-scene-flow-score", dest="score_scene_flow", action="store_false",
                     help="with ground truth, do not score the scene flow against exact_scene_flow/ (on a CPU about "
                     "2 s a frame at 128x224: the MLP carries every pixel 8 steps per frame)")
    run.add_argument("--start", type=int, default=0, help="first input frame (0-based, default 0)")
    run.add_argument("--end", type=int, help="stop before this input frame (default: the last)")
    run.add_argument("--stride", type=int, default=1, help="keep every n-th frame (default 1)")
    run.add_argument("--max-size", type=int, default=448, help="longest side of the working resolution (default 448)")
    run.add_argument("--until", choices=list(STAGES), help="stop after this stage")
    run.add_argument("--force", choices=list(STAGES), help="recompute this stage and every later one")
    run.add_argument("--motion", choices=list(MOTION_MODELS), help="motion model: " + "; ".join(
        f"{name}: {kind.help}" for name, kind in MOTION_MODELS.items()) + " (default mlp)")
    run.add_argument("--depth-model", choices=list(DEPTH_MODELS), help="depth model: " + "; ".join(
        f"{name}: {kind.help}" for name, kind in DEPTH_MODELS.items()) + " (default residual)")
    run.add_argument("--no-prior-loss", action="store_true", help="ablation: beta = 0 (no L_prior)")
    run.add_argument("--static-mask", action="store_true", help="use L_static on the motion masks' static parts")
    run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config field")
    mode = run.add_mutually_exclusive_group()
    mode.add_argument("--resume", action="store_true",
                      help="continue the workspace's checkpoint, and fail if there is none (default: continue if any)")
    mode.add_argument("--fresh", action="store_true", help="ignore an existing checkpoint and start over")
    add_threads(run)


def add_batch(sub) -> None:
    batch = sub.add_parser("batch", help="many clips, each its own workspace OUT/<name>/, as Ray tasks: "
                           "dynadepth batch INPUT... -o OUT [-- options of dynadepth run]")
    add_arguments(batch)


def cmd_run(args: argparse.Namespace) -> int:
    fields = {}
    if args.motion:
        fields["motion"] = args.motion
    if args.depth_model:
        fields["depth_model"] = args.depth_model
    if args.no_prior_loss:
        fields["beta"] = 0.0
    if args.static_mask:
        fields["static_mask"] = True
    config = requested_config(args.preset, args.set, prior=args.prior, **fields)
    adjusted, values = prior_adjustment(args.preset, args.prior), config.to_dict()
    if adjusted:
        print(f"preset {args.preset} with --prior {args.prior}: " + ", ".join(
            f"{k}={values[k]}" for k in adjusted) + " (README, Presets; --set KEY=VALUE overrides)")
    options = RunOptions(cameras=args.cameras, intrinsics=args.intrinsics, masks=args.masks, flow=args.flow,
                         flow_size=args.flow_size, flow_refine=args.flow_refine,
                         prior=args.prior, prior_kind=args.prior_kind, prior_size=args.prior_size,
                         prior_normalize=args.prior_normalize, prior_alignment=args.prior_alignment, gt=args.gt,
                         score_scene_flow=args.score_scene_flow,
                         selection=Selection(args.start, args.end, args.stride, args.max_size),
                         refine_cameras=args.refine_cameras, camera_motion=args.camera_motion,
                         overlay_mask=args.overlay_mask, fields_set=tuple(k.partition("=")[0] for k in args.set or ()),
                         until=args.until, force=args.force)
    metrics = run(args.input, args.output, config, preset=args.preset, resume=not args.fresh,
                  require_checkpoint=args.resume, options=options)
    if args.until and args.until != "optimize":
        print(f"stopped after stage '{args.until}'; workspace {args.output}")
        return 0
    print(f"wrote {args.output}: depth/, scene_flow/, disparity/, preview/, cameras.json, loss_curves.json")
    if metrics:
        print(metrics_summary(metrics))
    return 0


def run_clip(clip: str, workspace: str, run_args: list[str]) -> dict:
    """One clip of `dynadepth batch`, as `dynadepth run CLIP -o WORKSPACE RUN_ARGS` (in a Ray worker); its summary."""
    cmd_run(run_parser().parse_args(["run", clip, "-o", workspace, *run_args]))
    return summarize(Path(workspace))


def check_run_args(run_args: list[str]) -> None:
    """Refuse options `dynadepth run` would refuse, before any clip of a batch starts."""
    try:
        run_parser().parse_args(["run", "INPUT", "-o", "WS", *run_args])
    except SystemExit as exc:
        raise UsageError(f"batch: the run options after -- are not valid for dynadepth run: {' '.join(run_args)}") \
            from exc


def cmd_batch(args: argparse.Namespace) -> int:
    check_run_args(args.run_args)
    rows = batch(args.inputs, args.output, args.run_args, run_clip, args.address, args.cpus_per_video,
                 args.gpus_per_video, args.retries)
    print(render_flags(args, (args.output / "batch.md").read_text()))
    failed = [r for r in rows if r.get("status") != "done"]
    print(f"{len(rows) - len(failed)} of {len(rows)} clips done; summary in {args.output / 'batch.json'}")
    return 1 if failed else 0


def run_parser() -> argparse.ArgumentParser:
    """A parser of `dynadepth run` alone (what a batch's clips are run with)."""
    parser = argparse.ArgumentParser(prog="dynadepth")
    add_run(parser.add_subparsers(dest="command", required=True))
    return parser
