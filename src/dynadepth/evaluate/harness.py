"""`dynadepth eval`: the paper's Table 1 protocol on any Sintel-layout data (README, "Evaluation").

For every sequence the pre-processing (frames, flow from the flow stage, prior, masks, cameras from the
data's .cam files, scale calibration) runs once, in OUT/runs/SEQ/prep/; each method then trains in
its own workspace OUT/runs/SEQ/METHOD/ that starts from hard links to those files. A finished
(sequence, method) leaves OUT/runs/SEQ/METHOD/result.json and is not run again with the same settings;
an interrupted one continues from its checkpoint; one that fails is reported in the table and the
others go on.

Metrics (:mod:`dynadepth.metrics.errors`): L1 rel, log RMSE, RMSE, delta < 1.25 over Full, Dynamic and
Static (the data's motion masks), ground truth beyond 80 m excluded, ONE scale per sequence: by default
the pre-processing calibration's (the depth is in the prior's units, s = WS/scale.json, so metric depth
is depth / s), or the median ratio to ground truth (``scale="median"``, the only choice with SfM
cameras, whose units are arbitrary). Temporal: :func:`dynadepth.metrics.temporal.temporal_error` along
the data's ground-truth flow.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

from dynadepth import engine, runtime
from dynadepth.config import make_config
from dynadepth.evaluate.scoring import score_workspace
from dynadepth.evaluate.sequences import VIDEO, find_sequences
from dynadepth.evaluate.tables import write_tables
from dynadepth.io.atomic import atomic_write_json
from dynadepth.io.errors import UsageError
from dynadepth.optimize.train_config import requested_config
from dynadepth.pipeline import RunOptions, run
from dynadepth.prepare.flow_estimators import refinement
from dynadepth.prepare.frames import Selection
from dynadepth.prepare.workspace import WorkspaceLayout, fingerprint, share_preprocessing
from dynadepth.stages import optimize as optimize_stage

log = logging.getLogger(__name__)

METHODS: dict[str, dict | None] = {
    "prior": None,  # the single-frame initial depth, no training
    "cvd": {"motion": "static"},  # static scene: zero scene flow with the same losses (CVD-style)
    "analytic": {"motion": "analytic"},  # scene flow from the depths and the input flow (paper Sec. 5.1)
    "ours-noprior": {"beta": 0.0},  # without L_prior
    "ours": {},
    "ours-mask": {"static_mask": True},  # with L_static on the motion masks' static pixels, gamma = 100
}
"""The method names of the table (fixed) and the config fields each one changes."""

@dataclass
class EvalSettings:
    methods: tuple[str, ...] = tuple(METHODS)
    flow: str = "dis"
    cameras: str = "gt"
    preset: str = "fast"
    overrides: list[str] = field(default_factory=list)
    prior: str | None = None  # default: the data's simulated prior when present, else the pipeline default
    frames: str = "clean"  # clean | final (the Sintel pass) | video (the sequence's video.mp4 alone)
    scale: str = "calibration"  # calibration | median
    max_size: int = 448
    flow_refine: str = "auto"  # what refines a learned flow (RunOptions.flow_refine)
    flow_size: int | None = None  # gmflow: the short side it runs at (RunOptions.flow_size)

    def to_dict(self) -> dict:
        given = {"methods": list(self.methods), "flow": self.flow, "cameras": self.cameras, "preset": self.preset,
                 "overrides": list(self.overrides), "prior": self.prior, "frames": self.frames,
                 "scale": self.scale, "max_size": self.max_size}
        # the flow's two settings only where they are not the defaults: results kept under the keys of the
        # other settings alone stay valid
        if self.flow_refine != "auto":
            given["flow_refine"] = self.flow_refine
        if self.flow_size is not None:
            given["flow_size"] = self.flow_size
        return given


# -- sequences -------------------------------------------------------------------------------------


# -- one (sequence, method) --------------------------------------------------------------------------


def _prep_options(folder: Path, settings: EvalSettings):
    """A sequence's run options. From its video alone (``frames=video``) the data's motion masks are not
    read: the masks, like the cameras and the flow, are then estimated, and the data is only scored against."""
    masks = folder / "dynamic_mask"
    return RunOptions(cameras=settings.cameras, flow=settings.flow, prior=settings.prior, gt=str(folder),
                      flow_refine=settings.flow_refine, flow_size=settings.flow_size,
                      masks=str(masks) if masks.is_dir() and settings.frames != "video" else None,
                      selection=Selection(max_size=settings.max_size),
                      fields_set=tuple(item.partition("=")[0] for item in settings.overrides or ()))


def _run_input(folder: Path, settings: EvalSettings) -> Path:
    """What a sequence's runs read: its folder, or with ``frames=video`` its video.mp4."""
    return folder / VIDEO if settings.frames == "video" else folder


