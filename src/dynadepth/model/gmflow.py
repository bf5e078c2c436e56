"""GMFlow with refinement (Xu et al., "GMFlow: Learning Optical Flow via Global Matching", CVPR 2022).

Optical flow as global matching: a CNN extracts features at 1/8 and 1/4 of the image, a transformer
(self- and cross-attention in windows, shifted every other layer) makes the two frames' features
comparable, a softmax over all-pairs feature correlation gives the flow at 1/8 as an expected match,
self-attention on the first frame's features propagates it into occluded and textureless regions;
the refinement repeats this at 1/4 on features warped by the coarse flow with matching restricted to
a 9x9 window, and a learned convex combination upsamples the flow to full resolution.

Module and parameter names follow the official release (``backbone.*``, ``transformer.*``,
``feature_flow_attn.*``, ``upsampler.*``), so its checkpoints load as they are: a plain state dict or
one wrapped in ``{"model": ...}`` (gmflow_with_refine_*.pth). Settings are those of the refined
model: 2 scales, attention windows 2x2 then 8x8, global then radius-4 matching, global then radius-1
propagation. Input: RGB in [0, 1] (normalised with ImageNet mean and std inside), sides multiples of
32 (:class:`GMFlowEstimator` pads and crops).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import cast

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dynadepth.io.errors import FormatError, MissingInput, UsageError

MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)

WEIGHTS_HELP = ("GMFlow weights are not bundled: download gmflow_with_refine_things-36579974.pth or "
                "gmflow_with_refine_sintel-3ed1cf48.pth from the official GMFlow release (github.com/haofeixu/"
                "gmflow, 'pretrained models') and pass `flow=gmflow:FILE`")

MASKED = -100.0
"""Score added between positions of different regions of a shifted attention window (Swin's value)."""


# ----------------------------------------------------------------------------------------- backbone
class ResidualBlock(nn.Module):
    """Two 3x3 convolutions with instance norm and a (projected) skip connection."""

    def __init__(self, cin: int, cout: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1, bias=False)
        self.norm1, self.norm2 = nn.InstanceNorm2d(cout), nn.InstanceNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.norm3 = nn.InstanceNorm2d(cout)
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride=stride), self.norm3)

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.norm2(self.conv2(F.relu(self.norm1(self.conv1(x))))))
        return F.relu((x if self.downsample is None else self.downsample(x)) + y)


class SharedStrideConv(nn.Module):
    """One 3x3 convolution applied at several strides with the same weights (a multi-scale "trident")."""

    def __init__(self, channels: int, strides: tuple[int, ...]) -> None:
        super().__init__()
        self.strides = strides
        self.weight = nn.Parameter(torch.empty(channels, channels, 3, 3))
        nn.init.kaiming_uniform_(self.weight, nonlinearity="relu")

    def forward(self, x: Tensor) -> list[Tensor]:
        return [F.conv2d(x, self.weight, None, stride=s, padding=1) for s in self.strides]


class Backbone(nn.Module):
    """Features at 1/4 and 1/8 of the input (channels 64 -> 96 -> 128, then a shared strided conv)."""

    def __init__(self, channels: int = 128) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.norm1 = nn.InstanceNorm2d(64)
        self.layer1 = nn.Sequential(ResidualBlock(64, 64), ResidualBlock(64, 64))
        self.layer2 = nn.Sequential(ResidualBlock(64, 96, stride=2), ResidualBlock(96, 96))
        self.layer3 = nn.Sequential(ResidualBlock(96, 128), ResidualBlock(128, 128))
        self.conv2 = nn.Conv2d(128, channels, 1)
        self.trident_conv = SharedStrideConv(channels, (1, 2))

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        x = F.relu(self.norm1(self.conv1(x)))
        x = self.conv2(self.layer3(self.layer2(self.layer1(x))))
        quarter, eighth = self.trident_conv(x)
        return eighth, quarter


