"""The optimize stage: test-time training of the depth model and the motion model (WS/checkpoints/), then
the dense outputs (WS/depth/, scene_flow/, disparity/, preview/, loss_curves.json) and, with ground
truth, WS/metrics.json."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np
import torch

from dynadepth.config import TrainConfig
from dynadepth.io.atomic import atomic_path, atomic_write_json, save_npz
from dynadepth.io.colormap import colorize_depth
from dynadepth.io.images import read_mask, write_image, write_png16
from dynadepth.io.sintel import EXACT_SCENE_FLOW_DIR, EXACT_SCENE_FLOW_GAPS, pair_file
from dynadepth.metrics.errors import evaluate_sequence, scene_flow_errors
from dynadepth.model import FinetuneDepth, SmallDepthNet, fit_to_prior
from dynadepth.model.pretrained import load_network
from dynadepth.optimize.inputs import ClipInputs, load_workspace
from dynadepth.optimize.trainer import Trainer, residual_depth_model
from dynadepth.prepare import priors
from dynadepth.runtime import machine_info
from dynadepth.stages.base import Run, Stage

log = logging.getLogger(__name__)


def settings(run: Run) -> dict:
    """The training config (as adjusted for the cameras: Run.train_config) and the ground truth it is scored
    against."""
    return {"config": run.train_config.identity(), "gt": run.options.gt}


def compute(run: Run) -> None:
    ws, config, options = run.ws, run.train_config, run.options
    inputs = load_workspace(ws, config.schedule.gaps, options.gt)
    trainer = Trainer(inputs, config, depth_model=build_depth_model(inputs, config, ws.root, options.prior))
    runtime = {"machine": machine_info(trainer.device), "precision": trainer.precision.to_dict()}
    atomic_write_json(ws.path("runtime.json"), runtime)
    checkpoint = ws.path("checkpoints", "last.pt")
    if run.require_checkpoint and not checkpoint.is_file():
        raise FileNotFoundError(f"{checkpoint}: no checkpoint to resume; run without --resume to start")
    if checkpoint.is_file():
        trainer.load(checkpoint)
        log.info("resuming from %s at step %d of %d", checkpoint, trainer.step, config.total_steps)
    trainer.train(checkpoint=checkpoint)
    depth = trainer.predict_depth()
    scene_flow = trainer.predict_scene_flow(depth)
    write_outputs(ws.root, inputs, depth, scene_flow, trainer.history)
    metrics = {}
    if inputs.gt_depth is not None:
        metrics = evaluate(inputs, depth)
        if options.cameras == "gt":
            scale = json.loads(ws.path("scale.json").read_text())["scale"]
            metrics["scene_flow"] = score_scene_flow(trainer, depth, Path(options.gt), run.meta, inputs, scale)
        metrics |= {"seconds": time.perf_counter() - run.start, "stage_seconds": ws.seconds(), "preset": run.preset,
                    "config": config.to_dict(), "flow": options.flow, "cameras": options.cameras,
                    "prior": options.prior} | runtime
        atomic_write_json(ws.path("metrics.json"), metrics)
    run.metrics = metrics


def build_depth_model(inputs: ClipInputs, config: TrainConfig, ws: Path, prior: str = "simulated") -> torch.nn.Module:
    """The configured depth model. ``finetune`` fine-tunes the prior's own network when the prior is one
    (hf:MODEL, midas:CHECKPOINT: step 0 reproduces the prior); otherwise (simulated, folder, sfm priors)
    a :class:`SmallDepthNet` first fitted to the prior stands in for it (cached in
    ws/checkpoints/prior_network.pt). Seeded with ``config.schedule.seed``, so that a run's result depends on its
    settings only, not on what drew random numbers before it."""
    torch.manual_seed(config.schedule.seed)
    if config.depth.model == "residual":
        return residual_depth_model(inputs.frames, config)
    if config.depth.model != "finetune":
        raise ValueError(f"unknown depth model {config.depth.model!r}; use residual or finetune")
    kind, arg = priors.parse_spec(prior)
    if kind in ("hf", "midas"):
        return FinetuneDepth(load_network(kind, arg))
    network = SmallDepthNet(width=config.depth.residual_width)
    cache = ws / "checkpoints" / "prior_network.pt"
    if cache.is_file():
        network.load_state_dict(torch.load(cache, map_location="cpu"))
    else:
        error = fit_to_prior(network, inputs.images, inputs.prior, steps=config.depth.prior_fit_steps,
                             seed=config.schedule.seed)
        log.info("fitted the stand-in network to the prior: mean |log error| %.3f", error)
        with atomic_path(cache) as tmp:
            torch.save(network.state_dict(), tmp)
    return FinetuneDepth(network)


def evaluate(inputs: ClipInputs, depth: np.ndarray) -> dict:
    """Initial (prior) and final depth against ground truth, one median scale per sequence."""
    dynamic = inputs.dynamic_mask.numpy() if inputs.dynamic_mask is not None else None
    result = {}
    for name, pred in (("init", inputs.prior[:, 0].numpy()), ("final", depth)):
        result[name] = evaluate_sequence(pred, inputs.gt_depth, dynamic, scale="median")
    result["scale_method"] = "median"  # named in the output; `dynadepth eval` defaults to the calibration scale
    return result


def score_scene_flow(trainer: Trainer, depth: np.ndarray, truth_folder: Path, meta: dict,
                     inputs: ClipInputs, scale: float) -> dict:
    """3D end-point error of the motion model's scene flow S_{i->i+k} against a synthetic folder's exact
    scene flow (exact_scene_flow/, moving pixels from dynamic_mask/; metrics.scene_flow_errors), at the
    gaps k it holds (io.sintel.EXACT_SCENE_FLOW_GAPS), over every frame i with a frame k later; {} when the
    truth folder has none at the working size. In the scene's units: the run's cameras must be the ground
    truth's (--cameras gt), which the scale stage multiplied by ``scale`` (scale.json) into the prior's
    units, so the prediction is divided by it."""
    folder = truth_folder / EXACT_SCENE_FLOW_DIR
    masks = sorted((truth_folder / "dynamic_mask").glob("*.png"))
    if not folder.is_dir() or not masks:
        return {}
    source = {r["name"]: r["source_index"] for r in meta["frames"]}
    sources = [source[n] for n in inputs.names]
    out = {}
    for k in EXACT_SCENE_FLOW_GAPS:
        rows = list(range(inputs.frames - k))
        files = [pair_file(folder, sources[i], sources[i + k]) for i in rows]
        if not rows or not all(f.is_file() for f in files):
            continue  # a strided selection: its gap k is another gap of the input
        truth = np.stack([np.load(f)["scene_flow"] for f in files])
        if truth.shape[1:3] != tuple(inputs.size):
            return {}
        pred = [trainer.predict_scene_flow_over(depth, i, k) for i in rows]
        if pred[0] is None:
            return {}
        moving = np.stack([read_mask(masks[sources[i]]) for i in rows])
        out[f"gap_{k}"] = scene_flow_errors(np.stack(pred) / scale, truth, moving)
    return out


def write_outputs(ws: Path, inputs: ClipInputs, depth: np.ndarray, scene_flow: np.ndarray,
                  history: list[dict]) -> None:
    """depth/*.npz (key depth), scene_flow/*.npz (key scene_flow, S_{i->i+1}), disparity/*.png (16-bit),
    preview/*.png (colour-mapped depth, one colour scale for the whole clip), loss_curves.json."""
    disparity = 1.0 / np.maximum(depth, 1e-6)
    disparity_max = float(np.percentile(disparity, 99.9))
    near, far = (float(np.percentile(depth, q)) for q in (1, 99))
    for i, name in enumerate(inputs.names):
        save_npz(ws / "depth" / f"{name}.npz", depth=depth[i])
        if i < len(scene_flow):
            save_npz(ws / "scene_flow" / f"{name}.npz", scene_flow=scene_flow[i])
        levels = np.clip(disparity[i] / disparity_max, 0, 1) * 65535
        write_png16(ws / "disparity" / f"{name}.png", np.rint(levels).astype(np.uint16))
        write_image(ws / "preview" / f"{name}.png", colorize_depth(depth[i], near, far))
    atomic_write_json(ws / "disparity" / "scale.json", {"disparity_at_65535": disparity_max,
                                                        "note": "disparity = value / 65535 * disparity_at_65535"})
    atomic_write_json(ws / "loss_curves.json", history)


STAGE = Stage("optimize", settings, after=lambda run: ("frames", "flow", "prior", "masks", "scale"), compute=compute)
