"""What the trainer consumes: frames, prior depth, cameras, optical flow with occlusion masks.

Always loaded from a workspace the pre-processing stages wrote (:func:`load_workspace`): a video, an
image folder and a Sintel-layout folder (synthetic or MPI Sintel: ground-truth cameras and flow, given
prior) all reach the trainer by the same stages and this one loader.

Frames, priors and flow are read lazily (:class:`FrameStore`, :class:`PairStore`): a training window reads
its frames and pairs from the workspace when it first needs them, and the most recently used stay in
memory up to a byte budget, so a long clip's memory does not grow with its length (a 1000-frame 128x224
clip holds ~1.3 GB of flow at the training gaps). The tensors are the files' own values: a lazy clip
trains exactly as the same clip held in memory (:meth:`ClipInputs.in_memory`; tests/optimize/test_inputs.py).
"""

from __future__ import annotations

import json
import logging
from collections import OrderedDict
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from dynadepth.io import flow_files
from dynadepth.io.errors import FormatError, MissingInput, UsageError
from dynadepth.io.images import read_image, read_mask, resize_nearest
from dynadepth.io.sintel import read_dpt
from dynadepth.prepare import cameras as cam_io
from dynadepth.prepare import masks as mask_io
from dynadepth.prepare import priors
from dynadepth.prepare.workspace import Workspace

log = logging.getLogger(__name__)

FRAME_CACHE_MB = 96
"""Default budget of a FrameStore's cache (frames and priors each)."""
PAIR_CACHE_MB = 192
"""Default budget of a PairStore's cache (flow and validity of the most recently used pairs)."""


class _LRU:
    """Values by key, the least recently used dropped once their bytes exceed ``budget``."""

    def __init__(self, budget: int) -> None:
        self.budget, self.used = budget, 0
        self.items: OrderedDict = OrderedDict()

    def get(self, key, load: Callable[[], tuple[Tensor, ...]]) -> tuple[Tensor, ...]:
        if key in self.items:
            self.items.move_to_end(key)
            return self.items[key]
        value = load()
        size = sum(t.element_size() * t.numel() for t in value)
        self.items[key] = value
        self.used += size
        while self.used > self.budget and len(self.items) > 1:
            _, dropped = self.items.popitem(last=False)
            self.used -= sum(t.element_size() * t.numel() for t in dropped)
        return value


def _frame_list(index, n: int) -> list[int] | int:
    """The frames an index into the clip's first axis names (an int stays an int)."""
    if isinstance(index, Tensor):
        index = index.tolist()
    if isinstance(index, slice):
        return list(range(n))[index]
    if isinstance(index, (int, np.integer)):
        return int(index) + (n if index < 0 else 0)
    return [int(i) + (n if i < 0 else 0) for i in index]


class FrameStore:
    """(N, C, H, W) float32 per-frame tensors read by ``load(i)`` when first indexed, the most recent kept
    up to ``budget_mb``. Indexed like a tensor on its first axis (int, slice, list, tensor), with any
    further indices applied per frame (``store[:, 0, ::4, ::4]`` reads every frame once and keeps only the
    subsample)."""

    def __init__(self, load: Callable[[int], Tensor], frames: int, shape: tuple[int, ...],
                 budget_mb: float = FRAME_CACHE_MB, device: torch.device | str = "cpu") -> None:
        self._load, self.frames, self.frame_shape = load, frames, tuple(shape)
        self.device = torch.device(device)
        self._cache = _LRU(int(budget_mb * 2**20))

    @property
    def shape(self) -> torch.Size:
        return torch.Size((self.frames, *self.frame_shape))

    def __len__(self) -> int:
        return self.frames

    def frame(self, i: int) -> Tensor:
        return self._cache.get(i, lambda: (self._load(i).to(self.device),))[0]

    def __getitem__(self, index) -> Tensor:
        first, rest = (index[0], index[1:]) if isinstance(index, tuple) else (index, ())
        frames = _frame_list(first, self.frames)
        if isinstance(frames, int):
            return self.frame(frames)[rest] if rest else self.frame(frames)
        parts = [self.frame(i)[rest] if rest else self.frame(i) for i in frames]
        return torch.stack(parts) if parts else torch.empty((0, *self.frame_shape), device=self.device)

    def to(self, device: torch.device | str) -> FrameStore:
        """The same frames on ``device`` (a cache of its own)."""
        if torch.device(device) == self.device:
            return self
        return FrameStore(self._load, self.frames, self.frame_shape, self._cache.budget / 2**20, device)


