"""Any single-frame depth network exported to ONNX, run through onnxruntime (``--prior onnx:FILE``).

What the model expects is read from the model itself where it says so, else from options:

- **input**: the one float tensor of rank 4; layout NCHW when its second dimension is 3, NHWC when its
  last is 3 (or the metadata key ``layout``). A fixed height and width in the graph are the input size;
  for dynamic sides the frame is resized so that its short side is ``size`` (``--prior-size``, default
  :data:`DYNAMIC_SHORT_SIDE`, or the metadata key ``input_size``), rounded to a multiple of
  ``multiple`` (metadata key ``multiple``, default 32; 14 for ViT models such as Depth Anything).
- **values**: RGB in [0, 1], then ``normalize`` = ``none`` or ``imagenet`` (mean/std) (``--prior-normalize``,
  or the metadata keys ``normalize`` or ``mean`` and ``std``).
- **output**: the first output, (B, 1, H, W), (B, H, W) or (B, H, W, 1), resized back to the frame;
  ``kind`` = ``depth`` (metric or relative depth) or ``disparity`` (relative inverse depth, as MiDaS and
  Depth Anything predict; turned into depth with the prior's positive clamp) (``--prior-kind``, or the
  metadata key ``kind``).

Both resizes are separable weight matrices (:func:`frame_weights`, :func:`linear_weights`), the same in
numpy here and in torch in :class:`OnnxNetwork`, the trainable form of the same network
(``--depth-model finetune``), whose step 0 is therefore the prior this module writes.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from dynadepth.extras import require
from dynadepth.io.errors import FormatError, MissingInput, UsageError
from dynadepth.model.depth_maps import check_depth, disparity_to_depth
from dynadepth.model.onnx_torch import convert, resize_weights
from dynadepth.model.pretrained import disparity_to_depth as torch_disparity_to_depth

log = logging.getLogger(__name__)

DYNAMIC_SHORT_SIDE = 384
"""Short side of the network input when the model's height and width are dynamic and nothing says otherwise."""

NORMALIZATIONS = {"none": (np.zeros(3, np.float32), np.ones(3, np.float32)),
                  "imagenet": (np.array([0.485, 0.456, 0.406], np.float32),
                               np.array([0.229, 0.224, 0.225], np.float32))}

