"""Depth models: frames -> positive depth, behind one interface.

``residual``: a small CNN over the frame and a fixed prior depth predicts a log-depth correction;
its last layer is zero-initialised, so step 0 reproduces the prior exactly. One learnable log-scale
per frame gives it the per-frame freedom that removes a prior's global flicker (a throw-away
prototype showed the CNN alone stalls: design.md).
"""

from __future__ import annotations

from typing import cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dynadepth.config import TrainConfig
from dynadepth.io.errors import UsageError


def _block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride=stride, padding=1), nn.GroupNorm(4, cout), nn.ReLU(True))


_LINEAR_WEIGHTS: dict[tuple, Tensor] = {}


def _linear_weights(n_in: int, n_out: int, align_corners: bool, like: Tensor) -> Tensor:
    """(n_out, n_in): 1-D linear interpolation as F.interpolate does it (built by interpolating the
    identity), on ``like``'s device and in its dtype."""
    key = (n_in, n_out, align_corners, str(like.device), like.dtype)
    if key not in _LINEAR_WEIGHTS:
        eye = torch.eye(n_in, device=like.device, dtype=like.dtype)[None]
        weights = F.interpolate(eye, size=n_out, mode="linear", align_corners=align_corners)[0]
        _LINEAR_WEIGHTS[key] = weights.T.contiguous()
    return _LINEAR_WEIGHTS[key]


def bilinear_resize(x: Tensor, size: tuple[int, ...] | torch.Size, align_corners: bool = False) -> Tensor:
    """F.interpolate(x, size, mode="bilinear") of (..., h, w) as two matrix products, in fp32 (or x's
    fp64): bilinear interpolation is separable, so rows (H, h) @ x @ cols (w, W) gives the same values,
    and forward + backward ran 2-5x faster on a CPU than upsample_bilinear2d's (a frame's 6x10 deformation
    grid to 224x384: 14 -> 2.7 ms for 9 frames, AVX2)."""
    with torch.autocast(x.device.type, enabled=False):
        x = x if x.dtype == torch.float64 else x.float()
        rows = _linear_weights(x.shape[-2], size[0], align_corners, x)
        cols = _linear_weights(x.shape[-1], size[1], align_corners, x)
        return rows @ x @ cols.T


def shifted_filter(padded: Tensor, kernel: Tensor) -> Tensor:
    """Correlate (B, 1, H + k - 1, W + k - 1) with a (k, k) kernel -> (B, 1, H, W), as F.conv2d does, as
    k * k shifted multiply-adds: for one channel these are about 4x faster forward + backward on a CPU
    than a convolution (the 5x5 detail filter over 9 frames at 224x384: 52 -> 12 ms, AVX2)."""
    k = kernel.shape[-1]
    height, width = padded.shape[-2] - k + 1, padded.shape[-1] - k + 1
    out = None
    for i in range(k):
        for j in range(k):
            term = padded[..., i:i + height, j:j + width] * kernel[i, j]
            out = term if out is None else out + term
    assert out is not None  # k >= 1
    return out


def _box3(x: Tensor) -> Tensor:
    return F.avg_pool2d(F.pad(x, (1, 1, 1, 1), mode="replicate"), 3, stride=1)


def _edge_gate(log_depth: Tensor, sigma: float) -> Tensor:
    """1 where log depth is locally planar, toward 0 where it bends (depth edges): exp(-(L / sigma)^2), L
    the discrete Laplacian (3x3 mean minus the value) of the 3x3-smoothed log depth, then a 3x3 minimum
    so that both sides of an edge are gated. The pixel noise a prior carries bends it too, but far less."""
    smooth = _box3(log_depth)
    bend = _box3(smooth) - smooth
    gate = torch.exp(-(bend * bend) / sigma**2)
    return -F.max_pool2d(-gate, 3, stride=1, padding=1)


