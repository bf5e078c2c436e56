"""The test-time training loop: a depth model and a motion model fitted to one video.

One step = one window of consecutive frames: depth is computed once for every frame of the window and
every pair (i, i + k) inside it is scored from it (design idea 3). For each anchor frame i the MLP is
unrolled once, as far as its longest pair in the window, and S_{i->i+k} is read off at every k on the
way; L_prior uses its first two steps. Losses use ``pixels`` random pixels per anchor (0 = dense); outputs are dense.

A first Ctrl-C (or SIGTERM) during training stops it at the next step boundary with a checkpoint (so that a
rerun continues bit-for-bit, losing nothing); a second Ctrl-C stops at once. :func:`request_stop` does the
same from elsewhere (another thread).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from dynadepth import losses
from dynadepth.config import RUNTIME_FIELDS, TrainConfig, identity_of
from dynadepth.geometry import backward_warp, pixel_grid, project, unproject, unproject_points
from dynadepth.io.atomic import atomic_path, atomic_write_json
from dynadepth.io.errors import DynadepthError, UsageError
from dynadepth.model import SceneFlowMLP, SceneNormalizer
from dynadepth.model.depth import residual_depth_model
from dynadepth.model.motion import make_motion
from dynadepth.optimize.inputs import ClipInputs
from dynadepth.optimize.schedule import lr_factor
from dynadepth.prepare.workspace import file_digest
from dynadepth.progress import Progress
from dynadepth.runtime import Precision, bf16_autocast, choose_precision, resolve_device

log = logging.getLogger(__name__)

TERMS = ("total", "flow_2d", "disparity", "prior", "static", "anchor")


def scene_normalizer(inputs: ClipInputs, stride: int = 4) -> SceneNormalizer:
    """Centre = median of the prior's world points; radius = 1.25 x their 99th-percentile distance to it."""
    depth = inputs.prior[:, 0, ::stride, ::stride]
    points = []
    for i in range(inputs.frames):
        K = inputs.K[i].clone()
        K[:2] /= stride
        points.append(unproject(depth[i], K, inputs.world_from_cam[i]).reshape(-1, 3))
    cloud = torch.cat(points)
    centre = cloud.median(dim=0).values
    # the encoding is periodic (period 2 in normalised units): keep every point well inside [-1, 1]
    radius = 1.25 * torch.quantile((cloud - centre).norm(dim=-1), 0.99).item()
    return SceneNormalizer(tuple(centre.tolist()), max(radius, 1e-6), inputs.frames)


NEAR_FRACTION = 0.25
"""Points carried nearer to a camera than this fraction of the prior's 1st-percentile depth are not scored."""


def prior_depth_sample(inputs: ClipInputs, stride: int = 4) -> Tensor:
    """The prior's depth at every ``stride``-th pixel of every frame, flat: for the clip's depth statistics."""
    return inputs.prior[:, 0, ::stride, ::stride].flatten()


def near_depth(inputs: ClipInputs) -> float:
    """The nearest depth a scored point may have in the target camera: NEAR_FRACTION x the prior's 1st
    percentile. Nearer (or behind), its disparity and its projection blow up (r / z, f / z): on noisy real
    flow, a few such points made single steps' L_disp 100-1000x its usual value."""
    return NEAR_FRACTION * float(torch.quantile(prior_depth_sample(inputs), 0.01))


_STOP = threading.Event()


def request_stop(*_signal_args) -> None:
    """Ask the running (or next) training in this process to stop at a step boundary, checkpointed.
    Usable as a signal handler."""
    _STOP.set()


def stop_requested() -> bool:
    return _STOP.is_set()


