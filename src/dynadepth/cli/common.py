"""What several commands share: argument types, the synthetic-scene options, --threads."""

from __future__ import annotations

import argparse
from pathlib import Path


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


def _gaps(text: str) -> tuple[int, ...]:
    try:
        gaps = tuple(sorted({int(k) for k in text.split(",")}))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give frame gaps as K,K,... (e.g. 1,2,4,6,8)") from None
    if not gaps or gaps[0] < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: frame gaps are 1 or more")
    return gaps



def add_threads(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--threads", type=int, help="threads for torch, OpenCV and COLMAP (default: torch and "
                         "OpenCV use every core this process may run on, training measures whether one thread "
                         "is faster, COLMAP one thread so that its runs repeat exactly)")