class PairStore:
    """The flow (H, W, 2) and validity (H, W) of frame pairs (i, j), read by ``load(i, j)`` when first used,
    the most recent kept up to ``budget_mb``; ``flows`` and ``valid`` are its two read-only mappings."""

    def __init__(self, pairs: list[tuple[int, int]], load: Callable[[int, int], tuple[Tensor, Tensor]],
                 budget_mb: float = PAIR_CACHE_MB, device: torch.device | str = "cpu") -> None:
        self.pairs, self._keys = list(pairs), frozenset(pairs)
        self._load, self.device = load, torch.device(device)
        self._cache = _LRU(int(budget_mb * 2**20))
        self.flows, self.valid = _PairView(self, 0), _PairView(self, 1)

    def get(self, pair: tuple[int, int]) -> tuple[Tensor, Tensor]:
        if pair not in self._keys:
            raise KeyError(pair)
        return self._cache.get(pair, lambda: tuple(t.to(self.device) for t in self._load(*pair)))  # type: ignore[return-value]

    def to(self, device: torch.device | str) -> PairStore:
        if torch.device(device) == self.device:
            return self
        return PairStore(self.pairs, self._load, self._cache.budget / 2**20, device)


class _PairView(Mapping):
    def __init__(self, store: PairStore, part: int) -> None:
        self.store, self.part = store, part

    def __getitem__(self, pair) -> Tensor:
        return self.store.get(tuple(pair))[self.part]

    def __contains__(self, pair) -> bool:
        return pair in self.store._keys

    def __iter__(self) -> Iterator[tuple[int, int]]:
        return iter(self.store.pairs)

    def __len__(self) -> int:
        return len(self.store.pairs)


@dataclass
class ClipInputs:
    """One clip's (N, ...) inputs, float32 unless noted. ``images``, ``prior``, ``flows`` and ``valid`` are
    tensors and dicts held in memory or, as :func:`load_workspace` gives them, lazy stores indexed the
    same way."""

    images: Tensor | FrameStore  # (N, 3, H, W) in [0, 1]
    prior: Tensor | FrameStore  # (N, 1, H, W) positive depth
    K: Tensor  # (N, 3, 3)
    world_from_cam: Tensor  # (N, 4, 4)
    flows: Mapping[tuple[int, int], Tensor] = field(default_factory=dict)  # (i, j) -> (H, W, 2)
    valid: Mapping[tuple[int, int], Tensor] = field(default_factory=dict)  # (i, j) -> (H, W) bool, not occluded
    dynamic_mask: Tensor | None = None  # (N, H, W) bool, ground truth's moving regions (evaluation)
    motion_mask: Tensor | None = None  # (N, H, W) bool, the masks L_static trusts; None = dynamic_mask
    gt_depth: np.ndarray | None = None  # (N, H, W) for evaluation only
    names: list[str] = field(default_factory=list)
    pair_store: PairStore | None = None  # behind flows and valid when they are lazy

    @property
    def frames(self) -> int:
        return self.images.shape[0]

    @property
    def lazy(self) -> bool:
        return isinstance(self.images, FrameStore) or self.pair_store is not None

    def to(self, device: torch.device) -> ClipInputs:
        """The same inputs with every tensor on ``device`` (self when already there)."""
        if self.K.device == device:
            return self
        pairs = self.pair_store.to(device) if self.pair_store is not None else None
        return replace(
            self, images=self.images.to(device), prior=self.prior.to(device), K=self.K.to(device),
            world_from_cam=self.world_from_cam.to(device),
            flows=pairs.flows if pairs else {k: v.to(device) for k, v in self.flows.items()},
            valid=pairs.valid if pairs else {k: v.to(device) for k, v in self.valid.items()},
            dynamic_mask=None if self.dynamic_mask is None else self.dynamic_mask.to(device),
            motion_mask=None if self.motion_mask is None else self.motion_mask.to(device), pair_store=pairs)

    def in_memory(self) -> ClipInputs:
        """The same inputs with every frame and pair read into memory (tensors and dicts)."""
        if not self.lazy:
            return self
        return replace(self, images=self.images[:], prior=self.prior[:],
                       flows={k: self.flows[k] for k in self.flows}, valid={k: self.valid[k] for k in self.valid},
                       pair_store=None)

    @property
    def size(self) -> tuple[int, int]:
        return tuple(self.images.shape[-2:])  # type: ignore[return-value]


