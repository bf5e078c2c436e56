"""The stage orchestrator. Today: a Sintel-layout folder with ground-truth cameras -> optimize -> outputs.

Reads top to bottom, one call per stage. Video files, SfM cameras, estimated flow and network priors
are the next stages to arrive (issue "From a video file").
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import torch

from dynadepth.config import TrainConfig
from dynadepth.evaluate import evaluate_sequence
from dynadepth.io.atomic import atomic_path, atomic_write_json, save_npz
from dynadepth.io.images import write_image, write_png16
from dynadepth.model import FinetuneDepth, ResidualDepth, SmallDepthNet, fit_to_prior
from dynadepth.optimize.inputs import ClipInputs, load_sintel_folder
from dynadepth.optimize.trainer import Trainer
from dynadepth.viz.colormap import colorize_depth

log = logging.getLogger(__name__)


def run(input_dir: str | Path, workspace: str | Path, config: TrainConfig, preset: str = "fast",
        flow: str = "gt", prior: str = "simulated", cameras: str = "gt", resume: bool = True,
        require_checkpoint: bool = False) -> dict:
    """Optimise depth and scene flow for a Sintel-layout folder; returns the metrics (or {}).

    With ``resume`` an existing checkpoint in the workspace is continued (bit-for-bit); with
    ``require_checkpoint`` its absence is an error.
    """
    start = time.perf_counter()
    ws = Path(workspace)
    if cameras != "gt":
        raise ValueError(f"--cameras {cameras}: only 'gt' is available for Sintel-layout folders so far")
    inputs = load_sintel_folder(input_dir, flow=flow, prior=prior, gaps=config.gaps)
    trainer = Trainer(inputs, config, depth_model=build_depth_model(inputs, config, ws))
    checkpoint = ws / "checkpoints" / "last.pt"
    if require_checkpoint and not checkpoint.is_file():
        raise FileNotFoundError(f"{checkpoint}: no checkpoint to resume; run without --resume to start")
    if resume and checkpoint.is_file():
        trainer.load(checkpoint)
        log.info("resuming from %s at step %d of %d", checkpoint, trainer.step, config.total_steps)
    trainer.train(checkpoint=checkpoint)
    depth = trainer.predict_depth()
    scene_flow = trainer.predict_scene_flow(depth)
    write_outputs(ws, inputs, depth, scene_flow, trainer.history)
    metrics = {}
    if inputs.gt_depth is not None:
        metrics = evaluate(inputs, depth)
        metrics |= {"seconds": time.perf_counter() - start, "preset": preset, "config": config.to_dict(),
                    "flow": flow, "cameras": cameras, "prior": prior}
        atomic_write_json(ws / "metrics.json", metrics)
    return metrics


def build_depth_model(inputs: ClipInputs, config: TrainConfig, ws: Path) -> torch.nn.Module:
    """The configured depth model. ``finetune`` here uses :class:`SmallDepthNet` fitted to the prior
    (cached in ws/checkpoints/prior_network.pt); real pretrained networks plug into the same slot."""
    if config.depth_model == "residual":
        return ResidualDepth(inputs.frames, width=config.residual_width, grid=config.deformation_grid)
    if config.depth_model != "finetune":
        raise ValueError(f"unknown depth model {config.depth_model!r}; use residual or finetune")
    torch.manual_seed(config.seed)
    network = SmallDepthNet(width=config.residual_width)
    cache = ws / "checkpoints" / "prior_network.pt"
    if cache.is_file():
        network.load_state_dict(torch.load(cache, map_location="cpu"))
    else:
        error = fit_to_prior(network, inputs.images, inputs.prior, steps=config.prior_fit_steps, seed=config.seed)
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
    return result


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