def _area_weights(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in): output pixel i averages the input over [i n_in / n_out, (i + 1) n_in / n_out), each
    input pixel weighted by its overlap (area averaging, as OpenCV's INTER_AREA when shrinking)."""
    edges = np.arange(n_out + 1, dtype=np.float64) * (n_in / n_out)
    low, high = edges[:-1, None], edges[1:, None]
    pixels = np.arange(n_in, dtype=np.float64)[None]
    overlap = np.clip(np.minimum(high, pixels + 1) - np.maximum(low, pixels), 0, None)
    return overlap / overlap.sum(axis=1, keepdims=True)


def frame_weights(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) float32 weights resizing a frame's side to the network's: area averaging when
    shrinking, cubic convolution when enlarging (Keys, a = -0.75, at pixel centres, edge pixels repeated,
    as OpenCV's INTER_CUBIC and ONNX Resize's cubic half-pixel mode)."""
    if n_out == n_in:
        return np.eye(n_in, dtype=np.float32)
    if n_out < n_in:
        return _area_weights(n_in, n_out).astype(np.float32)
    return resize_weights(n_in, n_out, n_out / n_in, "cubic", "half_pixel").astype(np.float32)


def linear_weights(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) float32 weights of linear interpolation at pixel centres, edges clamped (the network's
    output back to the frame: F.interpolate's bilinear with align_corners=False, OpenCV's INTER_LINEAR)."""
    return resize_weights(n_in, n_out, n_out / n_in, "linear", "half_pixel").astype(np.float32)


def _resize(image: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """(H, W[, C]) -> (h, w[, C]) through (h, H) row and (w, W) column weights, in float32."""
    image = image.astype(np.float32)
    if image.ndim == 2:
        return rows @ image @ cols.T
    return np.einsum("ih,hwc,jw->ijc", rows, image, cols, optimize=True)


def _describe(values) -> str:
    return ", ".join(f"{v.name} {list(v.shape)} {v.type}" for v in values) or "none"


def _fixed(side) -> int | None:
    return side if isinstance(side, int) and side > 0 else None


class OnnxDepth:
    """uint8 RGB (H, W, 3) -> positive depth (H, W) float32 from an ONNX depth network."""

    def __init__(self, path: str | Path, size: int | None = None, normalize: str | None = None,
                 kind: str | None = None, device: str = "cpu", threads: int | None = None) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise MissingInput(f"`prior=onnx:{path}`: no such file; give the path of a depth model exported "
                                    "to ONNX (e.g. Depth Anything, MiDaS or DPT exports)")
        ort = require("onnxruntime", f"`prior=onnx:{path}`")
        options = ort.SessionOptions()
        options.log_severity_level = 3  # unused-initialiser notices of exported graphs are not the user's business
        if threads:
            options.intra_op_num_threads = threads
        available = ort.get_available_providers()
        providers = (["CUDAExecutionProvider"] if str(device).startswith("cuda")
                     and "CUDAExecutionProvider" in available else []) + ["CPUExecutionProvider"]
        try:
            self.graph = ort.InferenceSession(str(self.path), options, providers=providers)
        except Exception as exc:  # onnxruntime raises its own exception types for unreadable models
            raise FormatError(self.path, f"onnxruntime cannot load it ({str(exc).splitlines()[0][:200]})",
                              "is it an ONNX model file?") from exc
        self.provider = self.graph.get_providers()[0]
        meta = {k.lower(): v for k, v in self.graph.get_modelmeta().custom_metadata_map.items()}
        inputs, outputs = self.graph.get_inputs(), self.graph.get_outputs()
        where = f"inputs: {_describe(inputs)}; outputs: {_describe(outputs)}"
        images = [i for i in inputs if len(i.shape) == 4 and "float" in i.type]
        if len(inputs) != 1 or len(images) != 1:
            raise FormatError(self.path, f"expected one float image input of rank 4 ({where})",
                              "export the model with a single (1, 3, H, W) or (1, H, W, 3) image input")
        if not outputs or len(outputs[0].shape) not in (3, 4):
            raise FormatError(self.path, f"expected a depth output of rank 3 or 4 ({where})",
                              "the first output should be (1, 1, H, W), (1, H, W) or (1, H, W, 1)")
        spec = images[0]
        self.input_name, self.half = spec.name, spec.type == "tensor(float16)"
        layout = meta.get("layout", "").upper()
        if not layout:
            layout = "NCHW" if spec.shape[1] == 3 else "NHWC" if spec.shape[3] == 3 else ""
        if layout not in ("NCHW", "NHWC"):
            raise FormatError(self.path, f"cannot tell the input's layout ({where})",
                              "its channel dimension should be 3, or the model's metadata should say layout=NCHW|NHWC")
        self.layout = layout
        hw = (spec.shape[2], spec.shape[3]) if layout == "NCHW" else (spec.shape[1], spec.shape[2])
        fixed = (_fixed(hw[0]), _fixed(hw[1]))
        self.fixed: tuple[int, int] | None = None
        if fixed[0] is not None and fixed[1] is not None:
            if size is not None and size != min(fixed[0], fixed[1]):
                raise UsageError(f"`prior_size={size}`: {self.path} has a fixed {fixed[1]}x{fixed[0]} input; "
                                 "leave `prior_size` out")
            self.fixed = (fixed[0], fixed[1])
        self.short = int(size or meta.get("input_size", DYNAMIC_SHORT_SIDE))
        self.multiple = int(meta.get("multiple", 32))
        if "mean" in meta and "std" in meta and normalize is None:
            self.mean = np.array([float(v) for v in meta["mean"].split(",")], np.float32)
            self.std = np.array([float(v) for v in meta["std"].split(",")], np.float32)
            self.normalize = "metadata"
        else:
            self.normalize = (normalize or meta.get("normalize", "none")).lower()
            if self.normalize not in NORMALIZATIONS:
                raise UsageError(f"`prior_normalize={self.normalize}`: use none or imagenet")
            self.mean, self.std = NORMALIZATIONS[self.normalize]
        self.kind = (kind or meta.get("kind", "depth")).lower()
        if self.kind not in ("depth", "disparity"):
            raise UsageError(f"`prior_kind={self.kind}`: use depth or disparity")
        self.output_name = outputs[0].name
        log.info("prior onnx: %s (%s), input %s %s %s, normalize %s, output %s %s as %s", self.path.name,
                 self.provider, spec.name, layout, f"{fixed[1]}x{fixed[0]}" if self.fixed else
                 f"short side {self.short} (multiple of {self.multiple})", self.normalize, outputs[0].name,
                 list(outputs[0].shape), self.kind)

    def input_size(self, height: int, width: int) -> tuple[int, int]:
        """(h, w) the network is run at for a frame of (height, width)."""
        if self.fixed is not None:
            return self.fixed
        scale = self.short / min(height, width)
        m = self.multiple
        return max(m, round(height * scale / m) * m), max(m, round(width * scale / m) * m)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        height, width = image.shape[:2]
        h, w = self.input_size(height, width)
        x = _resize(image.astype(np.float32) / 255.0, frame_weights(height, h), frame_weights(width, w))
        x = (np.clip(x, 0.0, 1.0) - self.mean) / self.std  # cubic enlarging overshoots a little
        x = x[None] if self.layout == "NHWC" else x.transpose(2, 0, 1)[None]
        x = np.ascontiguousarray(x, np.float16 if self.half else np.float32)
        out = np.asarray(self.graph.run([self.output_name], {self.input_name: x})[0], np.float32)
        out = out.reshape(out.shape[-2:]) if out.ndim == 3 or out.shape[1] == 1 else out[0, ..., 0]
        if out.ndim != 2:
            raise FormatError(self.path, f"the output has shape {list(out.shape)}, not one map",
                              "the first output should be (1, 1, H, W), (1, H, W) or (1, H, W, 1)")
        # back to the frame, in disparity (smoother across depth edges, as the folder priors)
        rows, cols = linear_weights(out.shape[0], height), linear_weights(out.shape[1], width)
        if self.kind == "disparity":
            return disparity_to_depth(_resize(out, rows, cols))
        if not np.all(np.isfinite(out)) or np.any(out <= 0):
            bad = int((~np.isfinite(out) | (out <= 0)).sum())
            if bad > out.size // 2:
                raise FormatError(self.path, f"{bad} of {out.size} output values are not positive depths",
                                  "if the model predicts disparity (inverse depth) use `prior_kind=disparity`")
            good = out[np.isfinite(out) & (out > 0)]
            out = np.where(np.isfinite(out) & (out > 0), out, float(np.min(good))).astype(np.float32)
        depth = 1.0 / _resize(1.0 / out, rows, cols)
        return check_depth(depth.astype(np.float32), self.path)


class OnnxNetwork(nn.Module):
    mean: torch.Tensor  # buffers (register_buffer)
    std: torch.Tensor
    """The network of an :class:`OnnxDepth` prior as a trainable torch module (``--depth-model finetune``):
    images (B, 3, H, W) in [0, 1] -> depth (B, 1, H, W), with the prior's resizes, normalisation and
    output handling in torch and the graph converted by :func:`dynadepth.model.onnx_torch.convert`. At
    its initial weights it is the function OnnxDepth computes (up to float rounding): step 0 of
    fine-tuning is the prior. Batch normalisation uses the network's running statistics throughout."""

    def __init__(self, prior: OnnxDepth) -> None:
        super().__init__()
        self.spec = prior
        # channels-last convolutions: forward + backward of FastDepth on 9 frames 0.59 -> 0.38 s (oneDNN, AVX-512)
        self.graph = convert(prior.path).to(memory_format=torch.channels_last)
        self.register_buffer("mean", torch.from_numpy(prior.mean.copy()).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.from_numpy(prior.std.copy()).view(1, 3, 1, 1), persistent=False)
        self._weights: dict[tuple, Tensor] = {}
        # a graph that reshapes to fixed sizes may hold batch 1 in its shapes: run it one frame at a time
        self.batched = not any(n.op in ("Reshape", "Expand", "ConstantOfShape", "Tile", "Flatten")
                               for n in self.graph.nodes)

    def _matrix(self, kind: str, n_in: int, n_out: int, like: Tensor) -> Tensor:
        key = (kind, n_in, n_out, str(like.device))
        if key not in self._weights:
            weights = frame_weights(n_in, n_out) if kind == "frame" else linear_weights(n_in, n_out)
            self._weights[key] = torch.from_numpy(weights).to(like.device)
        return self._weights[key]

    def _resize(self, x: Tensor, kind: str, size: tuple[int, int]) -> Tensor:
        rows = self._matrix(kind, x.shape[-2], size[0], x)
        cols = self._matrix(kind, x.shape[-1], size[1], x)
        return rows @ x @ cols.T

    def forward(self, images: Tensor) -> Tensor:
        height, width = images.shape[-2:]
        size = self.spec.input_size(height, width)
        with torch.autocast(images.device.type, enabled=False):  # the resizes in fp32 whatever the graph runs in
            x = (self._resize(images.float(), "frame", size).clamp(0.0, 1.0) - self.mean) / self.std
        x = x.permute(0, 2, 3, 1) if self.spec.layout == "NHWC" else x.contiguous(memory_format=torch.channels_last)
        out = self.graph(x) if self.batched else torch.cat([self.graph(x[b:b + 1]) for b in range(len(x))])
        with torch.autocast(images.device.type, enabled=False):
            out = out.float()
            if out.ndim == 3:
                out = out[:, None]
            elif out.shape[1] != 1:
                out = out[..., 0][:, None]
            if self.spec.kind == "disparity":
                return torch_disparity_to_depth(self._resize(out, "linear", (height, width)))
            good = torch.isfinite(out) & (out > 0)
            floor = torch.where(good, out, torch.full_like(out, torch.inf)).amin(dim=(1, 2, 3), keepdim=True)
            out = torch.where(good, out, floor)
            return 1.0 / self._resize(1.0 / out, "linear", (height, width))
