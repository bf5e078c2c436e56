"""The command line, `dynadepth doctor`."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from dynadepth.cli.common import render_flags
from dynadepth.doctor import collect, format_report

log = logging.getLogger("dynadepth")


def add_doctor(sub) -> None:
    doctor = sub.add_parser("doctor", help="what this machine can run before a long run: versions, devices, the "
                            "precision auto picks, disk, which priors / flows / weights are ready, what to install")
    doctor.add_argument("-o", "--output", type=Path, help="where the workspace will go (free disk is checked there; "
                        "default the current folder)")
    doctor.add_argument("--weights", type=Path, nargs="*", default=[], metavar="FILE",
                        help="weights files to check (ONNX depth models, GMFlow / RAFT / MiDaS checkpoints)")
    doctor.add_argument("--json", action="store_true", help="print the report as JSON")
    doctor.add_argument("--no-probe", action="store_true", help="skip the short fp32 / bf16 timing")


def cmd_doctor(args: argparse.Namespace) -> int:
    info = collect(args.output, args.weights, probe=not args.no_probe)
    print(render_flags(args, json.dumps(info, indent=2) if args.json else format_report(info)))
    return 0
