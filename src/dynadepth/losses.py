"""The training losses of the paper (Sec. 3.3), as pure functions of tensors.

Units are pinned so that the weights alpha, beta, gamma mean something (docs/architecture.md):
- L_2D in pixels (L1 norm of the 2D difference);
- L_disp, L_prior and L_static in a per-video normalised scene: lengths divided by the scene radius,
  so disparities are multiplied by it.
Each loss is the mean over the pixels it is defined on (an unbiased estimate of the paper's sums up
to a constant when pixels are sampled at random), and 0 when there are none. The trainer pools the
terms of a window's pairs as sums over their pixels: the ``*_per_pixel`` forms are what it adds up.
"""

from __future__ import annotations

from torch import Tensor


def _masked_mean(values: Tensor, mask: Tensor | None) -> Tensor:
    if mask is None:
        return values.mean() if values.numel() else values.sum()
    mask = mask.to(values.dtype)
    return (values * mask).sum() / mask.sum().clamp_min(1.0)


def flow_2d(projected_uv: Tensor, target_uv: Tensor, valid: Tensor | None = None) -> Tensor:
    """L_2D: |M_j(X_i + S_ij) - (x + v_ij)|_1, in pixels, over valid (non-occluded) pixels.

    projected_uv, target_uv: (..., 2); valid: (...) bool.
    """
    return _masked_mean((projected_uv - target_uv).abs().sum(dim=-1), valid)


def disparity(reprojected_depth: Tensor, target_depth: Tensor, radius: float, valid: Tensor | None = None,
              min_disparity: float = 1e-3) -> Tensor:
    """L_disp: |1 / D_{i->j} - 1 / D_j(p_ij)| in normalised units (disparities times the scene radius).

    Both normalised disparities are clamped below at ``min_disparity``: a point far away or behind
    the camera (negative depth) gives a small positive disparity instead of inf or NaN.
    """
    a = (radius / reprojected_depth.clamp_min(1e-12)).where(reprojected_depth > 0,
                                                            reprojected_depth.new_tensor(min_disparity))
    b = (radius / target_depth.clamp_min(1e-12)).where(target_depth > 0, target_depth.new_tensor(min_disparity))
    return _masked_mean((a.clamp_min(min_disparity) - b.clamp_min(min_disparity)).abs(), valid)


def log_depth(reprojected_depth: Tensor, target_depth: Tensor, unit: float, valid: Tensor | None = None) -> Tensor:
    """L_disp in a scale-free form: |log D_{i->j} - log D_j(p_ij)| times ``unit``.

    Unchanged when both depths are scaled by the same factor, so, unlike the disparity difference (which
    shrinks as 1 / depth), it gives no pull toward the far end to points whose depth along their rays the
    other terms leave free (moving objects). With ``unit`` = radius / typical depth it matches the
    disparity form at that depth. Depths are clamped below at 1e-6.
    """
    diff = reprojected_depth.clamp_min(1e-6).log() - target_depth.clamp_min(1e-6).log()
    return _masked_mean(diff.abs() * unit, valid)


def constant_velocity_per_pixel(flow_now: Tensor, flow_next: Tensor, radius: float) -> Tensor:
    """|S_{i->i+1}(x) - G(X_i + S_{i->i+1}, i+1)|_1 / radius of every pixel (..., 3) -> (...)."""
    return (flow_now - flow_next).abs().sum(dim=-1) / radius


def robust(residual: Tensor, scale: float) -> Tensor:
    """A residual r >= 0 charged scale * log(1 + r / scale) (the Cauchy form of L1): r itself while r << scale,
    a pull fading as scale / r beyond it; scale <= 0 gives r unchanged."""
    if scale <= 0:
        return residual
    return scale * (residual / scale).log1p()


def constant_velocity(flow_now: Tensor, flow_next: Tensor, radius: float, valid: Tensor | None = None) -> Tensor:
    """L_prior: |S_{i->i+1}(x) - G(X_i + S_{i->i+1}, i+1)|_1 in normalised units.

    flow_now, flow_next: (..., 3) world-space scene flow of the same surface point over two
    consecutive steps.
    """
    return _masked_mean(constant_velocity_per_pixel(flow_now, flow_next, radius), valid)


def static_per_pixel(flow: Tensor, radius: float) -> Tensor:
    """|S_{i->i+1}(x)|_1 / radius of every pixel (..., 3) -> (...)."""
    return flow.abs().sum(dim=-1) / radius


def static(flow: Tensor, static_mask: Tensor, radius: float) -> Tensor:
    """L_static: |S_{i->i+1}(x)|_1 on static pixels, in normalised units."""
    return _masked_mean(static_per_pixel(flow, radius), static_mask)


ANCHOR_SMOOTH = 0.02
"""L_anchor's l1 form is sqrt(d^2 + e^2) - e with e this (log depth): quadratic within +-2%, linear beyond."""


def anchor_per_pixel(deviation: Tensor, form: str = "l2") -> Tensor:
    """L_anchor's cost of each moving pixel's ``deviation`` (its log-depth correction minus the frame's static
    median, see the trainer's ``_anchor_term``): the square (``l2``), or a smooth absolute value (``l1``:
    sqrt(d^2 + e^2) - e, e = ANCHOR_SMOOTH: quadratic near 0, a constant pull beyond)."""
    if form == "l1":
        return (deviation * deviation + ANCHOR_SMOOTH**2).sqrt() - ANCHOR_SMOOTH
    return deviation * deviation
