"""What the benchmark scripts share: their common options and their set-up (threads, logging).

Imported by the scripts beside it (``python benchmarks/bench_*.py`` puts this folder on the path).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np

from dynadepth.runtime import set_threads


def add_common_options(parser: argparse.ArgumentParser, data: Path | None = None) -> None:
    """--workdir, --json, --threads and, with ``data``, --data (the real footage's folder)."""
    parser.add_argument("--workdir", type=Path, help="keep scenes and workspaces here (default: a temporary folder)")
    parser.add_argument("--json", type=Path, help="also write the JSON result here")
    parser.add_argument("--threads", type=int, help="threads for torch, OpenCV and COLMAP (default: as dynadepth run)")
    if data is not None:
        parser.add_argument("--data", type=Path, default=data, help=f"the shared real footage (default {data})")


def set_up(args: argparse.Namespace, verbose: bool = False) -> None:
    """Threads as --threads says; log warnings (``verbose``: every stage's progress too, with times)."""
    set_threads(args.threads)
    if verbose:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    else:
        logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")


def emit_json(result: dict, path: Path | None) -> None:
    """Print the result as JSON (numpy scalars as numbers) and, with ``path``, write it there too."""
    text = json.dumps(result, indent=2, default=lambda o: o.item() if isinstance(o, np.generic) else str(o))
    print(text)
    if path:
        path.write_text(text + "\n")


def print_checks(checks: dict[str, bool]) -> None:
    """A benchmark's targets as a Markdown checklist: [x] met, [ ] not met."""
    print()
    for name, ok in checks.items():
        print(f"- [{'x' if ok else ' '}] {name}")
