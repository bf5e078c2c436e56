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
import csv
import itertools
import json
import logging
import math
import os
import shutil
import signal
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dynadepth import engine
from dynadepth.config import make_config
from dynadepth.io.atomic import atomic_write_bytes, atomic_write_json
from dynadepth.io.errors import MissingInput, UsageError
from dynadepth.io.sintel import EXACT_SCENE_FLOW_GAPS, frame_name
from dynadepth.metrics.errors import REGIONS, evaluate_sequence
from dynadepth.metrics.field import (
    abs_rel_delta1,
    align_scale_shift_disparity,
    fit_scale_shift_disparity,
    temporal_alignment_error,
)
from dynadepth.metrics.temporal import temporal_error
from dynadepth.optimize.inputs import load_ground_truth
from dynadepth.optimize.train_config import requested_config
from dynadepth.pipeline import RunOptions, run
from dynadepth.prepare.cameras import load_json, load_sintel_cameras, trajectory_errors
from dynadepth.prepare.flow_truth import GroundTruthFlow
from dynadepth.prepare.frames import Selection
from dynadepth.prepare.workspace import fingerprint, share_preprocessing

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

METRICS = ("l1_rel", "log_rmse", "rmse", "delta1", "temporal")
LABELS = {"l1_rel": "L1 rel", "log_rmse": "log RMSE", "rmse": "RMSE", "delta1": "δ<1.25", "temporal": "temporal"}
MASK_FOLDERS = ("dynamic_mask", "motion_mask", "motion_masks", "rigidity")
"""Where a sequence's motion masks are looked for (white / non-zero = moving)."""
@dataclass
class EvalSettings:
    methods: tuple[str, ...] = tuple(METHODS)
    flow: str = "dis"
    cameras: str = "gt"
    preset: str = "fast"
    overrides: list[str] = field(default_factory=list)
    prior: str | None = None  # default: the data's simulated prior when present, else the pipeline default
    frames: str = "clean"  # which frames of real Sintel: clean | final
    scale: str = "calibration"  # calibration | median
    max_size: int = 448

    def to_dict(self) -> dict:
        return {"methods": list(self.methods), "flow": self.flow, "cameras": self.cameras, "preset": self.preset,
                "overrides": list(self.overrides), "prior": self.prior, "frames": self.frames,
                "scale": self.scale, "max_size": self.max_size}


# -- sequences -------------------------------------------------------------------------------------


def find_sequences(paths: list[Path], out: Path, frames: str = "clean") -> dict[str, Path]:
    """Sintel-layout sequence folders by name.

    Each path is either one sequence (clean/ or final/ holding images, depth/, camdata_left/, ...) or the
    root of an MPI Sintel split (clean/SEQ/, final/SEQ/, depth/SEQ/, camdata_left/SEQ/, flow/SEQ/,
    occlusions/SEQ/ and a mask folder MASKS/SEQ/): a split's sequences are gathered as per-sequence
    views of symbolic links in OUT/data/SEQ/ and nothing is copied.
    """
    found: dict[str, Path] = {}
    for path in paths:
        path = Path(path)
        if not path.is_dir():
            raise MissingInput(f"{path}: no such folder (give Sintel-layout sequence folders or an MPI Sintel "
                                    "split such as MPI-Sintel/training)")
        if frames not in ("clean", "final"):
            raise UsageError(f"--frames {frames}: use clean or final")
        images = path / frames if (path / frames).is_dir() else path / ("final" if frames == "clean" else "clean")
        if images.is_dir() and any(p.suffix.lower() == ".png" for p in images.iterdir()):
            _add(found, path.name, path)
            continue
        if images.is_dir() and any(p.is_dir() for p in images.iterdir()):
            for seq in sorted(p for p in images.iterdir() if p.is_dir()):
                _add(found, seq.name, _sintel_view(path, seq.name, images.name, out / "data" / seq.name))
            continue
        raise UsageError(f"{path}: neither a Sintel-layout sequence (clean/*.png, depth/, camdata_left/) nor an MPI "
                         "Sintel split (clean/SEQ/*.png); see README, 'Evaluation'")
    if not found:
        raise UsageError("no sequences to evaluate")
    return found