def load_workspace(ws: Workspace, gaps: tuple[int, ...], gt: str | None = None, frames: range | None = None,
                   frame_cache_mb: float = FRAME_CACHE_MB, pair_cache_mb: float = PAIR_CACHE_MB) -> ClipInputs:
    """ClipInputs from a workspace whose scale stage has run, trimmed to the registered range of frames
    (and of those, ``frames`` alone: a segment of a long clip): the frames, the prior the training starts
    from, the scaled cameras, the flow of the training ``gaps`` (pixels in or landing in a burnt-in overlay
    not valid: the logo is not the scene), the motion masks L_static trusts and, with ``gt`` (a
    Sintel-layout folder), the ground truth to score against. Frames, priors and flow are read lazily
    into caches of the budgets given."""
    meta = json.loads((ws.frames_dir / "frames.json").read_text())
    names = [record["name"] for record in meta["frames"]]
    height, width = meta["size"]
    cams = cam_io.load_json(ws.scaled_cameras_file)
    keep = list(trained_range(cams))
    if frames is not None:
        keep = keep[frames.start:frames.stop]
    kept_names = [names[i] for i in keep]
    prior_folder = priors.starting_prior_folder(ws.root, kept_names)
    for path in (ws.frames_dir / f"{kept_names[0]}.png", prior_folder / f"{kept_names[0]}.npy"):
        if not path.is_file():
            raise MissingInput(f"{path}: missing; rerun the pipeline with `force={path.parent.name}`")

    def image(n: int) -> Tensor:
        pixels = np.array(read_image(ws.frames_dir / f"{kept_names[n]}.png"))  # a writable copy
        return torch.from_numpy(pixels).permute(2, 0, 1).float() / 255.0

    def prior(n: int) -> Tensor:
        return torch.from_numpy(np.load(prior_folder / f"{kept_names[n]}.npy")).float()[None]

    overlay = mask_io.read_overlay(ws.root)
    overlay = overlay if overlay is not None and overlay.any() else None
    folder = ws.flow_dir

    def pair(a: int, b: int) -> tuple[Tensor, Tensor]:
        flow, valid = flow_files.load_flow(folder, keep[a], keep[b])  # type: ignore[misc]
        if overlay is not None:
            valid = valid & ~overlay & ~_lands_in(flow, overlay)  # the logo is not the scene
        return torch.from_numpy(flow), torch.from_numpy(valid)

    available = [(a, a + k) for k in gaps for a in range(len(keep) - k)
                 if flow_files.pair_path(folder, keep[a], keep[a + k]).is_file()]
    if not available:
        raise UsageError(f"{folder}: no flow for the training gaps {gaps}")
    store = PairStore(available, pair, pair_cache_mb)
    inputs = ClipInputs(images=FrameStore(image, len(keep), (3, height, width), frame_cache_mb),
                        prior=FrameStore(prior, len(keep), (1, height, width), frame_cache_mb),
                        K=torch.from_numpy(cams.K[keep]).float(),
                        world_from_cam=torch.from_numpy(cams.world_from_cam[keep]).float(),
                        flows=store.flows, valid=store.valid, names=kept_names, pair_store=store)
    masks = mask_io.final_masks(ws.root, kept_names)
    if gt:
        gt_depth, gt_masks = load_ground_truth(Path(gt), meta, keep, (height, width))
        inputs.gt_depth = gt_depth
        inputs.dynamic_mask = torch.from_numpy(gt_masks) if gt_masks is not None else None
    if masks is not None:  # L_static trusts the masks the pipeline computed or was given, not --gt's
        inputs.motion_mask = torch.from_numpy(masks)
    return inputs


def trained_range(cams: cam_io.Cameras) -> range:
    """The frames a run trains on: the cameras' registered range (cameras.json's trim), else all of them."""
    return range(*cams.extra.get("trim", [0, len(cams.K)]))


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
        raise MissingInput(f"`gt={folder}`: no depth/*.dpt files (a Sintel-layout folder)")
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
