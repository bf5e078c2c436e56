"""The training objective: what one step's loss is (paper Sec. 3.3-4), apart from the loop that minimises it.

One step = one window of consecutive frames: depth is computed once for every frame of the window and
every pair (i, i + k) inside it is scored from it (design idea 3). For each anchor frame i the motion model
is unrolled once, as far as its longest pair in the window, and S_{i->i+k} is read off at every k on the
way; L_prior uses its first two steps. Losses use ``pixels`` random pixels per anchor (0 = dense). The
terms themselves are :mod:`dynadepth.losses`'; :data:`TERMS` names them for the history, the progress
lines and the report.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch
from torch import Tensor

from dynadepth import losses
from dynadepth.config import TrainConfig
from dynadepth.geometry import backward_warp, project, unproject, unproject_points
from dynadepth.model import SceneNormalizer
from dynadepth.model.motion import MotionModel
from dynadepth.optimize.inputs import ClipInputs
from dynadepth.runtime import Precision, bf16_autocast

log = logging.getLogger(__name__)


TERMS = ("total", "flow_2d", "disparity", "prior", "static", "anchor")


FAR_RATIO = 10.0
"""Prior depths beyond this multiple of the clip's median depth (the sky, a far background, a relative
prior's clamped far end) are left out of the scene's centre and radius: kept in, an outdoor clip's sky
(8.7% of the park's pixels, at 20-150x its median depth) set the radius and squeezed everything else into
a seventh of the encoding (docs/experiments.md, "Sky and far background")."""


def scene_normalizer(inputs: ClipInputs, stride: int = 4) -> SceneNormalizer:
    """Centre = median of the prior's world points; radius = 1.25 x their 99th-percentile distance to it;
    over the points whose prior depth is at most FAR_RATIO x the clip's median (farther ones are squeezed
    by :meth:`SceneNormalizer.points`)."""
    depth = inputs.prior[:, 0, ::stride, ::stride]
    near = depth <= FAR_RATIO * depth.median()
    points = []
    for i in range(inputs.frames):
        K = inputs.K[i].clone()
        K[:2] /= stride
        points.append(unproject(depth[i], K, inputs.world_from_cam[i]).reshape(-1, 3)[near[i].flatten()])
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


def unroll_lengths(anchors: list[int], local: dict[int, int], gaps: tuple[int, ...]) -> list[int]:
    """Steps of the scene-flow MLP each anchor frame needs in a window (``local``: its frames): its
    longest gap whose target lies in the window, and at least 2 (L_prior reads the second step)."""
    return [max([k for k in gaps if a + k in local] + [2]) for a in anchors]


def sample_map(image: Tensor, uv: Tensor) -> tuple[Tensor, Tensor]:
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


class Objective:
    """The loss terms of a window (:meth:`window_losses`), for the trainer that owns the models and state
    below (:class:`dynadepth.optimize.trainer.Trainer` sets them; this class only reads them, and draws
    the sampled pixels from ``generator``)."""

    inputs: ClipInputs
    config: TrainConfig
    device: torch.device
    depth_model: torch.nn.Module
    motion: MotionModel
    normalizer: SceneNormalizer
    near: float
    median_depth: float
    grid: Tensor
    generator: torch.Generator
    precision: Precision
    _frozen_depth: Tensor | None  # every frame's depth while the warm-up holds it fixed
    observable: Tensor | None  # (N, H, W) 1 where a pixel's distance is fixed by flow and cameras (observability_gate)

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
            # a model without an unrolling is a function of the points (and, reading the flow, of the targets')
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
            if self.observable is not None:  # held only where the flow and cameras leave the distance free
                cost = cost * (1 - self.observable[int(idx[f])][moving[f]])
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
                nxt, ok = self._flow_next(win, pairs)
            if nxt is not None and ok.any():
                per_pixel = losses.robust(losses.constant_velocity_per_pixel(now, nxt, radius),
                                          cfg.losses.prior_robust)
                if self.observable is not None and cfg.losses.observability_gate == "anchor+prior":
                    gate = torch.stack([self.observable[win.anchors[n]] for n in sel]).flatten(1).gather(1, pairs.pix)
                    per_pixel = per_pixel * gate
                per_pixel = per_pixel[ok]
                sums["prior"] = sums["prior"] + per_pixel.sum()
                counts["prior"] = counts["prior"] + per_pixel.numel()
        moving = data.motion_mask if data.motion_mask is not None else data.dynamic_mask
        if cfg.losses.static_mask and moving is not None:
            static = torch.stack([~moving[win.anchors[n]] for n in sel]).flatten(1).gather(1, pairs.pix)
            mask = static.to(now.dtype)
            sums["static"] = sums["static"] + (losses.static_per_pixel(now, radius) * mask).sum()
            counts["static"] = counts["static"] + mask.sum()

    def _flow_next(self, win: Window, pairs: Pairs):
        """S_{i+1->i+2} at p_{i->i+1}(x) from a model that reads its scene flow off the input flow
        (``reads_flow``): frame i+1's points there and frame i+2's at the flow's next target, where
        frames i+1 and i+2 and their flow exist; (None, ok) for any other model."""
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
            flow_next, _ = sample_map(data.flows[(a + 1, a + 2)].permute(2, 0, 1), uv1)
            uv2 = uv1 + flow_next
            d1, _ = sample_map(win.depth[local[a + 1]], uv1)
            d2, _ = sample_map(win.depth[local[a + 2]], uv2)
            x1 = unproject_points(uv1, d1[:, 0], data.K[a + 1], data.world_from_cam[a + 1])
            x2 = unproject_points(uv2, d2[:, 0], data.K[a + 2], data.world_from_cam[a + 2])
            rows.append(self.motion.scene_flow(x1, a + 1, a + 2, x2))
        return torch.stack(rows), ok