def _add(found: dict[str, Path], name: str, folder: Path) -> None:
    if name in found:
        raise UsageError(f"two sequences are named {name!r} ({found[name]} and {folder}); rename one")
    found[name] = folder


def _sintel_view(root: Path, seq: str, images: str, view: Path) -> Path:
    """OUT/data/SEQ/{clean,depth,camdata_left,flow,occlusions,dynamic_mask} -> the split's SEQ folders."""
    view.mkdir(parents=True, exist_ok=True)
    links = {images: root / images / seq}
    for sub in ("depth", "camdata_left", "flow", "occlusions"):
        if (root / sub / seq).is_dir():
            links[sub] = root / sub / seq
    for sub in MASK_FOLDERS:
        if (root / sub / seq).is_dir():
            links["dynamic_mask"] = root / sub / seq
            break
    for name in ("depth", "camdata_left"):
        if name not in links:
            raise MissingInput(f"{root / name / seq}: missing; evaluation needs ground-truth depth and "
                                    "cameras (the MPI Sintel depth training data)")
    for name, target in links.items():
        link = view / name
        if link.is_symlink() or link.exists():
            if link.is_symlink() and Path(os.readlink(link)) == target.resolve():
                continue
            link.unlink() if link.is_symlink() else shutil.rmtree(link)
        link.symlink_to(target.resolve(), target_is_directory=True)
    return view


# -- one (sequence, method) --------------------------------------------------------------------------


def _prep_options(folder: Path, settings: EvalSettings):
    masks = folder / "dynamic_mask"
    return RunOptions(cameras=settings.cameras, flow=settings.flow, prior=settings.prior, gt=str(folder),
                      masks=str(masks) if masks.is_dir() else None,
                      selection=Selection(max_size=settings.max_size))


def prepare(seq: str, folder: Path, runs: Path, settings: EvalSettings) -> Path:
    """The sequence's shared pre-processing (every stage before optimize) in RUNS/SEQ/prep/."""
    prep = runs / seq / "prep"
    options = _prep_options(folder, settings)
    options.until = "scale"
    run(folder, prep, make_config(settings.preset, settings.overrides), preset=settings.preset, options=options)
    return prep


def _prep_fingerprints(ws: Path) -> dict:
    record = json.loads((ws / "stages.json").read_text()) if (ws / "stages.json").is_file() else {}
    return {k: v.get("fingerprint") for k, v in record.items() if k != "optimize"}


def run_method(seq: str, folder: Path, method: str, prep: Path, runs: Path, settings: EvalSettings) -> dict:
    """Train (or reuse) one method on one sequence and score it; returns the per-region metrics."""
    ws = runs / seq / method
    fields = METHODS[method]
    if fields is not None:
        config = requested_config(settings.preset, settings.overrides, prior=settings.prior, **fields)
        if _prep_fingerprints(ws) != _prep_fingerprints(prep):  # new, or the pre-processing changed since
            share_preprocessing(prep, ws)
        run(folder, ws, config, preset=settings.preset, options=_prep_options(folder, settings))
    else:
        ws = prep
    return score_workspace(ws, folder, settings.scale if settings.cameras == "gt" else "median",
                           prior_only=METHODS[method] is None)


