"""ONNX graphs converted to trainable torch modules (--prior onnx:FILE --depth-model finetune): each
operator against onnxruntime on graphs the tests build, the real FastDepth network, step 0 of
fine-tuning equal to the prior the prior stage wrote, and a resume bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
import torch

onnx = pytest.importorskip("onnx", reason="fine-tuning ONNX networks needs onnx: pip install 'dynadepth[onnx]'")
ort = pytest.importorskip("onnxruntime", reason="--prior onnx needs onnxruntime: pip install 'dynadepth[onnx]'")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from dynadepth.io.errors import FormatError  # noqa: E402
from dynadepth.model.onnx_depth import OnnxDepth, OnnxNetwork  # noqa: E402
from dynadepth.model.onnx_torch import convert  # noqa: E402

RTOL = 1e-4
"""Step 0 of fine-tuning must equal onnxruntime's output to this relative difference."""


class Graph:
    """A small ONNX graph under construction: named random weights and a chain of nodes."""

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)
        self.nodes, self.inits, self.count = [], [], 0

    def weight(self, *shape, scale=0.3, positive=False, dtype=np.float32, values=None) -> str:
        name = f"w{len(self.inits)}"
        array = np.asarray(values, dtype) if values is not None else (self.rng.random(shape) + 0.5 if positive else
                                                                      self.rng.normal(0, scale, shape)).astype(dtype)
        self.inits.append(numpy_helper.from_array(array, name))
        return name

    def node(self, op, inputs, outputs=1, **attrs) -> str | list[str]:
        names = [f"v{self.count + k}" for k in range(outputs)]
        self.count += outputs
        self.nodes.append(helper.make_node(op, inputs, names, **attrs))
        return names[0] if outputs == 1 else names

    def conv(self, x, cin, cout, k=3, **attrs) -> str:
        return self.node("Conv", [x, self.weight(cout, cin, k, k), self.weight(cout)], kernel_shape=[k, k], **attrs)

    def bn(self, x, c) -> str:
        return self.node("BatchNormalization", [x, self.weight(c, positive=True), self.weight(c),
                                                self.weight(c, scale=0.1), self.weight(c, positive=True)],
                         epsilon=1e-5)

    def save(self, path, out, opset, shape=(1, 3, 32, 48), out_shape=("n", "c", "h", "w"), depth=True):
        if depth:  # positive, as a depth network's output: a relative difference means something everywhere
            out = self.node("Add", [self.node("Softplus", [out]), self.weight(values=0.1)])
        image = helper.make_tensor_value_info("image", TensorProto.FLOAT, shape)
        graph = helper.make_graph(self.nodes, "test", [image],
                                  [helper.make_tensor_value_info(out, TensorProto.FLOAT, out_shape)],
                                  initializer=self.inits)
        model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)])
        model.ir_version = 7 if opset < 14 else 8
        onnx.checker.check_model(model)
        onnx.save(model, str(path))
        return path


def _cnn_opset7(path):
    """FastDepth's operator set at its opset: Conv (strided, depthwise), BatchNormalization, Clip as
    attributes, Relu, Upsample (nearest, scales attribute), Add."""
    g = Graph(1)
    x = g.node("Clip", [g.bn(g.conv("image", 3, 8, strides=[2, 2], pads=[1, 1, 1, 1]), 8)], min=0.0, max=6.0)
    x = g.node("Relu", [g.bn(g.conv(x, 1, 8, group=8, pads=[1, 1, 1, 1]), 8)])  # depthwise: weight (8, 1, 3, 3)
    skip = g.conv(x, 8, 8, k=1)
    x = g.node("Add", [g.conv(x, 8, 8, pads=[1, 1, 1, 1]), skip])
    x = g.node("Upsample", [x], scales=[1.0, 1.0, 2.0, 2.0], mode="nearest")
    return g.save(path, g.conv(x, 8, 1, pads=[1, 1, 1, 1]), 7)


