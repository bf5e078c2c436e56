"""Typed configuration of the test-time training, and the named presets.

Every field is documented here; ``--set key=value`` on the command line overrides any of them.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from dynadepth.io.errors import UsageError
from dynadepth.runtime import parse_precision


@dataclass
class DepthSettings:
    """The depth model and its learning rates."""
    model: str = "residual"
    """Depth model: residual (a CNN correction over a fixed prior, with one log-scale per frame) or
    finetune (a single-frame network's own weights fine-tuned, as in the paper)."""
    residual_width: int = 32
    """Channels of the residual depth CNN (and of the small stand-in network of ``finetune``)."""
    deformation_grid: tuple[int, ...] = (24, 42)
    """Rows, cols of the residual model's per-frame log-depth deformation grid; 0,0 disables it
    (was 6,10: too coarse for a prior's distortion of 2-4 cycles across the frame; README, Presets)."""
    detail_kernel: int = 5
    """Side of the residual model's zero-sum filter on the log prior (how much of the prior's pixel-scale
    detail, e.g. its per-pixel noise, to keep; learned at lr_scale); 0 disables it."""
    detail_edge_sigma: float = 0.0
    """> 0: the detail filter is gated off where the log prior bends (depth edges), weight exp(-(L/sigma)^2)
    with L its Laplacian after a 3x3 mean; 0 = no gate (fast: 0.02, README, Presets)."""
    prior_fit_steps: int = 300
    """``finetune`` on synthetic data: steps fitting the stand-in network to the prior first."""
    lr_depth: float = 1e-6
    """Adam learning rate of the depth model (paper: 1e-6 MiDaS-like init, 1e-5 MC-like init)."""
    lr_scale: float = 0.0
    """Learning rate of the residual model's per-frame log-scales, deformation grids and detail filter; 0 = lr_depth."""
    finetune_scales: bool = False
    """``finetune``: also learn one log-scale per frame on top of the network (at lr_scale)."""


@dataclass
class MotionSettings:
    """The motion model (scene flow) and its learning rate."""
    model: str = "mlp"
    """Motion model: mlp (the method), analytic (Sec. 5.1 baseline), static (zero scene flow, CVD-style)."""
    mlp_output_scale: float = 0.01
    """The MLP's output times this is scene flow in normalised scene units (official code: 1/100)."""
    mlp_width: int = 256
    """Width of the MLP's four hidden layers (paper: 256). The MLP is about half of a training step on a
    CPU; 128 made the demo's method run 2.1x faster in fp32 on a CPU dispatching as AVX2 (docs/usage.md, "Speed")."""
    lr_mlp: float = 1e-3
    """Adam learning rate of the scene-flow MLP (paper: 1e-3)."""


@dataclass
class LossSettings:
    """The loss terms' weights and forms (paper Sec. 3.3; L_anchor is not in the paper)."""
    alpha: float = 0.1
    """Weight of L_disp."""
    disparity_form: str = "disparity"
    """L_disp as the paper writes it (``disparity``: |1/D_{i->j} - 1/D_j|) or scale-free (``log``:
    |log D_{i->j} - log D_j| times radius / the prior's median depth)."""
    beta: float = 1.0
    """Weight of L_prior (constant velocity); 0 disables it (ablation 'w/o L_prior')."""
    prior_robust: float = 0.0
    """> 0: L_prior charges each pixel's residual r (normalised units) as c log(1 + r / c), c this: the paper's L1
    for small residuals (the static scene, noise), a pull that fades as c / r for large ones (an object's
    real acceleration, a bounce); 0 = L1 (the paper)."""
    gamma: float = 100.0
    """Weight of L_static, used only with static masks."""
    anchor: float = 0.0
    """Weight of L_anchor (not in the paper): on the motion masks' moving pixels, the squared difference
    between the depth model's log correction of the prior and its median over the frame's static pixels.
    What flow and cameras cannot determine (a moving object's distance along its rays) then stays where
    the prior put it; 0 disables it."""
    anchor_form: str = "l1"
    """L_anchor's penalty of a moving pixel's deviation d: l1 (sqrt(d^2 + 0.02^2) - 0.02, a constant pull)
    or l2 (d^2, which also blocks the large corrections an observable motion calls for)."""
    static_mask: bool = False
    """Use the motion masks' static regions for L_static (the paper's 'w/ mask')."""
    observability_gate: str = "none"
    """none; anchor: L_anchor only on the moving objects whose distance the flow and cameras do not fix
    (a constant-velocity fit of their tracks misses the rays or is free along them,
    :mod:`dynadepth.optimize.observability`); anchor+prior: and L_prior off on those objects too."""


@dataclass
class ScheduleSettings:
    """What is scored when: epochs, pairs, windows, pixels, the learning-rate decay, the seed."""
    warmup_epochs: int = 5
    """Epochs training only the scene-flow MLP, depth frozen, beta = 0 (paper: 5)."""
    joint_epochs: int = 20
    """Epochs training both networks (paper: 20)."""
    pairs_per_epoch: int = 2000
    """Frame pairs scored per epoch (as the paper's official code, whatever the clip length, unless
    ``pairs_per_frame`` asks for more)."""
    pairs_per_frame: float = 0.0
    """> 0: an epoch scores at least this many pairs per frame of the clip (or of a segment:
    ``segment_frames``), pairs_per_epoch being the floor for short clips: every frame of a long clip is
    visited as often as in a short one and the time grows linearly with the length; 0 = pairs_per_epoch
    whatever the length."""
    segment_frames: int = 0
    """> 0: a clip longer than this is optimised in overlapping segments of about this many frames, each
    with its own depth corrections and scene-flow MLP (whose time encoding then spans a segment, not the
    whole clip), their depth and scene flow cross-faded over the overlap; 0 = one segment."""
    segment_overlap: int = 16
    """Frames two neighbouring segments share (at least the longest gap, so that pairs across the seam
    are scored in both); the cross-fade runs over them."""
    gaps: tuple[int, ...] = (1, 2, 4, 6, 8)
    """Frame gaps k of the pairs (i, i + k)."""
    window: int = 9
    """Frames per batch window: depth is computed once per frame and every pair inside is scored."""
    even_windows: bool = True
    """Draw window starts over [1 - window, frames - 1] and move them inside the clip, so that the first
    and last frames lie in windows as often as the middle ones (and gap-1 pairs are scored about equally
    often everywhere, as the paper's pass over all pairs); False: starts uniform over the clip, where the
    end frames lie in 1/window as many windows as the middle ones."""
    one_pair_per_step: bool = False
    """Score one random pair per step instead of a window (the slow baseline of the batching benchmark)."""
    pixels: int = 0
    """Pixels sampled per anchor frame for the losses; 0 = every pixel (dense, the paper)."""
    final_lr_fraction: float = 1.0
    """Learning rates decay on a cosine over the joint phase to this fraction; 1 = constant (the paper)."""
    seed: int = 0
    """Seeds the networks' initialisation and the pair and pixel sampling."""


@dataclass
class RuntimeSettings:
    """Where and how a run executes, not what it computes: not part of its identity (precision changes
    the result only at the level of rounding: tests/test_runtime.py)."""
    bf16: str = "auto"
    """bf16 autocast for the scene-flow MLP: auto (measured per machine at start-up and cached:
    dynadepth.runtime; on CUDA, when the GPU supports bf16), true, false. bf16 is 2.5-4.5x faster on CPUs
    with AMX / AVX512-BF16 and 16-18x slower on AVX2-only CPUs; the gradients agree (cosine >= 0.999)."""
    bf16_depth: str = "auto"
    """bf16 autocast for the depth model (residual or fine-tuned): auto, true, false, as ``bf16`` (the
    residual model 1.6-1.9x faster on AMX CPUs, depth within 0.3% of fp32)."""
    device: str = "auto"
    """Where to train: auto (CUDA when available, else CPU), cpu, cuda, cuda:1, ..."""
    checkpoint_minutes: float = 3.0
    """Write a checkpoint at least this often (and at the end)."""


@dataclass
class TrainConfig:
    """Test-time training of the depth model and the motion model (paper Sec. 3.3-4), in five sections.

    A field is read as ``config.losses.alpha``; ``--set``, the presets and :func:`make_config` name it by
    its flat name (``alpha``; ``motion`` and ``depth_model`` for the two ``model`` fields) or as
    ``section.field``. :meth:`identity` (every section but ``runtime``) is the run's identity.
    """

    depth: DepthSettings = field(default_factory=DepthSettings)
    motion: MotionSettings = field(default_factory=MotionSettings)
    losses: LossSettings = field(default_factory=LossSettings)
    schedule: ScheduleSettings = field(default_factory=ScheduleSettings)
    runtime: RuntimeSettings = field(default_factory=RuntimeSettings)

    def __post_init__(self) -> None:
        runtime, depth, losses = self.runtime, self.depth, self.losses
        runtime.bf16 = parse_precision(runtime.bf16, "bf16")
        runtime.bf16_depth = parse_precision(runtime.bf16_depth, "bf16_depth")
        if not (isinstance(self.motion.mlp_width, int) and self.motion.mlp_width >= 8):
            raise UsageError(f"mlp_width={self.motion.mlp_width!r}: use a whole number of at least 8 (paper: 256)")
        if losses.anchor_form not in ("l1", "l2"):
            raise UsageError(f"anchor_form={losses.anchor_form!r}: use l1 or l2")
        if losses.observability_gate not in ("none", "anchor", "anchor+prior"):
            raise UsageError(f"observability_gate={losses.observability_gate!r}: use none, anchor or anchor+prior")
        if losses.disparity_form not in ("disparity", "log"):
            raise UsageError(f"disparity_form={losses.disparity_form!r}: use disparity (the paper's L_disp) or log")
        if depth.detail_kernel < 0 or (depth.detail_kernel and depth.detail_kernel % 2 == 0):
            raise UsageError(f"detail_kernel={depth.detail_kernel}: use an odd size (3, 5, ...) or 0 to disable it")
        if depth.detail_edge_sigma < 0:
            raise UsageError(f"detail_edge_sigma={depth.detail_edge_sigma}: a positive value (0.01) or 0 (no gate)")

    @classmethod
    def from_flat(cls, values: dict) -> TrainConfig:
        """A config from flat names (or section.field), every other field at its default."""
        parts: dict[str, dict] = {section: {} for section in SECTIONS}
        for key, value in values.items():
            try:
                section, leaf = locate(key)
            except KeyError:
                raise TypeError(f"unknown config field {key!r}") from None
            parts[section][leaf] = value
        return cls(**{section: SECTIONS[section](**fields) for section, fields in parts.items()})

    def replace(self, **values) -> TrainConfig:
        """A copy with the fields named (flat names or section.field) changed."""
        return TrainConfig.from_flat(self.to_dict() | {flat_name(*locate(k)): v for k, v in values.items()})

    def total_steps(self, learned_motion: bool = True) -> int:
        """Steps of the whole training: the warm-up (:meth:`warmup_steps`) and the joint epochs."""
        return self.warmup_steps(learned_motion) + self.schedule.joint_epochs * self.steps_per_epoch

    def warmup_steps(self, learned_motion: bool = True) -> int:
        """Steps that train a learned motion model alone first (none for a motion model without parameters:
        the trainer passes its model's ``learned``)."""
        return self.schedule.warmup_epochs * self.steps_per_epoch if learned_motion else 0

    @property
    def steps_per_epoch(self) -> int:
        schedule = self.schedule
        if schedule.one_pair_per_step:
            return schedule.pairs_per_epoch
        pairs_per_window = sum(max(schedule.window - k, 0) for k in schedule.gaps)
        return max(1, round(schedule.pairs_per_epoch / max(pairs_per_window, 1)))

    def for_clip(self, frames: int) -> TrainConfig:
        """The config a clip (or segment) of ``frames`` frames trains with as one segment: ``pairs_per_frame``
        turned into pairs_per_epoch (the larger of the two) and the segment fields, which change nothing
        for it, at their neutral values. Self for a clip that runs in segments (each resolves its own).
        Idempotent."""
        schedule = self.schedule
        if 0 < schedule.segment_frames < frames:
            return self
        pairs = max(schedule.pairs_per_epoch, math.ceil(schedule.pairs_per_frame * frames))
        neutral = {k: v for k, v in NEUTRAL.items() if self.to_dict()[k] != v}
        return self.replace(pairs_per_epoch=pairs, **neutral) if neutral or pairs != schedule.pairs_per_epoch else self

    def to_dict(self) -> dict:
        """Every field by its flat name (tuples as lists): what checkpoints and metrics.json record."""
        out = {}
        for section in SECTIONS:
            for name, value in dataclasses.asdict(getattr(self, section)).items():
                out[flat_name(section, name)] = list(value) if isinstance(value, tuple) else value
        return out

    def identity(self) -> dict:
        """The fields that decide the result: to_dict() without the runtime section (where and how a run
        executes). The optimize stage's fingerprint and the checkpoint check use it, so a run moved to
        another device, saved more often or run in another precision continues instead of starting over."""
        return identity_of(self.to_dict())


SECTIONS = {"depth": DepthSettings, "motion": MotionSettings, "losses": LossSettings, "schedule": ScheduleSettings,
            "runtime": RuntimeSettings}
"""TrainConfig's sections, by attribute name."""

_FLAT_ALIASES = {"motion": ("motion", "model"), "depth_model": ("depth", "model")}
_FLAT_NAMES = {place: name for name, place in _FLAT_ALIASES.items()}
_LEAVES = {f.name: section for section, cls in SECTIONS.items() for f in dataclasses.fields(cls)
           if f.name != "model"}


def identity_of(flat: dict) -> dict:
    """The identity part of a flat config dict (TrainConfig.to_dict(), or a checkpoint's record of one)."""
    left_out = NEUTRAL | UNCHANGED
    return {k: v for k, v in flat.items() if k not in RUNTIME_FIELDS and not (k in left_out and v == left_out[k])}


def locate(key: str) -> tuple[str, str]:
    """(section, field) of a flat name (``alpha``, ``motion``) or of ``section.field``; KeyError if none."""
    if "." in key:
        section, _, leaf = key.partition(".")
        if section in SECTIONS and leaf in {f.name for f in dataclasses.fields(SECTIONS[section])}:
            return section, leaf
        raise KeyError(key)
    if key in _FLAT_ALIASES:
        return _FLAT_ALIASES[key]
    if key in _LEAVES:
        return _LEAVES[key], key
    raise KeyError(key)


def flat_name(section: str, leaf: str) -> str:
    """The flat name of a field (``motion`` for motion.model, ``depth_model`` for depth.model)."""
    return _FLAT_NAMES.get((section, leaf), leaf)


def _field(key: str) -> dataclasses.Field:
    section, leaf = locate(key)
    return next(f for f in dataclasses.fields(SECTIONS[section]) if f.name == leaf)


NEUTRAL = {"pairs_per_frame": 0.0, "segment_frames": 0, "segment_overlap": 16}
"""Fields left out of a config's identity at these values, where they change nothing: runs made before
the fields existed keep their fingerprints and checkpoints."""

UNCHANGED = {"mlp_width": 256, "finetune_scales": False}
"""Fields added later, left out of a config's identity at the value every run had before they existed,
so that those runs keep their fingerprints (unlike NEUTRAL's, a clip's config keeps them as set)."""

RUNTIME_FIELDS = tuple(flat_name("runtime", f.name) for f in dataclasses.fields(RuntimeSettings))
"""Flat names of the runtime section's fields."""


PRESETS: dict[str, dict] = {
    # The paper's schedule and hyperparameters exactly (Sec. 4): dense losses, 5 + 20 epochs.
    "paper": {},
    # What runs well on 2 CPU cores: sampled pixels, fewer pairs, a faster depth learning rate (the
    # residual CNN and per-frame scales start at the prior, not at pretrained weights), 24 joint epochs
    # with the rates decaying to 5% (at a constant rate the error stalls at
    # the optimiser's noise floor), and beta = 1000: in our units (L_2D in pixels, L_prior in the
    # normalised scene) beta = 1 leaves L_prior at ~1e-4 of L_2D; 1000 measured best on room and cube;
    # L_disp in its scale-free log form (no pull of moving objects toward the far end), and the detail
    # filter gated off at the prior's depth edges (sharper outlines, same planes) (README, "Presets").
    # An epoch scores 10 pairs per frame of the clip, at least 600 (clips up to 60 frames: as before),
    # and a clip longer than 150 frames runs in segments of 150 sharing 16 (README, "Long videos").
    "fast": {"warmup_epochs": 4, "joint_epochs": 24, "pairs_per_epoch": 600, "pairs_per_frame": 10.0,
             "segment_frames": 150, "pixels": 768,
             "lr_depth": 6e-4, "lr_scale": 6e-3, "final_lr_fraction": 0.05,
             "beta": 1000.0, "disparity_form": "log", "detail_edge_sigma": 0.02},
    # CI: a few steps on a tiny clip, in fp32 (nothing measured at start-up).
    "smoke": {"warmup_epochs": 1, "joint_epochs": 1, "pairs_per_epoch": 48, "pixels": 128,
              "lr_depth": 1e-4, "residual_width": 8, "prior_fit_steps": 30, "bf16": "false", "bf16_depth": "false"},
}


CAMERA_MOTION_ADJUSTMENTS: dict[str, dict] = {
    # A camera that only turns gives no parallax: nothing but the prior says how far a moving object is,
    # and the scene-flow MLP absorbs any distance, so the objects drift. L_anchor (l2) keeps them at the
    # prior's depth relative to their corrected surroundings. Synthetic pan, seed 0 (Benchmarks,
    # bench_pan.py): L1 rel Full / Dynamic 0.196 / 0.656 without it, 0.136 / 0.087 with it; prior 0.265 / 0.264.
    "rotating": {"anchor": 1.0, "anchor_form": "l2"},
    "static": {"anchor": 1.0, "anchor_form": "l2"},
}
"""Fields every preset changes when the cameras come from the rotation path (a rotating or static camera,
prepare/rotation.py), unless set by hand (--set)."""


ESTIMATED_FLOW_ADJUSTMENTS: dict[str, dict] = {
    # A 24 x 42 grid has cells of 10 pixels at 448 wide: each frame's grid then follows an estimated flow's
    # errors, which are correlated over a DIS patch, and the depth of plain surfaces turns blotchy (lady-running
    # with DIS: log depth's noise on 8-pixel blocks 0.083 against the prior's 0.041, 0.042 with 6 x 10; the
    # temporal alignment error 0.333 against 0.282; docs/experiments.md, "Blotches on real footage").
    # With exact flow the fine grid removes more of the prior's per-frame distortion, so it stays there.
    "paper": {"deformation_grid": (6, 10)},
    "fast": {"deformation_grid": (6, 10)},
}
"""Fields a preset changes when the flow is estimated (any --flow but gt), unless set by hand (--set)."""


def _adjusted(config: TrainConfig, fields: dict, keep: tuple[str, ...]) -> tuple[TrainConfig, dict]:
    """``config`` with ``fields`` applied except those in ``keep``, and what changed (tuples compared as
    to_dict() holds them, lists)."""
    current = config.to_dict()
    changes = {k: v for k, v in fields.items()
               if k not in keep and current[k] != (list(v) if isinstance(v, tuple) else v)}
    return (config.replace(**changes) if changes else config), changes


def estimated_flow_adjustment(config: TrainConfig, preset: str, keep: tuple[str, ...] = ()) -> tuple[TrainConfig,
                                                                                                      dict]:
    """``config`` with ESTIMATED_FLOW_ADJUSTMENTS[preset] applied to the fields not in ``keep``, and what changed."""
    return _adjusted(config, ESTIMATED_FLOW_ADJUSTMENTS.get(preset, {}), keep)


def camera_motion_adjustment(config: TrainConfig, kind: str, keep: tuple[str, ...] = ()) -> tuple[TrainConfig, dict]:
    """``config`` with CAMERA_MOTION_ADJUSTMENTS[kind] applied to the fields not in ``keep``, and what changed."""
    return _adjusted(config, CAMERA_MOTION_ADJUSTMENTS.get(kind, {}), keep)


def make_config(preset: str = "fast", overrides: list[str] | None = None, adjustments: dict | None = None,
                model_adjustments: dict[str, dict] | None = None, **fields) -> TrainConfig:
    """The preset's config, then ``adjustments`` (what the preset changes for the run's kind of prior), then
    ``fields``, then ``key=value`` strings (as --set gives them), then ``model_adjustments`` of the depth
    model chosen (depth model name -> fields), except the fields set by hand. A run resolves its config
    through :mod:`dynadepth.optimize.train_config`, which takes the adjustments from the registries."""
    if preset not in PRESETS:
        raise UsageError(f"unknown preset {preset!r}; presets: {', '.join(PRESETS)}")
    values = dict(PRESETS[preset]) | (adjustments or {}) | fields
    chosen = set(fields)
    for item in overrides or []:
        key, sep, text = item.partition("=")
        try:
            spec = _field(key)
        except KeyError:
            spec = None
        if not sep or spec is None:
            names = ", ".join(TrainConfig().to_dict())
            raise UsageError(f"`set={item!r}`: expected key=value with key one of {names} (or section.field)") from None
        values[flat_name(*locate(key))] = _parse(key, text, spec)
        chosen.add(flat_name(*locate(key)))
    model = values.get("depth_model", DepthSettings.model)
    values |= {k: v for k, v in (model_adjustments or {}).get(model, {}).items() if k not in chosen}
    return TrainConfig.from_flat(values)


def _parse(key: str, text: str, spec: dataclasses.Field) -> object:
    kind = spec.type if isinstance(spec.type, str) else spec.type.__name__
    try:
        if kind == "bool":
            if text.lower() not in ("1", "0", "true", "false", "yes", "no"):
                raise UsageError(text)
            return text.lower() in ("1", "true", "yes")
        if kind == "int":
            return int(text)
        if kind == "float":
            return float(text)
        if kind.startswith("tuple"):
            return tuple(int(x) for x in text.split(","))
        return text
    except ValueError:
        raise UsageError(f"`set={key}={text}`: not a valid {kind}") from None


__all__ = ["CAMERA_MOTION_ADJUSTMENTS", "PRESETS", "RUNTIME_FIELDS", "SECTIONS", "DepthSettings",
           "LossSettings", "MotionSettings", "RuntimeSettings", "ScheduleSettings", "TrainConfig",
           "camera_motion_adjustment", "flat_name", "locate", "make_config"]