def score_workspace(ws: Path, folder: Path, scale: str = "calibration", prior_only: bool = False) -> dict:
    """Metrics of a workspace's depth (or its prior, with ``prior_only``) against the sequence's truth."""
    meta = json.loads((ws / "frames" / "frames.json").read_text())
    names = [frame_name(i) for i in range(len(meta["frames"]))]
    cams = load_json(ws / "cameras.json")
    first, last = cams.extra.get("trim", [0, len(names)])
    keep = list(range(first, last))
    size = tuple(meta["size"])
    if prior_only:
        depth = np.stack([np.load(ws / "prior" / f"{names[i]}.npy") for i in keep])
    else:
        depth = np.stack([np.load(ws / "depth" / f"{names[i]}.npz")["depth"] for i in keep])
    gt, dynamic = load_ground_truth(folder, meta, keep, size)
    if scale == "calibration":
        s = json.loads((ws / "scale.json").read_text())["scale"]
        factor: float | str = 1.0 / s
    elif scale == "median":
        factor = "median"
    else:
        raise UsageError(f"--scale {scale}: use calibration or median")
    result = evaluate_sequence(depth, gt, dynamic, scale=factor)
    flows = ground_truth_flows(folder, meta, keep, size)
    regions = {"full": np.ones_like(gt, bool)}
    if dynamic is not None:
        regions |= {"dynamic": dynamic, "static": ~dynamic}
    temporal = temporal_error(depth, gt, flows, regions)
    out = {}
    for region in REGIONS:
        out[region] = {k: result[region][k] for k in ("l1_rel", "log_rmse", "rmse", "delta1", "count")}
        out[region]["temporal"] = temporal.get(region)
    out["scale"] = result["scale"]
    metrics_file = ws / "metrics.json"
    if not prior_only and metrics_file.is_file():  # the run's own score of its scene flow (--cameras gt)
        scene_flow = json.loads(metrics_file.read_text()).get("scene_flow")
        if scene_flow:
            out["scene_flow"] = scene_flow
    out["field"] = field_metrics(depth * result["scale"], gt, dynamic, folder, meta, keep, size,
                                 np.stack([cams.world_from_cam[i] for i in keep]))
    return out


def field_metrics(depth: np.ndarray, gt: np.ndarray, dynamic: np.ndarray | None, folder: Path, meta: dict,
                  keep: list[int], size: tuple[int, int], world_from_cam: np.ndarray) -> dict:
    """The literature's metrics (:mod:`dynadepth.metrics.field`) of depth already at the sequence's one scale:
    Abs Rel and delta < 1.25 after a scale and shift in disparity per sequence, TAE along the data's exact
    cameras and flow, and the cameras' ATE (Sim(3)) and RPE against the data's."""
    a, b = fit_scale_shift_disparity(depth, gt)
    aligned = align_scale_shift_disparity(depth, a, b)
    regions = {"full": None} | ({"dynamic": dynamic, "static": ~dynamic} if dynamic is not None else {})
    out: dict = {"ssi": {name: abs_rel_delta1(aligned, gt, mask) for name, mask in regions.items()},
                 "ssi_fit": [a, b]}
    sources = [meta["frames"][i]["source_index"] for i in keep]
    stems = [Path(meta["frames"][i]["source_file"]).stem if meta["frames"][i].get("source_file")
             else frame_name(s) for i, s in zip(keep, sources, strict=True)]
    if not all((folder / "camdata_left" / f"{stem}.cam").is_file() for stem in stems):
        return out
    truth = load_sintel_cameras(folder, stems).resized(*size)
    flows_source = GroundTruthFlow(folder, size, resize=True)
    flows = {}
    for k in range(len(keep) - 1):
        if sources[k + 1] != sources[k] + 1:
            continue
        for x, y in ((k, k + 1), (k + 1, k)):
            pair = flows_source.pair(sources[x], sources[y])
            if pair is not None:
                flows[(x, y)] = pair
    out["tae"] = temporal_alignment_error(depth, truth.K, truth.world_from_cam, flows, dynamic)
    out["cameras"] = {k: v for k, v in trajectory_errors(world_from_cam, truth.world_from_cam).items()
                      if k in ("ate_rmse", "ate_fraction_of_path", "rpe_translation_rmse", "rpe_rotation_deg_rmse")}
    return out


