"""The optimize stage: test-time training of the depth model and the motion model (WS/checkpoints/), then
the dense outputs (WS/depth/, scene_flow/, disparity/, preview/, loss_curves.json) and, with ground
truth, WS/metrics.json."""

from __future__ import annotations

import gc
import json
import logging
import os
import time
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch

from dynadepth.io.atomic import atomic_write_json, save_npz
from dynadepth.io.colormap import colorize_depth
from dynadepth.io.errors import MissingInput
from dynadepth.io.images import read_mask, write_image, write_png16
from dynadepth.io.sintel import EXACT_SCENE_FLOW_DIR, EXACT_SCENE_FLOW_GAPS, pair_file, read_dpt
from dynadepth.metrics.errors import SceneFlowScore, evaluate_sequence
from dynadepth.optimize.checkpoints import DamagedCheckpoint
from dynadepth.optimize.depth_models import build_depth_model
from dynadepth.optimize.inputs import ClipInputs, load_workspace
from dynadepth.optimize.segments import Blend, blend_weights, ramp_frames, segment_ranges
from dynadepth.optimize.trainer import Trainer
from dynadepth.prepare.workspace import WorkspaceLayout
from dynadepth.runtime import machine_info
from dynadepth.stages.base import Run, Stage

log = logging.getLogger(__name__)


def settings(run: Run) -> dict:
    """The training config exactly as trained (Run.train_config: resolved for the cameras and the clip's
    length) and the ground truth it is scored against."""
    return {"config": run.train_config.identity(), "gt": run.options.gt}


def compute(run: Run) -> None:
    ws, config, options = run.ws, run.train_config, run.options
    schedule = config.schedule
    clip = load_workspace(ws, schedule.gaps, options.gt)  # lazy: what the segments read, when they read it
    ranges = segment_ranges(clip.frames, schedule.segment_frames, schedule.segment_overlap)
    ramp = ramp_frames(schedule.segment_frames, schedule.segment_overlap)
    depth_blend = Blend(blend_weights(ranges, clip.frames, ramp), log_space=True)
    flow_weights = blend_weights(ranges, clip.frames, ramp, provides=lambda k, i: i + 1 in ranges[k])
    flow_blend = Blend(flow_weights, log_space=False)
    scoring = clip.gt_depth is not None and options.camera_spec[0].exact and options.score_scene_flow
    flow_scores = None
    if scoring and options.gt is not None:
        scale = json.loads(ws.scale_file.read_text())["scale"]
        flow_scores = SceneFlowScores(Path(options.gt), run.meta, clip, ranges, ramp, scale)
    depth = np.empty((clip.frames, *clip.size), np.float32)
    history: list[dict] = []
    runtime: dict = {}
    if len(ranges) > 1:
        log.info("optimize: %d frames in %d segments of %d (overlap >= %d): %s", clip.frames, len(ranges),
                 len(ranges[0]), ramp, ", ".join(f"{r.start}-{r.stop - 1}" for r in ranges))
    single = len(ranges) == 1
    for k, frames in enumerate(ranges):
        inputs = clip if single else load_workspace(ws, schedule.gaps, frames=frames)
        suffix = "" if single else f"_{k:03d}"
        onnx_options = {"size": options.prior_size, "normalize": options.prior_normalize, "kind": options.prior_kind}
        depth_model = build_depth_model(inputs, config, ws.root, options.prior, f"prior_network{suffix}.pt",
                                        onnx_options, first_frame=frames.start)
        trainer = Trainer(inputs, config, depth_model=depth_model)
        checkpoint = ws.checkpoints_dir / ("last.pt" if single else f"segment{suffix}.pt")
        if run.require_checkpoint and k == 0 and not checkpoint.is_file():
            raise MissingInput(f"{checkpoint}: no checkpoint to resume; run without `resume` to start")
        if checkpoint.is_file():
            try:
                trainer.load(checkpoint)
                log.info("resuming from %s at step %d of %d", checkpoint, trainer.step, trainer.total_steps)
            except DamagedCheckpoint as exc:
                if run.require_checkpoint:
                    raise
                aside = checkpoint.with_name(checkpoint.name + ".damaged")
                os.replace(checkpoint, aside)
                log.warning("optimize: %s; it is kept as %s and the training starts again from step 0", exc,
                            aside.name)
        if not runtime:
            runtime = {"machine": machine_info(trainer.device), "precision": trainer.precision.to_dict()}
            atomic_write_json(ws.runtime_file, runtime)
        if not single:
            log.info("optimize: segment %d of %d, frames %d-%d", k + 1, len(ranges), frames.start, frames.stop - 1)
        trainer.train(checkpoint=checkpoint)
        history += trainer.history if single else [record | {"segment": k} for record in trainer.history]
        segment_depth = trainer.predict_depth()
        for j, value in enumerate(segment_depth):
            blended = depth_blend.add(k, frames.start + j, value)
            if blended is not None:
                depth[frames.start + j] = blended
        for j, value in enumerate(trainer.iter_scene_flow(segment_depth)):
            blended = flow_blend.add(k, frames.start + j, value)
            if blended is not None:
                save_npz(ws.scene_flow_dir / f"{clip.names[frames.start + j]}.npz", scene_flow=blended)
        if flow_scores is not None:
            flow_scores.add(k, trainer, segment_depth)
        del trainer, inputs, segment_depth  # before the next segment's: one segment's caches in memory at a time
        gc.collect()
    write_outputs(ws, clip.names, depth, history)
    metrics = {}
    if clip.gt_depth is not None:
        metrics = evaluate(clip, depth)
        if flow_scores is not None:
            metrics["scene_flow"] = flow_scores.result()
        metrics |= {"seconds": time.perf_counter() - run.start, "stage_seconds": ws.seconds(), "preset": run.preset,
                    "config": config.to_dict(), "flow": options.flow, "cameras": options.cameras,
                    "prior": options.prior, "segments": [[r.start, r.stop] for r in ranges]} | runtime
        atomic_write_json(ws.metrics_file, metrics)
    run.metrics = metrics


