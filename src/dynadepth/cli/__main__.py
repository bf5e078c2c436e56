"""``python -m dynadepth.cli``: the command line."""

import sys

from dynadepth.cli import main

sys.exit(main())
