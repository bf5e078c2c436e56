"""Stopping a training cleanly: a first Ctrl-C (or SIGTERM) during training stops it at the next step
boundary with a checkpoint (so that a rerun continues bit-for-bit, losing nothing); a second Ctrl-C stops at
once. :func:`request_stop` does the same from elsewhere (another thread, a signal handler)."""

from __future__ import annotations

import contextlib
import logging
import signal
import threading

log = logging.getLogger(__name__)


_STOP = threading.Event()


def request_stop(*_signal_args) -> None:
    """Ask the running (or next) training in this process to stop at a step boundary, checkpointed.
    Usable as a signal handler."""
    _STOP.set()


def stop_requested() -> bool:
    return _STOP.is_set()


@contextlib.contextmanager
def stop_on_first_interrupt():
    """While training in the main thread: a first Ctrl-C or SIGTERM (as a job scheduler sends) requests a
    stop (:func:`request_stop`), a second Ctrl-C raises KeyboardInterrupt at once. Each signal is taken
    over only from its default: SIGINT where Python's own handler stands, SIGTERM where nothing handles
    it. So a run started with SIGINT ignored (``nohup ... &``) still stops cleanly on SIGTERM, and
    handlers someone else installed (Ray's workers exit on SIGTERM) are left as they are, as in a worker
    thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before_int, before_term = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    take_int, take_term = before_int is signal.default_int_handler, before_term is signal.SIG_DFL
    if not (take_int or take_term):
        yield
        return

    def first(signum, frame):
        if take_int:
            signal.signal(signal.SIGINT, signal.default_int_handler)
        log.warning("%s: stopping after this step with a checkpoint%s", signal.Signals(signum).name,
                    " (Ctrl-C again to stop at once)" if take_int else "")
        _STOP.set()

    _STOP.clear()
    if take_int:
        signal.signal(signal.SIGINT, first)
    if take_term:
        signal.signal(signal.SIGTERM, first)
    try:
        yield
    finally:
        if take_int:
            signal.signal(signal.SIGINT, before_int)
        if take_term:
            signal.signal(signal.SIGTERM, before_term)
