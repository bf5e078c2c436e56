"""Flow estimators: the :class:`FlowEstimator` protocol, its adapters, and the registry ``--flow`` reads.

An estimator takes pairs of frames (uint8 RGB, one size) and gives the flow of each both ways, in
pixels, (H, W, 2) x then y; ``batch`` pairs a call, on its ``device``; ``side_by_side`` ones (DIS) run one
pair per CPU thread, each thread with its own :meth:`clone`. The adapters: ``dis`` (OpenCV DIS refined to
full resolution, the CPU default; ``dis-medium`` OpenCV's MEDIUM preset), ``raft`` / ``raft-small``
(torchvision RAFT, its standard weights or ``raft:FILE``), ``gmflow:FILE`` (GMFlow with refinement,
:mod:`dynadepth.model.gmflow`, both directions of a pair in one pass), and ``gt`` (read from a
Sintel-layout input, not estimated).

Each is a :class:`FlowKind` in :data:`FLOWS`, which says once what the CLI, the checks before any stage,
the flow stage's fingerprint and its default refinement need: adding an estimator is its adapter and one
:func:`register_flow` call.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Protocol

import cv2
import numpy as np
import torch

from dynadepth.io.errors import CannotRun, FormatError, MissingInput, UsageError
from dynadepth.model.gmflow import MIN_SIDE, WEIGHTS_HELP, GMFlowEstimator


class FlowEstimator(Protocol):
    """Pairs of frames in, each pair's forward and backward flow out."""

    name: str
    batch: int  # pairs per call of both()
    side_by_side: bool  # several instances (clone()) on one CPU thread each beat one instance on all

    def both(self, firsts: list[np.ndarray], seconds: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
        """[(flow a -> b, flow b -> a)] for the pairs (firsts[k], seconds[k])."""
        ...


class Cloneable(FlowEstimator, Protocol):
    """A ``side_by_side`` estimator: each CPU thread gets its own instance."""

    def clone(self) -> FlowEstimator:
        ...


class DISFlow:
    """OpenCV's DIS optical flow on grayscale frames.

    ``fine`` (the default, ``--flow dis``): OpenCV's MEDIUM preset refined down to full resolution
    (finest scale 0, 8 px patches every 4 px, 25 gradient-descent and 5 variational iterations).
    Measured on the synthetic room (128x224, gaps 1-8, against exact flow): median endpoint error
    0.05 px static / 0.14 px moving vs 0.10 / 0.43 for MEDIUM, at 9 vs 4 ms a pair.
    ``medium`` (``--flow dis-medium``): OpenCV's preset as it is.
    """

    device = "cpu"
    batch = 1
    side_by_side = True  # one pair per CPU thread, each thread its own instance (DIS parallelises little itself)

    def __init__(self, quality: str = "fine") -> None:
        self.name = "dis" if quality == "fine" else f"dis-{quality}"
        self.quality = quality
        self.dis = cv2.DISOpticalFlow.create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
        if quality == "fine":
            self.dis.setFinestScale(0)
            self.dis.setPatchSize(8)
            self.dis.setPatchStride(4)
            self.dis.setGradientDescentIterations(25)
            self.dis.setVariationalRefinementIterations(5)

    def __call__(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        ga, gb = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in (a, b))
        return self.dis.calc(ga, gb, None)  # type: ignore[call-overload]  # OpenCV's stub wants a flow array

    def both(self, firsts: list[np.ndarray], seconds: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
        return [(self(a, b), self(b, a)) for a, b in zip(firsts, seconds, strict=True)]

    def clone(self) -> DISFlow:
        return DISFlow(self.quality)


RAFT_WEIGHTS_HELP = ("download the torchvision RAFT weights once where there is internet "
                     "(python -c 'import torchvision; torchvision.models.optical_flow.raft_large(weights=\"DEFAULT\")' "
                     "fills ~/.cache/torch/hub/checkpoints), pass a weights file with `flow=raft:FILE`, "
                     "or use `flow=dis`, which needs no weights")


class RAFTFlow:
    """torchvision RAFT (large or small), from its standard weights or a state-dict file."""

    batch = 1
    side_by_side = False

    def __init__(self, variant: str = "large", weights_file: str | Path | None = None,
                 device: str = "cpu", updates: int = 12) -> None:
        from torchvision.models import optical_flow as of

        builder = {"large": of.raft_large, "small": of.raft_small}[variant]
        self.name = f"raft-{variant}"
        if weights_file is not None:
            path = Path(weights_file)
            if not path.is_file():
                raise MissingInput(f"{path}: no such RAFT weights file ({RAFT_WEIGHTS_HELP})")
            model = builder(weights=None)
            try:
                state = torch.load(path, map_location="cpu", weights_only=True)
                model.load_state_dict(state.get("state_dict", state) if isinstance(state, dict) else state)
            except Exception as exc:  # torch raises pickle, runtime and key errors for a wrong file
                raise FormatError(path, f"not a RAFT-{variant} state dict ({str(exc)[:200]})",
                                  "use raft:FILE for raft_large weights and raft-small:FILE for raft_small") from exc
        else:
            try:
                model = builder(weights="DEFAULT", progress=False)
            except (OSError, RuntimeError) as exc:  # URLError is an OSError
                raise CannotRun(f"RAFT-{variant}: cannot get the pretrained weights ({exc}); "
                                   f"{RAFT_WEIGHTS_HELP}") from exc
        self.model = model.eval().to(device)
        self.device = device
        self.updates = updates

    @torch.no_grad()
    def __call__(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        h, w = a.shape[:2]
        # RAFT needs sides that are multiples of 8 and at least 128: pad by edge replication, crop after.
        ph, pw = max(128, -(-h // 8) * 8) - h, max(128, -(-w // 8) * 8) - w

        def prep(x: np.ndarray) -> torch.Tensor:
            t = torch.from_numpy(x).permute(2, 0, 1)[None].float().to(self.device) / 127.5 - 1.0
            return torch.nn.functional.pad(t, (0, pw, 0, ph), mode="replicate") if ph or pw else t

        flows = self.model(prep(a), prep(b), num_flow_updates=self.updates)
        return flows[-1][0, :, :h, :w].permute(1, 2, 0).cpu().numpy()

    def both(self, firsts: list[np.ndarray], seconds: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
        return [(self(a, b), self(b, a)) for a, b in zip(firsts, seconds, strict=True)]


def raft_weights_file(variant: str) -> Path | None:
    """torchvision's RAFT weights (``large`` or ``small``) in the torch hub cache (what ``--flow raft`` and
    ``raft-small`` load without a FILE), or None when they are not there."""
    from torchvision.models import optical_flow as of

    weights = {"large": of.Raft_Large_Weights.DEFAULT, "small": of.Raft_Small_Weights.DEFAULT}[variant]
    path = Path(torch.hub.get_dir()) / "checkpoints" / weights.url.rsplit("/", 1)[-1]
    return path if path.is_file() else None


Weights = Literal["none", "optional", "required"]


@dataclass(frozen=True)
class FlowKind:
    """One ``--flow`` choice: what a caller needs to know of it without building it."""

    name: str  # what --flow starts with (before any ':ARG')
    syntax: str  # as the help writes it, e.g. "raft[:FILE]"
    build: Callable[[str | None, str, int | None], FlowEstimator] | None  # (arg, device, size); None: read from input
    weights: Weights = "none"  # whether ':ARG' names a weights file
    weights_help: str = ""  # where the weights come from, for the errors
    learned: bool = False  # a network's flow: refined by DIS unless --flow-refine none
    settings: Callable[[str | None, int | None], dict] = field(default=lambda arg, size: {})
    """What else the flow stage's fingerprint holds for it, from (arg, --flow-size)."""
    ready: Callable[[list[Path]], tuple[bool, str]] | None = None
    """``dynadepth doctor``'s row: (the weights files given to it) -> (whether it can run here, a note); None:
    ready without weights."""

    @property
    def from_input(self) -> bool:
        return self.build is None


FLOWS: dict[str, FlowKind] = {}
"""Every --flow choice, by name, in the order the help lists them."""


def register_flow(kind: FlowKind) -> FlowKind:
    """Add a --flow choice (a later one of the same name replaces it)."""
    FLOWS[kind.name] = kind
    return kind


@dataclass(frozen=True)
class FlowSpec:
    """A --flow string parsed: its kind and argument (a weights file)."""

    kind: FlowKind
    arg: str | None
    text: str


def flow_choices() -> str:
    """The choices as the help and the errors list them."""
    return ", ".join(k.syntax for k in FLOWS.values())


def parse_flow(spec: str) -> FlowSpec:
    """``NAME[:ARG]`` -> FlowSpec; an unknown name is a ValueError listing the choices.

    >>> spec = parse_flow("raft-small:weights.pth"); spec.kind.name, spec.arg, spec.kind.learned
    ('raft-small', 'weights.pth', True)
    """
    name, _, arg = spec.partition(":")
    if name not in FLOWS:
        raise UsageError(f"`flow={spec}`: unknown estimator; use {flow_choices()}")
    return FlowSpec(FLOWS[name], arg or None, spec)


def check_available(spec: str) -> None:
    """Fail before any stage runs when a flow estimator's weights file is missing or the name is unknown."""
    parsed = parse_flow(spec)
    kind = parsed.kind
    if kind.weights == "required" and not parsed.arg:
        raise UsageError(f"`flow={kind.name}` needs a weights file, `flow={kind.name}:FILE` ({kind.weights_help})")
    if kind.weights != "none" and parsed.arg and not Path(parsed.arg).is_file():
        raise MissingInput(f"`flow={spec}`: no such file ({kind.weights_help})")


def make_estimator(spec: str, device: str = "cpu", size: int | None = None) -> FlowEstimator:
    """The estimator ``spec`` names (:data:`FLOWS`); ``size``: the short side GMFlow runs at (default
    :data:`dynadepth.model.gmflow.MIN_SIDE`)."""
    parsed = parse_flow(spec)
    if parsed.kind.build is None:
        raise UsageError(f"`flow={spec}` is read from the input folder, not estimated")
    return parsed.kind.build(parsed.arg, device, size)


REFINEMENTS = ("auto", "dis", "none")


def refinement(spec: str, refine: str = "auto") -> str:
    """What refines an estimator's flow: ``dis`` or ``none``. ``auto``: DIS after a learned estimator
    (``--flow raft`` or ``gmflow``), nothing after DIS or ground truth.

    Why by default, measured on the synthetic room from its mp4 (seed 0, 128x224, against the exact flow):
    the GMFlow weights of the GMFSS package read motions short (median error on static pixels 0.50 px at
    gap 1, 2.4 px at gap 8); refined, 0.10 / 0.21 px (DIS alone 0.09 / 0.15). On moving pixels at gap 8
    the mean error is 8.6 px with DIS (it loses fast objects), 3.4 px with GMFlow and 2.2 px refined
    (docs/experiments.md, "Refining a learned flow by DIS").
    """
    if refine not in REFINEMENTS:
        raise UsageError(f"`flow_refine={refine}`: use one of {', '.join(REFINEMENTS)}")
    learned = parse_flow(spec).kind.learned
    if refine == "auto":
        return "dis" if learned else "none"
    if refine == "dis" and not learned:
        names = " or ".join(k.name for k in FLOWS.values() if k.learned)
        raise UsageError(f"`flow_refine=dis` refines a learned flow (`flow={names}`); "
                         f"`flow={spec}` is not one: leave `flow_refine` out")
    return refine


register_flow(FlowKind("dis", "dis", lambda arg, device, size: DISFlow(),
                       ready=lambda given: (True, "OpenCV DIS; needs no weights (the default)")))
register_flow(FlowKind("dis-medium", "dis-medium", lambda arg, device, size: DISFlow("medium")))


def _raft(variant: str) -> Callable[[str | None, str, int | None], FlowEstimator]:
    return lambda arg, device, size: RAFTFlow(variant, arg, device=device)


def _raft_ready(variant: str) -> Callable[[list[Path]], tuple[bool, str]]:
    def ready(given: list[Path]) -> tuple[bool, str]:
        path = raft_weights_file(variant)
        if path is not None:
            return True, str(path)
        return False, (f"torchvision weights not in the torch hub cache ({Path(torch.hub.get_dir()) / 'checkpoints'}); "
                       f"or `flow=raft{'-small' if variant == 'small' else ''}:FILE`")
    return ready


for _name, _variant in (("raft", "large"), ("raft-large", "large"), ("raft-small", "small")):
    register_flow(FlowKind(_name, f"{_name}[:FILE]", _raft(_variant), weights="optional",
                           weights_help=RAFT_WEIGHTS_HELP, learned=True, ready=_raft_ready(_variant)))


def _gmflow_ready(given: list[Path]) -> tuple[bool, str]:
    files = [str(p) for p in given if p.is_file() and p.suffix.lower() in (".pkl", ".pth")]
    return bool(files), (f"given: {', '.join(files)}" if files else
                         "give the GMFlow weights file (official release: gmflow_with_refine_*.pth)")


register_flow(FlowKind("gmflow", "gmflow:FILE",
                       lambda arg, device, size: GMFlowEstimator(arg, device=device, min_side=size),
                       weights="required", weights_help=WEIGHTS_HELP, learned=True,
                       settings=lambda arg, size: {"network_short_side": size or MIN_SIDE}, ready=_gmflow_ready))
register_flow(FlowKind("gt", "gt", None, settings=lambda arg, size: {"ground_truth_pairs": "source_index"}))
# (ground_truth_pairs: earlier versions paired workspace indices)