def metrics_summary(metrics: dict) -> str:
    """WS/metrics.json in a few lines: L1 rel of the prior and of the result per region, and the scene flow's
    errors against the exact scene flow where it was scored."""
    lines = [f"{'':8} {'L1 rel init':>12} {'final':>8}   (one {metrics.get('scale_method', 'median')} scale "
             "per sequence)"]
    for region in ("full", "dynamic", "static"):
        init, final = metrics["init"][region]["l1_rel"], metrics["final"][region]["l1_rel"]
        if init is not None:
            lines.append(f"{region:8} {init:>12.4f} {final:>8.4f}")
    for gap, e in metrics.get("scene_flow", {}).items():
        if e.get("moving") is not None:
            lines.append(f"scene flow {gap.replace('_', ' ')}: static {e['static']:.4f}, moving {e['moving']:.4f} "
                         f"(scene units; {e['moving_relative']:.2f} of the true motion {e['true_motion']:.4f})")
    return "\n".join(lines)


def evaluate(inputs: ClipInputs, depth: np.ndarray) -> dict:
    """Initial (prior) and final depth against ground truth, one median scale per sequence."""
    dynamic = inputs.dynamic_mask.numpy() if inputs.dynamic_mask is not None else None
    prior = inputs.prior[:, 0].numpy() if isinstance(inputs.prior, torch.Tensor) else _PriorFrames(inputs.prior)
    if inputs.gt_depth is None:
        raise ValueError("evaluate needs the clip's ground-truth depth")
    result: dict[str, Any] = {}
    for name, pred in (("init", prior), ("final", depth)):
        # _PriorFrames is read a slice at a time, as the metrics read an array
        result[name] = evaluate_sequence(cast(np.ndarray, pred), inputs.gt_depth, dynamic, scale="median")
    result["scale_method"] = "median"  # named in the output; `dynadepth eval` defaults to the calibration scale
    return result


class _PriorFrames:
    """A lazy (N, 1, H, W) prior seen as the (N, H, W) array the metrics read a slice at a time."""

    def __init__(self, store) -> None:
        self.store, self.shape = store, (store.shape[0], *store.shape[2:])

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, index) -> np.ndarray:
        return self.store[index][:, 0].numpy()


def _median_true_depth(folder: Path, sources: list[int]) -> float:
    """The median true depth (within 80 m) of the frames used: the sequence's scale for scale-free errors."""
    files = sorted((folder / "depth").glob("*.dpt"))
    depths = (read_dpt(files[i]) for i in sources if i < len(files))
    values = [d[np.isfinite(d) & (d > 0) & (d <= 80.0)] for d in depths]
    values = [v for v in values if v.size]
    return float(np.median(np.concatenate(values))) if values else 1.0


