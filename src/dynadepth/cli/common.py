"""What several commands share: argument types, the synthetic-scene options, --threads, and the flags in
library messages."""

from __future__ import annotations

import argparse
import logging
import re
from pathlib import Path

from dynadepth.config import TrainConfig
from dynadepth.prepare.flow_estimators import REFINEMENTS

OPTION_MARK = re.compile(r"`([a-z][a-z0-9_]*)(?:=([^`]*))?`")
"""How library messages name an option: `name` or `name=value` in backticks (a RunOptions field, a
command's argument or a config field), the keyword a Python caller passes."""


class OptionFlags:
    """Turns the options library messages name into the command line's flags: `prior_size=320` becomes
    ``--prior-size 320``, `resume` ``--resume``, a config field `device=cpu` ``--set device=cpu``; the
    running command's own flags first, then ``run``'s, then the config's fields, then any other command's."""

    def __init__(self, parser: argparse.ArgumentParser) -> None:
        self.commands = {name: _flags(sub) for name, sub in _subcommands(parser)}
        self.every = {dest: flag for flags in self.commands.values() for dest, flag in flags.items()}
        self.fields = set(TrainConfig().to_dict())
        self.command: str | None = None

    def render(self, text: str) -> str:
        own = self.commands.get("run", {}) | self.commands.get(self.command or "", {})

        def flag(match: re.Match) -> str:
            name, value = match.group(1), match.group(2)
            if name in own or (name not in self.fields and name in self.every):
                option = own.get(name) or self.every[name]
                return option if value is None else f"{option} {value}"
            if name in self.fields:
                return f"--set {name}={'VALUE' if value is None else value}"
            return match.group(0)

        return OPTION_MARK.sub(flag, text)


def _subcommands(parser: argparse.ArgumentParser):
    """(name, parser) of every command and nested command (``apps segment``) under ``parser``."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield name, sub
                yield from ((f"{name} {inner}", nested) for inner, nested in _subcommands(sub))


def _flags(parser: argparse.ArgumentParser) -> dict[str, str]:
    """dest -> the longest option string of every optional argument of ``parser``."""
    return {action.dest: max(action.option_strings, key=len) for action in parser._actions
            if action.option_strings and action.dest != "help"}


def render_flags(args: argparse.Namespace, text: str) -> str:
    """``text`` with the options it names as the command line's flags (as the ``OptionFlags`` that main()
    put on ``args``; unchanged for a handler called without it)."""
    flags = getattr(args, "flags", None)
    return flags.render(text) if flags is not None else text


class FlagsInMessages(logging.Filter):
    """For the CLI's console handler: the options named in log lines shown as the command line's flags."""

    def __init__(self, flags: OptionFlags) -> None:
        super().__init__()
        self.flags = flags

    def filter(self, record: logging.LogRecord) -> bool:
        try:
            message = record.getMessage()
        except (TypeError, ValueError):  # a malformed record: logging reports it when the handler formats it
            return True
        if "`" in message:
            record.msg, record.args = self.flags.render(message), None
        return True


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



def add_flow_options(parser: argparse.ArgumentParser) -> None:
    """--flow-size and --flow-refine: how a learned flow runs (dynadepth run and eval)."""
    parser.add_argument("--flow-size", type=int, metavar="PX",
                        help="gmflow: short side it runs at; smaller frames are upsampled for it (default 384: "
                        "sub-pixel precision; 256 is about 2x faster)")
    parser.add_argument("--flow-refine", choices=list(REFINEMENTS), default="auto",
                        help="what refines a learned flow (raft, gmflow): dis (DIS on the motion the network's flow "
                        "leaves: its long-range matches with DIS's sub-pixel fit) or none; auto (default): dis "
                        "after a learned flow, nothing after dis or gt")


def add_threads(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--threads", type=int, help="threads for torch, OpenCV and COLMAP (default: torch and "
                         "OpenCV use every core this process may run on, training measures whether one thread "
                         "is faster, COLMAP one thread so that its runs repeat exactly)")
