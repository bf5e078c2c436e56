"""The ``dynadepth`` command line."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np

from dynadepth.apps.insert import InsertedObject, write_insert
from dynadepth.apps.keyframes import read_spec
from dynadepth.apps.light import PointLight, write_light
from dynadepth.apps.segment import fit_and_save_proxies, load_proxies, write_segment
from dynadepth.batch import add_arguments, batch, summarize
from dynadepth.config import make_config
from dynadepth.doctor import collect, format_report
from dynadepth.evaluate import bench
from dynadepth.evaluate.harness import METHODS, EvalSettings, evaluate_all
from dynadepth.export import clean_results, export, load_results
from dynadepth.io.errors import DynadepthError, UsageError
from dynadepth.metrics.errors import scene_flow_cell
from dynadepth.model.motion import MOTION_MODELS
from dynadepth.optimize.depth_models import DEPTH_MODELS
from dynadepth.optimize.train_config import prior_adjustment, requested_config
from dynadepth.pipeline import RunOptions, run
from dynadepth.prepare.camera_sources import camera_help
from dynadepth.prepare.flow_estimators import REFINEMENTS, flow_choices
from dynadepth.prepare.frames import Selection
from dynadepth.prepare.priors import DEFAULT_VIDEO_PRIOR, prior_choices
from dynadepth.prepare.workspace import STAGES, share_preprocessing
from dynadepth.progress import HideProgressOnTerminal
from dynadepth.runtime import cpu_times, describe_machine, machine_info, set_threads, steal_share
from dynadepth.synthetic import SCENES, PriorConfig, make_scene, render_clip, write_sintel_folder
from dynadepth.synthetic.catalog import scene_kind
from dynadepth.synthetic.clip import EXACT_FLOW_GAPS, PHOTOREAL_SPP
from dynadepth.synthetic.suite import SUITES, write_suite
from dynadepth.viz.outputs import write_viz
from dynadepth.viz.report import write_report
from dynadepth.viz.viewer import serve, write_recording

log = logging.getLogger("dynadepth")


def _size(text: str) -> tuple[int, int]:
    try:
        height, width = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be HxW, e.g. 128x224, got {text!r}") from None
    if height < 8 or width < 8:
        raise argparse.ArgumentTypeError(f"size {text} is too small (at least 8x8)")
    return height, width


def _add_synth_args(parser: argparse.ArgumentParser, default_out: str | None) -> None:
    parser.add_argument("-o", "--output", type=Path, required=default_out is None, default=default_out,
                        help="output folder (Sintel layout)")
    parser.add_argument("--frames", type=int, default=48, help="number of frames (default 48)")
    parser.add_argument("--size", type=_size, default=None,
                        help="HxW in pixels (default 128x224 for the analytic scenes, 256x448 for the photoreal ones)")
    parser.add_argument("--seed", type=int, default=0, help="seed for textures, motion jitter and the prior")
    parser.add_argument("--prior-strength", type=float, default=1.0,
                        help="scale of every error of the simulated prior (default 1; 0 = ground truth)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dynadepth", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)

    synth = sub.add_parser("synth", help="render a synthetic scene with exact ground truth (Sintel layout)")
    synth.add_argument("scene", choices=sorted(SCENES), help="which scene: an analytic one (cube, room, walker, "
                       "traffic, orbit, follow, pan, nearpan: ray-cast, seconds) or a photoreal one (living, kitchen, "
                       "hallway, playroom, office, street, park, parking: Mitsuba, minutes; needs the render extra)")
    _add_synth_args(synth, default_out=None)
    synth.add_argument("--spp", type=int, default=PHOTOREAL_SPP,
                       help="path-tracing samples per pixel of a photoreal scene, then denoised "
                       f"(default {PHOTOREAL_SPP})")
    synth.add_argument("--previews", action="store_true", help="also write colour-mapped previews")
    synth.add_argument("--flow-gaps", type=_gaps, default=None, metavar="K,K,...",
                       help="frame gaps of the exact flow written to exact_flow/ for --flow gt runs, both ways "
                       "(default 1,2,4,6,8: the training's gaps; a run with --stride S needs S times them)")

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
    run.add_argument("--flow-size", type=int, metavar="PX",
                     help="gmflow: short side it runs at; smaller frames are upsampled for it (default 384: "
                     "sub-pixel precision; 256 is about 2x faster)")
    run.add_argument("--flow-refine", choices=list(REFINEMENTS), default="auto",
                     help="what refines a learned flow (raft, gmflow): dis (DIS on the motion the network's flow "
                     "leaves: its long-range matches with DIS's sub-pixel fit) or none; auto (default): dis "
                     "after a learned flow, nothing after dis or gt")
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

    export = sub.add_parser("export", help="write a workspace's results in other formats (into WS/out/)")
    export.add_argument("target", nargs="+", metavar="WS", help="the workspace (`export cameras WS` is the same "
                        "as `export WS` with a camera format)")
    export.add_argument("--format", required=True, action="append",
                        choices=["exr", "png16", "ply", "scene-flow", "colmap", "tum", "json"],
                        help="exr (float32 depth), png16 (16-bit depth + scale.json), ply (coloured world points per "
                        "frame), scene-flow (npz), colmap | tum | json (cameras); repeat for several")
    export.add_argument("-o", "--output", type=Path, help="where (default WS/out/, cameras WS/export/...)")
    export.add_argument("--clean-edges", action="store_true",
                        help="sharpen depth edges first (paper Sec. 5.4: each pixel of a depth-jump band takes "
                             "the depth of the nearby pixel off the band most like it in colour)")
    export.add_argument("--stride", type=int, default=1, help="ply: every n-th pixel in each direction (default 1)")

    viz = sub.add_parser("viz", help="depth videos, x-t slices, re-projection, scene-flow pictures and "
                         "WS/report.html for a finished workspace")
    viz.add_argument("workspace", type=Path)
    viz.add_argument("--row", type=int, help="image row of the x-t slice (default: the middle)")
    viz.add_argument("--reference", type=int, help="frame (0-based) whose camera the video is re-projected into "
                     "(default: the middle one)")

    view = sub.add_parser("view", help="write a 4D rerun recording (WS/out/scene.rrd) of cameras, points, depth "
                          "and scene flow")
    view.add_argument("workspace", type=Path)
    view.add_argument("-o", "--output", type=Path, help="where (default WS/out/scene.rrd)")
    view.add_argument("--stride", type=int, default=2, help="every n-th pixel in the point clouds (default 2)")
    view.add_argument("--serve", action="store_true", help="then open it in rerun's web viewer")

    apps = sub.add_parser("apps", help="editing effects on a finished workspace: insert, light, segment (WS/out/)")
    app = apps.add_subparsers(dest="app", required=True)
    ins = app.add_parser("insert", help="insert a textured 3D object, composited by depth")
    ins.add_argument("workspace", type=Path)
    ins.add_argument("--object", default="box", help="box | sphere | a mesh file (obj, ply, stl, glb; via trimesh)")
    ins.add_argument("--size", default="0.2", help="box half-sizes x,y,z (one: a cube), sphere radius, mesh scale")
    ins.add_argument("--position", help="x,y,z in world coordinates (cameras.json's frame and units)")
    ins.add_argument("--trajectory", type=Path, help="JSON/YAML keyframes [{frame, position, rotation}, ...]")
    ins.add_argument("--color", default="0.9,0.55,0.15", help="r,g,b in [0, 1]")
    lig = app.add_parser("light", help="insert a point light that shades the scene from the depth")
    lig.add_argument("workspace", type=Path)
    lig.add_argument("--position", help="x,y,z in world coordinates")
    lig.add_argument("--trajectory", type=Path, help="JSON/YAML keyframes [{frame, position, intensity, color}, ...]")
    lig.add_argument("--color", default="1.0,0.85,0.6", help="r,g,b")
    lig.add_argument("--intensity", type=float, default=1.0, help="scaled by 1 / distance^2 (world units)")
    lig.add_argument("--ambient", type=float, default=0.6, help="the frame's own light kept (default 0.6)")
    lig.add_argument("--shadows", action="store_true", help="ray-march the depth map towards the light")
    seg = app.add_parser("segment", help="colour pixels by the 3D box / plane proxy their point falls in")
    seg.add_argument("workspace", type=Path)
    which = seg.add_mutually_exclusive_group(required=True)
    which.add_argument("--proxies", type=Path, help="JSON/YAML proxy file (README, 'Editing effects')")
    which.add_argument("--keyframe-masks", type=Path, metavar="DIR",
                       help="fit a box proxy per object from rough masks on a few keyframes: DIR/<object>/<frame>.png "
                       "(white = the object); the fitted proxies are written to the output folder's proxies.yaml")
    seg.add_argument("--margin", type=float, default=0.05,
                     help="with --keyframe-masks: grow each box across by this share of its extent per side "
                     "(default 0.05)")
    seg.add_argument("--depth-margin", type=float, default=0.1,
                     help="with --keyframe-masks: extend each box along the ray by this share of its distance "
                     "at both ends (default 0.1)")
    for parser_ in (ins, lig, seg):
        parser_.add_argument("-o", "--output", type=Path, help="folder (default WS/out/insert|light|segment)")
        parser_.add_argument("--clean-edges", action="store_true",
                             help="sharpen depth edges first (paper Sec. 5.4; as `dynadepth export --clean-edges`)")

    bench = sub.add_parser("bench", help="benchmarks that print JSON and a Markdown table")
    bench.add_argument("what", choices=["method"], help="method: the method's accuracy and speed criteria")
    bench.add_argument("--seeds", type=int, nargs="+", default=[0], help="scene seeds (default 0)")
    bench.add_argument("--preset", default="fast")
    bench.add_argument("--frames", type=int, default=48)
    bench.add_argument("--size", type=_size, default=(128, 224))
    bench.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    bench.add_argument("--workdir", type=Path, help="keep scenes and workspaces here (default: a temp folder)")
    bench.add_argument("--skip", nargs="*", default=[], choices=["accuracy", "cost", "batching"])
    bench.add_argument("--json", type=Path, help="also write the JSON here")
    bench.add_argument("--paper-epochs", type=int, nargs=2, default=[1, 1], metavar=("WARMUP", "JOINT"),
                       help="epochs of the paper's schedule (one pair per step, every pixel) in the batching "
                       "comparison (default 1 1; the paper's 5 20 take days on a CPU)")
    bench.add_argument("--paper-pairs", type=int,
                       help="pairs per epoch of the paper's schedule (default: the preset's)")

    suite = sub.add_parser("synth-suite", help="render an evaluation suite (Sintel layout): six analytic sequences, "
                           "or eight physically rendered ones (--kind photoreal)")
    suite.add_argument("-o", "--output", type=Path, required=True, help="output folder (one sub-folder per sequence)")
    suite.add_argument("--kind", choices=sorted(SUITES), default="analytic",
                       help="analytic (ray-cast, 32 frames 112x192, a minute) or photoreal (Mitsuba, 48 frames "
                       "256x448, like MPI Sintel's clean pass; needs the render extra)")
    suite.add_argument("--seed", type=int, default=0, help="suite seed (default 0); any other gives a fresh suite")
    suite.add_argument("--frames", type=int, default=None, help="frames per sequence (default: the kind's)")
    suite.add_argument("--size", type=_size, default=None, help="HxW (default: the kind's; 436x1024 is Sintel's)")
    suite.add_argument("--scenes", nargs="+", help="a subset of the suite's scenes")
    suite.add_argument("--jobs", type=int, default=2, help="sequences rendered at once, each in its own process "
                       "(default 2: the ray casting of one overlaps the other's rendering)")

    ev = sub.add_parser("eval", help="the paper's Table 1 protocol: every method on every sequence, tables and JSON")
    ev.add_argument("data", type=Path, nargs="+", help="Sintel-layout sequence folders (e.g. from synth-suite: "
                    "give the suite folder's sequences, DIR/*) or an MPI Sintel split (MPI-Sintel/training)")
    ev.add_argument("-o", "--output", type=Path, required=True, help="where table.md, table.csv, results.json "
                    "and the runs go")
    ev.add_argument("--methods", help="comma-separated subset of prior,cvd,analytic,ours-noprior,ours,ours-mask "
                    "(default all)")
    ev.add_argument("--flow", default="dis", help=f"{flow_choices()} (default dis)")
    ev.add_argument("--cameras", default="gt", choices=["gt", "sfm"], help="default gt (the data's .cam files)")
    ev.add_argument("--preset", default="fast", help="paper | fast | smoke (default fast)")
    ev.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config field")
    ev.add_argument("--prior", help="prior SPEC (default: the data's simulated prior when present, else "
                    "hf:depth-anything/Depth-Anything-V2-Small-hf)")
    ev.add_argument("--frames", default="clean", choices=["clean", "final"], help="MPI Sintel pass (default clean)")
    ev.add_argument("--scale", default="calibration", choices=["calibration", "median"],
                    help="one scale per sequence: the pre-processing calibration (default, the paper) or the "
                    "median ratio to ground truth")
    ev.add_argument("--max-size", type=int, default=448, help="longest side of the working resolution (default 448)")
    ev.add_argument("--jobs", type=int, default=1, help="(sequence, method) runs trained at once, each in its own "
                    "process (default 1; on a CPU, 2 one-thread runs side by side finish sooner than one "
                    "after the other)")
    ev.add_argument("--threads", type=int, help="torch threads per run (default: all cores with --jobs 1, "
                    "else cores / jobs)")

    batch = sub.add_parser("batch", help="many clips, each its own workspace OUT/<name>/, as Ray tasks: "
                           "dynadepth batch INPUT... -o OUT [-- options of dynadepth run]")
    add_arguments(batch)

    doctor = sub.add_parser("doctor", help="what this machine can run before a long run: versions, devices, the "
                            "precision auto picks, disk, which priors / flows / weights are ready, what to install")
    doctor.add_argument("-o", "--output", type=Path, help="where the workspace will go (free disk is checked there; "
                        "default the current folder)")
    doctor.add_argument("--weights", type=Path, nargs="*", default=[], metavar="FILE",
                        help="weights files to check (ONNX depth models, GMFlow / RAFT / MiDaS checkpoints)")
    doctor.add_argument("--json", action="store_true", help="print the report as JSON")
    doctor.add_argument("--no-probe", action="store_true", help="skip the short fp32 / bf16 timing")

    demo = sub.add_parser("demo", help="the demo: render 'room', run the method and baselines, print a table")
    _add_synth_args(demo, default_out="demo_output")
    demo.add_argument("--preset", default="fast", help="training preset (default fast)")
    for command in (run, bench, demo):
        command.add_argument("--threads", type=int, help="threads for torch, OpenCV and COLMAP (default: torch and "
                             "OpenCV use every core this process may run on, training measures whether one thread "
                             "is faster, COLMAP one thread so that its runs repeat exactly)")
    return parser


def _gaps(text: str) -> tuple[int, ...]:
    try:
        gaps = tuple(sorted({int(k) for k in text.split(",")}))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give frame gaps as K,K,... (e.g. 1,2,4,6,8)") from None
    if not gaps or gaps[0] < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: frame gaps are 1 or more")
    return gaps


def _render(args: argparse.Namespace, scene_name: str, previews: bool,
            flow_gaps: tuple[int, ...] = EXACT_FLOW_GAPS):
    if args.frames < 2:
        raise UsageError(f"--frames must be at least 2, got {args.frames}")
    height, width = args.size or (None, None)
    scene = make_scene(scene_name, frames=args.frames, height=height, width=width, seed=args.seed)
    clip = render_clip(scene, PriorConfig(strength=args.prior_strength), spp=getattr(args, "spp", PHOTOREAL_SPP))
    write_sintel_folder(clip, args.output, previews=previews, flow_gaps=flow_gaps)
    return clip


def cmd_synth(args: argparse.Namespace) -> int:
    clip = _render(args, args.scene, args.previews, args.flow_gaps or EXACT_FLOW_GAPS)
    print(f"wrote {args.output}: {clip.frames} frames of the {scene_kind(args.scene)} scene '{args.scene}' "
          f"(seed {args.seed}, {clip.scene.height}x{clip.scene.width}) in {clip.render_seconds:.1f} s")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """Render 'room', optimise it with the method and two baselines, print the comparison table."""
    scene_dir = Path(args.output) / "scene"
    args.size = args.size or (128, 224)
    clip = _render(argparse.Namespace(**vars(args) | {"output": scene_dir}), "room", previews=True)
    print(f"rendered 'room': {clip.frames} frames, {args.size[0]}x{args.size[1]}, seed {args.seed}, "
          f"{clip.render_seconds:.1f} s -> {scene_dir}/", flush=True)
    rows: dict[str, dict] = {}
    first = None
    for label, motion in (("ours (mlp)", "mlp"), ("analytic scene flow", "analytic"), ("static (CVD-style)", "static")):
        workspace = Path(args.output) / f"ws_{motion}"
        if first is not None and not (workspace / "stages.json").is_file():
            share_preprocessing(first, workspace)  # the same frames, exact flow, prior and scale: linked, not redone
        first = first or workspace
        print(f"optimising with {label} -> {workspace}/ ...", flush=True)
        # the table is depth alone: scoring the scene flow against the exact one (carried 8 frames for every
        # frame) would add a minute on a 2-core CPU; `dynadepth run` and the benchmarks score it
        metrics = run(scene_dir, workspace, make_config(args.preset, motion=motion), preset=args.preset,
                      options=RunOptions(score_scene_flow=False))
        rows.setdefault("prior (simulated)", metrics["init"])
        rows[label] = metrics["final"] | {"seconds": metrics["seconds"]}
    print(f"\nL1 rel / log RMSE against exact ground truth, '{args.preset}' preset, GT cameras and flow, "
          "one median scale per sequence:\n")
    print(f"| {'method':<22} | {'Full':^15} | {'Dynamic':^15} | {'Static':^15} | {'time':>6} |")
    print(f"|{'-' * 24}|{'-' * 17}|{'-' * 17}|{'-' * 17}|{'-' * 8}|")
    for label, m in rows.items():
        cells = " | ".join(f"{m[r]['l1_rel']:.3f} / {m[r]['log_rmse']:.3f}".center(15)
                           for r in ("full", "dynamic", "static"))
        seconds = f"{m['seconds']:.0f} s" if "seconds" in m else ""
        print(f"| {label:<22} | {cells} | {seconds:>6} |")
    print(f"\nOpen {scene_dir}/preview/overview.png and the disparity maps in {args.output}/ws_mlp/disparity/.")
    return 0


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
        print(f"{'':8} {'L1 rel init':>12} {'final':>8}   (one {metrics.get('scale_method', 'median')} scale "
              "per sequence)")
        for region in ("full", "dynamic", "static"):
            init, final = metrics["init"][region]["l1_rel"], metrics["final"][region]["l1_rel"]
            if init is not None:
                print(f"{region:8} {init:>12.4f} {final:>8.4f}")
        for gap, e in metrics.get("scene_flow", {}).items():
            if e.get("moving") is not None:
                print(f"scene flow {gap.replace('_', ' ')}: static {e['static']:.4f}, moving {e['moving']:.4f} "
                      f"(scene units; {e['moving_relative']:.2f} of the true motion {e['true_motion']:.4f})")
    return 0


def cmd_synth_suite(args: argparse.Namespace) -> int:
    names = SUITES[args.kind][0]
    scenes = tuple(args.scenes or names)
    unknown = [s for s in scenes if s not in names]
    if unknown:
        raise UsageError(f"--scenes: {', '.join(unknown)} not in the {args.kind} suite ({', '.join(names)})")
    if args.jobs < 1:
        raise UsageError(f"--jobs must be at least 1, got {args.jobs}")
    started = time.perf_counter()
    folders = write_suite(args.output, args.seed, args.frames, args.size, scenes, kind=args.kind, jobs=args.jobs)
    print(f"wrote {len(folders)} {args.kind} sequences (seed {args.seed}) to {args.output}/ in "
          f"{time.perf_counter() - started:.0f} s: {', '.join(f.name for f in folders)}")
    print(f"evaluate them with: dynadepth eval {' '.join(str(f) for f in folders)} -o OUT")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    methods = tuple(m.strip() for m in args.methods.split(",")) if args.methods else tuple(METHODS)
    settings = EvalSettings(methods=methods, flow=args.flow, cameras=args.cameras, preset=args.preset,
                            overrides=args.set, prior=args.prior, frames=args.frames, scale=args.scale,
                            max_size=args.max_size)
    results = evaluate_all(args.data, args.output, settings, jobs=args.jobs, threads=args.threads)
    print((args.output / "table.md").read_text())
    failed = [(m, s) for m, v in results["methods"].items() for s, r in v["sequences"].items() if "error" in r]
    for method, seq in failed:
        print(f"failed: {seq} / {method}: {results['methods'][method]['sequences'][seq]['error']}", file=sys.stderr)
    print(f"wrote {args.output}/table.md, table.csv, results.json ({results['settings']['seconds']:.0f} s)")
    return 1 if failed else 0


def cmd_export(args: argparse.Namespace) -> int:
    target = list(args.target)
    if len(target) == 2 and target[0] == "cameras":
        target = target[1:]
        if any(f not in ("colmap", "tum", "json") for f in args.format):
            raise UsageError("export cameras: --format colmap, tum or json")
    if len(target) != 1:
        raise UsageError(f"export: give one workspace, got {' '.join(args.target)}")
    for fmt in args.format:
        out = export(Path(target[0]), fmt, args.output, clean_edges=args.clean_edges, stride=args.stride)
        print(f"wrote {out} ({fmt})")
    return 0


def _vector(text: str, name: str, count: int | None = 3) -> list[float]:
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        raise UsageError(f"--{name} {text}: expected comma-separated numbers") from None
    if count is not None and len(values) != count:
        raise UsageError(f"--{name} {text}: expected {count} numbers")
    return values


def _keyframes(args: argparse.Namespace) -> list[dict]:
    if args.trajectory:
        data = read_spec(args.trajectory, "trajectory")
        keys = data.get("keyframes") if isinstance(data, dict) else data
        if not isinstance(keys, list) or not keys:
            raise UsageError(f"{args.trajectory}: expected a list of keyframes or {{\"keyframes\": [...]}}")
        return keys
    if not args.position:
        raise UsageError("give --position x,y,z or --trajectory FILE")
    return [{"frame": 0, "position": _vector(args.position, "position")}]


def cmd_viz(args: argparse.Namespace) -> int:
    outputs = write_viz(args.workspace, row=args.row, reference=args.reference)
    report = write_report(args.workspace, outputs)
    print(f"wrote {len(outputs)} outputs to {args.workspace / 'out' / 'viz'}/ and {report} (open it in a browser)")
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    path = write_recording(args.workspace, args.output, stride=args.stride)
    print(f"wrote {path}; open it with: rerun {path}")
    if args.serve:
        serve(path)
    return 0


def run_clip(clip: str, workspace: str, run_args: list[str]) -> dict:
    """One clip of `dynadepth batch`, as `dynadepth run CLIP -o WORKSPACE RUN_ARGS` (in a Ray worker); its summary."""
    cmd_run(build_parser().parse_args(["run", clip, "-o", workspace, *run_args]))
    return summarize(Path(workspace))


def check_run_args(run_args: list[str]) -> None:
    """Refuse options `dynadepth run` would refuse, before any clip of a batch starts."""
    try:
        build_parser().parse_args(["run", "INPUT", "-o", "WS", *run_args])
    except SystemExit as exc:
        raise UsageError(f"batch: the run options after -- are not valid for dynadepth run: {' '.join(run_args)}") \
            from exc


def cmd_batch(args: argparse.Namespace) -> int:
    check_run_args(args.run_args)
    rows = batch(args.inputs, args.output, args.run_args, run_clip, args.address, args.cpus_per_video,
                 args.gpus_per_video, args.retries)
    print((args.output / "batch.md").read_text())
    failed = [r for r in rows if r.get("status") != "done"]
    print(f"{len(rows) - len(failed)} of {len(rows)} clips done; summary in {args.output / 'batch.json'}")
    return 1 if failed else 0


def cmd_doctor(args: argparse.Namespace) -> int:
    info = collect(args.output, args.weights, probe=not args.no_probe)
    print(json.dumps(info, indent=2) if args.json else format_report(info))
    return 0


def cmd_apps(args: argparse.Namespace) -> int:
    results = load_results(args.workspace)
    if args.clean_edges:
        results = clean_results(results)
    out = args.output or args.workspace / "out" / args.app
    if args.app == "insert":
        size = _vector(args.size, "size", None)
        kind, mesh = (args.object, None) if args.object in ("box", "sphere") else ("mesh", args.object)
        if kind == "box" and len(size) == 1:
            size = size * 3
        red, green, blue = _vector(args.color, "color")
        obj = InsertedObject(kind, tuple(size), _keyframes(args), (red, green, blue), mesh)
        visible = write_insert(results, obj, out)
        print(f"wrote {out}/ ({len(results.names)} frames, insert.mp4); the object is visible on "
              f"{visible:.0%} of the pixels it covers")
    elif args.app == "light":
        red, green, blue = _vector(args.color, "color")
        light = PointLight(_keyframes(args), (red, green, blue), args.intensity)
        write_light(results, light, out, args.ambient, args.shadows)
        print(f"wrote {out}/ ({len(results.names)} frames, light.mp4)")
    else:
        if args.proxies is not None:
            proxies = load_proxies(args.proxies)
        else:
            proxies = fit_and_save_proxies(results, args.keyframe_masks, out, args.margin, args.depth_margin)
            keys = ", ".join(f"{p.name} {len(p.keyframes)}" for p in proxies)
            print(f"fitted {len(proxies)} box proxies (keyframes: {keys}) -> {out / 'proxies.yaml'} "
                  "(edit it and re-run with --proxies)")
        labels = write_segment(results, proxies, out)
        shares = ", ".join(f"{p.name} {np.mean(labels == k):.1%}" for k, p in enumerate(proxies))
        print(f"wrote {out}/ ({len(results.names)} frames, segment.mp4, labels.npz); pixels: {shares}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    before = cpu_times()
    with tempfile.TemporaryDirectory() as tmp:
        root = args.workdir or Path(tmp)
        result: dict = {"benchmark": "method", "machine": machine_info(), "preset": args.preset,
                        "frames": args.frames, "size": list(args.size), "overrides": args.set, "seeds": {}}
        if "accuracy" not in args.skip:
            for seed in args.seeds:
                accuracy = bench.accuracy(root, seed, args.preset, args.frames, args.size, args.set)
                result["seeds"][str(seed)] = {"accuracy": accuracy, "checks": bench.checks(accuracy)}
        room = bench._scene_folder(root, "room", args.seeds[0], args.frames, args.size)
        if "cost" not in args.skip:
            result["step_cost"] = bench.step_cost(room, make_config(args.preset, args.set))
        if "batching" not in args.skip:
            paper = {"warmup_epochs": args.paper_epochs[0], "joint_epochs": args.paper_epochs[1]}
            if args.paper_pairs:
                paper["pairs_per_epoch"] = args.paper_pairs
            result["batching"] = bench.batching(room, args.preset, args.set, paper)
    result["cpu_steal"] = steal_share(before)  # other guests' share of a shared virtual machine's CPU time
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    for seed, entry in result["seeds"].items():
        print(f"\n### seed {seed}: L1 rel (Full / Dynamic / Static)\n")
        print("| scene | method | Full | Dynamic | Static | scene flow static, moving / true motion: gap 1 | gap 8 "
              "| time |\n|---|---|---|---|---|---|---|---|")
        for scene, methods in entry["accuracy"].items():
            for method, m in methods.items():
                cells = " | ".join(f"{m[r]['l1_rel']:.4f}" for r in ("full", "dynamic", "static"))
                flow = " | ".join(scene_flow_cell(m.get("scene_flow", {}).get(g, {})) for g in ("gap_1", "gap_8"))
                print(f"| {scene} | {method} | {cells} | {flow} | {m.get('seconds', 0):.0f} s |")
        print("\nthe field's metrics: SSI Abs Rel Full / Dynamic / Static, SSI δ<1.25, TAE; scene flow gap 1 on "
              "moving pixels: EPE3D, Acc3DS, Acc3DR, Outliers3D\n")
        print("| scene | method | SSI Abs Rel | SSI δ<1.25 | TAE | EPE3D | Acc3DS | Acc3DR | Outliers3D |\n"
              "|---|---|---|---|---|---|---|---|---|")
        for scene, methods in entry["accuracy"].items():
            for method, m in methods.items():
                ssi, flow = m.get("field", {}).get("ssi", {}), m.get("scene_flow", {}).get("gap_1", {})

                def cell(value, digits=4):
                    return "–" if value is None else f"{value:.{digits}f}"

                abs_rel = " / ".join(cell(ssi.get(r, {}).get("abs_rel")) for r in ("full", "dynamic", "static"))
                print(f"| {scene} | {method} | {abs_rel} | {cell(ssi.get('full', {}).get('delta1'), 3)} | "
                      f"{cell(m.get('field', {}).get('tae'))} | {cell(flow.get('epe3d'))} | "
                      f"{cell(flow.get('acc3d_strict'), 3)} | {cell(flow.get('acc3d_relaxed'), 3)} | "
                      f"{cell(flow.get('outliers3d'), 3)} |")
        print()
        for name, ok in entry["checks"].items():
            print(f"- [{'x' if ok else ' '}] {name}")
    print(f"\nmachine: {describe_machine(result['machine'])}")
    if result["cpu_steal"] is not None:
        print(f"CPU steal during the benchmark: {100 * result['cpu_steal']:.1f}% of the machine's CPU time")
    if "step_cost" in result:
        c = result["step_cost"]
        p = c["precision"]
        print(f"precision chosen: MLP {'bf16' if p['mlp_bf16'] else 'fp32'}, depth network "
              f"{'bf16' if p['depth_bf16'] else 'fp32'}, {p['threads']} thread(s) ({p['source']})")
        print(f"step: {c['step_s']:.3f} s (depth network {c['depth_network_s']:.3f} s, MLP {c['mlp_s']:.3f} s, "
              f"losses and the rest {c['losses_and_rest_s']:.3f} s); MLP bf16 {c['mlp_bf16_s']:.3f} s vs fp32 "
              f"{c['mlp_fp32_s']:.3f} s ({c['bf16_speedup']:.1f}x); depth network bf16 {c['depth_bf16_s']:.3f} s vs "
              f"fp32 {c['depth_fp32_s']:.3f} s ({c['depth_bf16_speedup']:.1f}x)")
    if "batching" in result:
        b, t = result["batching"], result["batching"]["time_to_error"]
        reached = "never" if t["ours_seconds"] is None else f"{t['ours_seconds']:.0f} s"
        speedup = "n/a" if b["speedup"] is None else f"{b['speedup']:.1f}x"
        print(f"the paper's schedule ({b['paper_schedule']}): {t['paper_seconds']:.0f} s, "
              f"{b['paper']['optimizer_steps']} steps, L1 rel {t['target_l1_rel']:.4f}; ours reaches it in {reached} "
              f"(its full schedule: L1 rel "
              f"{b['ours']['l1_rel_full']:.4f} in {b['ours']['seconds']:.0f} s): speed-up {speedup}")
    return 0


COMMANDS = {"synth": cmd_synth, "synth-suite": cmd_synth_suite, "eval": cmd_eval, "demo": cmd_demo,
            "run": cmd_run, "export": cmd_export, "viz": cmd_viz, "view": cmd_view, "apps": cmd_apps,
            "bench": cmd_bench, "doctor": cmd_doctor, "batch": cmd_batch}


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    run_args: list[str] = []
    if "batch" in argv[:1] + argv[1:2] and "--" in argv:  # batch: what follows -- is for dynadepth run
        cut = argv.index("--")
        argv, run_args = argv[:cut], argv[cut + 1:]
    args = parser.parse_args(argv)
    if args.command == "batch":
        args.run_args = run_args
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    if sys.stderr.isatty():  # the bars show the progress; its log lines go to WS/run.log only
        for handler in logging.getLogger().handlers:
            handler.addFilter(HideProgressOnTerminal())
    try:
        if args.command in ("run", "bench", "demo"):
            set_threads(args.threads)
            log.info("machine: %s", describe_machine())
        return COMMANDS[args.command](args)
    except (DynadepthError, OSError) as exc:  # what the user can fix (a missing file, a full disk, a bad option)
        log.debug("failed", exc_info=True)
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted; files already written are complete (atomic writes), and a stopped optimisation left a "
              "checkpoint: run the same command again to continue", file=sys.stderr)
        return 130
    except Exception:  # a fault of dynadepth or of a library under it: the traceback is what finds it
        traceback.print_exc()
        print("error: the above is a fault of dynadepth, not of your input; files already written are complete, "
              "and the same command continues from them. Please report it with the traceback and `dynadepth "
              "doctor --json`.", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