# ------------------------------------------------------------------------------- windowed attention
def to_windows(x: Tensor, k: int) -> Tensor:
    """(B, H, W, C) -> (B, k*k, H/k * W/k, C): k x k windows, row-major, each flattened row-major."""
    b, h, w, c = x.shape
    x = x.view(b, k, h // k, k, w // k, c).permute(0, 1, 3, 2, 4, 5)
    return x.reshape(b, k * k, (h // k) * (w // k), c)


def from_windows(x: Tensor, k: int, h: int, w: int) -> Tensor:
    """Inverse of :func:`to_windows`."""
    b, c = x.shape[0], x.shape[-1]
    x = x.view(b, k, k, h // k, w // k, c).permute(0, 1, 3, 2, 4, 5)
    return x.reshape(b, h, w, c)


def shifted_window_mask(h: int, w: int, k: int, device) -> Tensor:
    """(k*k, n, n) scores to add inside each window of a feature map rolled by half a window: positions
    that come from different regions of the unrolled map (wrapped around) do not attend to each other."""
    wh, ww = h // k, w // k

    def bands(n: int, window: int) -> Tensor:
        band = torch.zeros(n, dtype=torch.long, device=device)
        band[n - window:] = 1
        band[n - window // 2:] = 2
        return band

    labels = (bands(h, wh)[:, None] * 3 + bands(w, ww)[None, :]).to(torch.float32)
    labels = to_windows(labels[None, :, :, None], k)[0, :, :, 0]  # (k*k, n)
    return torch.where(labels[:, :, None] != labels[:, None, :], MASKED, 0.0)


def attend(q: Tensor, k: Tensor, v: Tensor, mask: Tensor | None = None) -> Tensor:
    """Single-head scaled dot-product attention over the second-to-last axis."""
    scores = q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1])
    if mask is not None:
        scores = scores + mask
    return torch.softmax(scores, dim=-1) @ v


def window_attention(q: Tensor, k: Tensor, v: Tensor, splits: int, shift: bool, mask: Tensor | None) -> Tensor:
    """Attention within each of splits x splits windows of (B, H, W, C) maps; ``shift`` rolls the maps by
    half a window first (and back after), so that information crosses window borders every other layer."""
    h, w = q.shape[1:3]
    dy, dx = (h // splits) // 2, (w // splits) // 2
    if shift:
        q, k, v = (torch.roll(t, shifts=(-dy, -dx), dims=(1, 2)) for t in (q, k, v))
    out = attend(to_windows(q, splits), to_windows(k, splits), to_windows(v, splits), mask if shift else None)
    out = from_windows(out, splits, h, w)
    return torch.roll(out, shifts=(dy, dx), dims=(1, 2)) if shift else out


class AttentionLayer(nn.Module):
    """source + norm(attention(source -> target)), with a feed-forward on [source, message] if ``ffn``."""

    def __init__(self, d: int = 128, ffn: bool = True, expansion: int = 4, shift: bool = False) -> None:
        super().__init__()
        self.shift = shift
        self.q_proj, self.k_proj, self.v_proj = (nn.Linear(d, d, bias=False) for _ in range(3))
        self.merge = nn.Linear(d, d, bias=False)
        self.norm1 = nn.LayerNorm(d)
        self.ffn = ffn
        if ffn:
            self.mlp = nn.Sequential(nn.Linear(2 * d, 2 * d * expansion, bias=False), nn.GELU(),
                                     nn.Linear(2 * d * expansion, d, bias=False))
            self.norm2 = nn.LayerNorm(d)

    def forward(self, source: Tensor, target: Tensor, splits: int, mask: Tensor | None) -> Tensor:
        """source, target: (B, H, W, C)."""
        q, k, v = self.q_proj(source), self.k_proj(target), self.v_proj(target)
        if splits > 1:
            message = window_attention(q, k, v, splits, self.shift, mask)
        else:
            b, h, w, c = q.shape
            message = attend(q.view(b, h * w, c), k.view(b, h * w, c), v.view(b, h * w, c)).view(b, h, w, c)
        message = self.norm1(self.merge(message))
        if self.ffn:
            message = self.norm2(self.mlp(torch.cat([source, message], dim=-1)))
        return source + message


class Block(nn.Module):
    """Self-attention, then cross-attention with the other frame and a feed-forward."""

    def __init__(self, d: int, expansion: int, shift: bool) -> None:
        super().__init__()
        self.self_attn = AttentionLayer(d, ffn=False, shift=shift)
        self.cross_attn_ffn = AttentionLayer(d, ffn=True, expansion=expansion, shift=shift)

    def forward(self, source: Tensor, target: Tensor, splits: int, mask: Tensor | None) -> Tensor:
        return self.cross_attn_ffn(self.self_attn(source, source, splits, mask), target, splits, mask)


class FeatureTransformer(nn.Module):
    def __init__(self, layers: int = 6, d: int = 128, expansion: int = 4) -> None:
        super().__init__()
        self.layers = nn.ModuleList(Block(d, expansion, shift=i % 2 == 1) for i in range(layers))

    def forward(self, f0: Tensor, f1: Tensor, splits: int) -> tuple[Tensor, Tensor]:
        """(B, C, H, W) features of both frames, updated symmetrically (each attends to the other)."""
        b, _, h, w = f0.shape
        x = torch.cat([f0, f1]).permute(0, 2, 3, 1)  # (2B, H, W, C): frame 0's then frame 1's
        mask = shifted_window_mask(h, w, splits, x.device).to(x.dtype) if splits > 1 else None
        for layer in self.layers:
            x = layer(x, torch.cat(x.chunk(2)[::-1]), splits, mask)
        x = x.permute(0, 3, 1, 2).contiguous()
        return x[:b], x[b:]


def sine_position(c: int, h: int, w: int, device) -> Tensor:
    """(C, h, w) sine-cosine position code of an h x w window (positions normalised to (0, 2 pi]): the
    first C/2 channels encode the row, the rest the column, as alternating sin / cos pairs."""
    half = c // 2
    freqs = 10000.0 ** (2 * (torch.arange(half, device=device) // 2) / half)
    ys = torch.arange(1, h + 1, device=device, dtype=torch.float32) / (h + 1e-6) * 2 * math.pi
    xs = torch.arange(1, w + 1, device=device, dtype=torch.float32) / (w + 1e-6) * 2 * math.pi

    def code(pos: Tensor) -> Tensor:  # (n,) -> (half, n)
        angles = pos[None, :] / freqs[:, None]
        even = (torch.arange(half, device=device) % 2 == 0)[:, None]
        return torch.where(even, angles.sin(), angles.cos())

    return torch.cat([code(ys)[:, :, None].expand(half, h, w), code(xs)[:, None, :].expand(half, h, w)])


def add_position(f: Tensor, splits: int) -> Tensor:
    """Add the position code of each window (the same in every window) to (B, C, H, W) features."""
    c, h, w = f.shape[1:]
    code = sine_position(c, h // splits, w // splits, f.device).to(f.dtype)
    return f + code.repeat(1, splits, splits)[None]


# ------------------------------------------------------------------------------------------ matching
def pixel_grid(h: int, w: int, like: Tensor) -> Tensor:
    """(2, H, W) pixel coordinates x, y."""
    ys, xs = torch.meshgrid(torch.arange(h, device=like.device, dtype=like.dtype),
                            torch.arange(w, device=like.device, dtype=like.dtype), indexing="ij")
    return torch.stack([xs, ys])


def global_matching(f0: Tensor, f1: Tensor, bidirectional: bool) -> Tensor:
    """Flow as the expected match under a softmax over all-pairs correlation: (B, 2, H, W), or the
    forward flows then the backward flows (2B, 2, H, W) with ``bidirectional`` (one correlation, both ways)."""
    c, h, w = f0.shape[1:]
    corr = f0.flatten(2).transpose(1, 2) @ f1.flatten(2) / math.sqrt(c)  # (B, HW0, HW1)
    if bidirectional:
        corr = torch.cat([corr, corr.transpose(1, 2)])
    grid = pixel_grid(h, w, f0).flatten(1).t()  # (HW, 2)
    match = torch.softmax(corr, dim=-1) @ grid  # (B', HW, 2)
    return match.transpose(1, 2).reshape(-1, 2, h, w) - grid.t().reshape(1, 2, h, w)


def shifted(x: Tensor, dx: int, dy: int) -> Tensor:
    """x[..., y + dy, x + dx], zero outside the map."""
    h, w = x.shape[-2:]
    padded = F.pad(x, (max(-dx, 0), max(dx, 0), max(-dy, 0), max(dy, 0)))
    return padded[..., max(dy, 0):max(dy, 0) + h, max(dx, 0):max(dx, 0) + w]


def window_offsets(radius: int) -> list[tuple[int, int]]:
    return [(dx, dy) for dy in range(-radius, radius + 1) for dx in range(-radius, radius + 1)]


def local_matching(f0: Tensor, f1: Tensor, radius: int) -> Tensor:
    """Residual flow as the expected offset under a softmax over the (2r+1)^2 neighbours in frame 1
    (neighbours outside the frame excluded): (B, 2, H, W)."""
    c, h, w = f0.shape[1:]
    offsets = window_offsets(radius)
    grid = pixel_grid(h, w, f0)
    scores = []
    for dx, dy in offsets:
        s = (f0 * shifted(f1, dx, dy)).sum(1) / math.sqrt(c)
        inside = ((grid[0] + dx >= 0) & (grid[0] + dx <= w - 1) & (grid[1] + dy >= 0) & (grid[1] + dy <= h - 1))
        scores.append(s.masked_fill(~inside, -1e9 if s.dtype == torch.float32 else -1e4))
    prob = torch.softmax(torch.stack(scores, dim=1), dim=1)  # (B, K, H, W)
    vectors = torch.tensor(offsets, dtype=f0.dtype, device=f0.device)  # (K, 2)
    return torch.einsum("bkhw,kd->bdhw", prob, vectors)


def warp(x: Tensor, flow: Tensor) -> Tensor:
    """Bilinear lookup of x at p + flow(p) (zeros outside)."""
    h, w = x.shape[-2:]
    pos = pixel_grid(h, w, flow)[None] + flow
    norm = torch.stack([2 * pos[:, 0] / max(w - 1, 1) - 1, 2 * pos[:, 1] / max(h - 1, 1) - 1], dim=-1)
    return F.grid_sample(x, norm, mode="bilinear", padding_mode="zeros", align_corners=True)


class FeatureFlowAttention(nn.Module):
    """Propagate flow by self-attention on frame 0's features (query and key from the features, value the
    flow): globally at 1/8, within a (2r+1)^2 window at 1/4."""

    def __init__(self, c: int = 128) -> None:
        super().__init__()
        self.q_proj, self.k_proj = nn.Linear(c, c), nn.Linear(c, c)

    def forward(self, feature: Tensor, flow: Tensor, radius: int) -> Tensor:
        b, c, h, w = feature.shape
        tokens = feature.flatten(2).transpose(1, 2)  # (B, HW, C)
        query = self.q_proj(tokens)
        if radius <= 0:
            # the released weights were trained with the key projected from the projected query
            key = self.k_proj(query)
            out = attend(query, key, flow.flatten(2).transpose(1, 2))
            return out.transpose(1, 2).reshape(b, 2, h, w)
        key = self.k_proj(tokens).transpose(1, 2).reshape(b, c, h, w)
        query = query.transpose(1, 2).reshape(b, c, h, w)
        offsets = window_offsets(radius)  # neighbours outside the map: zero key (score 0) and zero flow
        scores = torch.stack([(query * shifted(key, dx, dy)).sum(1) for dx, dy in offsets], 1) / math.sqrt(c)
        prob = torch.softmax(scores, dim=1)
        return cast(Tensor, sum(prob[:, i:i + 1] * shifted(flow, dx, dy) for i, (dx, dy) in enumerate(offsets)))


# ------------------------------------------------------------------------------------------ the model
class GMFlow(nn.Module):
    mean: Tensor  # buffers (register_buffer)
    std: Tensor
    """GMFlow with refinement; forward(img0, img1) in [0, 1], sides multiples of 32 -> flow (B, 2, H, W),
    or (2B, 2, H, W) forward then backward with ``bidirectional``."""

    SPLITS = (2, 8)
    MATCH_RADIUS = (-1, 4)
    PROPAGATION_RADIUS = (-1, 1)

    def __init__(self, channels: int = 128, layers: int = 6, expansion: int = 4, upsample: int = 4) -> None:
        super().__init__()
        self.upsample = upsample
        self.backbone = Backbone(channels)
        self.transformer = FeatureTransformer(layers, channels, expansion)
        self.feature_flow_attn = FeatureFlowAttention(channels)
        self.upsampler = nn.Sequential(nn.Conv2d(2 + channels, 256, 3, padding=1), nn.ReLU(inplace=True),
                                       nn.Conv2d(256, upsample ** 2 * 9, 1))
        self.register_buffer("mean", torch.tensor(MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(STD).view(1, 3, 1, 1), persistent=False)

    def convex_upsample(self, flow: Tensor, feature: Tensor) -> Tensor:
        """Each full-resolution flow vector a learned convex combination of its 3x3 coarse neighbours."""
        b, _, h, w = flow.shape
        k = self.upsample
        weights = torch.softmax(self.upsampler(torch.cat([flow, feature], 1)).view(b, 1, 9, k, k, h, w), dim=2)
        neighbours = F.unfold(k * flow, 3, padding=1).view(b, 2, 9, 1, 1, h, w)
        up = (weights * neighbours).sum(2)  # (B, 2, k (rows), k (columns), H, W)
        return up.permute(0, 1, 4, 2, 5, 3).reshape(b, 2, k * h, k * w)

    def forward(self, img0: Tensor, img1: Tensor, bidirectional: bool = False) -> Tensor:
        b = img0.shape[0]
        x = (torch.cat([img0, img1]) - self.mean) / self.std
        coarse, fine = self.backbone(x)
        # 1/8: global matching, global propagation
        f0, f1 = add_position(coarse[:b], self.SPLITS[0]), add_position(coarse[b:], self.SPLITS[0])
        f0, f1 = self.transformer(f0, f1, self.SPLITS[0])
        flow = global_matching(f0, f1, bidirectional)
        flow = self.feature_flow_attn(torch.cat([f0, f1]) if bidirectional else f0, flow, self.PROPAGATION_RADIUS[0])
        # 1/4: local matching on features warped by the upsampled coarse flow, local propagation
        f0, f1 = fine[:b], fine[b:]
        if bidirectional:
            f0, f1 = torch.cat([f0, f1]), torch.cat([f1, f0])
        flow = 2 * F.interpolate(flow, scale_factor=2, mode="bilinear", align_corners=True)
        f1 = warp(f1, flow)
        f0, f1 = add_position(f0, self.SPLITS[1]), add_position(f1, self.SPLITS[1])
        f0, f1 = self.transformer(f0, f1, self.SPLITS[1])
        flow = flow + local_matching(f0, f1, self.MATCH_RADIUS[1])
        flow = self.feature_flow_attn(f0, flow, self.PROPAGATION_RADIUS[1])
        return self.convex_upsample(flow, f0)


def load_gmflow(path: str | Path) -> GMFlow:
    """A GMFlow-with-refinement model from a checkpoint: a state dict, or the official release's
    {"model": state dict} (names with a "module." prefix from multi-GPU training are accepted)."""
    path = Path(path)
    if not path.is_file():
        raise MissingInput(f"`flow=gmflow:{path}`: no such file ({WEIGHTS_HELP})")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # pickle, zip and runtime errors for a file of another kind
        raise FormatError(path, f"cannot read it as a torch checkpoint ({str(exc).splitlines()[0][:200]})",
                          WEIGHTS_HELP) from exc
    if isinstance(state, dict) and isinstance(state.get("model"), dict):
        state = state["model"]
    if not isinstance(state, dict):
        raise FormatError(path, f"holds a {type(state).__name__}, not a state dict", WEIGHTS_HELP)
    state = {k.removeprefix("module."): v for k, v in state.items()}
    model = GMFlow()
    expected = set(model.state_dict())
    missing, unexpected = sorted(expected - set(state)), sorted(set(state) - expected)
    if missing or unexpected:
        raise FormatError(path, f"not GMFlow-with-refinement weights ({len(missing)} parameters missing, e.g. "
                          f"{missing[:3]}; {len(unexpected)} unexpected, e.g. {unexpected[:3]})",
                          "the weights of gmflow_with_refine (2 scales, 128 channels, 6 layers) are needed")
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:  # shape mismatches
        raise FormatError(path, f"parameter shapes do not fit GMFlow with refinement ({str(exc)[:300]})",
                          WEIGHTS_HELP) from exc
    return model.eval()


MIN_SIDE = 384
"""Short side GMFlow runs at by default: smaller frames are upsampled first. Its matching works on
features at 1/8 and 1/4 of the input, so at low resolution it loses sub-pixel precision and small
structures. Measured on the synthetic room (seed 5, against exact flow, static pixels, gap 1): median
error 4.4 px at 128x224 as it is, 0.76 px upsampled 1.5x, 0.43 px upsampled 2x; at 256x448 0.87 px as
it is, 0.24 px upsampled to 384x672 (moving pixels at gap 8: 0.90 -> 0.32 px)."""


class GMFlowEstimator:
    """``--flow gmflow:FILE``: (uint8 RGB a, b) -> flow a -> b, or both directions of a batch of pairs at
    once (:meth:`both`). Frames with a short side under ``min_side`` are upsampled (bicubic) to it and the
    flow brought back; others are padded to multiples of 32 by edge replication and the flow cropped."""

    name = "gmflow"
    side_by_side = False  # (the FlowEstimator protocol of dynadepth.prepare.flow_estimators)

    def __init__(self, weights: str | Path | None, device: str = "cpu", batch: int | None = None,
                 min_side: int | None = None) -> None:
        if not weights:
            raise UsageError(f"`flow=gmflow` needs a weights file: `flow=gmflow:FILE` ({WEIGHTS_HELP})")
        self.device = torch.device(device)
        self.model = load_gmflow(weights).to(self.device)
        self.batch = batch or (4 if self.device.type == "cuda" else 1)
        self.min_side = MIN_SIDE if min_side is None else min_side

    def network_size(self, h: int, w: int) -> tuple[int, int]:
        """(h, w) the network runs at for frames of (h, w): sides multiples of 32."""
        scale = max(1.0, self.min_side / min(h, w))
        if scale == 1.0:
            return -(-h // 32) * 32, -(-w // 32) * 32
        return max(32, round(h * scale / 32) * 32), max(32, round(w * scale / 32) * 32)

    def upsampled(self, h: int, w: int) -> bool:
        return self.min_side > min(h, w)

    def _tensor(self, frames: list[np.ndarray]) -> Tensor:
        x = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).float().to(self.device) / 255.0
        h, w = x.shape[-2:]
        nh, nw = self.network_size(h, w)
        if not self.upsampled(h, w):
            return F.pad(x, (0, nw - w, 0, nh - h), mode="replicate") if (nh, nw) != (h, w) else x
        return F.interpolate(x, size=(nh, nw), mode="bicubic", align_corners=False).clamp(0, 1)

    def _back(self, flow: Tensor, h: int, w: int) -> Tensor:
        """Network-size flow (B, 2, h', w') -> the frames' size and pixels."""
        nh, nw = flow.shape[-2:]
        if not self.upsampled(h, w):
            return flow[..., :h, :w]
        flow = F.interpolate(flow, size=(h, w), mode="bilinear", align_corners=False)
        return flow * torch.tensor([w / nw, h / nh], dtype=flow.dtype, device=flow.device).view(1, 2, 1, 1)

    @torch.no_grad()
    def both(self, firsts: list[np.ndarray], seconds: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
        """[(flow a -> b, flow b -> a)] for pairs of frames of one size."""
        h, w = firsts[0].shape[:2]
        out = []
        for s in range(0, len(firsts), self.batch):
            a, b = self._tensor(firsts[s:s + self.batch]), self._tensor(seconds[s:s + self.batch])
            flows = self._back(self.model(a, b, bidirectional=True), h, w).permute(0, 2, 3, 1).float().cpu().numpy()
            n = a.shape[0]
            out += [(flows[k], flows[n + k]) for k in range(n)]
        return out

    @torch.no_grad()
    def __call__(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        h, w = a.shape[:2]
        flow = self._back(self.model(self._tensor([a]), self._tensor([b])), h, w)
        return flow[0].permute(1, 2, 0).cpu().numpy()