def ground_truth_flows(folder: Path, meta: dict, keep: list[int], size: tuple[int, int]) -> list:
    """Flow i -> i + 1 and visibility of the kept frames at the working size (prepare.flow.GroundTruthFlow:
    a synthetic scene's exact flow, or a Sintel folder's .flo files resized); None for frames whose next
    frame was not selected or that have no flow file."""
    sources = [meta["frames"][i]["source_index"] for i in keep]
    truth = GroundTruthFlow(folder, size, resize=True)
    return [truth.pair(i, j) if j == i + 1 else None for i, j in itertools.pairwise(sources)]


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
        raise UsageError(f"--methods: unknown {', '.join(unknown)}; methods: {', '.join(METHODS)}")
    if jobs < 1 or (threads is not None and threads < 1):
        raise UsageError(f"--jobs {jobs} --threads {threads}: give 1 or more")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sequences = find_sequences(paths, out, settings.frames)
    runs = out / "runs"
    key = fingerprint(settings.to_dict() | {"methods": None})
    results: dict = {"methods": {m: {"mean": {}, "sequences": {}} for m in settings.methods},
                     "settings": settings.to_dict() | {"sequences": {k: str(v) for k, v in sequences.items()}}}
    started = time.perf_counter()
    todo: list[tuple[str, str, Path, str]] = []  # (seq, method, prep, result key) still to run
    for seq, folder in sequences.items():
        todo += _sequence_tasks(seq, folder, runs, settings, key, results)
        if jobs == 1:  # one after the other, the table written after every sequence
            with _torch_threads(threads):
                for task in todo:
                    _record(results, runs, task, _timed_method(task[0], sequences[task[0]], task[1], task[2],
                                                               runs, settings))
            todo.clear()
            write_tables(results, out)
    if todo:
        _run_parallel(todo, sequences, runs, settings, jobs, threads, results, out)
    results["settings"]["seconds"] = time.perf_counter() - started
    write_tables(results, out)
    return results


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
            if cached.get("key") == seq_key:
                entry[seq] = cached["metrics"]
                log.info("eval: %s / %s: done before", seq, method)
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


def _record(results: dict, runs: Path, task: tuple, metrics: dict) -> None:
    seq, method, _, seq_key = task
    results["methods"][method]["sequences"][seq] = metrics
    if "error" not in metrics:
        atomic_write_json(_result_path(runs, seq, method), {"key": seq_key, "metrics": metrics})


COST = {"prior": 0, "cvd": 1, "analytic": 1, "ours-noprior": 2, "ours": 2, "ours-mask": 2}
"""Relative cost of a method's run: the pool starts the longest first, so that none is left alone at the end."""


@contextlib.contextmanager
def _torch_threads(threads: int | None):
    """torch's intra-op thread count set to ``threads`` for a while (None: left as it is)."""
    import torch

    before = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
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
                         cpus=threads) for task in order]

    def record(task: engine.Task, result: dict) -> None:
        status = result.pop("status", None)
        if status == "interrupted":
            return  # its checkpoint is on disk: a rerun continues it
        if status == "failed":  # _timed_method reports a run's own failure as {"error"}; this is the worker's
            result = {"error": result.get("error", "worker failed")}
            log.error("eval: %s / %s: %s", task.key[0], task.key[1], result["error"])
        _record(results, runs, task.key, result)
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


def mean_over_sequences(sequences: dict) -> dict:
    """Each metric's mean over the sequences that have it (every sequence weighs the same)."""
    ok = [m for m in sequences.values() if "error" not in m]
    mean: dict = {}
    for region in REGIONS:
        mean[region] = {}
        for metric in METRICS:
            values = [m[region][metric] for m in ok if m.get(region, {}).get(metric) is not None]
            mean[region][metric] = float(np.mean(values)) if values else None
    return mean


def _fmt(value) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    return f"{value:.4f}" if abs(value) < 10 else f"{value:.3f}"


def _row(metrics: dict) -> list[str]:
    if "error" in metrics:
        return [f"failed: {metrics['error'][:60]}"] + [""] * (len(REGIONS) * len(METRICS) - 1)
    return [_fmt(metrics.get(r, {}).get(m)) for r in REGIONS for m in METRICS]