def prepare(seq: str, folder: Path, runs: Path, settings: EvalSettings) -> Path:
    """The sequence's shared pre-processing (every stage before optimize) in RUNS/SEQ/prep/."""
    prep = runs / seq / "prep"
    options = _prep_options(folder, settings)
    options.until = "scale"
    run(_run_input(folder, settings), prep, make_config(settings.preset, settings.overrides), preset=settings.preset,
        options=options)
    return prep


def _prep_fingerprints(ws: Path) -> dict:
    stages = WorkspaceLayout(ws).stages_file
    record = json.loads(stages.read_text()) if stages.is_file() else {}
    return {k: v.get("fingerprint") for k, v in record.items() if k != "optimize"}


def run_method(seq: str, folder: Path, method: str, prep: Path, runs: Path, settings: EvalSettings) -> dict:
    """Train (or reuse) one method on one sequence and score it; returns the per-region metrics."""
    ws = runs / seq / method
    fields = METHODS[method]
    if fields is not None:
        config = requested_config(settings.preset, settings.overrides, prior=settings.prior, **fields)
        if _prep_fingerprints(ws) != _prep_fingerprints(prep):  # new, or the pre-processing changed since
            share_preprocessing(prep, ws)
        run(_run_input(folder, settings), ws, config, preset=settings.preset, options=_prep_options(folder, settings))
    return score_method(seq, folder, method, prep, runs, settings)


def score_method(seq: str, folder: Path, method: str, prep: Path, runs: Path, settings: EvalSettings) -> dict:
    """The metrics of one method's finished workspace on one sequence (the prior's: the pre-processing)."""
    prior_only = METHODS[method] is None
    return score_workspace(prep if prior_only else runs / seq / method, folder,
                           settings.scale if settings.cameras == "gt" else "median", prior_only=prior_only)


# -- the whole table -------------------------------------------------------------------------------


