"""Benchmark of the method (issue "The method"): accuracy on cube and room, step cost, batching speed-up.

Same as `dynadepth bench method`; arguments pass through, e.g.
    .venv/bin/python benchmarks/bench_method.py --seeds 0 7 --json out/bench_method.json
"""

import sys

from dynadepth.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", "method", *sys.argv[1:]]))
