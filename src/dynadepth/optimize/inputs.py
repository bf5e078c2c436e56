"""What the trainer consumes: frames, prior depth, cameras, optical flow with occlusion masks.

Loaded from a Sintel-layout folder (``dynadepth synth`` output or MPI Sintel). ``--flow gt`` on a
synthetic folder rebuilds the scene from meta.json to get exact flow for every gap; on other folders
only the gap-1 flow files exist.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from dynadepth.io.errors import FormatError
from dynadepth.io.images import read_image, read_mask
from dynadepth.io.sintel import read_dpt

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


def _stems(folder: Path, sub: str, suffix: str) -> list[Path]:
    files = sorted((folder / sub).glob(f"*{suffix}"))
    if not files:
        raise FileNotFoundError(f"{folder / sub}: no {suffix} files (is {folder} a Sintel-layout folder?)")
    return files


def load_sintel_folder(folder: str | Path, flow: str = "gt", prior: str = "simulated",
                       gaps: tuple[int, ...] = (1, 2, 4, 6, 8)) -> ClipInputs:
    """Load a Sintel-layout folder with ground-truth cameras, the given flow and prior."""
    folder = Path(folder)
    images = [read_image(p) for p in _stems(folder, "clean", ".png")]
    names = [p.stem for p in _stems(folder, "clean", ".png")]
    shapes = {im.shape for im in images}
    if len(shapes) != 1:
        raise FormatError(folder / "clean", f"frames of different sizes {sorted(shapes)}", "resize them to one size")
    if len(images) < 2:
        raise FormatError(folder / "clean", "only one frame", "a video needs at least 2 frames")
    from dynadepth.prepare.cameras import load_sintel_cameras

    cams = load_sintel_cameras(folder, names)
    K, poses = cams.K, cams.world_from_cam
    if prior != "simulated":
        raise ValueError(f"--prior {prior}: only 'simulated' is available for Sintel-layout folders so far")
    prior_maps = np.stack([np.load(folder / "prior" / f"{n}.npy") for n in names])
    if not np.all(np.isfinite(prior_maps)) or np.any(prior_maps <= 0):
        raise FormatError(folder / "prior", "the prior has NaN, inf or non-positive depth", "recompute it")
    inputs = ClipInputs(
        images=torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).float() / 255.0,
        prior=torch.from_numpy(prior_maps).float()[:, None],
        K=torch.from_numpy(K).float(), world_from_cam=torch.from_numpy(poses).float(), names=names)
    if (folder / "dynamic_mask").is_dir():
        inputs.dynamic_mask = torch.from_numpy(np.stack([read_mask(folder / "dynamic_mask" / f"{n}.png")
                                                         for n in names]))
    if (folder / "depth").is_dir():
        inputs.gt_depth = np.stack([read_dpt(folder / "depth" / f"{n}.dpt") for n in names])
    if flow != "gt":
        raise ValueError(f"--flow {flow}: only 'gt' is available for Sintel-layout folders so far")
    _load_gt_flow(folder, inputs, gaps)
    return inputs


def _load_gt_flow(folder: Path, inputs: ClipInputs, gaps: tuple[int, ...]) -> None:
    """Every frame of the folder is used, so workspace and source indices agree."""
    from dynadepth.prepare.flow import GroundTruthFlow, frame_pairs

    truth = GroundTruthFlow(folder, inputs.size)
    pairs = frame_pairs(inputs.frames, gaps) if truth.every_pair else [(i, i + 1) for i in range(inputs.frames - 1)]
    for i, j in pairs:
        found = truth.pair(i, j)
        if found is not None:
            inputs.flows[(i, j)] = torch.from_numpy(found[0]).float()
            inputs.valid[(i, j)] = torch.from_numpy(found[1])
    if truth.every_pair:
        log.info("exact flow for gaps %s from the synthetic scene in %s", gaps, folder / "meta.json")
    else:
        log.warning("%s: ground-truth flow exists only for gap 1; training uses gap 1 only", folder)