def _unet_opset13(path):
    """A U-Net's operators at opset 13: asymmetric pads, LeakyRelu, MaxPool, ConvTranspose, Concat,
    Resize (linear half-pixel by scales, nearest by sizes, cubic), Clip with inputs, Sigmoid, arithmetic."""
    g = Graph(2)
    e1 = g.node("LeakyRelu", [g.bn(g.conv("image", 3, 8, pads=[0, 1, 2, 1]), 8)], alpha=0.1)  # 31 x 48
    p = g.node("MaxPool", [e1], kernel_shape=[2, 2], strides=[2, 2], ceil_mode=1)  # 16 x 24
    e2 = g.node("Elu", [g.conv(p, 8, 16, pads=[1, 1, 1, 1])])
    a = g.node("AveragePool", [e2], kernel_shape=[3, 3], strides=[1, 1], pads=[1, 1, 1, 1])
    up = g.node("ConvTranspose", [a, g.weight(16, 8, 2, 2), g.weight(8)], strides=[2, 2])  # 32 x 48
    e1r = g.node("Resize", [e1, "", "", g.weight(values=[1, 8, 32, 48], dtype=np.int64)], mode="nearest",
                 coordinate_transformation_mode="asymmetric", nearest_mode="round_prefer_floor")
    x = g.node("Concat", [up, e1r], axis=1)
    x = g.node("Clip", [g.conv(x, 16, 8, pads=[1, 1, 1, 1]), g.weight(values=-1.0), g.weight(values=2.0)])
    lin = g.node("Resize", [x, "", g.weight(values=[1, 1, 1.5, 1.5])], mode="linear",
                 coordinate_transformation_mode="half_pixel")
    cub = g.node("Resize", [x, "", g.weight(values=[1, 1, 1.5, 1.5])], mode="cubic",
                 coordinate_transformation_mode="half_pixel")
    x = g.node("Sub", [g.node("Mul", [lin, g.weight(1, 8, 1, 1)]),
                       g.node("Div", [cub, g.weight(1, 8, 1, 1, positive=True)])])
    gate = g.node("Sigmoid", [g.node("GlobalAveragePool", [x])])
    return g.save(path, g.conv(g.node("Mul", [x, gate]), 8, 1, k=1), 13)


def _transformer_opset17(path):
    """A ViT-like head at opset 17: patch Conv, Reshape, Transpose, LayerNormalization, MatMul, Softmax,
    Erf-GELU, Shape/Gather/Slice/Unsqueeze/Concat shape arithmetic, ReduceMean, Pow, Sqrt."""
    g = Graph(3)
    tokens = g.conv("image", 3, 16, k=8, strides=[8, 8])  # (1, 16, 4, 6)
    shape = g.node("Shape", [tokens])
    batch = g.node("Gather", [shape, g.weight(values=[0], dtype=np.int64)], axis=0)
    chans = g.node("Slice", [shape, g.weight(values=[1], dtype=np.int64), g.weight(values=[2], dtype=np.int64)])
    flat_shape = g.node("Concat", [batch, chans, g.weight(values=[-1], dtype=np.int64)], axis=0)
    x = g.node("Transpose", [g.node("Reshape", [tokens, flat_shape])], perm=[0, 2, 1])  # (1, 24, 16)
    x = g.node("LayerNormalization", [x, g.weight(16, positive=True), g.weight(16)], axis=-1, epsilon=1e-5)
    q, k = g.node("MatMul", [x, g.weight(16, 16)]), g.node("MatMul", [x, g.weight(16, 16)])
    att = g.node("Softmax", [g.node("MatMul", [q, g.node("Transpose", [k], perm=[0, 2, 1])])], axis=-1)
    x = g.node("Add", [x, g.node("MatMul", [att, x])])
    half = g.node("Mul", [x, g.weight(values=0.5)])
    erf = g.node("Erf", [g.node("Mul", [x, g.weight(values=0.70710678)])])
    x = g.node("Mul", [half, g.node("Add", [erf, g.weight(values=1.0)])])  # GELU
    spread = g.node("Sqrt", [g.node("ReduceMean", [g.node("Pow", [x, g.weight(values=2.0)])], axes=[2], keepdims=1)])
    x = g.node("Div", [x, g.node("Add", [spread, g.weight(values=1e-3)])])
    x = g.node("Reshape", [g.node("Transpose", [x], perm=[0, 2, 1]), g.weight(values=[1, 16, 4, 6], dtype=np.int64)])
    x = g.node("Resize", [x, "", g.weight(values=[1, 1, 8, 8])], mode="linear",
               coordinate_transformation_mode="asymmetric")
    out = g.node("Unsqueeze", [g.node("Squeeze", [g.conv(x, 16, 1, k=1), g.weight(values=[1], dtype=np.int64)]),
                               g.weight(values=[1], dtype=np.int64)])
    return g.save(path, out, 17)


