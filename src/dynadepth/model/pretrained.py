"""Pretrained single-frame depth networks as differentiable torch modules: images in, depth out.

One forward path serves both the prior stage (the network's depth is the prior) and the ``finetune``
depth model (the same network's weights are then trained on the video, as in the paper), so step 0 of
fine-tuning reproduces the prior exactly. Relative networks predict disparity; depth is its inverse
with a positive clamp (:data:`dynadepth.model.depth_maps.CLAMP` of the frame's 99th percentile).
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dynadepth.extras import require
from dynadepth.io.errors import UsageError
from dynadepth.model.depth_maps import CLAMP
from dynadepth.model.midas import load_midas


def _fit_sides(height: int, width: int, short: int, multiple: int) -> tuple[int, int]:
    scale = short / min(height, width)
    return (max(multiple, round(height * scale / multiple) * multiple),
            max(multiple, round(width * scale / multiple) * multiple))


def disparity_to_depth(disparity: Tensor) -> Tensor:
    """(B, 1, H, W) relative disparity -> depth, clamping below CLAMP x each frame's 99th percentile."""
    flat = disparity.flatten(1)
    top = torch.quantile(flat.detach().float(), 0.99, dim=1).clamp_min(1e-12)
    return 1.0 / torch.maximum(disparity, (CLAMP * top)[:, None, None, None])


class HFNetwork(nn.Module):
    mean: Tensor  # buffers (register_buffer)
    std: Tensor
    """A transformers AutoModelForDepthEstimation with its processor's resize and normalisation in torch."""

    def __init__(self, model_id: str) -> None:
        super().__init__()
        transformers = require("transformers", f"the depth network {model_id}")
        AutoImageProcessor = transformers.AutoImageProcessor
        AutoModelForDepthEstimation = transformers.AutoModelForDepthEstimation

        processor = AutoImageProcessor.from_pretrained(model_id)
        self.model = AutoModelForDepthEstimation.from_pretrained(model_id)
        size = getattr(processor, "size", None) or {}
        self.short = int(min(size.get("height", 518), size.get("width", 518)) if "height" in size
                         else size.get("shortest_edge", 518))
        self.multiple = int(getattr(processor, "ensure_multiple_of", None) or getattr(processor, "size_divisor", None)
                            or 14)
        mean = getattr(processor, "image_mean", None) or [0.5, 0.5, 0.5]
        std = getattr(processor, "image_std", None) or [0.5, 0.5, 0.5]
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)
        self.metric = getattr(self.model.config, "depth_estimation_type", "relative") == "metric"

    def forward(self, images: Tensor) -> Tensor:
        h, w = images.shape[-2:]
        x = F.interpolate(images, size=_fit_sides(h, w, self.short, self.multiple), mode="bicubic",
                          align_corners=False)
        predicted = self.model(pixel_values=(x - self.mean) / self.std).predicted_depth
        if predicted.ndim == 3:
            predicted = predicted[:, None]
        out = F.interpolate(predicted, size=(h, w), mode="bicubic", align_corners=False)
        return out.clamp_min(1e-3) if self.metric else disparity_to_depth(out)


class MiDaSNetwork(nn.Module):
    mean: Tensor  # buffers (register_buffer)
    std: Tensor
    """An original MiDaS checkpoint (:mod:`dynadepth.model.midas`) with MiDaS's input normalisation."""

    def __init__(self, checkpoint: str | Path) -> None:
        super().__init__()
        self.model, self.short = load_midas(Path(checkpoint))
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: Tensor) -> Tensor:
        h, w = images.shape[-2:]
        x = F.interpolate(images, size=_fit_sides(h, w, self.short, 32), mode="bicubic", align_corners=False)
        disparity = self.model((x - self.mean) / self.std)[:, None]
        return disparity_to_depth(F.interpolate(disparity, size=(h, w), mode="bicubic", align_corners=False))


def load_network(kind: str, arg: str) -> nn.Module:
    """``hf`` + model id / folder, or ``midas`` + checkpoint -> images (B, 3, H, W) in [0, 1] -> depth."""
    if kind == "hf":
        return HFNetwork(arg)
    if kind == "midas":
        return MiDaSNetwork(arg)
    raise UsageError(f"no pretrained network for prior kind {kind!r} (use hf:MODEL or midas:CHECKPOINT)")


def hf_cache() -> Path:
    """The Hugging Face hub cache (HF_HUB_CACHE, else HF_HOME/hub, else ~/.cache/huggingface/hub)."""
    if os.environ.get("HF_HUB_CACHE"):
        return Path(os.environ["HF_HUB_CACHE"])
    home = os.environ.get("HF_HOME") or Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "huggingface"
    return Path(home) / "hub"


def hf_depth_models() -> list[str]:
    """Depth models in the Hugging Face cache (a downloaded config.json; names with 'depth' or 'dpt')."""
    root = hf_cache()
    found = []
    for folder in sorted(root.glob("models--*")) if root.is_dir() else []:
        model_id = folder.name[len("models--"):].replace("--", "/")
        if any(word in model_id.lower() for word in ("depth", "dpt", "midas")) and any(
                folder.glob("snapshots/*/config.json")):
            found.append(model_id)
    return found
