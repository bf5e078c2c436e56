"""MiDaS (Ranftl et al.), the single-frame depth network the paper starts from, built with timm.

Two architectures, with the parameter names of the original checkpoints so that their ``.pt`` files
load as they are: ``v2`` (``model.pt``, ResNeXt-101 32x8d encoder, 256 features, 384 px input) and
``v21_small`` (``midas_v21_small_256.pt``, EfficientNet-Lite3 encoder, 64 features, 256 px input).
:func:`load_midas` tells them apart from the checkpoint's keys. Both predict relative inverse depth.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, cast

import torch
import torch.nn.functional as F
from torch import nn

from dynadepth.extras import require
from dynadepth.io.errors import FormatError, MissingInput, UsageError

ARCHS = {
    # name: timm encoder, encoder channels at strides 4..32, features, expand, input size
    "v2": ("resnext101_32x8d", (256, 512, 1024, 2048), 256, False, 384),
    "v21_small": ("tf_efficientnet_lite3", (32, 48, 136, 384), 64, True, 256),
}


class _ResidualUnit(nn.Module):
    def __init__(self, features: int, inplace_quirk: bool) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1, bias=True)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1, bias=True)
        self.inplace_quirk = inplace_quirk

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(x)
        if self.inplace_quirk:  # v2's ReLU(inplace=True) also rectifies the skip connection
            x = out
        return self.conv2(F.relu(self.conv1(out))) + x


class _Fusion(nn.Module):
    def __init__(self, features: int, out_features: int, v2: bool) -> None:
        super().__init__()
        self.resConfUnit1 = _ResidualUnit(features, v2)
        self.resConfUnit2 = _ResidualUnit(features, v2)
        self.out_conv = None if v2 else nn.Conv2d(features, out_features, 1)

    def forward(self, x: torch.Tensor, skip: torch.Tensor | None = None) -> torch.Tensor:
        if skip is not None:
            x = x + self.resConfUnit1(skip)
        x = F.interpolate(self.resConfUnit2(x), scale_factor=2, mode="bilinear", align_corners=True)
        return x if self.out_conv is None else self.out_conv(x)


class _Upsample(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)


class MiDaS(nn.Module):
    """MiDaS v2 / v2.1-small: encoder (``pretrained``), decoder (``scratch``); output (B, H, W) disparity."""

    def __init__(self, arch: str = "v21_small") -> None:
        super().__init__()
        timm = require("timm", "a MiDaS prior")

        if arch not in ARCHS:
            raise UsageError(f"unknown MiDaS architecture {arch!r}; known: {', '.join(ARCHS)}")
        backbone, channels, features, expand, self.input_size = ARCHS[arch]
        self.arch = arch
        net = timm.create_model(backbone, pretrained=False)
        self.pretrained = nn.Module()
        if arch == "v2":
            self.pretrained.layer1 = nn.Sequential(net.conv1, net.bn1, net.act1, net.maxpool, net.layer1)
            self.pretrained.layer2, self.pretrained.layer3, self.pretrained.layer4 = net.layer2, net.layer3, net.layer4
        else:  # gen-efficientnet's conv_stem, bn1, act1 (timm folds the act into bn1), blocks
            blocks = list(net.blocks)
            self.pretrained.layer1 = nn.Sequential(net.conv_stem, net.bn1, nn.Identity(), *blocks[0:2])
            self.pretrained.layer2 = nn.Sequential(*blocks[2:3])
            self.pretrained.layer3 = nn.Sequential(*blocks[3:5])
            self.pretrained.layer4 = nn.Sequential(*blocks[5:9])
        widths = [features * 2 ** k for k in range(4)] if expand else [features] * 4
        s = self.scratch = nn.Module()
        for k in range(4):
            setattr(s, f"layer{k + 1}_rn", nn.Conv2d(channels[k], widths[k], 3, padding=1, bias=False))
        v2 = arch == "v2"
        s.refinenet4 = _Fusion(widths[3], widths[2], v2)
        s.refinenet3 = _Fusion(widths[2], widths[1], v2)
        s.refinenet2 = _Fusion(widths[1], widths[0], v2)
        s.refinenet1 = _Fusion(widths[0], widths[0], v2)
        head = [nn.Conv2d(features, features // 2, 3, padding=1), _Upsample(),
                nn.Conv2d(features // 2, 32, 3, padding=1), nn.ReLU(), nn.Conv2d(32, 1, 1), nn.ReLU()]
        s.output_conv = nn.Sequential(*head) if v2 else nn.Sequential(*head, nn.Identity())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pretrained, s = cast(Any, self.pretrained), cast(Any, self.scratch)  # submodules set by name above
        l1 = pretrained.layer1(x)
        l2 = pretrained.layer2(l1)
        l3 = pretrained.layer3(l2)
        l4 = pretrained.layer4(l3)
        p = s.refinenet4(s.layer4_rn(l4))
        p = s.refinenet3(p, s.layer3_rn(l3))
        p = s.refinenet2(p, s.layer2_rn(l2))
        p = s.refinenet1(p, s.layer1_rn(l1))
        return s.output_conv(p)[:, 0]


def detect_arch(state: dict) -> str:
    """v2 has a 2048-channel stride-32 encoder output, v2.1-small 384."""
    weight = state.get("scratch.layer4_rn.weight")
    return "v2" if weight is not None and weight.shape[1] == 2048 else "v21_small"


def load_midas(path: Path) -> tuple[MiDaS, int]:
    """Build the architecture the checkpoint holds and load it; returns (model, input size)."""
    if not path.is_file():
        raise MissingInput(f"`prior=midas:{path}`: no such checkpoint (download midas_v21_small_256.pt or "
                                "model.pt (MiDaS v2) from the MiDaS releases on GitHub)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a bad file
        raise FormatError(path, f"torch cannot read it ({str(exc)[:160]})", "is it a MiDaS .pt checkpoint?") from exc
    if isinstance(state, dict) and "state_dict" in state:
        state = state["state_dict"]
    if not isinstance(state, dict) or "scratch.output_conv.0.weight" not in state:
        raise FormatError(path, "not a MiDaS checkpoint (no scratch.output_conv weights)",
                          "use MiDaS v2 model.pt or v2.1 midas_v21_small_256.pt")
    model = MiDaS(detect_arch(state))
    missing, unexpected = model.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.endswith("num_batches_tracked")]
    if missing or unexpected:
        raise FormatError(path, f"checkpoint does not match MiDaS {model.arch}: missing {missing[:4]}, "
                          f"unexpected {unexpected[:4]}", "is it MiDaS v2 or v2.1-small?")
    return model, model.input_size
