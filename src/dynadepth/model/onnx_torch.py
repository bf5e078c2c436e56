"""An ONNX graph as a torch module whose weights can be trained: the fine-tunable form of ``--prior onnx:FILE``.

:func:`convert` reads the graph with the ``onnx`` package and returns an :class:`OnnxGraph`, an
``nn.Module`` that runs the graph's nodes in order with torch operations. The weights of convolutions,
transposed convolutions, fully connected layers and normalisation scales and offsets become trainable
parameters; every other initialiser (running means and variances, shape constants, fixed tensors)
becomes a buffer. Batch normalisation runs as at inference (its running statistics), since a
network is fine-tuned on a few frames at a time, too few for batch statistics.

The converter covers the operators single-frame depth networks are exported with (CNN encoders and
decoders, U-Nets, MiDaS-like and ViT-like graphs: convolutions, normalisations, activations, arithmetic,
resizing, pooling, reshaping, matrix products, softmax). :data:`SUPPORTED` lists them; a graph with
any other operator is refused up front with every missing operator named. A converter of our own, not
a general one from PyPI: the general one refused FastDepth (opset 7's BatchNormalization) and, after
the graph was upgraded to opset 13, differed from onnxruntime by up to 5x in its output
(docs/experiments.md, "Fine-tuning an ONNX network"); here each operator follows the ONNX specification
for every opset it names, and the tests compare each with onnxruntime.
"""

from __future__ import annotations

import functools
import logging
import math
import re
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dynadepth.extras import require
from dynadepth.io.errors import FormatError, UsageError

log = logging.getLogger(__name__)

# ONNX TensorProto data types -> torch dtypes (the ones networks use)
_DTYPES = {1: torch.float32, 2: torch.uint8, 3: torch.int8, 5: torch.int16, 6: torch.int32, 7: torch.int64,
           9: torch.bool, 10: torch.float16, 11: torch.float64, 16: torch.bfloat16}

# which input of which operator is a trainable weight
_TRAINABLE_INPUTS = {"Conv": (1, 2), "ConvTranspose": (1, 2), "Gemm": (1, 2), "BatchNormalization": (1, 2),
                     "InstanceNormalization": (1, 2), "LayerNormalization": (1, 2), "PRelu": (1,),
                     "MatMul": (1,)}


def _ints(values) -> list[int]:
    return [int(v) for v in values]


# operators that are one torch function of their inputs, attributes aside
_ELEMENTWISE: dict[str, Callable] = {
    "Relu": F.relu, "Sigmoid": torch.sigmoid, "HardSwish": F.hardswish, "Tanh": torch.tanh, "Softplus": F.softplus,
    "Erf": torch.erf, "Exp": torch.exp, "Log": torch.log, "Sqrt": torch.sqrt, "Abs": torch.abs, "Neg": torch.neg,
    "Floor": torch.floor, "Ceil": torch.ceil, "Not": torch.logical_not, "Reciprocal": torch.reciprocal,
    "Add": torch.add, "Sub": torch.sub, "Mul": torch.mul, "Equal": torch.eq, "Less": torch.lt, "Greater": torch.gt,
    "Identity": lambda x: x, "Dropout": lambda x: x,  # Dropout at inference: its optional ratio inputs unused
}
_ARITY = {"Add": 2, "Sub": 2, "Mul": 2, "Equal": 2, "Less": 2, "Greater": 2}


def _elementwise(op: str) -> Callable:
    fn, arity = _ELEMENTWISE[op], _ARITY.get(op, 1)
    return lambda node, args: fn(*args[:arity])


class _Node:
    """One graph node: operator, inputs, outputs and attributes (as Python values)."""

    def __init__(self, proto, helper, numpy_helper) -> None:
        self.op, self.name = proto.op_type, proto.name
        self.inputs, self.outputs = list(proto.input), list(proto.output)
        self.attrs = {a.name: helper.get_attribute_value(a) for a in proto.attribute}
        for key, value in list(self.attrs.items()):
            if isinstance(value, bytes):
                self.attrs[key] = value.decode()
            elif hasattr(value, "dims") and hasattr(value, "data_type"):  # a tensor (Constant, ConstantOfShape)
                self.attrs[key] = numpy_helper.to_array(value)


