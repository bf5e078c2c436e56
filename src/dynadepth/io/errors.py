"""Errors raised for bad input files."""

from pathlib import Path


class FormatError(ValueError):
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
