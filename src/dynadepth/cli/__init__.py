"""The ``dynadepth`` command line."""

from __future__ import annotations

import argparse
import logging
import sys
import traceback

from dynadepth.cli import data, doctor, evaluation, results
from dynadepth.cli import run as run_command
from dynadepth.cli.common import FlagsInMessages, OptionFlags
from dynadepth.cli.run import run_clip
from dynadepth.io.errors import DynadepthError
from dynadepth.progress import HideProgressOnTerminal
from dynadepth.runtime import describe_machine, set_threads

log = logging.getLogger("dynadepth")

__all__ = ["COMMANDS", "build_parser", "main", "run_clip"]


def build_parser() -> argparse.ArgumentParser:
    """Every command's parser, each added by the module that handles it (in the order the help lists them)."""
    parser = argparse.ArgumentParser(prog="dynadepth", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)
    for add in (data.add_synth, run_command.add_run, results.add_export, results.add_viz, results.add_view,
                results.add_apps, evaluation.add_bench, data.add_synth_suite, evaluation.add_eval,
                run_command.add_batch, doctor.add_doctor, data.add_demo):
        add(sub)
    return parser


COMMANDS = {"synth": data.cmd_synth, "synth-suite": data.cmd_synth_suite, "eval": evaluation.cmd_eval,
            "demo": data.cmd_demo, "run": run_command.cmd_run, "export": results.cmd_export, "viz": results.cmd_viz,
            "view": results.cmd_view, "apps": results.cmd_apps, "bench": evaluation.cmd_bench,
            "doctor": doctor.cmd_doctor, "batch": run_command.cmd_batch}
"""The handler of each command."""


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
    flags = args.flags = OptionFlags(parser)
    flags.command = args.command if args.command != "apps" else f"apps {getattr(args, 'app', '')}"
    for handler in logging.getLogger().handlers:
        for old in [f for f in handler.filters if isinstance(f, FlagsInMessages)]:  # an earlier main() in this process
            handler.removeFilter(old)
        handler.addFilter(FlagsInMessages(flags))
        if sys.stderr.isatty():  # the bars show the progress; its log lines go to WS/run.log only
            handler.addFilter(HideProgressOnTerminal())
    try:
        if args.command in ("run", "bench", "demo"):
            set_threads(args.threads)
            log.info("machine: %s", describe_machine())
        return COMMANDS[args.command](args)
    except (DynadepthError, OSError) as exc:  # what the user can fix (a missing file, a full disk, a bad option)
        log.debug("failed", exc_info=True)
        print(f"error: {flags.render(str(exc))}", file=sys.stderr)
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