class SceneFlowScores:
    """3D end-point error of the motion model's scene flow S_{i->i+k} against a synthetic folder's exact
    scene flow (exact_scene_flow/, moving pixels from dynamic_mask/; metrics.SceneFlowScore), at the gaps k
    it holds (io.sintel.EXACT_SCENE_FLOW_GAPS), over every frame i with a frame k later, each scored by
    the segment weighing most at frame i among those holding frame i + k; nothing when the truth folder
    has none at the working size. In the scene's units: the run's cameras must be the ground truth's
    (--cameras gt), which the scale stage multiplied by the scale of scale.json into the prior's units,
    so the prediction is divided by it."""

    def __init__(self, truth_folder: Path, meta: dict, clip: ClipInputs, ranges: list[range], ramp: int,
                 scale: float) -> None:
        self.folder, self.clip, self.ranges = truth_folder / EXACT_SCENE_FLOW_DIR, clip, ranges
        self.masks = sorted((truth_folder / "dynamic_mask").glob("*.png"))
        self.scale = scale
        source = {r["name"]: r["source_index"] for r in meta["frames"]}
        self.sources = [source[n] for n in clip.names]
        self.scores: dict[int, SceneFlowScore] = {}
        self.usable = self.folder.is_dir() and bool(self.masks)
        self.sequence_scale = _median_true_depth(truth_folder, self.sources) if self.usable else 1.0
        self.owner: dict[int, list[int | None]] = {}
        for k in EXACT_SCENE_FLOW_GAPS:
            rows = range(clip.frames - k)
            files = [pair_file(self.folder, self.sources[i], self.sources[i + k]) for i in rows]
            if not rows or not all(f.is_file() for f in files):
                continue  # a strided selection: its gap k is another gap of the input
            weights = blend_weights(ranges, clip.frames, ramp, provides=lambda s, i, k=k: i + k in ranges[s])
            self.owner[k] = [int(weights[:, i].argmax()) for i in rows]
            self.scores[k] = SceneFlowScore(self.sequence_scale)

    def add(self, segment: int, trainer: Trainer, depth: np.ndarray) -> None:
        """Score the rows ``segment`` owns, from its trainer and its own depth."""
        if not self.usable:
            return
        start = self.ranges[segment].start
        for k, owners in self.owner.items():
            for i, owner in enumerate(owners):
                if owner != segment:
                    continue
                truth = np.load(pair_file(self.folder, self.sources[i], self.sources[i + k]))["scene_flow"]
                if truth.shape[:2] != tuple(self.clip.size):
                    self.usable = False
                    return
                pred = trainer.predict_scene_flow_over(depth, i - start, k)
                if pred is None:
                    self.usable = False
                    return
                self.scores[k].add(pred / self.scale, truth, read_mask(self.masks[self.sources[i]]))

    def result(self) -> dict:
        if not self.usable:
            return {}
        return {f"gap_{k}": score.result() for k, score in self.scores.items()}


def write_outputs(layout: WorkspaceLayout, names: list[str], depth: np.ndarray, history: list[dict]) -> None:
    """depth/*.npz (key depth), disparity/*.png (16-bit), preview/*.png (colour-mapped depth, one colour
    scale for the whole clip), loss_curves.json; scene_flow/*.npz (key scene_flow, S_{i->i+1}) are written
    by :func:`compute` as each frame's is known."""
    scratch = np.maximum(depth, 1e-6)  # one clip-sized buffer for the three percentiles
    np.divide(1.0, scratch, out=scratch)
    disparity_max = float(np.percentile(scratch, 99.9, overwrite_input=True))
    np.copyto(scratch, depth)
    near, far = (float(np.percentile(scratch, q, overwrite_input=True)) for q in (1, 99))
    del scratch
    for i, name in enumerate(names):
        save_npz(layout.depth_dir / f"{name}.npz", depth=depth[i])
        disparity = 1.0 / np.maximum(depth[i], 1e-6)
        levels = np.clip(disparity / disparity_max, 0, 1) * 65535
        write_png16(layout.disparity_dir / f"{name}.png", np.rint(levels).astype(np.uint16))
        write_image(layout.preview_dir / f"{name}.png", colorize_depth(depth[i], near, far))
    atomic_write_json(layout.disparity_dir / "scale.json", {"disparity_at_65535": disparity_max,
                                                        "note": "disparity = value / 65535 * disparity_at_65535"})
    atomic_write_json(layout.loss_curves_file, history)


STAGE = Stage("optimize", settings, after=lambda run: ("frames", "flow", "prior", "masks", "scale"), compute=compute,
              version=2)  # 2: the sky and far background out of the scene-flow MLP's radius
