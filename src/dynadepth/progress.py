"""Progress of long work: a bar on a terminal, and lines a log file can read.

On a terminal (stderr a tty) a tqdm bar shows the progress. Either way a line is logged at least every
:data:`PROGRESS_SECONDS` (what, count / total, elapsed, time to go, and any detail such as the losses),
and one line at the end; on a terminal those lines are marked ``progress`` so that the console handler
of the CLI can leave them to the log file (WS/run.log) instead of breaking the bar.
"""

from __future__ import annotations

import contextlib
import logging
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from tqdm import tqdm

PROGRESS_SECONDS = 30.0
"""Long work logs a line at least this often."""


def _clock(seconds: float) -> str:
    seconds = round(seconds)
    if seconds < 60:
        return f"{seconds} s"
    minutes, seconds = divmod(seconds, 60)
    if minutes < 60:
        return f"{minutes} min {seconds:02d} s"
    hours, minutes = divmod(minutes, 60)
    return f"{hours} h {minutes:02d} min"


class Progress:
    """Counts ``total`` units of ``what`` (starting at ``initial``, e.g. a resumed optimisation)."""

    def __init__(self, what: str, total: int, unit: str, log: logging.Logger, initial: int = 0) -> None:
        self.what, self.total, self.unit, self.log = what, total, unit, log
        self.done = self.initial = initial
        self.began = self.logged = time.monotonic()
        self.tty = sys.stderr.isatty()
        self.bar = tqdm(total=total, initial=initial, desc=what, unit=unit, leave=False, disable=not self.tty)

    def _emit(self, message: str, *args) -> None:
        self.log.info(message, *args, extra={"progress": self.tty})

    def update(self, count: int = 1, detail: str = "", postfix: dict | None = None) -> None:
        self.done += count
        self.bar.update(count)
        if postfix:
            self.bar.set_postfix(postfix)
        now = time.monotonic()
        if now - self.logged >= PROGRESS_SECONDS and self.done < self.total:
            self.logged = now
            elapsed = now - self.began
            per_unit = elapsed / max(self.done - self.initial, 1)
            self._emit("%s: %d / %d %s, %s elapsed, about %s to go%s", self.what, self.done, self.total, self.unit,
                       _clock(elapsed), _clock(per_unit * (self.total - self.done)), f" ({detail})" if detail else "")

    def close(self, detail: str = "") -> float:
        """Ends the bar and logs the closing line; returns the seconds taken."""
        self.bar.close()
        elapsed = time.monotonic() - self.began
        if self.done > self.initial:
            self._emit("%s: %d %s in %s%s", self.what, self.done - self.initial, self.unit, _clock(elapsed),
                       f" ({detail})" if detail else "")
        return elapsed

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.bar.close()


class HideProgressOnTerminal(logging.Filter):
    """For a console handler: drops the progress lines a terminal already shows as a bar."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not getattr(record, "progress", False)


LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


@contextlib.contextmanager
def log_to_file(path: Path, logger: str = "dynadepth") -> Iterator[Path]:
    """Append everything dynadepth logs at INFO and above to ``path`` (a workspace's run.log) while the
    block runs, with times; a rerun of the same workspace appends to the same file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(path, encoding="utf-8")
    handler.setLevel(logging.INFO)
    handler.setFormatter(logging.Formatter(LOG_FORMAT))
    target = logging.getLogger(logger)
    level, effective = target.level, target.getEffectiveLevel()
    quieter: list[tuple[logging.Handler, logging.Filter]] = []
    if effective > logging.INFO:  # INFO records must be made for the file, but not reach the user's handlers
        target.setLevel(logging.INFO)
        keep = _AtLeast(effective, logger)
        for other in logging.getLogger().handlers:
            other.addFilter(keep)
            quieter.append((other, keep))
    target.addHandler(handler)
    try:
        yield path
    except KeyboardInterrupt:
        target.warning("interrupted; run the same command again to continue")
        raise
    except Exception as exc:
        target.error("stopped: %s", exc)
        raise
    finally:
        target.removeHandler(handler)
        target.setLevel(level)
        for other, added in quieter:
            other.removeFilter(added)
        handler.close()


class _AtLeast(logging.Filter):
    """Lets through what the user's configuration would have: records of ``logger`` at ``level`` and above,
    and everything from other loggers."""

    def __init__(self, level: int, logger: str) -> None:
        super().__init__()
        self.level, self.prefix = level, logger

    def filter(self, record: logging.LogRecord) -> bool:
        ours = record.name == self.prefix or record.name.startswith(self.prefix + ".")
        return record.levelno >= self.level or not ours
