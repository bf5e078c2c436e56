"""The command line, synthetic data: `dynadepth synth`, `synth-suite` and `demo`."""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from dynadepth.cli.common import _add_synth_args, _gaps, _size, add_threads
from dynadepth.config import make_config
from dynadepth.io.errors import UsageError
from dynadepth.pipeline import RunOptions, run
from dynadepth.prepare.workspace import share_preprocessing
from dynadepth.synthetic import SCENES, PriorConfig, make_scene, render_clip, write_sintel_folder
from dynadepth.synthetic.catalog import scene_kind
from dynadepth.synthetic.clip import EXACT_FLOW_GAPS, PHOTOREAL_SPP
from dynadepth.synthetic.suite import SUITES, write_suite

log = logging.getLogger("dynadepth")


def add_synth(sub) -> None:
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


def add_synth_suite(sub) -> None:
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


def add_demo(sub) -> None:
    demo = sub.add_parser("demo", help="the demo: render 'room', run the method and baselines, print a table")
    _add_synth_args(demo, default_out="demo_output")
    demo.add_argument("--preset", default="fast", help="training preset (default fast)")
    add_threads(demo)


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
