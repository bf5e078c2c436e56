"""The ``dynadepth`` command line."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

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
    parser.add_argument("--size", type=_size, default=(128, 224), help="HxW in pixels (default 128x224)")
    parser.add_argument("--seed", type=int, default=0, help="seed for textures, motion jitter and the prior")
    parser.add_argument("--prior-strength", type=float, default=1.0,
                        help="scale of every error of the simulated prior (default 1; 0 = ground truth)")


def build_parser() -> argparse.ArgumentParser:
    from dynadepth.synthetic import SCENES

    parser = argparse.ArgumentParser(prog="dynadepth", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)

    synth = sub.add_parser("synth", help="render a synthetic scene with exact ground truth (Sintel layout)")
    synth.add_argument("scene", choices=sorted(SCENES), help="which scene")
    _add_synth_args(synth, default_out=None)
    synth.add_argument("--previews", action="store_true", help="also write colour-mapped previews")

    demo = sub.add_parser("demo", help="the demo: render the room scene, write ground truth, previews, metrics")
    _add_synth_args(demo, default_out="demo_output")
    return parser


def _render(args: argparse.Namespace, scene_name: str, previews: bool):
    from dynadepth.synthetic import PriorConfig, make_scene, render_clip, write_sintel_folder

    if args.frames < 2:
        raise ValueError(f"--frames must be at least 2, got {args.frames}")
    height, width = args.size
    scene = make_scene(scene_name, frames=args.frames, height=height, width=width, seed=args.seed)
    clip = render_clip(scene, PriorConfig(strength=args.prior_strength))
    write_sintel_folder(clip, args.output, previews=previews)
    return clip


def cmd_synth(args: argparse.Namespace) -> int:
    clip = _render(args, args.scene, args.previews)
    print(f"wrote {args.output}: {clip.frames} frames of '{args.scene}' (seed {args.seed}) "
          f"in {clip.render_seconds:.1f} s")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from dynadepth.evaluate import evaluate_sequence
    from dynadepth.io.atomic import atomic_write_json

    clip = _render(args, "room", previews=True)
    metrics = evaluate_sequence(clip.prior, clip.depth, clip.dynamic_mask)
    atomic_write_json(Path(args.output) / "prior_metrics.json", metrics)
    print(f"\nRendered the 'room' scene: {clip.frames} frames, {args.size[0]}x{args.size[1]}, "
          f"seed {args.seed}, {clip.render_seconds:.1f} s -> {args.output}/")
    print("Simulated single-frame prior against exact ground truth (one scale per sequence):\n")
    print(f"  {'region':<8} {'L1 rel':>8} {'log RMSE':>9} {'RMSE':>7} {'d<1.25':>7} {'pixels':>9}")
    for region in ("full", "dynamic", "static"):
        m = metrics[region]
        print(f"  {region:<8} {m['l1_rel']:>8.4f} {m['log_rmse']:>9.4f} {m['rmse']:>7.4f} "
              f"{m['delta1']:>7.4f} {m['count']:>9d}")
    print(f"\nOpen {args.output}/preview/overview.png (colour | depth | prior | flow | moving mask), "
          f"{args.output}/video.mp4, and the per-frame previews in {args.output}/preview/.")
    return 0


COMMANDS = {"synth": cmd_synth, "demo": cmd_demo}


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return COMMANDS[args.command](args)
    except (ValueError, FileNotFoundError, OSError) as exc:
        log.debug("failed", exc_info=True)
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted; files already written are complete (atomic writes)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
