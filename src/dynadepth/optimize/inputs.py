"""What the trainer consumes: frames, prior depth, cameras, optical flow with occlusion masks.

Always loaded from a workspace the pre-processing stages wrote (:func:`load_workspace`): a video, an
image folder and a Sintel-layout folder (synthetic or MPI Sintel: ground-truth cameras and flow, given
prior) all reach the trainer by the same stages and this one loader.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from dynadepth.io.errors import FormatError
from dynadepth.io.images import read_image, read_mask, resize_nearest
from dynadepth.io.sintel import read_dpt
from dynadepth.prepare import cameras as cam_io
from dynadepth.prepare import flow as flow_io
from dynadepth.prepare import masks as mask_io
from dynadepth.prepare import priors
from dynadepth.prepare.workspace import Workspace

log = logging.getLogger(__name__)


@dataclass
class ClipInputs:
    """All (N, ...) tensors of one clip, float32 unless noted."""

    images: Tensor  # (N, 3, H, W) in [0, 1]
    prior: Tensor  # (N, 1, H, W) positive depth
    K: Tensor  # (N, 3, 3)
    world_from_cam: Tensor  # (N, 4, 4)
    flows: dict[tuple[int, int], Tensor] = field(default_factory=dict)  # (i, j) -> (H, W, 2)
    valid: dict[tuple[int, int], Tensor] = field(default_factory=dict)  # (i, j) -> (H, W) bool, not occluded
    dynamic_mask: Tensor | None = None  # (N, H, W) bool, ground truth's moving regions (evaluation)
    motion_mask: Tensor | None = None  # (N, H, W) bool, the masks L_static trusts; None = dynamic_mask
    gt_depth: np.ndarray | None = None  # (N, H, W) for evaluation only
    names: list[str] = field(default_factory=list)

    @property
    def frames(self) -> int:
        return self.images.shape[0]

    def to(self, device: torch.device) -> ClipInputs:
        """The same inputs with every tensor on ``device`` (self when already there)."""
        if self.images.device == device:
            return self
        return ClipInputs(
            images=self.images.to(device), prior=self.prior.to(device), K=self.K.to(device),
            world_from_cam=self.world_from_cam.to(device),
            flows={k: v.to(device) for k, v in self.flows.items()},
            valid={k: v.to(device) for k, v in self.valid.items()},
            dynamic_mask=None if self.dynamic_mask is None else self.dynamic_mask.to(device),
            motion_mask=None if self.motion_mask is None else self.motion_mask.to(device),
            gt_depth=self.gt_depth, names=self.names)

    @property
    def size(self) -> tuple[int, int]:
        return tuple(self.images.shape[-2:])  # type: ignore[return-value]


def load_workspace(ws: Workspace, gaps: tuple[int, ...], gt: str | None = None) -> ClipInputs:
    """ClipInputs from a workspace whose scale stage has run, trimmed to the registered range of frames:
    the frames, the prior the training starts from, the scaled cameras, the flow of the training ``gaps``
    (pixels in or landing in a burnt-in overlay not valid: the logo is not the scene), the motion masks
    L_static trusts and, with ``gt`` (a Sintel-layout folder), the ground truth to score against."""
    meta = json.loads(ws.path("frames", "frames.json").read_text())
    names = [record["name"] for record in meta["frames"]]
    cams = cam_io.load_json(ws.path("cameras.json"))
    first, last = cams.extra.get("trim", [0, len(names)])
    keep = list(range(first, last))
    images = np.stack([read_image(ws.path("frames", f"{names[i]}.png")) for i in keep])
    prior = priors.load_prior(ws, [names[i] for i in keep])
    inputs = ClipInputs(images=torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255.0,
                        prior=torch.from_numpy(prior).float()[:, None],
                        K=torch.from_numpy(cams.K[keep]).float(),
                        world_from_cam=torch.from_numpy(cams.world_from_cam[keep]).float(),
                        names=[names[i] for i in keep])
    overlay = mask_io.read_overlay(ws.root)
    for k in gaps:
        for a in range(len(keep) - k):
            pair = flow_io.load_flow(ws.path("flow"), keep[a], keep[a + k])
            if pair is not None:
                flow, valid = pair
                if overlay is not None and overlay.any():
                    valid = valid & ~overlay & ~_lands_in(flow, overlay)  # the logo is not the scene
                inputs.flows[(a, a + k)] = torch.from_numpy(flow)
                inputs.valid[(a, a + k)] = torch.from_numpy(valid)
    if not inputs.flows:
        raise ValueError(f"{ws.path('flow')}: no flow for the training gaps {gaps}")
    masks = mask_io.final_masks(ws.root, names)
    if gt:
        gt_depth, gt_masks = load_ground_truth(Path(gt), meta, keep, tuple(meta["size"]))
        inputs.gt_depth = gt_depth
        inputs.dynamic_mask = torch.from_numpy(gt_masks) if gt_masks is not None else None
    if masks is not None:  # L_static trusts the masks the pipeline computed or was given, not --gt's
        inputs.motion_mask = torch.from_numpy(masks[keep])
    return inputs


def _lands_in(flow: np.ndarray, region: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels whose flow lands (nearest pixel) inside ``region``."""
    h, w = region.shape
    ys, xs = np.mgrid[0:h, 0:w]
    tx = np.clip(np.rint(xs + flow[..., 0]), 0, w - 1).astype(int)
    ty = np.clip(np.rint(ys + flow[..., 1]), 0, h - 1).astype(int)
    return region[ty, tx]


def load_ground_truth(folder: Path, meta: dict, keep: list[int], size: tuple[int, int]):
    """GT depth (and motion masks when present) of the kept frames, resized (nearest) to the working size."""
    files = sorted((folder / "depth").glob("*.dpt"))
    if not files:
        raise FileNotFoundError(f"--gt {folder}: no depth/*.dpt files (a Sintel-layout folder)")
    depth, masks = [], []
    for i in keep:
        index = meta["frames"][i]["source_index"]
        if index >= len(files):
            raise FormatError(folder / "depth", f"{len(files)} depth files, frame {index} asked for",
                              "the ground truth must cover every input frame")
        d = read_dpt(files[index])
        depth.append(resize_nearest(d, size))
        mask_path = folder / "dynamic_mask" / f"{files[index].stem}.png"
        if mask_path.is_file():
            m = read_mask(mask_path)
            masks.append(resize_nearest(m, size))
    return np.stack(depth), (np.stack(masks) if len(masks) == len(keep) else None)