def _key(name: str, used: set[str]) -> str:
    """A valid, unique module attribute name for an ONNX tensor name."""
    key = "t_" + re.sub(r"\W", "_", name)
    while key in used:
        key += "_"
    used.add(key)
    return key


class OnnxGraph(nn.Module):
    """The nodes of an ONNX graph run with torch; one image input, the graph's first output returned.

    ``forward(x)`` takes the input tensor as the graph expects it (layout and normalisation are the
    caller's, :class:`dynadepth.model.onnx_depth.OnnxNetwork`) and returns the first output.
    """

    def __init__(self, model, path: Path | str = "model.onnx") -> None:
        super().__init__()
        onnx = require("onnx", f"fine-tuning {path}")
        helper, numpy_helper = onnx.helper, onnx.numpy_helper
        self.path = Path(path)
        graph = model.graph
        self.opset = next((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), 13)
        self.nodes = [_Node(n, helper, numpy_helper) for n in graph.node]
        others = sorted({n.domain for n in graph.node if n.domain not in ("", "ai.onnx")})
        missing = Counter(n.op for n in self.nodes if n.op not in SUPPORTED)
        if missing or others:
            listed = ", ".join(f"{op} ({count}x)" for op, count in sorted(missing.items()))
            what = f"operators not supported for fine-tuning: {listed}" if missing else ""
            if others:
                what += ("; " if what else "") + f"custom operator domains {', '.join(others)}"
            raise FormatError(self.path, what, "use it as a prior only (`depth_model=residual`), or re-export "
                              "the network with standard ONNX operators")
        read = {name for node in self.nodes for name in node.inputs}
        initial = {t.name: numpy_helper.to_array(t) for t in graph.initializer if t.name in read}
        trainable = {node.inputs[i] for node in self.nodes for i in _TRAINABLE_INPUTS.get(node.op, ())
                     if i < len(node.inputs) and node.inputs[i] in initial
                     and np.issubdtype(initial[node.inputs[i]].dtype, np.floating)}
        used: set[str] = set()
        self._keys: dict[str, str] = {}
        for name, array in initial.items():
            key = _key(name, used)
            self._keys[name] = key
            floating = np.issubdtype(array.dtype, np.floating)
            tensor = torch.from_numpy(np.array(array, np.float32 if floating else array.dtype, copy=True))
            if name in trainable:
                self.register_parameter(key, nn.Parameter(tensor))
            else:
                self.register_buffer(key, tensor)
        weights = {t.name for t in graph.initializer}
        inputs = [i for i in graph.input if i.name not in weights]
        if len(inputs) != 1:
            raise FormatError(self.path, f"the graph has {len(inputs)} inputs besides its weights",
                              "export it with one image input")
        self.input_name, self.output_name = inputs[0].name, graph.output[0].name
        self._ops: list[Callable] = [_elementwise(n.op) if n.op in _ELEMENTWISE else getattr(self, f"_op_{n.op}")
                                     for n in self.nodes]
        # how many nodes read each value: a value is dropped after its last reader (memory, at 256x448)
        self._last_use: list[list[str]] = [[] for _ in self.nodes]
        last: dict[str, int] = {}
        for k, node in enumerate(self.nodes):
            for name in node.inputs:
                if name:
                    last[name] = k
        for name, k in last.items():
            if name != self.output_name:
                self._last_use[k].append(name)

    # -- running ------------------------------------------------------------------------------------
    def forward(self, x: Tensor) -> Tensor:
        values: dict[str, Tensor] = {self.input_name: x}
        for k, (node, op) in enumerate(zip(self.nodes, self._ops, strict=True)):
            args = [self._value(values, name) for name in node.inputs]
            out = op(node, args)
            for name, value in zip(node.outputs, out if isinstance(out, tuple) else (out,), strict=False):
                if name:
                    values[name] = value
            for name in self._last_use[k]:
                values.pop(name, None)
        return values[self.output_name]

    def _value(self, values: dict[str, Tensor], name: str) -> Tensor | None:
        if not name:
            return None  # an optional input left out
        if name in values:
            return values[name]
        return getattr(self, self._keys[name])

    def _fail(self, node: _Node, problem: str) -> FormatError:
        return FormatError(self.path, f"node {node.name or node.op} ({node.op}): {problem}",
                           "use it as a prior only (`depth_model=residual`)")

    # -- convolution and normalisation --------------------------------------------------------------
    def _pads(self, node: _Node, x: Tensor, kernel: list[int], strides: list[int], dilations: list[int]) -> list[int]:
        """ONNX pads (begin..., end...) for the spatial axes, auto_pad resolved."""
        dims = len(kernel)
        auto = node.attrs.get("auto_pad", "NOTSET")
        if auto in ("SAME_UPPER", "SAME_LOWER"):
            begin, end = [], []
            for size, k, s, d in zip(x.shape[2:], kernel, strides, dilations, strict=True):
                total = max(0, (math.ceil(size / s) - 1) * s + (k - 1) * d + 1 - size)
                small, large = total // 2, total - total // 2
                begin.append(small if auto == "SAME_UPPER" else large)
                end.append(large if auto == "SAME_UPPER" else small)
            return begin + end
        if auto == "VALID":
            return [0] * (2 * dims)
        return _ints(node.attrs.get("pads", [0] * (2 * dims)))

    @staticmethod
    def _pad_input(x: Tensor, pads: list[int], value: float = 0.0) -> tuple[Tensor, list[int] | int]:
        """Symmetric pads are passed to the convolution; others are applied to x first."""
        dims = len(pads) // 2
        if pads[:dims] == pads[dims:]:
            return x, pads[:dims]
        torch_pads = []
        for axis in reversed(range(dims)):
            torch_pads += [pads[axis], pads[axis + dims]]
        return F.pad(x, torch_pads, value=value), 0

    def _op_Conv(self, node: _Node, args: list) -> Tensor:
        x, w, b = args[0], args[1], args[2] if len(args) > 2 else None
        dims = w.ndim - 2
        kernel = _ints(node.attrs.get("kernel_shape", w.shape[2:]))
        strides = _ints(node.attrs.get("strides", [1] * dims))
        dilations = _ints(node.attrs.get("dilations", [1] * dims))
        x, padding = self._pad_input(x, self._pads(node, x, kernel, strides, dilations))
        conv = (F.conv1d, F.conv2d, F.conv3d)[dims - 1]
        return conv(x, w, b, strides, padding, dilations, int(node.attrs.get("group", 1)))

    def _op_ConvTranspose(self, node: _Node, args: list) -> Tensor:
        x, w, b = args[0], args[1], args[2] if len(args) > 2 else None
        dims = w.ndim - 2
        if "output_shape" in node.attrs or node.attrs.get("auto_pad", "NOTSET") not in ("NOTSET", "VALID"):
            raise self._fail(node, "output_shape and auto_pad SAME are not supported")
        strides = _ints(node.attrs.get("strides", [1] * dims))
        dilations = _ints(node.attrs.get("dilations", [1] * dims))
        pads = _ints(node.attrs.get("pads", [0] * (2 * dims)))
        extra = _ints(node.attrs.get("output_padding", [0] * dims))
        conv = (F.conv_transpose1d, F.conv_transpose2d, F.conv_transpose3d)[dims - 1]
        group = int(node.attrs.get("group", 1))
        if pads[:dims] == pads[dims:]:
            return conv(x, w, b, strides, pads[:dims], extra, group, dilations)
        out = conv(x, w, b, strides, 0, extra, group, dilations)
        index = [slice(None), slice(None)] + [slice(pads[a], out.shape[2 + a] - pads[a + dims]) for a in range(dims)]
        return out[tuple(index)]

    def _op_BatchNormalization(self, node: _Node, args: list) -> Tensor:
        if not node.attrs.get("spatial", 1):
            raise self._fail(node, "spatial=0 is not supported")
        if sum(1 for o in node.outputs if o) > 1:
            raise self._fail(node, "training-mode outputs (running mean and variance) are not supported")
        x, scale, bias, mean, var = args[:5]
        return F.batch_norm(x, mean, var, scale, bias, False, 0.0, float(node.attrs.get("epsilon", 1e-5)))

    def _op_InstanceNormalization(self, node: _Node, args: list) -> Tensor:
        return F.instance_norm(args[0], weight=args[1], bias=args[2], eps=float(node.attrs.get("epsilon", 1e-5)))

    def _op_LayerNormalization(self, node: _Node, args: list) -> Tensor:
        x, scale = args[0], args[1]
        bias = args[2] if len(args) > 2 else None
        axis = int(node.attrs.get("axis", -1)) % x.ndim
        shape = x.shape[axis:]
        return F.layer_norm(x, shape, scale.expand(shape) if scale is not None else None,
                            bias.expand(shape) if bias is not None else None, float(node.attrs.get("epsilon", 1e-5)))

    def _op_Gemm(self, node: _Node, args: list) -> Tensor:
        a, b = args[0], args[1]
        c = args[2] if len(args) > 2 else None
        a = a.T if node.attrs.get("transA", 0) else a
        b = b.T if node.attrs.get("transB", 0) else b
        out = float(node.attrs.get("alpha", 1.0)) * (a @ b)
        return out if c is None else out + float(node.attrs.get("beta", 1.0)) * c

    def _op_MatMul(self, node: _Node, args: list) -> Tensor:
        return torch.matmul(args[0], args[1])

    # -- element-wise -------------------------------------------------------------------------------
    def _op_Div(self, node, args):
        a, b = args
        if not a.is_floating_point() and not b.is_floating_point():
            return torch.div(a, b, rounding_mode="trunc")
        return a / b

    def _op_Pow(self, node, args):
        return torch.pow(args[0], args[1].to(args[0].dtype) if args[1].is_floating_point() else args[1])

    def _op_Max(self, node, args):
        return functools.reduce(torch.maximum, args)

    def _op_Min(self, node, args):
        return functools.reduce(torch.minimum, args)

    def _op_Sum(self, node, args):
        return functools.reduce(torch.add, args)

    def _op_Mean(self, node, args):
        return self._op_Sum(node, args) / len(args)

    def _op_LeakyRelu(self, node, args):
        return F.leaky_relu(args[0], float(node.attrs.get("alpha", 0.01)))

    def _op_PRelu(self, node, args):
        x, slope = args
        return torch.where(x >= 0, x, x * slope)

    def _op_Elu(self, node, args):
        return F.elu(args[0], float(node.attrs.get("alpha", 1.0)))

    def _op_Selu(self, node, args):
        alpha = float(node.attrs.get("alpha", 1.67326319217681884765625))
        gamma = float(node.attrs.get("gamma", 1.05070102214813232421875))
        x = args[0]
        return gamma * torch.where(x > 0, x, alpha * (torch.exp(x) - 1))

    def _op_HardSigmoid(self, node, args):
        alpha, beta = float(node.attrs.get("alpha", 0.2)), float(node.attrs.get("beta", 0.5))
        return torch.clamp(alpha * args[0] + beta, 0.0, 1.0)

    def _op_Gelu(self, node, args):
        return F.gelu(args[0], approximate="tanh" if node.attrs.get("approximate", "none") == "tanh" else "none")

    def _op_Clip(self, node, args):
        x = args[0]
        if self.opset < 11:
            low, high = node.attrs.get("min"), node.attrs.get("max")
        else:
            low = args[1] if len(args) > 1 and args[1] is not None else None
            high = args[2] if len(args) > 2 and args[2] is not None else None
            low = None if low is None else float(low)
            high = None if high is None else float(high)
        return torch.clamp(x, low, high)

    def _op_Cast(self, node, args):
        dtype = _DTYPES.get(int(node.attrs["to"]))
        if dtype is None:
            raise self._fail(node, f"cast to ONNX type {node.attrs['to']} is not supported")
        # float16 and float64 stay float32: the module computes in fp32 (or under the trainer's autocast)
        return args[0].float() if dtype in (torch.float16, torch.float64, torch.bfloat16) else args[0].to(dtype)

    def _op_Where(self, node, args):
        return torch.where(args[0], args[1], args[2])

    def _op_Softmax(self, node, args):
        x = args[0]
        axis = int(node.attrs.get("axis", -1 if self.opset >= 13 else 1)) % x.ndim
        if self.opset >= 13:
            return torch.softmax(x, axis)
        flat = x.reshape(math.prod(x.shape[:axis]), -1)
        return torch.softmax(flat, 1).reshape(x.shape)

    # -- reductions ---------------------------------------------------------------------------------
    def _reduce_axes(self, node: _Node, args: list, from_input_opset: int) -> list[int] | None:
        if self.opset >= from_input_opset and len(args) > 1 and args[1] is not None:
            return _ints(args[1].tolist())
        axes = node.attrs.get("axes")
        return None if axes is None else _ints(axes)

    def _reduce(self, node: _Node, args: list, fn, from_input_opset: int) -> Tensor:
        x = args[0]
        axes = self._reduce_axes(node, args, from_input_opset)
        keep = bool(node.attrs.get("keepdims", 1))
        if axes is None or not axes:
            if axes is not None and node.attrs.get("noop_with_empty_axes", 0):
                return x
            axes = list(range(x.ndim))
        return fn(x, [a % x.ndim for a in axes], keep)

    def _op_ReduceMean(self, node, args):
        return self._reduce(node, args, lambda x, a, k: x.mean(dim=a, keepdim=k), 18)

    def _op_ReduceSum(self, node, args):
        return self._reduce(node, args, lambda x, a, k: x.sum(dim=a, keepdim=k), 13)

    def _op_ReduceMax(self, node, args):
        return self._reduce(node, args, lambda x, a, k: x.amax(dim=a, keepdim=k), 18)

    def _op_ReduceMin(self, node, args):
        return self._reduce(node, args, lambda x, a, k: x.amin(dim=a, keepdim=k), 18)

    # -- pooling ------------------------------------------------------------------------------------
    def _pool(self, node: _Node, x: Tensor, average: bool) -> Tensor:
        kernel = _ints(node.attrs["kernel_shape"])
        dims = len(kernel)
        strides = _ints(node.attrs.get("strides", [1] * dims))
        dilations = _ints(node.attrs.get("dilations", [1] * dims))
        pads = self._pads(node, x, kernel, strides, dilations)
        ceil = bool(node.attrs.get("ceil_mode", 0))
        if average:
            include = bool(node.attrs.get("count_include_pad", 0))
            if pads[:dims] != pads[dims:]:
                raise self._fail(node, "asymmetric padding of an average pool is not supported")
            average_pool: Callable[..., Tensor] = (F.avg_pool1d, F.avg_pool2d, F.avg_pool3d)[dims - 1]
            return average_pool(x, kernel, strides, pads[:dims], ceil, include)
        x, padding = self._pad_input(x, pads, value=-math.inf)
        max_pool: Callable[..., Tensor] = (F.max_pool1d, F.max_pool2d, F.max_pool3d)[dims - 1]
        return max_pool(x, kernel, strides, padding, dilations, ceil)

    def _op_MaxPool(self, node, args):
        if sum(1 for o in node.outputs if o) > 1:
            raise self._fail(node, "the indices output is not supported")
        return self._pool(node, args[0], average=False)

    def _op_AveragePool(self, node, args):
        return self._pool(node, args[0], average=True)

    def _op_GlobalAveragePool(self, node, args):
        x = args[0]
        return x.mean(dim=tuple(range(2, x.ndim)), keepdim=True)

    def _op_GlobalMaxPool(self, node, args):
        x = args[0]
        return x.amax(dim=tuple(range(2, x.ndim)), keepdim=True)

    # -- resizing -----------------------------------------------------------------------------------
    def _op_Upsample(self, node, args):
        scales = node.attrs.get("scales") if self.opset < 9 else args[1].tolist()
        mode = node.attrs.get("mode", "nearest")
        return resize(args[0], [float(s) for s in scales], None, mode, "asymmetric", "floor" if mode == "nearest"
                      else "round_prefer_floor", -0.75, False)

    def _op_Resize(self, node, args):
        x = args[0]
        if self.opset < 11:
            scales, sizes = args[1], None
        else:
            scales = args[2] if len(args) > 2 else None
            sizes = args[3] if len(args) > 3 else None
        if "axes" in node.attrs or node.attrs.get("keep_aspect_ratio_policy", "stretch") != "stretch":
            raise self._fail(node, "axes and keep_aspect_ratio_policy are not supported")
        scale_list = scales.tolist() if scales is not None and scales.numel() else None
        size_list = _ints(sizes.tolist()) if sizes is not None and sizes.numel() else None
        transform = node.attrs.get("coordinate_transformation_mode", "asymmetric" if self.opset < 11 else "half_pixel")
        if transform == "tf_crop_and_resize":
            raise self._fail(node, "coordinate_transformation_mode tf_crop_and_resize is not supported")
        return resize(x, scale_list, size_list, node.attrs.get("mode", "nearest"), transform,
                      node.attrs.get("nearest_mode", "round_prefer_floor"),
                      float(node.attrs.get("cubic_coeff_a", -0.75)),
                      bool(node.attrs.get("exclude_outside", 0)))

    def _op_DepthToSpace(self, node, args):
        x, block = args[0], int(node.attrs["blocksize"])
        b, c, h, w = x.shape
        if node.attrs.get("mode", "DCR") == "CRD":
            return F.pixel_shuffle(x, block)
        x = x.reshape(b, block, block, c // block**2, h, w).permute(0, 3, 4, 1, 5, 2)
        return x.reshape(b, c // block**2, h * block, w * block)

    # -- shapes -------------------------------------------------------------------------------------
    def _op_Concat(self, node, args):
        return torch.cat([a for a in args if a is not None and (a.ndim or a.numel())], dim=int(node.attrs["axis"]))

    def _op_Shape(self, node, args):
        shape = list(args[0].shape)
        start, end = int(node.attrs.get("start", 0)), node.attrs.get("end")
        return torch.tensor(shape[start:None if end is None else int(end)], dtype=torch.int64)

    def _op_Constant(self, node, args):
        for key in ("value", "value_float", "value_floats", "value_int", "value_ints"):
            if key in node.attrs:
                value = node.attrs[key]
                if key == "value":
                    floating = np.issubdtype(value.dtype, np.floating)
                    return torch.from_numpy(np.array(value, np.float32 if floating else value.dtype, copy=True))
                return torch.tensor(value, dtype=torch.float32 if "float" in key else torch.int64)
        raise self._fail(node, "a Constant of sparse or string type is not supported")

    def _op_ConstantOfShape(self, node, args):
        fill = node.attrs.get("value", np.zeros(1, np.float32))
        dtype = torch.float32 if np.issubdtype(fill.dtype, np.floating) else torch.from_numpy(fill).dtype
        return torch.full(_ints(args[0].tolist()), fill.reshape(-1)[0].item(), dtype=dtype)

    def _op_Reshape(self, node, args):
        x, shape = args[0], _ints(args[1].tolist())
        if not node.attrs.get("allowzero", 0):
            shape = [x.shape[i] if s == 0 else s for i, s in enumerate(shape)]
        return x.reshape(shape)

    def _op_Flatten(self, node, args):
        x = args[0]
        axis = int(node.attrs.get("axis", 1)) % (x.ndim + 1) if x.ndim else 0
        return x.reshape(math.prod(x.shape[:axis]), -1)

    def _op_Transpose(self, node, args):
        x = args[0]
        perm = _ints(node.attrs.get("perm", list(reversed(range(x.ndim)))))
        return x.permute(perm)

    def _axes(self, node: _Node, args: list) -> list[int]:
        if self.opset >= 13 and len(args) > 1 and args[1] is not None:
            return _ints(args[1].tolist())
        return _ints(node.attrs.get("axes", []))

    def _op_Squeeze(self, node, args):
        x, axes = args[0], self._axes(node, args)
        if not axes:
            return x.squeeze()
        return x.squeeze(tuple(a % x.ndim for a in axes))

    def _op_Unsqueeze(self, node, args):
        x, axes = args[0], self._axes(node, args)
        rank = x.ndim + len(axes)
        for a in sorted(a % rank for a in axes):
            x = x.unsqueeze(a)
        return x

    def _op_Gather(self, node, args):
        x, index = args
        axis = int(node.attrs.get("axis", 0)) % x.ndim
        index = torch.where(index < 0, index + x.shape[axis], index)
        out = torch.index_select(x, axis, index.reshape(-1))
        return out.reshape(*x.shape[:axis], *index.shape, *x.shape[axis + 1:])

    def _op_Slice(self, node, args):
        x = args[0]
        if self.opset < 10:
            starts, ends = _ints(node.attrs["starts"]), _ints(node.attrs["ends"])
            axes = _ints(node.attrs.get("axes", range(len(starts))))
            steps = [1] * len(starts)
        else:
            starts, ends = _ints(args[1].tolist()), _ints(args[2].tolist())
            axes = _ints(args[3].tolist()) if len(args) > 3 and args[3] is not None else list(range(len(starts)))
            steps = _ints(args[4].tolist()) if len(args) > 4 and args[4] is not None else [1] * len(starts)
        index = [slice(None)] * x.ndim
        flips = []
        for start, end, axis, step in zip(starts, ends, axes, steps, strict=True):
            axis %= x.ndim
            n = x.shape[axis]
            if step > 0:
                start = min(max(start + n if start < 0 else start, 0), n)
                end = min(max(end + n if end < 0 else end, 0), n)
                index[axis] = slice(start, end, step)
            else:  # a reversed slice: torch slices forward only, so flip then slice
                start = min(max(start + n if start < 0 else start, -1), n - 1)
                end = min(max(end + n if end < 0 else end, -1), n - 1)
                index[axis] = slice(n - 1 - start, n - 1 - end, -step)
                flips.append(axis)
        if flips:
            x = torch.flip(x, flips)
        return x[tuple(index)]

    def _op_Split(self, node, args):
        x = args[0]
        axis = int(node.attrs.get("axis", 0)) % x.ndim
        if self.opset >= 13 and len(args) > 1 and args[1] is not None:
            parts = _ints(args[1].tolist())
        elif "split" in node.attrs:
            parts = _ints(node.attrs["split"])
        else:
            count = int(node.attrs.get("num_outputs", len(node.outputs)))
            size = math.ceil(x.shape[axis] / count)
            parts = [min(size, x.shape[axis] - k * size) for k in range(count)]
        return tuple(torch.split(x, parts, dim=axis))

    def _op_Expand(self, node, args):
        x, shape = args[0], _ints(args[1].tolist())
        rank = max(x.ndim, len(shape))
        shape = [1] * (rank - len(shape)) + shape
        have = [1] * (rank - x.ndim) + list(x.shape)
        return x.reshape(have).expand([max(a, b) for a, b in zip(have, shape, strict=True)])

    def _op_Tile(self, node, args):
        return args[0].repeat(_ints(args[1].tolist()))

    def _op_Pad(self, node, args):
        x = args[0]
        if self.opset < 11:
            pads, value = _ints(node.attrs["pads"]), float(node.attrs.get("value", 0.0))
        else:
            pads = _ints(args[1].tolist())
            value = float(args[2]) if len(args) > 2 and args[2] is not None and args[2].numel() else 0.0
            if len(args) > 3 and args[3] is not None:
                raise self._fail(node, "the axes input is not supported")
        mode = node.attrs.get("mode", "constant")
        dims = x.ndim
        torch_pads = []
        for axis in reversed(range(dims)):
            torch_pads += [pads[axis], pads[axis + dims]]
        while len(torch_pads) > 2 and torch_pads[-2:] == [0, 0]:
            torch_pads = torch_pads[:-2]  # reflect and replicate pad the trailing axes only
        if mode == "constant":
            return F.pad(x, torch_pads, value=value)
        return F.pad(x, torch_pads, mode={"reflect": "reflect", "edge": "replicate", "wrap": "circular"}[mode])


def resize_weights(n_in: int, n_out: int, scale: float, mode: str, transform: str, nearest: str = "round_prefer_floor",
                   cubic_a: float = -0.75, exclude_outside: bool = False) -> np.ndarray:
    """(n_out, n_in) weights of ONNX Resize along one axis (float64)."""
    out = np.arange(n_out, dtype=np.float64)
    if transform == "half_pixel":
        x = (out + 0.5) / scale - 0.5
    elif transform == "pytorch_half_pixel":
        x = (out + 0.5) / scale - 0.5 if n_out > 1 else np.zeros(n_out)
    elif transform == "align_corners":
        x = out * (n_in - 1) / (n_out - 1) if n_out > 1 else np.zeros(n_out)
    elif transform == "asymmetric":
        x = out / scale
    elif transform == "half_pixel_symmetric":
        adjustment = n_out / (scale * n_in)
        centre = n_in / 2.0
        offset = centre * (1 - adjustment)
        x = offset + (out + 0.5) / scale - 0.5
    else:
        raise UsageError(f"coordinate_transformation_mode {transform} is not supported")
    weights = np.zeros((n_out, n_in))
    rows = np.arange(n_out)
    if mode == "nearest":
        if nearest == "round_prefer_floor":
            index = np.ceil(x - 0.5)
        elif nearest == "round_prefer_ceil":
            index = np.floor(x + 0.5)
        elif nearest == "floor":
            index = np.floor(x)
        else:
            index = np.ceil(x)
        weights[rows, np.clip(index, 0, n_in - 1).astype(int)] = 1.0
        return weights
    if mode == "linear":
        x = np.clip(x, 0, n_in - 1)
        low = np.floor(x).astype(int)
        high = np.minimum(low + 1, n_in - 1)
        frac = x - low
        np.add.at(weights, (rows, low), 1 - frac)
        np.add.at(weights, (rows, high), frac)
        return weights
    if mode == "cubic":
        base = np.floor(x).astype(int)
        a = cubic_a
        for offset in (-1, 0, 1, 2):
            index = base + offset
            t = np.abs(x - index)
            w = np.where(t <= 1, ((a + 2) * t - (a + 3)) * t * t + 1,
                         np.where(t < 2, ((a * t - 5 * a) * t + 8 * a) * t - 4 * a, 0.0))
            inside = (index >= 0) & (index < n_in)
            if exclude_outside:
                w = np.where(inside, w, 0.0)
            np.add.at(weights, (rows, np.clip(index, 0, n_in - 1)), w)
        if exclude_outside:
            weights /= weights.sum(axis=1, keepdims=True)
        return weights
    raise UsageError(f"resize mode {mode} is not supported")


def resize(x: Tensor, scales: list[float] | None, sizes: list[int] | None, mode: str, transform: str,
           nearest: str, cubic_a: float, exclude_outside: bool) -> Tensor:
    """ONNX Resize / Upsample of x over its spatial axes (batch and channel scales must be 1)."""
    if sizes is not None:
        scales = [o / i for o, i in zip(sizes, x.shape, strict=True)]
    elif scales is not None:
        sizes = [math.floor(n * s) for n, s in zip(x.shape, scales, strict=True)]
    else:
        raise ValueError("a resize needs its scales or its sizes")
    if scales[0] != 1 or scales[1] != 1:
        raise UsageError(f"resizing the batch or channel axis (scales {scales}) is not supported")
    spatial = list(range(2, x.ndim))
    if mode == "nearest" and transform == "asymmetric" and nearest == "floor" and all(
            float(scales[a]).is_integer() for a in spatial):
        # integer upscaling: each output pixel repeats input pixel floor(out / s), torch's "nearest"
        out = x
        for a in spatial:
            out = out.repeat_interleave(int(scales[a]), dim=a)
        return out
    exact_ratio = all(abs(sizes[a] / x.shape[a] - scales[a]) < 1e-9 for a in spatial)
    if mode == "linear" and x.ndim == 4 and all(sizes[a] > 1 for a in spatial) and (
            transform == "align_corners" or (transform in ("half_pixel", "pytorch_half_pixel") and exact_ratio)):
        return F.interpolate(x, size=sizes[2:], mode="bilinear", align_corners=transform == "align_corners")
    out = x
    for a in spatial:
        if sizes[a] == x.shape[a] and scales[a] == 1:
            continue
        weights = resize_weights(x.shape[a], sizes[a], float(scales[a]), mode, transform, nearest, cubic_a,
                                 exclude_outside)
        matrix = torch.from_numpy(weights).to(out.device, out.dtype if out.is_floating_point() else torch.float32)
        out = torch.movedim(torch.movedim(out, a, -1) @ matrix.T, -1, a)
    return out


SUPPORTED = frozenset(name[4:] for name in dir(OnnxGraph) if name.startswith("_op_")) | frozenset(_ELEMENTWISE)
"""The ONNX operators the converter runs."""


def convert(path: str | Path) -> OnnxGraph:
    """Read an ONNX file and return it as a trainable torch module (raises FormatError naming
    unsupported operators, or what else is wrong with the file)."""
    onnx = require("onnx", f"fine-tuning `prior=onnx:{path}`")
    path = Path(path)
    try:
        model = onnx.load(str(path))
    except Exception as exc:  # protobuf's own decode errors
        raise FormatError(path, f"cannot be read as an ONNX model ({str(exc).splitlines()[0][:200]})",
                          "is it an ONNX model file?") from exc
    graph = OnnxGraph(model, path)
    log.info("converted %s to torch: %d nodes (opset %d), %d trainable tensors (%d weights)", path.name,
             len(graph.nodes), graph.opset, sum(1 for _ in graph.parameters()),
             sum(p.numel() for p in graph.parameters()))
    return graph