def evaluate_all(paths: list[Path], out: Path, settings: EvalSettings, jobs: int = 1,
                 threads: int | None = None) -> dict:
    """Run every method on every sequence (resumable), write OUT/table.md, table.csv, results.json.

    ``jobs`` > 1 trains that many (sequence, method) runs at once in worker processes (the
    pre-processing of every sequence runs first, here), each with ``threads`` torch threads (default:
    its share of the CPU cores). On a CPU the small tensors of one run use two threads poorly, so two
    one-thread runs side by side finish sooner than the same two runs one after the other (README,
    Evaluation). A run's figures depend on its thread count, at the level of the training's own noise;
    with the same count they are the same whichever way the runs are scheduled.
    """
    unknown = [m for m in settings.methods if m not in METHODS]
    if unknown:
        raise UsageError(f"`methods`: unknown {', '.join(unknown)}; methods: {', '.join(METHODS)}")
    if settings.frames == "video" and (settings.cameras == "gt" or settings.flow == "gt"
                                       or settings.prior == "simulated"):
        raise UsageError(f"`frames=video` runs from each sequence's video alone, so the data's cameras, flow and "
                         f"simulated prior are not there (`cameras={settings.cameras}` `flow={settings.flow}` "
                         f"`prior={settings.prior}`): give `cameras=sfm`, an estimated flow (`flow=dis`) and a "
                         "network's prior (`prior=onnx:FILE`)")
    refinement(settings.flow, settings.flow_refine)  # an unknown flow or a refinement that does not fit it: UsageError
    if jobs < 1 or (threads is not None and threads < 1):
        raise UsageError(f"`jobs={jobs}` `threads={threads}`: give 1 or more")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sequences = find_sequences(paths, out, settings.frames)
    runs = out / "runs"
    key = results_key(settings)
    results: dict = {"methods": {m: {"mean": {}, "sequences": {}} for m in settings.methods},
                     "settings": settings.to_dict() | {"sequences": {k: str(v) for k, v in sequences.items()}}}
    started = time.perf_counter()
    todo: list[tuple[str, str, Path, str]] = []  # (seq, method, prep, result key) still to run
    for seq, folder in sequences.items():
        todo += _sequence_tasks(seq, folder, runs, settings, key, results)
        if jobs == 1:  # one after the other, the table written after every sequence
            with _run_threads(threads):
                for task in todo:
                    _record(results, runs, task, _timed_method(task[0], sequences[task[0]], task[1], task[2],
                                                               runs, settings), settings.scale)
            todo.clear()
            write_tables(results, out)
    if todo:
        _run_parallel(todo, sequences, runs, settings, jobs, threads, results, out)
    results["settings"]["seconds"] = time.perf_counter() - started
    write_tables(results, out)
    return results


def results_key(settings: EvalSettings) -> str:
    """What a finished run's result.json is reused under: the settings but the method list and the scale
    (a finished run is scored again under another one, not trained again), and the optimize stage's
    version (a run of an earlier method is trained again)."""
    return fingerprint(settings.to_dict() | {"methods": None, "scale": None,
                                             "optimize_version": optimize_stage.STAGE.version})


def _sequence_tasks(seq: str, folder: Path, runs: Path, settings: EvalSettings, key: str, results: dict) -> list:
    """A sequence's pre-processing (shared by its methods), then its (seq, method, prep, result key) runs
    still to do; runs finished with the same settings and pre-processing go into ``results`` from their
    result.json, and a failed pre-processing is every method's error."""
    try:
        prep = prepare(seq, folder, runs, settings)
        prep_error = None
    except Exception as exc:
        log.error("eval: %s: pre-processing failed: %s", seq, exc)
        log.debug("%s", traceback.format_exc())
        prep, prep_error = None, f"pre-processing failed: {exc}"
    seq_key = fingerprint([key, _prep_fingerprints(prep)]) if prep else None
    tasks = []
    for method in settings.methods:
        entry = results["methods"][method]["sequences"]
        done = _result_path(runs, seq, method)
        if done.is_file() and seq_key:
            cached = json.loads(done.read_text())
            if cached.get("key") == seq_key and prep is not None:
                if cached.get("scale") == settings.scale:
                    entry[seq] = cached["metrics"]
                    log.info("eval: %s / %s: done before", seq, method)
                else:  # trained before, scored under another --scale: scored again, not trained again
                    metrics = score_method(seq, folder, method, prep, runs, settings)
                    metrics["seconds"] = cached["metrics"].get("seconds")
                    _record(results, runs, (seq, method, prep, seq_key), metrics, settings.scale)
                    log.info("eval: %s / %s: done before, scored again with scale %s", seq, method, settings.scale)
                continue
        if prep_error:
            entry[seq] = {"error": prep_error}
            continue
        tasks.append((seq, method, prep, seq_key))
    return tasks