class ResidualDepth(nn.Module):
    """D_i = prior_i * exp(c tanh(CNN(I_i, log prior_i) / c) + s_i + up(G_i)).

    The CNN's encoder goes down to 1/8 resolution and its decoder works at 1/4 (most of its correction
    is smooth; the prior carries the sharp edges; a decoder at 1/2 cost 2.3x the depth model's time for
    no better depth, docs/experiments.md), its output is upsampled bilinearly, and a two-layer
    full-resolution path adds per-pixel detail (the prior's pixel noise and blurred edges). The
    correction is bounded to +-``max_log_correction`` so that no pixel can run off to a depth the prior
    never hinted at (moving objects pushed to infinity, where the scene-flow MLP could explain anything, are
    the failure this prevents).

    Per frame it also learns a log-scale s_i and a coarse grid G_i of log-depth offsets, bilinearly
    upsampled (as Robust CVD's per-frame deformation): a single-frame network's errors include a
    smooth, per-frame distortion that no function of the frame's content can predict, so a shared
    CNN alone cannot remove it.

    Last, a small zero-sum filter k (shared by all frames) acts on the centred log prior and adds
    k * log prior to the correction: a linear choice of how much of the prior's pixel-scale detail to
    keep. Zero-sum, it cannot change a frame's overall scale or flatten its depth range, only its detail;
    a prior's per-pixel noise is the detail no image feature predicts, and the two-layer path above
    removes it only slowly (measured: the cube's static error 0.025 -> 0.014 with it; README, Presets).

    Args:
        frames: number of frames (one log-scale and one grid each).
        width: channels of the CNN.
        max_log_correction: c, the bound of the per-pixel log-depth correction (log 4 by default).
        grid: (rows, cols) of the per-frame deformation grid; (0, 0) disables it.
        detail_kernel: side (odd) of the zero-sum filter on the log prior; 0 disables it.
        detail_edge_sigma: > 0 gates the filter off where the prior bends (depth edges): its weight is
            exp(-(L / sigma)^2), L the Laplacian of the 3x3-smoothed log prior (0 on planes), min over 3x3.
    """

    def __init__(self, frames: int, width: int = 32, max_log_correction: float = 1.386,
                 grid: tuple[int, ...] = (6, 10), detail_kernel: int = 5, detail_edge_sigma: float = 0.0) -> None:
        super().__init__()
        self.max_log_correction = max_log_correction
        self.encoder = nn.Sequential(_block(4, width, 2), _block(width, width, 2), _block(width, 2 * width, 2))
        self.decoder = nn.Sequential(_block(2 * width + width, width), _block(width, width))
        self.head = nn.Conv2d(width, 1, 3, padding=1)
        # a light full-resolution path: per-pixel detail (noise, edges) the quarter-resolution decoder cannot reach
        self.refine = nn.Sequential(nn.Conv2d(5, 8, 3, padding=1), nn.ReLU(True), nn.Conv2d(8, 1, 3, padding=1))
        for layer in (self.head, cast(nn.Conv2d, self.refine[2])):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(cast(torch.Tensor, layer.bias))  # both convolutions have one
        self.log_scale = nn.Parameter(torch.zeros(frames))
        if detail_kernel and detail_kernel % 2 == 0:
            raise UsageError(f"detail_kernel={detail_kernel}: use an odd size (3, 5, ...) or 0 to disable it")
        self.detail = nn.Parameter(torch.zeros(1, 1, detail_kernel, detail_kernel)) if detail_kernel else None
        self.detail_edge_sigma = detail_edge_sigma
        # the edge gate depends on a frame's prior only, which this model corrects and never changes: one
        # per frame, device and size (a frame is passed whole, or cropped to its first rows by the precision
        # measurement), computed on first use (27 ms of a 9-frame window's 96 ms forward at 224x384)
        self._gates: dict[tuple[int, str, int, int], Tensor] = {}
        self.deformation = nn.Parameter(torch.zeros(frames, 1, *grid)) if min(grid) > 0 else None
        # channels-last convolutions: 1.3x faster forward + backward on a CPU (oneDNN), the same on tensor cores
        for block in (self.encoder, self.decoder, self.head, self.refine):
            block.to(memory_format=torch.channels_last)

    def forward(self, frame_indices: Tensor, images: Tensor, prior: Tensor) -> Tensor:
        """frame_indices (B,) long, images (B, 3, H, W) in [0, 1], prior (B, 1, H, W) -> depth (B, 1, H, W)."""
        frame_indices = frame_indices.to(self.log_scale.device)
        log_prior = prior.clamp_min(1e-6).log()
        centred = log_prior - log_prior.mean(dim=(2, 3), keepdim=True)
        x = torch.cat([images, centred], dim=1).contiguous(memory_format=torch.channels_last)
        skip = self.encoder[1](self.encoder[0](x))  # 1/4 resolution
        deep = self.encoder[2](skip)  # 1/8
        up = F.interpolate(deep, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        raw = self.head(self.decoder(torch.cat([up, skip], dim=1)))
        raw = bilinear_resize(raw, prior.shape[-2:])
        raw = raw + self.refine(torch.cat([x, raw], dim=1))
        correction = self.max_log_correction * torch.tanh(raw / self.max_log_correction)
        correction = correction + self.log_scale[frame_indices].view(-1, 1, 1, 1)
        if self.detail is not None:
            half = self.detail.shape[-1] // 2
            kernel = self.detail - self.detail.mean()  # zero-sum: detail only, no change of scale or range
            detail = shifted_filter(F.pad(centred, (half,) * 4, mode="replicate"), kernel[0, 0])
            if self.detail_edge_sigma > 0:
                detail = detail * self._edge_gates(frame_indices, centred)
            correction = correction + detail
        if self.deformation is not None:
            correction = correction + bilinear_resize(self.deformation[frame_indices], prior.shape[-2:],
                                                      align_corners=True)
        return prior * torch.exp(correction)

    def _edge_gates(self, frame_indices: Tensor, centred: Tensor) -> Tensor:
        """The detail filter's edge gate of each frame in the batch (B, 1, H, W), from the cache where known."""
        keys = [(int(i), str(centred.device), int(centred.shape[-2]), int(centred.shape[-1]))
                for i in frame_indices.tolist()]
        missing = [b for b, key in enumerate(keys) if key not in self._gates]
        if missing:
            with torch.no_grad(), torch.autocast(centred.device.type, enabled=False):
                fresh = _edge_gate(centred[missing].detach().float(), self.detail_edge_sigma)
            for b, gate in zip(missing, fresh, strict=True):
                self._gates[keys[b]] = gate
        return torch.stack([self._gates[key] for key in keys])


class SmallDepthNet(nn.Module):
    """A small single-frame depth network, image (B, 3, H, W) -> positive depth (B, 1, H, W).

    The stand-in for a pretrained monocular network on machines without pretrained weights: it is
    first fitted to reproduce a prior (:func:`fit_to_prior`), then fine-tuned like MiDaS in the paper.
    """

    def __init__(self, width: int = 32) -> None:
        super().__init__()
        self.down = nn.Sequential(_block(3, width, 2), _block(width, width, 2), _block(width, 2 * width, 2),
                                  _block(2 * width, 2 * width))
        self.skip = _block(3, width // 2)
        self.up = nn.Sequential(_block(2 * width + width // 2, width), nn.Conv2d(width, 1, 3, padding=1))

    def forward(self, images: Tensor) -> Tensor:
        deep = self.down(images)
        up = F.interpolate(deep, size=images.shape[-2:], mode="bilinear", align_corners=False)
        return torch.exp(self.up(torch.cat([up, self.skip(images)], dim=1)))


class FinetuneDepth(nn.Module):
    """The paper's depth model: a single-frame network whose own weights are fine-tuned.

    ``network`` maps images (B, 3, H, W) in [0, 1] to positive depth (B, 1, H, W); the prior is not an
    input (it is what the network was trained to produce).

    Args:
        network: the single-frame network, at its pretrained weights.
        alignment: (N, 2) per-frame (a, b) of a relative network's disparity alignment (the scale
            stage's, prepare/scale.align_disparity): depth = 1 / max(a / network + b, floor x the frame's
            99th percentile), fixed, so that the model's depth is in the units of the training prior.
        alignment_floor: that floor's fraction.
        frames: number of frames, for ``per_frame_scale``.
        per_frame_scale: also learn one log-scale per frame (as the residual model does), at lr_scale.
    """

    def __init__(self, network: nn.Module, alignment: Tensor | None = None, alignment_floor: float = 1e-3,
                 frames: int = 0, per_frame_scale: bool = False) -> None:
        super().__init__()
        self.network = network
        self.alignment_floor = alignment_floor
        if alignment is not None:
            self.register_buffer("alignment", alignment.double())
        else:
            self.alignment = None
        self.log_scale = nn.Parameter(torch.zeros(frames)) if per_frame_scale else None

    def forward(self, frame_indices: Tensor, images: Tensor, prior: Tensor) -> Tensor:
        depth = self.network(images)
        if self.alignment is not None:
            a, b = self.alignment[frame_indices.to(self.alignment.device)].T
            with torch.autocast(depth.device.type, enabled=False):  # in fp64, as the scale stage aligned the prior
                disparity = a.view(-1, 1, 1, 1) / depth.double() + b.view(-1, 1, 1, 1)
                top = torch.quantile(disparity.detach().flatten(1), 0.99, dim=1).clamp_min(1e-12 / self.alignment_floor)
                depth = (1.0 / torch.maximum(disparity, (self.alignment_floor * top).view(-1, 1, 1, 1))).float()
        if self.log_scale is not None:
            depth = depth * torch.exp(self.log_scale[frame_indices.to(self.log_scale.device)]).view(-1, 1, 1, 1)
        return depth


def fit_to_prior(network: nn.Module, images: Tensor, prior: Tensor, steps: int = 300, batch: int = 4,
                 lr: float = 1e-3, seed: int = 0) -> float:
    """Fit ``network`` so that network(images) reproduces ``prior`` (L1 in log depth); returns the
    final mean |log error| over all frames."""
    generator = torch.Generator().manual_seed(seed)
    optimizer = torch.optim.Adam(network.parameters(), lr=lr)
    for _ in range(steps):  # images and prior indexed per batch: tensors or lazy frame stores alike
        pick = torch.randint(0, images.shape[0], (batch,), generator=generator)
        loss = (network(images[pick]).log() - prior[pick].clamp_min(1e-6).log()).abs().mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        errors = [(network(images[i:i + 1]).log() - prior[i:i + 1].clamp_min(1e-6).log()).abs().mean()
                  for i in range(len(images))]
    return float(torch.stack(errors).mean())


def residual_depth_model(frames: int, config: TrainConfig) -> ResidualDepth:
    """The ``residual`` depth model as the config sets it up."""
    return ResidualDepth(frames, width=config.depth.residual_width, grid=config.depth.deformation_grid,
                         detail_kernel=config.depth.detail_kernel, detail_edge_sigma=config.depth.detail_edge_sigma)