@contextlib.contextmanager
def _stop_on_first_interrupt():
    """While training in the main thread: a first Ctrl-C or SIGTERM (as a job scheduler sends) requests a
    stop (:func:`request_stop`), a second Ctrl-C raises KeyboardInterrupt at once. Each signal is taken
    over only from its default: SIGINT where Python's own handler stands, SIGTERM where nothing handles
    it. So a run started with SIGINT ignored (``nohup ... &``) still stops cleanly on SIGTERM, and
    handlers someone else installed (Ray's workers exit on SIGTERM) are left as they are, as in a worker
    thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before_int, before_term = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    take_int, take_term = before_int is signal.default_int_handler, before_term is signal.SIG_DFL
    if not (take_int or take_term):
        yield
        return

    def first(signum, frame):
        if take_int:
            signal.signal(signal.SIGINT, signal.default_int_handler)
        log.warning("%s: stopping after this step with a checkpoint%s", signal.Signals(signum).name,
                    " (Ctrl-C again to stop at once)" if take_int else "")
        _STOP.set()

    _STOP.clear()
    if take_int:
        signal.signal(signal.SIGINT, first)
    if take_term:
        signal.signal(signal.SIGTERM, first)
    try:
        yield
    finally:
        if take_int:
            signal.signal(signal.SIGINT, before_int)
        if take_term:
            signal.signal(signal.SIGTERM, before_term)


def unroll_lengths(anchors: list[int], local: dict[int, int], gaps: tuple[int, ...]) -> list[int]:
    """Steps of the scene-flow MLP each anchor frame needs in a window (``local``: its frames): its
    longest gap whose target lies in the window, and at least 2 (L_prior reads the second step)."""
    return [max([k for k in gaps if a + k in local] + [2]) for a in anchors]


def _sample_map(image: Tensor, uv: Tensor) -> tuple[Tensor, Tensor]:
    """image (C, H, W) bilinearly at uv (P, 2) -> (P, C) and inside (P,)."""
    sampled, inside = backward_warp(image[None], uv[None, None])
    return sampled[0, :, 0].T, inside[0, 0]


@dataclass
class Window:
    """One window of frames as a training step scores it."""

    gaps: tuple[int, ...]  # the gaps scored
    idx: Tensor  # (F,) frame indices
    local: dict[int, int]  # frame index -> row of depth
    depth: Tensor  # (F, 1, H, W)
    anchors: list[int]  # frames with a pair inside the window
    pix: Tensor  # (A, P) sampled pixel indices of each anchor
    uv: Tensor  # (A, P, 2) their pixel coordinates
    points: Tensor  # (A, P, 3) their world points
    steps: list[Tensor]  # the motion model's unrolling: steps[s] is S_{a->a+s+1}, [] when it has none


@dataclass
class Pairs:
    """A window's pairs at one gap k: anchors[sel] -> anchors[sel] + k, over the anchors' sampled pixels."""

    sel: list[int]  # rows of Window.anchors
    pix: Tensor  # (S, P)
    target_uv: Tensor  # (S, P, 2) x + v_ij(x)
    target_depth: Tensor  # (S, P) D_j at the flow target
    valid: Tensor  # (S, P) bool: not occluded, inside frame j, in front of camera j
    flow3d: Tensor  # (S, P, 3) S_{i->j}
    projected: Tensor  # (S, P, 2) the moved points in camera j
    z: Tensor  # (S, P) their depth there


class DamagedCheckpoint(DynadepthError, ValueError):
    """A checkpoint whose bytes are not those written (or that torch cannot read back)."""


def _digest_path(path: Path) -> Path:
    return path.with_name(path.name + ".sum")


def write_checkpoint(path: Path, state: dict) -> None:
    """``state`` saved to ``path`` atomically, and the BLAKE2b digest of its bytes to ``path``.sum. The digest
    file lists the new digest beside the old one while the checkpoint is replaced, so that a stop at any
    moment leaves a checkpoint whose digest it lists."""
    path.parent.mkdir(parents=True, exist_ok=True)
    digests = _digest_path(path)
    with atomic_path(path) as tmp:
        torch.save(state, tmp)
        new = file_digest(tmp)
        # the file there now is one of those listed (hashed only when none is: one of an earlier version)
        old = (_listed_digests(digests) or [file_digest(path)]) if path.is_file() else []
        atomic_write_json(digests, {"blake2b": [*old, new]})
    atomic_write_json(digests, {"blake2b": [new]})


def _listed_digests(digests: Path) -> list[str]:
    try:
        return list(json.loads(digests.read_text())["blake2b"])
    except (OSError, ValueError, KeyError, TypeError):
        return []


def read_checkpoint(path: Path) -> dict:
    """A checkpoint written by :func:`write_checkpoint`, read with ``weights_only=True`` (no code in it runs).
    Raises DamagedCheckpoint when its digest is not one ``path``.sum lists or torch cannot read it (a checkpoint
    without a digest file, as earlier versions wrote them, is read without the first check)."""
    digests = _digest_path(path)
    if digests.is_file() and file_digest(path) not in _listed_digests(digests):
        raise DamagedCheckpoint(f"{path}: its bytes are not those written (digest not in {digests.name})")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise DamagedCheckpoint(f"{path}: unreadable ({type(exc).__name__}: {exc})") from exc


class Trainer:
    """Owns the models, optimisers, sampling RNG and step counter; checkpointable and resumable."""

    def __init__(self, inputs: ClipInputs, config: TrainConfig, depth_model: torch.nn.Module | None = None) -> None:
        """``depth_model`` (frame indices, images, prior) -> depth; by default a fresh ResidualDepth."""
        self.device = resolve_device(config.runtime.device)
        config = config.replace(segment_frames=0).for_clip(inputs.frames)  # one model: this clip's length
        self.inputs, self.config = inputs.to(self.device), config
        torch.manual_seed(config.schedule.seed)
        self.normalizer = scene_normalizer(self.inputs)
        self.near = near_depth(self.inputs)
        self.median_depth = float(prior_depth_sample(self.inputs).median())  # log L_disp's unit: radius / this
        depth_model = depth_model or residual_depth_model(inputs.frames, config)
        self.depth_model = depth_model.to(self.device)
        self.mlp = SceneFlowMLP(self.normalizer, width=config.motion.mlp_width,
                                output_scale=config.motion.mlp_output_scale).to(self.device)
        self.motion = make_motion(config.motion.model, self.mlp)
        self.warmup_steps = config.warmup_steps(self.motion.learned)  # the MLP alone first; none without one
        self.total_steps = config.total_steps(self.motion.learned)
        direct = ("log_scale", "deformation", "detail")  # few, directly acting parameters: lr_scale
        groups = [{"params": [p for n, p in self.depth_model.named_parameters() if n not in direct],
                   "lr": config.depth.lr_depth}]
        params = [p for n, p in self.depth_model.named_parameters() if n in direct]
        if params:
            groups.append({"params": params, "lr": config.depth.lr_scale or config.depth.lr_depth})
        self.depth_optimizer = torch.optim.Adam(groups, betas=(0.9, 0.999))
        self.mlp_optimizer = torch.optim.Adam(self.mlp.parameters(), lr=config.motion.lr_mlp, betas=(0.9, 0.999))
        for optimizer in (self.mlp_optimizer, self.depth_optimizer):
            for group in optimizer.param_groups:
                group["base_lr"] = group["lr"]
        self.generator = torch.Generator().manual_seed(config.schedule.seed)
        self.step = 0
        self.history: list[dict] = []
        height, width = inputs.size
        self.grid = pixel_grid(height, width, device=self.device).reshape(-1, 2)
        self.precision = self._choose_precision()
        self.motion.use_bf16(self.precision.mlp_bf16)
        self._frozen_depth: Tensor | None = None  # every frame's depth while the warm-up holds it fixed

    def _choose_precision(self) -> Precision:
        """bf16 or fp32 for the MLP and the depth model (config ``bf16``, ``bf16_depth``: auto
        measures both at this run's batch shape, :mod:`dynadepth.runtime`), and the CPU threads."""
        cfg, data = self.config, self.inputs
        window = 2 if cfg.schedule.one_pair_per_step else min(cfg.schedule.window, data.frames)
        height, width = data.size
        anchors, pixels = max(window - 1, 1), cfg.schedule.pixels or self.grid.shape[0]
        probe = torch.Generator(device="cpu").manual_seed(12345)  # never the run's own random streams
        points = torch.randn(anchors, pixels, 3, generator=probe).to(self.device) * (0.3 * self.normalizer.radius)
        points = points + points.new_tensor(self.normalizer.centre)
        times = torch.arange(anchors, dtype=points.dtype, device=self.device)[:, None]

        def mlp(bf16: bool, fraction: float) -> None:
            n = max(1, round(pixels * fraction))
            with self._autocast(bf16):
                out = self.mlp(points[:, :n], times).float()
            out.sum().backward()

        def depth(bf16: bool, fraction: float) -> None:  # a fraction of the window's frames, then of one's rows
            frames = max(1, math.floor(window * fraction))
            rows = height if frames > 1 else min(height, max(8, 8 * math.ceil(height * window * fraction / 8)))
            idx = torch.arange(frames)
            with self._autocast(bf16):
                out = self.depth_model(idx, data.images[idx, :, :rows], data.prior[idx, :, :rows]).float()
            out.mean().backward()

        workloads: dict = {}
        requested = {}
        if self.motion.learned:
            workloads["mlp"], requested["mlp"] = mlp, cfg.runtime.bf16
        if any(p.requires_grad for p in self.depth_model.parameters()):
            workloads["depth"], requested["depth"] = depth, cfg.runtime.bf16_depth
        shape = (f"mlp {anchors}x{pixels} width {cfg.motion.mlp_width} | depth {type(self.depth_model).__name__} "
                 f"{window}x{height}x{width}")
        choice = choose_precision(requested, workloads, self.device, shape)
        self.mlp.zero_grad(set_to_none=True)
        self.depth_model.zero_grad(set_to_none=True)
        return choice

    # -- one window --------------------------------------------------------------------------------
    def _autocast(self, enabled: bool):
        return bf16_autocast(self.device.type, enabled)

    def _depth(self, idx: Tensor, images: Tensor, prior: Tensor) -> Tensor:
        """The depth model on frames ``idx``; the residual model under bf16 autocast when the precision
        chosen for it is bf16, in training and prediction alike (the final depth is the function trained)."""
        with self._autocast(self.precision.depth_bf16):
            return self.depth_model(idx, images, prior).float()

    def window_losses(self, start: int, train_depth: bool, beta: float,
                      pair: tuple[int, int] | None = None) -> dict[str, Tensor]:
        """The loss terms of one window, all its pairs batched together (or of one ``pair`` alone).

        Each term is the mean over every (pair, sampled pixel) where it is defined, an estimate of the
        paper's sum over pairs and pixels up to a constant factor.
        """
        cfg = self.config
        win = self._window(start, train_depth, pair)
        radius = self.normalizer.radius
        sums = {t: win.points.new_zeros(()) for t in TERMS}
        counts = {t: win.points.new_zeros(()) for t in TERMS}
        for k in win.gaps:
            pairs = self._pairs(win, k)
            if pairs is None:
                continue
            valid, z, depth_j = pairs.valid, pairs.z, pairs.target_depth
            n_valid = valid.sum()  # the pure losses are means over valid pixels: back to sums for pooling
            sums["flow_2d"] = sums["flow_2d"] + losses.flow_2d(pairs.projected, pairs.target_uv, valid) * n_valid
            if cfg.losses.disparity_form == "log":
                l_disp = losses.log_depth(z, depth_j, radius / self.median_depth, valid)
            else:
                l_disp = losses.disparity(z, depth_j, radius, valid)
            sums["disparity"] = sums["disparity"] + l_disp * n_valid
            counts["flow_2d"] = counts["flow_2d"] + n_valid
            counts["disparity"] = counts["disparity"] + n_valid
            if k == 1:
                self._first_step_terms(sums, counts, win, pairs, beta)
        if cfg.losses.anchor > 0 and train_depth:
            sums["anchor"], counts["anchor"] = self._anchor_term(win.idx, win.depth)
        out = {t: sums[t] / counts[t].clamp_min(1.0) for t in TERMS[1:]}
        w = cfg.losses  # the weights
        out["total"] = (out["flow_2d"] + w.alpha * out["disparity"] + beta * out["prior"]
                        + (w.gamma * out["static"] if w.static_mask else 0.0) + w.anchor * out["anchor"])
        return out

    def _window(self, start: int, train_depth: bool, pair: tuple[int, int] | None) -> Window:
        """The window's frames and depth, its anchors' sampled pixels and world points, and the motion
        model's unrolling from them (one per anchor, as far as its longest pair)."""
        cfg, data = self.config, self.inputs
        frames = list(pair) if pair else list(range(start, min(start + cfg.schedule.window, data.frames)))
        gaps = (pair[1] - pair[0],) if pair else cfg.schedule.gaps
        idx = torch.tensor(frames)
        if not train_depth and self._frozen_depth is not None:
            depth = self._frozen_depth[idx.to(self._frozen_depth.device)]
        else:
            with torch.set_grad_enabled(train_depth):
                depth = self._depth(idx, data.images[idx], data.prior[idx])  # (F, 1, H, W)
        local = {f: n for n, f in enumerate(frames)}
        anchors = [a for a in frames if any((a, a + k) in data.flows and a + k in local for k in gaps)]
        n_pixels = self.grid.shape[0]
        count = cfg.schedule.pixels or n_pixels
        if cfg.schedule.pixels:
            pix = torch.randint(0, n_pixels, (len(anchors), count), generator=self.generator)  # (A, P)
        else:
            pix = torch.arange(n_pixels).expand(len(anchors), n_pixels)
        pix = pix.to(self.device)
        rows = torch.tensor([local[a] for a in anchors])
        uv = self.grid[pix]  # (A, P, 2)
        depth_a = depth[rows, 0].flatten(1).gather(1, pix)  # (A, P)
        points = unproject_points(uv, depth_a, data.K[anchors], data.world_from_cam[anchors])  # (A, P, 3)
        anchor_t = torch.tensor(anchors, dtype=points.dtype, device=self.device)[:, None]  # (A, 1)
        steps = self.motion.unrolled(points, anchor_t, unroll_lengths(anchors, local, gaps)) or []
        return Window(gaps, idx, local, depth, anchors, pix, uv, points, steps)

    def _pairs(self, win: Window, k: int) -> Pairs | None:
        """The window's pairs at gap k: flow targets, the target frame's depth there, the scene flow and
        the anchors' points moved by it into the target cameras; None when the window has none."""
        data = self.inputs
        sel = [n for n, a in enumerate(win.anchors) if a + k in win.local and (a, a + k) in data.flows]
        if not sel:
            return None
        targets = [win.anchors[n] + k for n in sel]
        sel_t = torch.tensor(sel)
        pix = win.pix[sel_t]
        flow = torch.stack([data.flows[(win.anchors[n], win.anchors[n] + k)] for n in sel]).flatten(1, 2)  # (S, HW, 2)
        target_uv = win.uv[sel_t] + flow.gather(1, pix[:, :, None].expand(-1, -1, 2))
        valid = torch.stack([data.valid[(win.anchors[n], win.anchors[n] + k)] for n in sel]).flatten(1)
        valid = valid.gather(1, pix)
        sampled, inside = backward_warp(win.depth[[win.local[j] for j in targets]], target_uv[:, None])
        depth_j = sampled[:, 0, 0]  # (S, P)
        valid = valid & inside[:, 0]
        K_j, pose_j = data.K[targets], data.world_from_cam[targets]
        points = win.points[sel_t]
        if win.steps:
            flow3d = win.steps[k - 1][sel_t]
        else:
            target_points = unproject_points(target_uv, depth_j, K_j, pose_j)  # X_j(p_ij(x))
            # analytic and static motion depend only on the points, not on the frame indices
            flow3d = self.motion.scene_flow(points, win.anchors[0], win.anchors[0] + k, target_points)
        projected, z = project(points + flow3d, K_j, pose_j)
        valid = valid & (z > self.near)  # on (or behind) the camera plane: no finite loss to score
        return Pairs(sel, pix, target_uv, depth_j, valid, flow3d, projected, z)

    def _anchor_term(self, idx: Tensor, depth: Tensor) -> tuple[Tensor, Tensor]:
        """(sum, count) of L_anchor over the window's moving pixels: rho(c(x) - m_i), c = log(D / prior) the
        depth model's correction and m_i its median over frame i's static pixels (held fixed), so that a
        moving region keeps the prior's depth relative to its corrected surroundings unless the other
        terms pay for moving it. Flow and cameras fix the static scene's depth, not a moving object's
        distance along its rays: without this term the scene-flow MLP absorbs any such distance and the
        objects drift (with a real prior, to the correction's bound). rho is the squared difference
        (``anchor_form = l2``) or a smooth absolute value (``l1``): a constant pull that weak evidence
        cannot overcome but strong evidence (an object whose constant velocity fixes its depth) can."""
        data = self.inputs
        moving = data.motion_mask if data.motion_mask is not None else data.dynamic_mask
        if moving is None:
            zero = depth.new_zeros(())
            return zero, zero
        moving = moving[idx.to(moving.device)].to(self.device)  # (F, H, W)
        correction = (depth[:, 0].clamp_min(1e-6) / data.prior[idx.to(data.prior.device), 0].to(self.device)).log()
        total, count = depth.new_zeros(()), depth.new_zeros(())
        for f in range(len(idx)):
            if not moving[f].any() or moving[f].all():
                continue
            reference = correction[f][~moving[f]].detach().median()
            deviation = correction[f][moving[f]] - reference
            cost = losses.anchor_per_pixel(deviation, self.config.losses.anchor_form)
            total = total + cost.sum()
            count = count + deviation.numel()
        return total, count

    def _first_step_terms(self, sums: dict, counts: dict, win: Window, pairs: Pairs, beta: float) -> None:
        """L_prior (constant velocity over steps i->i+1->i+2) and L_static, on the gap-1 pairs."""
        cfg, data = self.config, self.inputs
        radius = self.normalizer.radius
        now, sel = pairs.flow3d, pairs.sel
        if beta > 0:
            if win.steps:  # the unrolling's second step is G(X_i + S_{i,i+1}, i+1)
                nxt = win.steps[1][sel] - win.steps[0][sel]
                ok = torch.ones(len(sel), dtype=torch.bool, device=self.device)
            else:
                nxt, ok = self._analytic_next(win, pairs)
            if nxt is not None and ok.any():
                per_pixel = losses.constant_velocity_per_pixel(now, nxt, radius)[ok]
                sums["prior"] = sums["prior"] + per_pixel.sum()
                counts["prior"] = counts["prior"] + per_pixel.numel()
        moving = data.motion_mask if data.motion_mask is not None else data.dynamic_mask
        if cfg.losses.static_mask and moving is not None:
            static = torch.stack([~moving[win.anchors[n]] for n in sel]).flatten(1).gather(1, pairs.pix)
            mask = static.to(now.dtype)
            sums["static"] = sums["static"] + (losses.static_per_pixel(now, radius) * mask).sum()
            counts["static"] = counts["static"] + mask.sum()

    def _analytic_next(self, win: Window, pairs: Pairs):
        """Analytic S_{i+1->i+2} at p_{i->i+1}(x), where frames i+1 and i+2 and their flow exist."""
        data, anchors, local = self.inputs, win.anchors, win.local
        ok = torch.tensor([anchors[n] + 2 in local and (anchors[n] + 1, anchors[n] + 2) in data.flows
                           for n in pairs.sel], device=self.device)
        if not self.motion.reads_flow or not ok.any():
            return None, ok
        rows = []
        for row, n in enumerate(pairs.sel):
            a = anchors[n]
            if not ok[row]:
                rows.append(pairs.target_uv.new_zeros(pairs.target_uv.shape[1], 3))
                continue
            uv1 = pairs.target_uv[row]
            flow_next, _ = _sample_map(data.flows[(a + 1, a + 2)].permute(2, 0, 1), uv1)
            uv2 = uv1 + flow_next
            d1, _ = _sample_map(win.depth[local[a + 1]], uv1)
            d2, _ = _sample_map(win.depth[local[a + 2]], uv2)
            x1 = unproject_points(uv1, d1[:, 0], data.K[a + 1], data.world_from_cam[a + 1])
            x2 = unproject_points(uv2, d2[:, 0], data.K[a + 2], data.world_from_cam[a + 2])
            rows.append(x2 - x1)
        return torch.stack(rows), ok

    # -- the loop ------------------------------------------------------------------------------------
    def train(self, checkpoint: Path | None = None, stop_after: int | None = None,
              callback: Callable[[Trainer], None] | None = None, every: int = 25) -> None:
        """Run to the end of the schedule (or ``stop_after`` more steps), checkpointing on the way;
        ``callback(trainer)`` runs every ``every`` steps (e.g. to evaluate against ground truth).

        Raises KeyboardInterrupt at a step boundary, after writing the checkpoint, when a stop was
        requested (a first Ctrl-C, or :func:`request_stop`)."""
        with _stop_on_first_interrupt():
            self._train(checkpoint, stop_after, callback, every)

    def _train(self, checkpoint, stop_after, callback, every) -> None:
        cfg = self.config
        total = self.total_steps
        last_save = time.monotonic()
        bar = Progress(f"optimize ({cfg.motion.model})", total, "steps", log, initial=self.step)
        end = total if stop_after is None else min(total, self.step + stop_after)
        while self.step < end:
            if _STOP.is_set():
                bar.close()
                if checkpoint is not None:
                    self.save(checkpoint)
                    log.warning("optimize: stopped at step %d of %d; checkpoint %s (run again to continue)",
                                self.step, total, checkpoint)
                raise KeyboardInterrupt(f"stopped at step {self.step} of {total}")
            warmup = self.step < self.warmup_steps
            if warmup and self._frozen_depth is None:  # the depth model does not change until the joint phase
                data = self.inputs
                with torch.no_grad():
                    self._frozen_depth = torch.cat([self._depth(chunk, data.images[chunk], data.prior[chunk])
                                                    for chunk in torch.arange(data.frames).split(cfg.schedule.window)])
            elif not warmup:
                self._frozen_depth = None
            factor = lr_factor(self.step, self.warmup_steps, total, cfg.schedule.final_lr_fraction)
            for optimizer in (self.mlp_optimizer, self.depth_optimizer):
                for group in optimizer.param_groups:
                    group["lr"] = group["base_lr"] * factor
            start, pair = self._draw()
            beta = 0.0 if warmup else cfg.losses.beta
            values = self.window_losses(start, train_depth=not warmup, beta=beta, pair=pair)
            self.mlp_optimizer.zero_grad(set_to_none=True)
            self.depth_optimizer.zero_grad(set_to_none=True)
            if values["total"].requires_grad:
                values["total"].backward()
                if self.motion.learned:
                    self.mlp_optimizer.step()
                if not warmup:
                    self.depth_optimizer.step()
            self.step += 1
            record: dict[str, Any] = {"step": self.step, "phase": "warmup" if warmup else "joint"}
            record |= {k: float(v.detach()) if torch.is_tensor(v) else float(v) for k, v in values.items()}
            if not all(math.isfinite(record[k]) for k in TERMS):
                raise FloatingPointError(f"loss became {record} at step {self.step}; lower the learning rates")
            self.history.append(record)
            bar.update(1, f"{record['phase']}: " + ", ".join(f"{k} {record[k]:.4g}" for k in TERMS),
                       {k[:4]: f"{record[k]:.3g}" for k in TERMS})
            if callback is not None and self.step % every == 0:
                callback(self)
            if checkpoint is not None and time.monotonic() - last_save > 60 * cfg.runtime.checkpoint_minutes:
                self.save(checkpoint)
                last_save = time.monotonic()
        last = self.history[-1] if self.history else None
        bar.close(", ".join(f"{k} {last[k]:.4g}" for k in TERMS) if last else "")
        self._frozen_depth = None
        if checkpoint is not None:
            self.save(checkpoint)

    def _draw(self) -> tuple[int, tuple[int, int] | None]:
        """A random window start, or with ``one_pair_per_step`` a random pair (i, i + k)."""
        n = self.inputs.frames
        if not self.config.schedule.one_pair_per_step:
            last = max(n - self.config.schedule.window, 0)
            if not self.config.schedule.even_windows:
                return int(torch.randint(0, last + 1, (1,), generator=self.generator)), None
            start = int(torch.randint(1 - self.config.schedule.window, n, (1,), generator=self.generator))
            return min(max(start, 0), last), None
        pairs = sorted(self.inputs.flows)
        i, j = pairs[int(torch.randint(0, len(pairs), (1,), generator=self.generator))]
        return i, (i, j)

    # -- checkpoints ---------------------------------------------------------------------------------
    def state(self) -> dict:
        return {"step": self.step, "config": self.config.to_dict(), "depth_model": self.depth_model.state_dict(),
                "mlp": self.mlp.state_dict(), "depth_optimizer": self.depth_optimizer.state_dict(),
                "mlp_optimizer": self.mlp_optimizer.state_dict(), "generator": self.generator.get_state(),
                "torch_rng": torch.get_rng_state(), "history": self.history, "precision": self.precision.to_dict()}

    def save(self, path: Path) -> None:
        """Write a checkpoint atomically (a killed run never leaves a half-written one), with its digest in
        ``path``.sum (see :func:`write_checkpoint`)."""
        write_checkpoint(path, self.state())
        log.debug("checkpoint at step %d -> %s", self.step, path)

    def load(self, path: Path) -> None:
        """Continue from the checkpoint ``path`` (:func:`read_checkpoint`: raises DamagedCheckpoint when its bytes
        are not those written)."""
        state = read_checkpoint(path)
        # a field added since the checkpoint was made counts as its default (what that run used)
        usual = TrainConfig().to_dict()
        saved = usual | state["config"]
        then, now = identity_of(saved), self.config.identity()
        if then != now:  # a field left out of one identity (at its usual value) counts as that value
            changed = sorted(k for k in then.keys() | now.keys() if then.get(k, usual[k]) != now.get(k, usual[k]))
            raise UsageError(f"{path}: checkpoint was made with another config ({', '.join(changed)} differ); "
                             "rerun without --resume or delete the checkpoint")
        now = self.config.to_dict()
        moved = {k: (saved.get(k), now[k]) for k in RUNTIME_FIELDS if saved.get(k) != now[k]}
        if moved:
            log.info("continuing %s with other run settings: %s", path,
                     ", ".join(f"{k} {a} -> {b}" for k, (a, b) in moved.items()))
        self._resume_precision(path, state.get("precision"))
        self.step = state["step"]
        self.depth_model.load_state_dict(state["depth_model"])
        self.mlp.load_state_dict(state["mlp"])
        self.depth_optimizer.load_state_dict(state["depth_optimizer"])
        self.mlp_optimizer.load_state_dict(state["mlp_optimizer"])
        self.generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        self.history = state["history"]

    def _resume_precision(self, path: Path, saved: dict | None) -> None:
        """Continue with the precision and threads the checkpoint's steps ran with (on the same device), so that
        the resumed run is the uninterrupted one to the bit even where this start measured another choice
        (a busy machine's timings are not cached, and fp32 sums differ between thread counts)."""
        if not saved or saved.get("device") != self.precision.device:
            return
        then = Precision(**saved)
        now = self.precision
        if (then.mlp_bf16, then.depth_bf16, then.threads) == (now.mlp_bf16, now.depth_bf16, now.threads):
            return
        log.info("continuing %s with the precision it was made with: %s (chosen now: %s)", path, then.describe(),
                 now.describe())
        self.precision = dataclasses.replace(then, source="checkpoint")
        self.motion.use_bf16(self.precision.mlp_bf16)
        if self.device.type == "cpu":
            torch.set_num_threads(then.threads)

    # -- dense outputs -------------------------------------------------------------------------------
    @torch.no_grad()
    def predict_depth(self) -> np.ndarray:
        """(N, H, W) float32 dense depth of every frame."""
        data = self.inputs
        out = [self._depth(torch.tensor([i]), data.images[i:i + 1], data.prior[i:i + 1])[0, 0]
               for i in range(data.frames)]
        return torch.stack(out).float().cpu().numpy()

    @torch.no_grad()
    def predict_scene_flow_over(self, depth: np.ndarray, i: int, k: int) -> np.ndarray | None:
        """(H, W, 3) S_{i->i+k} in world units: frame i's points carried k steps by the scene-flow MLP
        (X_i, then X + G(X, i), X + G(X, i + 1), ...), zero for the static model, None for the analytic
        baseline (its scene flow exists only between frames joined by flow)."""
        data = self.inputs
        points = unproject(torch.from_numpy(depth[i]).to(self.device), data.K[i], data.world_from_cam[i])
        points = points.reshape(-1, 3)
        carried = self.motion.carry(points, i, k)
        if carried is None:
            return None
        return (carried - points).reshape(*data.size, 3).float().cpu().numpy()

    def predict_scene_flow(self, depth: np.ndarray) -> np.ndarray:
        """(N - 1, H, W, 3) dense S_{i->i+1} in world units, from the motion model."""
        return np.stack(list(self.iter_scene_flow(depth)))

    @torch.no_grad()
    def iter_scene_flow(self, depth: np.ndarray):
        """S_{i->i+1} (H, W, 3) for i = 0 .. N - 2 in turn, as :meth:`predict_scene_flow` (one frame in memory)."""
        data = self.inputs
        height, width = data.size
        for i in range(data.frames - 1):
            points = unproject(torch.from_numpy(depth[i]).to(self.device), data.K[i], data.world_from_cam[i])
            points = points.reshape(-1, 3)
            flow3d = self.motion.step(points, float(i))
            if flow3d is None and (i, i + 1) not in data.flows:
                flow3d = torch.zeros_like(points)
            elif flow3d is None:  # the analytic baseline: read off the flow and the next frame's depth
                target_uv = self.grid + data.flows[(i, i + 1)].reshape(-1, 2)
                d_next, _ = _sample_map(torch.from_numpy(depth[i + 1]).to(self.device)[None], target_uv)
                flow3d = unproject_points(target_uv, d_next[:, 0], data.K[i + 1], data.world_from_cam[i + 1]) - points
            yield flow3d.reshape(height, width, 3).float().cpu().numpy()