def _timed_method(seq: str, folder: Path, method: str, prep: Path, runs: Path, settings: EvalSettings) -> dict:
    """run_method with its wall time, or {"error": ...}: a failure is reported, never raised."""
    log.info("eval: %s / %s", seq, method)
    t0 = time.perf_counter()
    try:
        metrics = run_method(seq, folder, method, prep, runs, settings)
    except Exception as exc:
        log.error("eval: %s / %s failed: %s", seq, method, exc)
        log.debug("%s", traceback.format_exc())
        return {"error": str(exc).splitlines()[0] if str(exc) else type(exc).__name__}
    metrics["seconds"] = time.perf_counter() - t0
    return metrics


def _result_path(runs: Path, seq: str, method: str) -> Path:
    """Where a finished (sequence, method) run's metrics and settings key are kept."""
    return runs / seq / method / "result.json"


def _record(results: dict, runs: Path, task: tuple, metrics: dict, scale: str) -> None:
    seq, method, _, seq_key = task
    results["methods"][method]["sequences"][seq] = metrics
    if "error" not in metrics:
        atomic_write_json(_result_path(runs, seq, method), {"key": seq_key, "scale": scale, "metrics": metrics})


COST = {"prior": 0, "cvd": 1, "analytic": 1, "ours-noprior": 2, "ours": 2, "ours-mask": 2}
"""Relative cost of a method's run: the pool starts the longest first, so that none is left alone at the end."""


@contextlib.contextmanager
def _run_threads(threads: int | None):
    """The runs' threads set to ``threads`` for a while, as ``--threads`` sets them (None: left as they are).

    An explicit count, not torch's alone: without one, the trainer's precision step would take its thread
    count from the machine's own measurement (all cores), so that runs side by side would each use every core.
    """
    import torch

    before, explicit = torch.get_num_threads(), runtime.explicit_threads()
    if threads is not None:
        runtime.set_threads(threads)
    try:
        yield
    finally:
        if threads is not None:
            runtime.set_threads(explicit)
            torch.set_num_threads(before)


def _run_parallel(todo: list[tuple], sequences: dict[str, Path], runs: Path, settings: EvalSettings, jobs: int,
                  threads: int | None, results: dict, out: Path) -> None:
    """The runs of ``todo`` as Ray tasks (dynadepth.engine), ``jobs`` at once with ``threads`` CPUs each;
    each result is kept as soon as it is in. A worker that dies is retried and continues from the run's
    checkpoint; Ctrl-C (or SIGTERM) cancels what has not finished."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    threads = threads or max(1, cores // jobs)
    log.info("eval: %d runs, %d at once, %d thread(s) each", len(todo), jobs, threads)
    order = sorted(todo, key=lambda task: -COST.get(task[1], 2))
    tasks = [engine.Task(task, _timed_method, (task[0], sequences[task[0]], task[1], task[2], runs, settings),
                         cpus=threads, info={"label": f"{task[0]} / {task[1]}"}) for task in order]

    def record(task: engine.Task, result: dict) -> None:
        status = result.pop("status", None)
        if status == "interrupted":
            return  # its checkpoint is on disk: a rerun continues it
        if status == "failed":  # _timed_method reports a run's own failure as {"error"}; this is the worker's
            result = {"error": result.get("error", "worker failed")}
            log.error("eval: %s / %s: %s", task.key[0], task.key[1], result["error"])
        _record(results, runs, task.key, result, settings.scale)
        write_tables(results, out)

    started = engine.start(cpus=jobs * threads)
    main_thread = threading.current_thread() is threading.main_thread()
    if main_thread:  # a scheduler's SIGTERM: as a Ctrl-C (the workers would otherwise run on, orphaned)
        before_term = signal.signal(signal.SIGTERM, _interrupt)
    try:
        engine.run_tasks(tasks, record, what=f"eval of {len(tasks)} runs", unit="runs")
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, before_term)
        if started:
            engine.stop()


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt(signal.Signals(signum).name)


