"""What every stage shares: the run's options (:class:`RunOptions`), the state of one run (:class:`Run`)
and the shape of a stage (:class:`Stage`).

A stage is a function of (workspace, settings) -> outputs on disk plus a fingerprint: ``settings(run)``
are its own parameters (fingerprinted with the stages it reads, ``after(run)``), ``compute(run)``
writes its outputs into the workspace. The orchestrator (:mod:`dynadepth.pipeline`) orders the stages
and handles --until / --force; a stage decides everything else.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from dynadepth.config import TrainConfig
from dynadepth.optimize.train_config import trained_config
from dynadepth.prepare import cameras as cam_io
from dynadepth.prepare import priors
from dynadepth.prepare.camera_sources import CameraSource, parse_cameras
from dynadepth.prepare.flow_estimators import FlowSpec, parse_flow
from dynadepth.prepare.frames import Selection, load_frames
from dynadepth.prepare.workspace import Workspace
from dynadepth.runtime import resolve_device

log = logging.getLogger(__name__)

MASK_GAPS = (1, 2, 4, 8)
"""Flow gaps the motion masks and the focal self-calibration read (computed whatever the training gaps)."""


@dataclass
class RunOptions:
    """Where each pre-processing input comes from; None = the default for the kind of input."""

    cameras: str | None = None  # sfm | gt | FILE; default gt for Sintel-layout input, else sfm
    intrinsics: str | None = None  # fx,fy,cx,cy in the input's own pixels
    masks: str | None = None  # a folder of masks, white = moving; default: automatic
    flow: str | None = None  # dis | raft[-small][:FILE] | gmflow:FILE | gt; default gt for Sintel-layout, else dis
    flow_size: int | None = None  # gmflow: short side it runs at (default dynadepth.model.gmflow.MIN_SIDE)
    flow_refine: str = "auto"  # auto | dis | none: what refines a learned flow (prepare.flow.refinement)
    prior: str | None = None  # see dynadepth.prepare.priors; default simulated for Sintel-layout, else hf:...
    prior_kind: str | None = None  # depth | disparity: what folder:DIR files or an onnx model give (default depth)
    prior_size: int | None = None  # onnx: short side of a model with dynamic input size
    prior_normalize: str | None = None  # onnx: none | imagenet (default: the model's metadata, else none)
    prior_alignment: str = "auto"  # auto | scale | scale-shift (prepare/scale.py): relative priors get scale-shift
    gt: str | None = None  # Sintel-layout folder to score against; default: the input when it has depth/
    score_scene_flow: bool = True  # with gt and its cameras: the scene flow against exact_scene_flow/ too
    selection: Selection = field(default_factory=Selection)
    refine_cameras: bool = True  # bundle-adjust SfM poses with the flow's dense tracks (prepare/refine.py)
    camera_motion: str = "auto"  # auto | translating | rotating (prepare/camera_motion.py)
    overlay_mask: str = "auto"  # auto | none | FILE: burnt-in logos and borders (prepare/camera_motion.py)
    fields_set: tuple[str, ...] = ()  # TrainConfig fields set by hand (--set): no automatic adjustment changes them
    until: str | None = None
    force: str | None = None


@dataclass
class ResolvedOptions(RunOptions):
    """RunOptions with every default filled in for the kind of input (:func:`dynadepth.pipeline.resolve_options`):
    what the stages read."""

    cameras: str = ""
    flow: str = ""
    prior: str = ""

    @cached_property
    def camera_spec(self) -> tuple[CameraSource, str | None]:
        """--cameras parsed once: its source and argument (prepare.camera_sources)."""
        return parse_cameras(self.cameras)

    @cached_property
    def flow_spec(self) -> FlowSpec:
        """--flow parsed once (prepare.flow_estimators)."""
        return parse_flow(self.flow)

    @cached_property
    def prior_spec(self) -> tuple[priors.PriorKind, str | None]:
        """--prior parsed once: its kind and argument (prepare.priors)."""
        return priors.parse_prior(self.prior)


@dataclass
class Run:
    """One run of the pipeline: where it reads and writes, its resolved options and training config, and
    what the stages read from the workspace (loaded once, when first asked for)."""

    ws: Workspace
    source: Path
    options: ResolvedOptions
    config: TrainConfig
    preset: str = "fast"
    require_checkpoint: bool = False
    start: float = field(default_factory=time.perf_counter)
    metrics: dict | None = None  # set by the optimize stage when it ran

    @cached_property
    def meta(self) -> dict:
        """WS/frames/frames.json."""
        return json.loads((self.ws.frames_dir / "frames.json").read_text())

    @cached_property
    def _frames(self) -> tuple[np.ndarray, list[str]]:
        return load_frames(self.ws.frames_dir)

    @property
    def frames(self) -> np.ndarray:
        """(N, H, W, 3) uint8, the working frames."""
        return self._frames[0]

    @property
    def names(self) -> list[str]:
        return self._frames[1]

    @property
    def size(self) -> tuple[int, int]:
        return tuple(self.meta["size"])

    @property
    def sources(self) -> list[int]:
        """Each working frame's index in the input (frames.json's source_index)."""
        return [record["source_index"] for record in self.meta["frames"]]

    @cached_property
    def gaps(self) -> tuple[int, ...]:
        """The flow gaps computed: the training's and the masks'."""
        return tuple(sorted(set(self.config.schedule.gaps) | set(MASK_GAPS)))

    @cached_property
    def device(self) -> str:
        """Flow, prior and training networks run on one device."""
        return str(resolve_device(self.config.runtime.device))

    @cached_property
    def train_config(self) -> TrainConfig:
        """The config the optimize stage fingerprints and trains with: ``config`` resolved for the cameras and
        the clip's length (:func:`dynadepth.optimize.train_config.trained_config`); read once the cameras exist."""
        return trained_config(self.config, cam_io.load_json(self.ws.scaled_cameras_file), self.options.fields_set,
                              self.options.flow, self.preset)

    @property
    def prior_after_cameras(self) -> bool:
        """The sfm prior densifies the cameras' points, so its stage runs after the cameras stage."""
        return self.options.prior_spec[0].after_cameras

    @cached_property
    def K_hint(self) -> np.ndarray | None:
        """--intrinsics rescaled from the input's resolution to the working one, or None."""
        K = cam_io.parse_intrinsics(self.options.intrinsics)
        if K is None:
            return None
        (H, W), (h, w) = self.meta["original_size"], self.meta["size"]
        probe = cam_io.Cameras(K[None], np.eye(4)[None], ["x"], W, H)
        return probe.resized(h, w).K[0]


@dataclass(frozen=True)
class Stage:
    """A stage: its name in WS/stages.json, its fingerprinted settings, the stages it reads, what it writes."""

    name: str
    settings: Callable[[Run], dict]
    after: Callable[[Run], tuple[str, ...]]
    compute: Callable[[Run], None]
    version: int | None = None  # bumped when what the stage computes changes: workspaces then recompute it
    notes: Callable[[Run], dict] | None = None  # recorded beside the settings, not fingerprinted

    def fingerprinted(self, run: Run) -> dict:
        """The settings recorded and fingerprinted in WS/stages.json: the stage's own, and its version."""
        return self.settings(run) | ({"version": self.version} if self.version is not None else {})