def _constants_opset13(path):
    """Constants in the graph rather than its initialisers (Constant, ConstantOfShape from Shape), and
    variadic Max and Sum, Neg, Reciprocal."""
    g = Graph(4)
    scale = g.node("Constant", [], value=numpy_helper.from_array(np.full((1, 3, 1, 1), 0.7, np.float32)))
    offset = g.node("ConstantOfShape", [g.node("Shape", ["image"])],
                    value=numpy_helper.from_array(np.array([0.25], np.float32)))
    floor = g.node("Constant", [], value_floats=[0.5])
    x = g.node("Add", [g.node("Mul", ["image", scale]), offset])
    x = g.node("Max", [x, g.node("Neg", [x]), floor])
    x = g.node("Sum", [x, g.node("Reciprocal", [g.node("Add", [x, g.weight(values=1.0)])]), x])
    return g.save(path, g.conv(x, 3, 1), 13)


GRAPHS = {"cnn-opset7": _cnn_opset7, "constants-opset13": _constants_opset13, "unet-opset13": _unet_opset13,
          "transformer-opset17": _transformer_opset17}


def _run_both(path, x):
    runtime = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    reference = runtime.run(None, {runtime.get_inputs()[0].name: x})[0]
    with torch.no_grad():
        ours = convert(path)(torch.from_numpy(x)).numpy()
    return reference, ours


def _relative(a, b):
    return float(np.max(np.abs(a - b) / np.abs(b)))


@pytest.mark.parametrize("name", sorted(GRAPHS))
def test_each_graph_equals_onnxruntime(tmp_path, name):
    path = GRAPHS[name](tmp_path / f"{name}.onnx")
    x = np.random.default_rng(5).random((1, 3, 32, 48), dtype=np.float32)
    reference, ours = _run_both(path, x)
    assert ours.shape == reference.shape
    assert _relative(ours, reference) <= RTOL
    assert np.std(reference) > 1e-3  # a graph that computes something


def test_the_comparison_notices_a_wrong_operator(tmp_path, monkeypatch):
    """The same check fails when one operator is implemented wrongly (Upsample's nearest as linear)."""
    from dynadepth.model import onnx_torch

    path = _cnn_opset7(tmp_path / "cnn.onnx")
    x = np.random.default_rng(5).random((1, 3, 32, 48), dtype=np.float32)

    def wrong(self, node, args):
        return torch.nn.functional.interpolate(args[0], scale_factor=2, mode="bilinear", align_corners=False)

    monkeypatch.setattr(onnx_torch.OnnxGraph, "_op_Upsample", wrong)
    reference, ours = _run_both(path, x)
    assert _relative(ours, reference) > 100 * RTOL


def test_unsupported_operators_are_all_named(tmp_path):
    g = Graph()
    x = g.node("Relu", ["image"])
    x = g.node("Mod", [g.node("Round", [x]), g.weight(values=2.0)], fmod=1)
    x = g.node("Round", [x])
    path = g.save(tmp_path / "odd.onnx", x, 13, depth=False)
    with pytest.raises(FormatError, match=r"odd\.onnx.*Mod \(1x\), Round \(2x\).*`depth_model=residual`"):
        convert(path)


def test_weights_are_parameters_and_running_statistics_are_buffers(tmp_path):
    graph = convert(_cnn_opset7(tmp_path / "cnn.onnx"))
    parameters = dict(graph.named_parameters())
    buffers = dict(graph.named_buffers())
    # 5 convolutions (weight, bias) and 2 batch norms (scale, offset) are trainable; the 2 x 2 statistics
    # and the output's constant offset are not
    assert len(parameters) == 5 * 2 + 2 * 2
    assert len(buffers) == 2 * 2 + 1
    x = torch.rand(2, 3, 32, 48)  # a batch of two, though the graph was built for one
    loss = graph(x).mean()
    loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in parameters.values())
    with torch.no_grad():
        single = graph(x[1:])
        assert torch.allclose(graph(x)[1:], single, rtol=1e-5, atol=1e-6)


