"""GMFlow: its building blocks against brute force, loading, and the real weights against exact flow."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dynadepth.io.errors import FormatError
from dynadepth.model import gmflow as gm


def test_windows_round_trip_and_order():
    x = torch.arange(2 * 8 * 12 * 3, dtype=torch.float32).view(2, 8, 12, 3)
    w = gm.to_windows(x, 4)
    assert w.shape == (2, 16, 6, 3)
    assert torch.equal(gm.from_windows(w, 4, 8, 12), x)
    # window 1 (row 0, column 1) starts at pixel (0, 3) and holds a 2x3 block, row-major
    assert torch.equal(w[0, 1, :, 0], x[0, 0:2, 3:6, 0].reshape(-1))


def brute_force_shifted_attention(q, k, v, splits):
    """Per-pixel attention over the pixels in the same window of the map rolled by half a window, and in
    the same region of the unrolled map (no wrap-around), written out pixel by pixel."""
    _, h, w, c = q.shape
    wh, ww = h // splits, w // splits
    sy, sx = wh // 2, ww // 2
    out = torch.zeros_like(q)

    def window(y, x):  # window index of pixel (y, x) of the original map after rolling by (-sy, -sx)
        ry, rx = (y - sy) % h, (x - sx) % w
        return ry // wh, rx // ww

    def region(y, x):  # rolled position's band: 0 inside, 1 / 2 the wrapped-around parts
        ry, rx = (y - sy) % h, (x - sx) % w
        band = lambda r, n, s, win: 0 if r < n - win else (1 if r < n - s else 2)  # noqa: E731
        return band(ry, h, sy, wh), band(rx, w, sx, ww)

    for y in range(h):
        for x in range(w):
            keys = [(yy, xx) for yy in range(h) for xx in range(w)
                    if window(yy, xx) == window(y, x) and region(yy, xx) == region(y, x)]
            ks = torch.stack([k[:, yy, xx] for yy, xx in keys], 1)  # (B, n, C)
            vs = torch.stack([v[:, yy, xx] for yy, xx in keys], 1)
            att = torch.softmax((ks @ q[:, y, x, :, None])[..., 0] / math.sqrt(c), dim=1)
            out[:, y, x] = (att[..., None] * vs).sum(1)
    return out


def test_shifted_window_attention_matches_brute_force():
    torch.manual_seed(0)
    q, k, v = (torch.randn(1, 8, 8, 4) for _ in range(3))
    mask = gm.shifted_window_mask(8, 8, 2, q.device)
    ours = gm.window_attention(q, k, v, 2, True, mask)
    # the -100 mask leaves exp(-100) of weight: equal to brute force to within that
    torch.testing.assert_close(ours, brute_force_shifted_attention(q, k, v, 2), atol=1e-5, rtol=1e-5)


def peaked_features(h, w):
    """A distinct one-hot code per pixel, large enough that a correlation softmax picks its match alone."""
    return 40.0 * torch.eye(h * w)[torch.randperm(h * w, generator=torch.Generator().manual_seed(0))].T.reshape(
        1, h * w, h, w)


def test_global_matching_finds_a_known_shift_both_ways():
    f0 = peaked_features(12, 16)
    f1 = torch.roll(f0, shifts=(2, -3), dims=(2, 3))  # content moves down 2, left 3: flow (-3, 2)
    flow = gm.global_matching(f0, f1, bidirectional=True)
    inner = (slice(None), slice(None), slice(3, -3), slice(4, -4))
    assert torch.allclose(flow[:1][inner][:, 0], torch.tensor(-3.0), atol=1e-3)
    assert torch.allclose(flow[:1][inner][:, 1], torch.tensor(2.0), atol=1e-3)
    assert torch.allclose(flow[1:][inner], -flow[:1][inner], atol=1e-3)  # backward = -forward


def test_local_matching_finds_a_shift_inside_its_radius_and_excludes_outside_pixels():
    f0 = peaked_features(10, 12)
    f1 = torch.roll(f0, shifts=(-1, 2), dims=(2, 3))  # flow (2, -1)
    flow = gm.local_matching(f0, f1, radius=4)
    assert torch.allclose(flow[0, 0, 2:-2, 1:-3], torch.tensor(2.0), atol=1e-3)
    assert torch.allclose(flow[0, 1, 2:-2, 1:-3], torch.tensor(-1.0), atol=1e-3)
    # at the left border no match lies outside the frame: the expected offset never points out of it
    assert float(flow[0, 0, :, 0].min()) >= 0.0


def test_shifted_reads_neighbours_with_zero_outside():
    x = torch.arange(12.0).view(1, 1, 3, 4)
    s = gm.shifted(x, 1, -1)  # x[y - 1, x + 1]
    assert s[0, 0, 1, 0] == x[0, 0, 0, 1] and s[0, 0, 0, 0] == 0 and s[0, 0, 2, 3] == 0


def test_position_code_is_the_same_in_every_window():
    f = torch.zeros(1, 8, 8, 12)
    coded = gm.add_position(f, 2)
    assert torch.equal(coded[..., :4, :6], coded[..., 4:, 6:])
    assert not torch.equal(coded[..., 0, 0], coded[..., 0, 1])


def test_checkpoints_load_plain_wrapped_and_prefixed(tmp_path):
    torch.manual_seed(1)
    state = gm.GMFlow().state_dict()
    torch.save(state, tmp_path / "plain.pth")
    torch.save({"model": {f"module.{k}": v for k, v in state.items()}, "step": 3}, tmp_path / "release.pth")
    a, b = gm.load_gmflow(tmp_path / "plain.pth"), gm.load_gmflow(tmp_path / "release.pth")
    for (name, p), (_, q) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert torch.equal(p, q), name
        assert torch.equal(p, state[name])


def test_wrong_weights_and_missing_weights_are_explained(tmp_path):
    torch.save({"conv.weight": torch.zeros(3)}, tmp_path / "other.pth")
    with pytest.raises(FormatError, match="not GMFlow-with-refinement weights"):
        gm.load_gmflow(tmp_path / "other.pth")
    with pytest.raises(FileNotFoundError, match="official GMFlow release"):
        gm.load_gmflow(tmp_path / "none.pth")
    with pytest.raises(ValueError, match="gmflow:FILE"):
        gm.GMFlowEstimator(None)


def test_network_size_upsamples_small_frames_only():
    est = gm.GMFlowEstimator.__new__(gm.GMFlowEstimator)
    est.min_side = 384
    assert est.network_size(128, 224) == (384, 672)
    assert est.network_size(436, 1024) == (448, 1024)  # padded, not resized
    assert est.upsampled(128, 224) and not est.upsampled(436, 1024)


@pytest.fixture(scope="module")
def gmflow_estimator(real_model):
    return gm.GMFlowEstimator(real_model("gmflow-with-refine.pkl"), min_side=256)


def test_real_gmflow_against_exact_flow_and_its_own_backward_flow(gmflow_estimator):
    """The released weights on a synthetic room pair (128x224, run at 256x448): sub-pixel on static pixels
    (median 0.4 px measured; DIS 0.04 px on this texture), moving objects tracked, and the backward flow
    consistent with the forward flow."""
    from dynadepth.io.images import to_uint8
    from dynadepth.prepare.flow import consistency
    from dynadepth.synthetic import make_scene

    scene = make_scene("room", frames=8, height=128, width=224, seed=5)
    a, b = to_uint8(scene.render_rgb(2)), to_uint8(scene.render_rgb(3))
    truth, visible = scene.flow(2, 3)
    moving = scene.dynamic_mask(2)
    forward, backward = gmflow_estimator.both([a], [b])[0]
    error = np.linalg.norm(forward - truth, axis=-1)
    assert float(np.median(error[visible & ~moving])) < 1.0
    assert float(np.median(error[visible & moving])) < 1.5
    assert float(consistency(forward, backward)[visible].mean()) > 0.6
    single = gmflow_estimator(a, b)  # the one-direction path gives the same forward flow
    np.testing.assert_allclose(single, forward, atol=1e-2)


@pytest.mark.slow
def test_real_gmflow_refined_by_dis_through_the_flow_stage(gmflow_estimator, real_model, tmp_path):
    """--flow gmflow:FILE as a run computes it (refined by DIS by default): these weights read motions short
    (a 1-pixel shift as 0.15 px); the written flow is sub-pixel on static pixels, where the network's own is not."""
    from dynadepth.io.flow_files import load_flow
    from dynadepth.io.images import to_uint8
    from dynadepth.prepare.flow import compute_flow
    from dynadepth.synthetic import make_scene

    scene = make_scene("room", frames=8, height=128, width=224, seed=5)
    frames = np.stack([to_uint8(scene.render_rgb(k)) for k in (2, 3)])
    truth, visible = scene.flow(2, 3)
    static = visible & ~scene.dynamic_mask(2)
    raw = gmflow_estimator.both([frames[0]], [frames[1]])[0][0]
    compute_flow(frames, tmp_path, f"gmflow:{real_model('gmflow-with-refine.pkl')}", (1,), size=256)
    written = load_flow(tmp_path, 0, 1)[0]
    raw_error = float(np.median(np.linalg.norm(raw - truth, axis=-1)[static]))
    refined_error = float(np.median(np.linalg.norm(written - truth, axis=-1)[static]))
    assert refined_error < min(0.2, 0.6 * raw_error), (raw_error, refined_error)
