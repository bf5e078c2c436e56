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

ONNX models are not differentiable here, so they serve as priors only (``--depth-model residual``).
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

from dynadepth.extras import require
from dynadepth.io.errors import FormatError
from dynadepth.model.depth_maps import check_depth, disparity_to_depth

log = logging.getLogger(__name__)

DYNAMIC_SHORT_SIDE = 384
"""Short side of the network input when the model's height and width are dynamic and nothing says otherwise."""

NORMALIZATIONS = {"none": (np.zeros(3, np.float32), np.ones(3, np.float32)),
                  "imagenet": (np.array([0.485, 0.456, 0.406], np.float32),
                               np.array([0.229, 0.224, 0.225], np.float32))}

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
            raise FileNotFoundError(f"--prior onnx:{path}: no such file; give the path of a depth model exported "
                                    "to ONNX (e.g. Depth Anything, MiDaS or DPT exports)")
        ort = require("onnxruntime", f"--prior onnx:{path}")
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
        if all(fixed):
            if size is not None and size != min(fixed):
                raise ValueError(f"--prior-size {size}: {self.path} has a fixed {fixed[1]}x{fixed[0]} input; "
                                 "leave --prior-size out")
            self.fixed = fixed
        else:
            self.fixed = None
        self.short = int(size or meta.get("input_size", DYNAMIC_SHORT_SIDE))
        self.multiple = int(meta.get("multiple", 32))
        if "mean" in meta and "std" in meta and normalize is None:
            self.mean = np.array([float(v) for v in meta["mean"].split(",")], np.float32)
            self.std = np.array([float(v) for v in meta["std"].split(",")], np.float32)
            self.normalize = "metadata"
        else:
            self.normalize = (normalize or meta.get("normalize", "none")).lower()
            if self.normalize not in NORMALIZATIONS:
                raise ValueError(f"--prior-normalize {self.normalize}: use none or imagenet")
            self.mean, self.std = NORMALIZATIONS[self.normalize]
        self.kind = (kind or meta.get("kind", "depth")).lower()
        if self.kind not in ("depth", "disparity"):
            raise ValueError(f"--prior-kind {self.kind}: use depth or disparity")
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
        x = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if h < height else cv2.INTER_CUBIC)
        x = (x.astype(np.float32) / 255.0 - self.mean) / self.std
        x = x[None] if self.layout == "NHWC" else x.transpose(2, 0, 1)[None]
        x = np.ascontiguousarray(x, np.float16 if self.half else np.float32)
        out = np.asarray(self.graph.run([self.output_name], {self.input_name: x})[0], np.float32)
        out = out.reshape(out.shape[-2:]) if out.ndim == 3 or out.shape[1] == 1 else out[0, ..., 0]
        if out.ndim != 2:
            raise FormatError(self.path, f"the output has shape {list(out.shape)}, not one map",
                              "the first output should be (1, 1, H, W), (1, H, W) or (1, H, W, 1)")
        # back to the frame, in disparity (smoother across depth edges, as the folder priors)
        if self.kind == "disparity":
            disparity = cv2.resize(out, (width, height), interpolation=cv2.INTER_LINEAR)
            return disparity_to_depth(disparity)
        if not np.all(np.isfinite(out)) or np.any(out <= 0):
            bad = int((~np.isfinite(out) | (out <= 0)).sum())
            if bad > out.size // 2:
                raise FormatError(self.path, f"{bad} of {out.size} output values are not positive depths",
                                  "if the model predicts disparity (inverse depth) use --prior-kind disparity")
            good = out[np.isfinite(out) & (out > 0)]
            out = np.where(np.isfinite(out) & (out > 0), out, float(np.min(good))).astype(np.float32)
        depth = 1.0 / cv2.resize(1.0 / out, (width, height), interpolation=cv2.INTER_LINEAR)
        return check_depth(depth.astype(np.float32), self.path)
