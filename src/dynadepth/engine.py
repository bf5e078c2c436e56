"""Many runs at once, on Ray: `dynadepth batch` (one video's whole pipeline a task) and `dynadepth eval --jobs`.

Ray starts embedded on this machine by default (``ray.init`` with its cores; nothing to set up), or joins
a running cluster with ``address`` ("auto", or "HOST:PORT" of ``ray start --head``). Each task asks for
its CPUs and GPUs; Ray places as many at once as the resources allow. A task that raises is reported
with its error and the others go on; a worker that dies (out of memory, killed) is retried, and since
every stage and the optimisation resume from what is on disk, the retry continues where the dead one
stopped. Workspaces must be on a filesystem every node sees (one machine: any folder).
"""

from __future__ import annotations

import logging
import signal
import threading
import time
import traceback
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from dynadepth.extras import require
from dynadepth.progress import Progress
from dynadepth.runtime import available_cores, set_threads

log = logging.getLogger(__name__)


@dataclass
class Task:
    """One unit of work: ``function(*args)`` run in a worker (a module-level function, so that workers can
    import it), with its resources."""

    key: Any
    function: Callable
    args: tuple = ()
    cpus: float = 1.0
    gpus: float = 0.0
    retries: int = 2
    """How often a task whose worker died is started again (an exception raised by the task is not retried:
    it is the task's answer)."""
    info: dict = field(default_factory=dict)
    """Anything the caller keeps with the task; ``label`` names it in the progress lines (default: ``key``)."""


def start(address: str | None = None, cpus: int | None = None) -> bool:
    """Connect to Ray (``address``) or start it embedded with ``cpus`` (default: this process's cores).
    Returns whether this call started it (and so should shut it down)."""
    ray = require("ray", "running many videos at once (dynadepth batch, eval `jobs`)")
    if ray.is_initialized():
        return False
    if threading.current_thread() is threading.main_thread():  # ray.init installs its own; stop() puts them back
        _HANDLERS.update({s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)})
    if address:
        ray.init(address=address, logging_level=logging.WARNING, log_to_driver=False)
    else:  # each task logs into its own workspace (WS/run.log); here, the progress over tasks
        # Ray starts its workers at niceness 15 (below the driver); here the workers do all of the work and the
        # driver waits, so at 15 any other program on the machine took their CPU (a batch's training steps 9x
        # slower beside one busy process): they run at the user's own priority instead
        ray.init(num_cpus=cpus or available_cores(), include_dashboard=False, logging_level=logging.WARNING,
                 log_to_driver=False, _system_config={"worker_niceness": 0})
    resources = ray.cluster_resources()
    log.info("ray: %s, %g CPUs, %g GPUs", f"cluster at {address}" if address else "embedded on this machine",
             resources.get("CPU", 0), resources.get("GPU", 0))
    return True


_HANDLERS: dict = {}
"""The signal handlers before start(): Ray's driver handlers (SIGTERM exits the process) do not outlive it."""


def stop() -> None:
    ray = require("ray")
    if ray.is_initialized():
        ray.shutdown()
    if threading.current_thread() is threading.main_thread():
        for signum, handler in _HANDLERS.items():
            signal.signal(signum, handler if handler is not None else signal.SIG_DFL)
        _HANDLERS.clear()


def _call(function: Callable, args: tuple, threads: int, level: int) -> dict:
    """The worker side: torch / OpenCV / COLMAP threads set to the task's CPUs, logging as the driver's;
    an exception becomes {"error": ...} so that one broken input fails alone."""
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger().setLevel(level)
    set_threads(max(1, threads))
    start = time.perf_counter()
    main = threading.current_thread() is threading.main_thread()
    # SIGTERM (a scheduler preempting the worker) stops the task as Ctrl-C would: at once between stages,
    # at the next step with a checkpoint inside the training (its own handler); the driver starts it again
    previous = signal.signal(signal.SIGTERM, _stop_task) if main else None
    try:
        result = function(*args) or {}
    except BaseException as exc:
        if isinstance(exc, KeyboardInterrupt | SystemExit):
            return {"status": "interrupted", "seconds": time.perf_counter() - start}
        return {"status": "failed", "error": f"{type(exc).__name__}: {exc}".splitlines()[0],
                "traceback": traceback.format_exc(), "seconds": time.perf_counter() - start}
    finally:
        if main:
            signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)
    return {"status": "done", "seconds": time.perf_counter() - start} | result


def _stop_task(signum, frame) -> None:
    raise KeyboardInterrupt(f"{signal.Signals(signum).name}")


def run_tasks(tasks: Iterable[Task], on_result: Callable[[Task, dict], None], what: str = "tasks",
              unit: str = "tasks") -> None:
    """Run every task on Ray (start() first), calling ``on_result(task, result)`` in this process as each
    finishes; a result is {"status": "done" | "failed" | "interrupted", "seconds", ...}. Ctrl-C cancels
    what has not finished (a cancelled optimisation keeps its last checkpoint) and re-raises."""
    ray = require("ray", "running many videos at once (dynadepth batch, eval `jobs`)")
    remote = ray.remote(_call)
    level = logging.getLogger().getEffectiveLevel()
    pending = {}
    restarts: dict[int, int] = {}  # a task's restarts after its worker was stopped (SIGTERM, preemption)
    tasks = list(tasks)

    def submit(task: Task):
        return remote.options(num_cpus=task.cpus, num_gpus=task.gpus, max_retries=task.retries,
                              retry_exceptions=False).remote(task.function, task.args, int(task.cpus), level)

    for task in tasks:
        pending[submit(task)] = task
    bar = Progress(what, len(tasks), unit, log)
    try:
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                task = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception as exc:  # the worker died more often than the retries allow
                    result = {"status": "failed", "error": f"worker failed: {type(exc).__name__}: "
                              f"{str(exc).splitlines()[0] if str(exc) else ''}"}
                # Interrupted while this process did not ask it to stop: its worker was sent SIGTERM or SIGINT
                # (a scheduler's preemption, a node going down): started again like a killed one.
                count = restarts.get(id(task), 0)
                if result.get("status") == "interrupted" and count < task.retries:
                    restarts[id(task)] = count + 1
                    log.warning("%s: its worker was stopped; starting it again (%d of %d), from its checkpoints",
                                task.key, count + 1, task.retries)
                    pending[submit(task)] = task
                    continue
                status = "failed" if result.get("error") else result.get("status")  # on_result may take it
                on_result(task, result)
                bar.update(1, f"{task.info.get('label', task.key)}: {status}")
    except KeyboardInterrupt:
        log.warning("%s: interrupted; cancelling %d unfinished (checkpoints and finished stages are kept: run the "
                    "same command again to continue)", what, len(pending))
        for ref in pending:
            ray.cancel(ref)
        raise
    finally:
        bar.close()
