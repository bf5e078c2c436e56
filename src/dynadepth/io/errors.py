"""dynadepth's own errors: what a user can fix, with a message that names what is wrong.

Every error dynadepth raises for bad input, a bad option or a machine it cannot run on derives from
:class:`DynadepthError`; the CLI prints those as one line and exits with 2. Anything else that reaches it is
a fault of dynadepth (or of a library under it) and is shown with its traceback. Each class also derives
from the built-in error a caller would expect (ValueError, FileNotFoundError, ...), so ``except ValueError``
still catches a bad option.

A message names an option as a Python caller passes it, in backticks (`prior_size=320`, `resume`, a config
field `device=cpu`); the CLI shows those as its flags (``--prior-size 320``).
"""

from pathlib import Path


class DynadepthError(Exception):
    """An error the user can act on; its message says what is wrong and, where it can, what to do."""


class UsageError(DynadepthError, ValueError):
    """An option or a combination of options that cannot work."""


class MissingInput(DynadepthError, FileNotFoundError):
    """A file or folder named by an option or an input is not there."""


class CannotRun(DynadepthError, RuntimeError):
    """Something the run needs cannot be had or done here (weights that cannot be downloaded or loaded, a
    scene that cannot be rendered)."""


class FormatError(DynadepthError, ValueError):
    """A file exists but its content is not what its format promises.

    The message always names the file, what is wrong, and what to try.
    """

    def __init__(self, path: str | Path, problem: str, hint: str = "") -> None:
        self.path = Path(path)
        self.problem = problem
        self.hint = hint
        message = f"{self.path}: {problem}"
        if hint:
            message += f" ({hint})"
        super().__init__(message)
