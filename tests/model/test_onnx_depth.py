"""--prior onnx:FILE: tiny ONNX graphs with a known function, and the real FastDepth network."""

from __future__ import annotations

import numpy as np
import pytest

onnx = pytest.importorskip("onnx", reason="the tiny test models are built with onnx: pip install 'dynadepth[dev]'")
pytest.importorskip("onnxruntime", reason="--prior onnx needs onnxruntime: pip install 'dynadepth[onnx]'")
from onnx import TensorProto, helper  # noqa: E402

from dynadepth.io.errors import FormatError  # noqa: E402
from dynadepth.model.onnx_depth import OnnxDepth  # noqa: E402

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406])
IMAGENET_STD = np.array([0.229, 0.224, 0.225])


def channel_mean_model(path, layout="NCHW", size=None, offset=5.0, metadata=None, inputs=1):
    """An ONNX model whose output is mean over channels of its input + offset, shaped (1, 1, H, W)."""
    h, w = size if size else ("h", "w")
    shape = [1, 3, h, w] if layout == "NCHW" else [1, h, w, 3]
    ins = [helper.make_tensor_value_info(f"image{k}", TensorProto.FLOAT, shape) for k in range(inputs)]
    axis = 1 if layout == "NCHW" else 3
    nodes = [helper.make_node("ReduceMean", ["image0", "axes"], ["m"], keepdims=1),
             helper.make_node("Add", ["m", "offset"], ["s"])]
    inits = [helper.make_tensor("axes", TensorProto.INT64, [1], [axis]),
             helper.make_tensor("offset", TensorProto.FLOAT, [], [offset])]
    if layout == "NHWC":  # (1, H, W, 1) -> (1, 1, H, W)
        nodes.append(helper.make_node("Transpose", ["s"], ["depth"], perm=[0, 3, 1, 2]))
    else:
        nodes.append(helper.make_node("Identity", ["s"], ["depth"]))
    out = helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, 1, h, w])
    graph = helper.make_graph(nodes, "mean", ins, [out], initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    for key, value in (metadata or {}).items():
        model.metadata_props.add(key=key, value=value)
    onnx.save(model, str(path))
    return path


def flat_image(value=(200, 100, 50), size=(40, 70)):
    return np.broadcast_to(np.array(value, np.uint8), (*size, 3)).copy()


@pytest.mark.parametrize("layout", ["NCHW", "NHWC"])
def test_output_is_the_models_function_of_rgb_in_0_1(tmp_path, layout):
    net = OnnxDepth(channel_mean_model(tmp_path / "m.onnx", layout))
    depth = net(flat_image())
    assert depth.shape == (40, 70)
    np.testing.assert_allclose(depth, (200 + 100 + 50) / 3 / 255 + 5.0, rtol=1e-5)


def test_imagenet_normalisation_from_option_and_from_metadata(tmp_path):
    expected = float(np.mean((np.array([200, 100, 50]) / 255 - IMAGENET_MEAN) / IMAGENET_STD)) + 5.0
    by_option = OnnxDepth(channel_mean_model(tmp_path / "a.onnx"), normalize="imagenet")(flat_image())
    by_meta = OnnxDepth(channel_mean_model(tmp_path / "b.onnx", metadata={"normalize": "imagenet"}))(flat_image())
    np.testing.assert_allclose(by_option, expected, rtol=1e-5)
    np.testing.assert_allclose(by_meta, expected, rtol=1e-5)


def test_disparity_output_becomes_its_inverse(tmp_path):
    net = OnnxDepth(channel_mean_model(tmp_path / "d.onnx", offset=1.0), kind="disparity")
    expected_disparity = (200 + 100 + 50) / 3 / 255 + 1.0
    np.testing.assert_allclose(net(flat_image()), 1.0 / expected_disparity, rtol=1e-5)
    meta = OnnxDepth(channel_mean_model(tmp_path / "e.onnx", offset=1.0, metadata={"kind": "disparity"}))
    np.testing.assert_allclose(meta(flat_image()), 1.0 / expected_disparity, rtol=1e-5)


def test_input_size_fixed_by_the_graph_or_dynamic(tmp_path):
    fixed = OnnxDepth(channel_mean_model(tmp_path / "f.onnx", size=(96, 160)))
    assert fixed.input_size(252, 448) == (96, 160)
    with pytest.raises(ValueError, match="fixed 160x96"):
        OnnxDepth(channel_mean_model(tmp_path / "g.onnx", size=(96, 160)), size=200)
    dynamic = OnnxDepth(channel_mean_model(tmp_path / "h.onnx"), size=256)
    h, w = dynamic.input_size(252, 448)
    assert h % 32 == 0 and w % 32 == 0 and h == 256 and abs(w / h - 448 / 252) < 0.1
    vit = OnnxDepth(channel_mean_model(tmp_path / "i.onnx", metadata={"multiple": "14", "input_size": "518"}))
    assert vit.input_size(252, 448) == (518, 924)


def test_models_that_do_not_fit_name_their_inputs_and_outputs(tmp_path):
    with pytest.raises(FormatError, match=r"image0 \[1, 3, 'h', 'w'\].*image1"):
        OnnxDepth(channel_mean_model(tmp_path / "two.onnx", inputs=2))
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(FormatError, match=r"junk\.onnx: onnxruntime cannot load it"):
        OnnxDepth(tmp_path / "junk.onnx")
    with pytest.raises(FileNotFoundError, match="no such file"):
        OnnxDepth(tmp_path / "missing.onnx")


def test_negative_depth_output_suggests_disparity(tmp_path):
    net = OnnxDepth(channel_mean_model(tmp_path / "n.onnx", offset=-5.0))
    with pytest.raises(FormatError, match="`prior_kind=disparity`"):
        net(flat_image())


def test_fastdepth_gives_plausible_metric_depth_nearer_where_the_scene_is_nearer(real_model):
    """The real FastDepth network (NYU, metric, 224x224 input) on a synthetic room frame at 128x224: the
    map has the frame's size, metres in an indoor range, and orders depth like the truth on average
    (Spearman correlation with the exact depth clearly positive), though blurred."""
    from scipy.stats import spearmanr

    from dynadepth.io.images import to_uint8
    from dynadepth.synthetic import make_scene

    scene = make_scene("room", frames=4, height=128, width=224, seed=3)
    net = OnnxDepth(real_model("fastdepth_7.onnx"))
    assert net.fixed == (224, 224) and net.kind == "depth" and net.normalize == "none"
    depth = net(to_uint8(scene.render_rgb(0)))
    assert depth.shape == (128, 224) and np.all(depth > 0)
    assert 0.5 < float(np.median(depth)) < 10.0
    rho = spearmanr(depth.ravel(), scene.depth(0).ravel()).statistic
    assert rho > 0.2, rho