@pytest.fixture(scope="module")
def fastdepth(real_model):
    return real_model("fastdepth_7.onnx")


def test_fastdepth_converts_and_equals_onnxruntime(fastdepth):
    x = np.random.default_rng(0).random((1, 3, 224, 224), dtype=np.float32)
    reference, ours = _run_both(fastdepth, x)
    assert _relative(ours, reference) <= RTOL


@pytest.mark.parametrize("size", [(128, 224), (256, 448)])
def test_the_network_at_step_0_is_the_prior_onnxruntime_gives(fastdepth, size, seed):
    """OnnxNetwork (torch: resizes, graph, output handling) against OnnxDepth (numpy + onnxruntime) on
    a rendered room frame at the working sizes of the analytic and photoreal scenes."""
    from dynadepth.synthetic import make_scene, render_clip

    image = render_clip(make_scene("room", frames=2, height=size[0], width=size[1], seed=seed)).rgb[0]
    prior = OnnxDepth(fastdepth)
    expected = prior(image)
    with torch.no_grad():
        ours = OnnxNetwork(prior)(torch.from_numpy(image).permute(2, 0, 1)[None].float() / 255)[0, 0].numpy()
    assert ours.shape == expected.shape == size
    assert _relative(ours, expected) <= RTOL
    assert expected.max() / expected.min() > 1.2  # a depth map, not a constant


def _tiny_depth_network(path, disparity=False):
    """An image-reading depth (or disparity) network: two convolutions, a resize back, Softplus + 0.1 at
    the end (positive), at a fixed 32 x 48 input, so the frames are resized to it and back. Its disparity
    grows toward the image's bottom, as a floor's does (so that it aligns to a scene's with a > 0)."""
    g = Graph(7)
    x = g.node("Relu", [g.bn(g.conv("image", 3, 8, strides=[2, 2], pads=[1, 1, 1, 1]), 8)])
    x = g.node("Resize", [g.conv(x, 8, 1, pads=[1, 1, 1, 1]), "", g.weight(values=[1, 1, 2, 2])], mode="linear")
    if disparity:
        ramp = np.broadcast_to(np.linspace(-1.0, 3.0, 32, dtype=np.float32)[:, None], (1, 1, 32, 48))
        x = g.node("Add", [g.node("Mul", [x, g.weight(values=0.2)]), g.weight(values=ramp)])
    path = g.save(path, x, 13, out_shape=(1, 1, 32, 48))
    if disparity:
        model = onnx.load(str(path))
        model.metadata_props.add(key="kind", value="disparity")
        onnx.save(model, str(path))
    return path


def _workspace(folder, ws, prior, config):
    from dynadepth.optimize.inputs import load_workspace
    from dynadepth.pipeline import run
    from dynadepth.prepare.workspace import Workspace
    from dynadepth.stages.base import RunOptions

    run(folder, ws, config, options=RunOptions(until="scale", prior=prior, cameras="gt", flow="gt"))
    return load_workspace(Workspace(ws), config.schedule.gaps, gt=str(folder))


@pytest.fixture(scope="module")
def room_96x160(seed, tmp_path_factory):
    """An orbit (strong parallax) large enough to triangulate the points a relative prior's alignment needs."""
    from dynadepth.synthetic import make_scene, render_clip, write_sintel_folder

    clip = render_clip(make_scene("orbit", frames=12, height=96, width=160, seed=seed))
    return write_sintel_folder(clip, tmp_path_factory.mktemp("room96"))