SCENE_FLOW_GAPS = tuple(f"gap_{k}" for k in EXACT_SCENE_FLOW_GAPS)


def _scene_flow_table(methods: dict, sequences: list[str]) -> list[str]:
    """table.md's scene-flow section: each run's 3D end-point error against the exact scene flow (static
    pixels, and moving pixels in scene units and relative to the true motion), where it was scored."""
    rows = [[seq, name, *[_fmt(m["scene_flow"].get(g, {}).get(k)) for g in SCENE_FLOW_GAPS
                          for k in ("static", "moving", "moving_relative")]]
            for seq in sequences for name, v in methods.items()
            if (m := v["sequences"].get(seq, {})).get("scene_flow")]
    if not rows:
        return []
    header = ["sequence", "method"] + [f"{g.replace('_', ' ')} {k}" for g in SCENE_FLOW_GAPS
                                       for k in ("static", "moving", "moving / true motion")]
    return ["## Scene flow", "", "3D end-point error of S_{i->i+k} against the exact scene flow, in scene units "
            "(static: |S| on static pixels; moving: |S - S_true| on moving pixels, and that over the mean true "
            "motion: 1 = as large as the motion, what zero scene flow scores).", "",
            "| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + \
        ["| " + " | ".join(r) + " |" for r in rows] + [""]


FIELD_COLUMNS = (
    ("SSI Abs Rel Full", lambda m: m.get("field", {}).get("ssi", {}).get("full", {}).get("abs_rel")),
    ("SSI Abs Rel Dynamic", lambda m: m.get("field", {}).get("ssi", {}).get("dynamic", {}).get("abs_rel")),
    ("SSI Abs Rel Static", lambda m: m.get("field", {}).get("ssi", {}).get("static", {}).get("abs_rel")),
    ("SSI δ<1.25", lambda m: m.get("field", {}).get("ssi", {}).get("full", {}).get("delta1")),
    ("TAE", lambda m: m.get("field", {}).get("tae")),
    ("EPE3D", lambda m: m.get("scene_flow", {}).get("gap_1", {}).get("epe3d")),
    ("Acc3DS", lambda m: m.get("scene_flow", {}).get("gap_1", {}).get("acc3d_strict")),
    ("Acc3DR", lambda m: m.get("scene_flow", {}).get("gap_1", {}).get("acc3d_relaxed")),
    ("Outliers3D", lambda m: m.get("scene_flow", {}).get("gap_1", {}).get("outliers3d")),
    ("ATE / path", lambda m: m.get("field", {}).get("cameras", {}).get("ate_fraction_of_path")),
    ("RPE t", lambda m: m.get("field", {}).get("cameras", {}).get("rpe_translation_rmse")),
    ("RPE r (deg)", lambda m: m.get("field", {}).get("cameras", {}).get("rpe_rotation_deg_rmse")),
)
"""table.md's columns of the literature's metrics: (header, the value of one sequence's result)."""


def _field_table(methods: dict, sequences: list[str]) -> list[str]:
    """table.md's section of the literature's metrics: each method's mean over the sequences, then each sequence."""
    header = ["sequence", "method"] + [name for name, _ in FIELD_COLUMNS]
    rows = []
    for seq in ["mean", *sequences]:
        for name, v in methods.items():
            scored = [m for m in v["sequences"].values() if "error" not in m]
            if seq == "mean":
                cells = []
                for _, get in FIELD_COLUMNS:
                    values = [get(m) for m in scored if get(m) is not None]
                    cells.append(_fmt(float(np.mean(values)) if values else None))
            else:
                metrics = v["sequences"].get(seq, {})
                if "error" in metrics or not metrics:
                    continue
                cells = [_fmt(get(metrics)) for _, get in FIELD_COLUMNS]
            rows.append([seq, name, *cells])
    return ["## The field's metrics", "", "Depth after one scale and shift in disparity per sequence (SSI: Abs Rel, "
            "δ<1.25); TAE: Abs Rel of each frame's depth moved into the next along the exact cameras and flow, both "
            "ways, static pixels; scene flow S_{i->i+1} on moving pixels, in scene units (EPE3D; Acc3DS: error < 0.05 "
            "or < 5%; Acc3DR: < 0.1 or < 10%; Outliers3D: > 0.3 or > 10%); cameras after a Sim(3) alignment (ATE as "
            "a share of the path, RPE between neighbouring frames).", "",
            "| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + \
        ["| " + " | ".join(r) + " |" for r in rows] + [""]


def write_tables(results: dict, out: Path) -> None:
    """OUT/table.md (the mean, then each sequence), OUT/table.csv (one row per sequence|mean and method),
    OUT/results.json."""
    settings = results["settings"]
    methods = results["methods"]
    for method in methods.values():
        method["sequences"] = {s: method["sequences"][s] for s in settings["sequences"] if s in method["sequences"]}
        method["mean"] = mean_over_sequences(method["sequences"])
        method["scored"] = sum("error" not in m for m in method["sequences"].values())
    header = ["method"] + [f"{r.capitalize()} {LABELS[m]}" for r in REGIONS for m in METRICS]
    lines = [f"# Depth accuracy ({len(settings['sequences'])} sequences)", "",
             f"Input flow: **{settings['flow']}** (estimated by the flow stage); cameras: **{settings['cameras']}**; "
             f"preset: **{settings['preset']}** {' '.join(settings['overrides'])}; "
             f"one scale per sequence: **{settings['scale'] if settings['cameras'] == 'gt' else 'median'}**; "
             "ground truth beyond 80 m excluded; Dynamic/Static from the motion masks. Lower is better except "
             "δ<1.25. Temporal: mean |change of log depth along the ground-truth flow − true change| (README).", ""]

    def table(rows: list[list[str]]) -> list[str]:
        return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + \
               ["| " + " | ".join(r) + " |" for r in rows] + [""]

    count = {m: v["scored"] for m, v in methods.items()}
    total = len(settings["sequences"])
    lines += ["## Mean over sequences", ""]
    lines += table([[name + ("" if count[name] == total else f" ({count[name]} of {total})"), *_row(v["mean"])]
                    for name, v in methods.items()])
    for seq in settings["sequences"]:
        lines += [f"## {seq}", ""]
        lines += table([[name, *_row(v["sequences"].get(seq, {"error": "not run"}))] for name, v in methods.items()])
    lines += _scene_flow_table(methods, settings["sequences"])
    lines += _field_table(methods, settings["sequences"])
    atomic_write_bytes(out / "table.md", "\n".join(lines).encode())
    rows = []
    for name, v in methods.items():
        for seq, metrics in [("mean", v["mean"]), *list(v["sequences"].items())]:
            row = {"sequence": seq, "method": name, "error": metrics.get("error", "")}
            for r in REGIONS:
                for m in METRICS:
                    row[f"{r}_{m}"] = "" if "error" in metrics else metrics.get(r, {}).get(m)
            for gap in SCENE_FLOW_GAPS:
                for key in ("static", "moving", "moving_relative"):
                    row[f"scene_flow_{gap}_{key}"] = metrics.get("scene_flow", {}).get(gap, {}).get(key, "")
            for label, get in FIELD_COLUMNS:
                value = None if seq == "mean" or "error" in metrics else get(metrics)
                row[label.lower().replace(" ", "_").replace("<", "lt").replace("(", "").replace(")", "")] = \
                    "" if value is None else value
            rows.append(row)
    with open(out / "table.csv.tmp", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]) if rows else ["sequence", "method"])
        writer.writeheader()
        writer.writerows(rows)
    os.replace(out / "table.csv.tmp", out / "table.csv")
    atomic_write_json(out / "results.json", results)