@pytest.mark.parametrize("kind", ["depth", "disparity"])
def test_step_0_of_finetuning_is_the_training_prior(room_96x160, tmp_path, kind):
    """The fine-tuned network at step 0 gives the prior onnxruntime gave the prior stage (WS/prior) to
    1e-4, and the model the run trains from gives the training prior: WS/prior itself, or for a
    relative network WS/prior_aligned, its disparity aligned to the cameras per frame (a / d + b)."""
    import json

    from dynadepth.optimize.depth_models import build_depth_model
    from dynadepth.optimize.train_config import requested_config

    model_file = _tiny_depth_network(tmp_path / "net.onnx", disparity=kind == "disparity")
    prior = f"onnx:{model_file}"
    config = requested_config("smoke", ["depth_model=finetune"], prior=prior)
    inputs = _workspace(room_96x160, tmp_path / "ws", prior, config)
    aligned = json.loads((tmp_path / "ws" / "scale.json").read_text()).get("alignment")
    assert (aligned is not None) == (kind == "disparity")  # a relative prior was aligned in scale and shift
    model = build_depth_model(inputs, config, tmp_path / "ws", prior)
    written = torch.from_numpy(np.stack([np.load(tmp_path / "ws" / "prior" / f"{n}.npy") for n in inputs.names]))
    with torch.no_grad():
        raw = model.network(inputs.images[:])[:, 0]
        depth = model(torch.arange(inputs.frames), inputs.images[:], inputs.prior[:])
    assert float(((raw - written).abs() / written).max()) <= RTOL
    training_prior = inputs.prior[:]
    if kind == "depth":
        assert float(((depth - training_prior).abs() / training_prior).max()) <= RTOL
    else:
        # in disparity, relative to each frame's median: where the shift b nearly cancels a / d, the aligned
        # depth magnifies the network's float rounding by a / (a + b d), up to 1000x at the clamp
        truth = 1.0 / training_prior
        scale = truth.flatten(1).median(dim=1).values.view(-1, 1, 1, 1)
        assert float(((1.0 / depth - truth).abs() / scale).max()) <= RTOL
        # the alignment is what makes it so: the network's own units differ
        assert float(((raw[:, None] - training_prior).abs() / training_prior).max()) > 0.05


def test_finetuning_an_onnx_network_trains_its_weights_and_resumes_bit_for_bit(room_folder, tmp_path):
    from dynadepth.optimize.depth_models import build_depth_model
    from dynadepth.optimize.train_config import requested_config
    from dynadepth.optimize.trainer import Trainer
    from dynadepth.runtime import set_threads

    set_threads(torch.get_num_threads())  # both trainers on one thread count (sums in one order)
    model_file = _tiny_depth_network(tmp_path / "net.onnx")
    prior = f"onnx:{model_file}"
    config = requested_config("smoke", ["depth_model=finetune", "lr_depth=1e-3", "gaps=1,2", "window=4",
                                   "pairs_per_epoch=24"], prior=prior)
    inputs = _workspace(room_folder, tmp_path / "ws", prior, config)

    def trainer():
        return Trainer(inputs, config, depth_model=build_depth_model(inputs, config, tmp_path / "ws", prior))

    straight = trainer()
    start = {k: v.clone() for k, v in straight.depth_model.state_dict().items()}
    straight.train()
    trained = straight.depth_model.state_dict()
    moved = [k for k in start if not torch.equal(start[k], trained[k])]
    conv_weights = [k for k in start if k.startswith("network.graph.") and start[k].ndim == 4]
    assert conv_weights and set(conv_weights) <= set(moved)  # the network's own convolutions were trained
    interrupted = trainer()
    interrupted.train(checkpoint=tmp_path / "last.pt", stop_after=3)
    resumed = trainer()
    resumed.load(tmp_path / "last.pt")
    assert resumed.step == 3
    resumed.train()
    for key, value in trained.items():
        assert torch.equal(value, resumed.depth_model.state_dict()[key]), key
    assert [h["total"] for h in straight.history] == [h["total"] for h in resumed.history]


def test_a_graph_that_cannot_be_fine_tuned_stops_the_run_before_any_stage(room_folder, tmp_path, capsys):
    from dynadepth.cli import main

    g = Graph()
    x = g.node("Round", [g.node("Relu", ["image"])])
    path = g.save(tmp_path / "odd.onnx", g.node("ReduceMean", [x], axes=[1], keepdims=1), 13)
    code = main(["run", str(room_folder), "-o", str(tmp_path / "ws"), "--prior", f"onnx:{path}",
                 "--depth-model", "finetune", "--preset", "smoke"])
    assert code == 2
    err = capsys.readouterr().err
    assert "odd.onnx" in err and "Round (1x)" in err and "--depth-model residual" in err
    assert not (tmp_path / "ws" / "frames").exists()  # nothing was computed first
