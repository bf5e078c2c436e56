import copy
import math

import pytest
import torch

from dynadepth.model import MLPMotion, ResidualDepth, SceneFlowMLP, SceneNormalizer, StaticMotion, positional_encoding
from dynadepth.model.depth import bilinear_resize, shifted_filter


def test_positional_encoding_values():
    x = torch.tensor([[0.5, 0.0]])
    enc = positional_encoding(x, frequencies=3)
    assert enc.shape == (1, 2 * 2 * 3)
    # channel 0 = 0.5: [sin(pi/2), cos(pi/2), sin(pi), cos(pi), sin(3pi/2), cos(3pi/2)]
    expected = [1.0, 0.0, 0.0, -1.0, -1.0, 0.0]
    torch.testing.assert_close(enc[0, :6], torch.tensor(expected), atol=1e-6, rtol=0)
    torch.testing.assert_close(enc[0, 6:], torch.tensor([0.0, 1.0] * 3), atol=1e-6, rtol=0)


@pytest.fixture
def mlp():
    torch.manual_seed(0)
    normalizer = SceneNormalizer(centre=(0.0, 0.0, 3.0), radius=4.0, frames=10)
    return SceneFlowMLP(normalizer, output_scale=0.5).double()  # large output so unrolling moves points


def test_mlp_shape_and_architecture(mlp):
    linears = [m for m in mlp.net if isinstance(m, torch.nn.Linear)]
    assert [m.in_features for m in linears] == [128, 256, 256, 256, 256]
    assert linears[-1].out_features == 3
    out = mlp(torch.zeros(7, 5, 3, dtype=torch.float64), 2.0)
    assert out.shape == (7, 5, 3)


def test_unrolling_k_steps_equals_k_single_steps(mlp):
    points = torch.randn(50, 3, dtype=torch.float64)
    for k in (1, 2, 4, 8):
        unrolled = mlp.unroll(points, 1, 1 + k)
        current = points.clone()
        for step in range(1, 1 + k):
            current = current + mlp(current, float(step))
        torch.testing.assert_close(unrolled, current - points)
    assert torch.equal(mlp.unroll(points, 3, 3), torch.zeros_like(points))
    # unrolling composes: S_{1->5} = S_{1->3} + S_{3->5}(X + S_{1->3})
    first = mlp.unroll(points, 1, 3)
    torch.testing.assert_close(mlp.unroll(points, 1, 5), first + mlp.unroll(points + first, 3, 5))
    with pytest.raises(ValueError, match="j >= i"):
        mlp.unroll(points, 4, 2)


def test_time_is_normalised_to_the_clip_without_wrapping(mlp):
    from dynadepth.model.encoding import positional_encoding

    n = mlp.normalizer
    like = torch.zeros(1, dtype=torch.float64)
    first, last = n.time(0, like), n.time(n.frames - 1, like)
    assert first.item() == pytest.approx(-0.8) and last.item() == pytest.approx(0.8)
    # the encoding has period 2: the first and last frames must not encode alike (over [-1, 1] they did, to 1e-14)
    codes = positional_encoding(torch.stack([first, last])[:, None], 16)  # (2 times, 1 channel)
    assert (codes[0] - codes[1]).abs().max() > 0.5
    # and every frame encodes unlike every other
    times = torch.stack([n.time(t, like) for t in range(n.frames)])
    codes = positional_encoding(times[:, None], 16)
    gaps = torch.cdist(codes, codes) + torch.eye(n.frames, dtype=codes.dtype) * 1e9
    assert gaps.min() > 0.1


def test_motion_models(mlp):
    points = torch.randn(4, 3, dtype=torch.float64)
    target = points + 1.0
    assert torch.equal(StaticMotion().scene_flow(points, 0, 3, target), torch.zeros_like(points))
    torch.testing.assert_close(MLPMotion(mlp).scene_flow(points, 0, 3, target), mlp.unroll(points, 0, 3))


def test_the_motion_interface_agrees_with_the_unrolling(mlp):
    """What the trainer reads through MotionModel (batched unrolling, one step, k steps carried) is the
    paper's Eq. 6 unrolling of the MLP; the baselines answer what their definitions say."""
    from dynadepth.model.motion import AnalyticMotion, make_motion

    points = torch.randn(3, 5, 3, dtype=torch.float64)  # 3 anchors at frames 2, 3, 4
    motion = make_motion("mlp", mlp)
    steps = motion.unrolled(points, torch.tensor([[2.0], [3.0], [4.0]], dtype=torch.float64), [3, 2, 2])
    assert [s.shape[0] for s in steps] == [3, 3, 1]
    for a in range(3):
        for k in range(1, 4 if a == 0 else 3):
            torch.testing.assert_close(steps[k - 1][a], mlp.unroll(points[a], 2 + a, 2 + a + k))
    torch.testing.assert_close(motion.carry(points[0], 2, 3) - points[0], mlp.unroll(points[0], 2, 5))
    torch.testing.assert_close(motion.step(points[1], 3.0), mlp(points[1], 3.0).float())
    static = make_motion("static", mlp)
    assert torch.equal(static.carry(points[0], 0, 4), points[0]) and not static.learned and motion.learned
    analytic = make_motion("analytic", mlp)
    assert isinstance(analytic, AnalyticMotion) and analytic.reads_flow and analytic.carry(points[0], 0, 1) is None
    with pytest.raises(ValueError, match="motion 'spline'"):
        make_motion("spline", mlp)


@pytest.fixture
def residual():
    """A fresh residual model over 5 frames, and frames 1 and 3 of a random 16x24 clip with its prior."""
    torch.manual_seed(0)
    model = ResidualDepth(frames=5, width=8)
    images = torch.rand(2, 3, 16, 24)
    prior = torch.rand(2, 1, 16, 24) * 5 + 1
    return model, images, prior, torch.tensor([1, 3])


def test_residual_depth_starts_at_the_prior_and_learns(residual):
    model, images, prior, indices = residual
    depth = model(indices, images, prior)
    torch.testing.assert_close(depth, prior, rtol=0, atol=0)
    (depth.log().mean()).backward()
    assert model.head.weight.grad.abs().sum() > 0
    assert model.log_scale.grad[1] != 0 and model.log_scale.grad[0] == 0
    assert model.deformation.grad[3].abs().sum() > 0 and model.deformation.grad[0].abs().sum() == 0
    with torch.no_grad():
        model.log_scale[3] = math.log(2.0)
    torch.testing.assert_close(model(indices, images, prior)[1], 2 * prior[1])


def test_residual_correction_is_bounded_and_grid_deforms_smoothly():
    model = ResidualDepth(frames=2, width=8, grid=(2, 3))
    images = torch.rand(1, 3, 16, 24)
    prior = torch.ones(1, 1, 16, 24)
    with torch.no_grad():
        model.head.bias.fill_(50.0)  # a runaway correction...
        depth = model(torch.tensor([0]), images, prior)
    assert depth.max() <= 4.0 + 1e-4  # ...is held to exp(log 4)
    with torch.no_grad():
        model.head.bias.zero_()
        model.deformation[1, 0, 0, 0] = math.log(2.0)  # top-left grid node
        depth = model(torch.tensor([1]), images, prior)[0, 0]
    assert depth[0, 0] == pytest.approx(2.0, rel=1e-5)  # at the node
    assert depth[-1, -1] == pytest.approx(1.0, rel=1e-5)  # far corner untouched
    assert 1.0 < depth[4, 6] < 2.0  # in between: interpolated


def test_residual_detail_filter_keeps_the_depth_range_and_can_remove_pixel_noise():
    # Ground truth: a smooth depth ramp; the prior carries 5% per-pixel log-depth noise on top.
    torch.manual_seed(1)
    height, width = 48, 64
    v, u = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    clean = (2.0 + 0.03 * u + 0.02 * v).float()[None, None]
    noise = 0.05 * torch.randn(1, 1, height, width)
    prior = clean * noise.exp()
    images = torch.rand(1, 3, height, width)
    model = ResidualDepth(frames=1, width=8, grid=(0, 0), detail_kernel=5)
    frame = torch.tensor([0])
    inner = (slice(None), slice(None), slice(2, -2), slice(2, -2))
    with torch.no_grad():
        # Weights that would be a gain of 3 on the log prior (stretching its depth range) if the filter
        # were not zero-sum: as 3 (identity - box5) it leaves a planar log-depth ramp unchanged inside
        # the border, while the same weights move a noisy prior's pixels a lot.
        model.detail.zero_()
        model.detail[0, 0, 2, 2] = 3.0
        ramp = (0.2 + 0.01 * u - 0.02 * v).float()[None, None].exp()
        torch.testing.assert_close(model(frame, images, ramp)[inner], ramp[inner], rtol=1e-4, atol=0)
        assert (model(frame, images, prior).log() - prior.log())[inner].abs().mean() > 0.1
        model.detail.zero_()
        model.detail[0, 0, 2, 2] = -1.0
        error = model(frame, images, prior).log() - clean.log()
    assert error[inner].std() < 0.3 * noise[inner].std()
    assert error[inner].mean().abs() < 0.005


def test_residual_detail_edge_gate_keeps_depth_edges_and_still_smooths_planes():
    # A slanted plane with a depth step (log +0.5) at column 32, 2% per-pixel log noise (as the simulated
    # prior's); the filter set to the 5x5 mean (weights -1 at the centre).
    torch.manual_seed(2)
    height, width = 40, 64
    v, u = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    clean = (0.3 + 0.01 * u + 0.005 * v + 0.5 * (u >= 32)).float()[None, None]
    noise = 0.02 * torch.randn(1, 1, height, width)
    prior = (clean + noise).exp()
    images = torch.rand(1, 3, height, width)
    outputs = {}
    for sigma in (0.0, 0.01):
        model = ResidualDepth(frames=1, width=8, grid=(0, 0), detail_kernel=5, detail_edge_sigma=sigma)
        with torch.no_grad():
            model.detail[0, 0, 2, 2] = -1.0
            outputs[sigma] = model(torch.tensor([0]), images, prior).log() - clean
    rows = slice(3, -3)
    edge, plane = slice(30, 34), slice(6, 24)
    # ungated, the step is smeared over the columns next to it; gated, they keep (about) the prior
    smeared = outputs[0.0][..., rows, edge].abs().mean()
    assert smeared > 0.05
    assert outputs[0.01][..., rows, edge].abs().mean() < 0.3 * smeared
    # on the plane the gated filter still removes most of the noise
    assert outputs[0.01][..., rows, plane].std() < 0.6 * noise[..., rows, plane].std()


def test_residual_edge_gates_are_each_frames_own_whatever_the_batch():
    # The gate of a frame is computed once and reused: every batch (frames in any order, repeated, new
    # ones, a frame cropped to its first rows as the precision measurement passes it) must give the depth
    # and gradients of a model computing every gate afresh.
    torch.manual_seed(3)
    frames, height, width = 4, 24, 40
    images = torch.rand(frames, 3, height, width)
    prior = (1.5 + torch.rand(frames, 1, height, width)).exp()
    model = ResidualDepth(frames=frames, width=8, grid=(2, 3), detail_kernel=5, detail_edge_sigma=0.05)
    with torch.no_grad():
        model.detail.normal_(0, 0.3)
    fresh_model = copy.deepcopy(model)
    ungated = copy.deepcopy(model)
    ungated.detail_edge_sigma = 0.0
    seen: set[int] = set()
    for batch, rows in (([0, 2], height), ([2, 1, 3], height), ([0], 16), ([3, 3, 0], height), ([1], height)):
        indices = torch.tensor(batch)
        depth = model(indices, images[indices, :, :rows], prior[indices, :, :rows])
        (grad,) = torch.autograd.grad(depth.log().sum(), model.detail)
        fresh_model._gates.clear()
        fresh = fresh_model(indices, images[indices, :, :rows], prior[indices, :, :rows])
        (grad_fresh,) = torch.autograd.grad(fresh.log().sum(), fresh_model.detail)
        assert torch.equal(depth, fresh)
        assert torch.equal(grad, grad_fresh)
        assert not torch.allclose(ungated(indices, images[indices, :, :rows], prior[indices, :, :rows]), depth)
        seen |= {(i, rows) for i in batch}
        assert sorted((i, h) for i, _, h, _ in model._gates) == sorted(seen)  # one gate a frame and size, kept


def test_residual_depth_under_bf16_autocast(residual):
    # the `fast` preset's bf16_depth: step 0 still reproduces the prior exactly (the zero correction is
    # exact in bf16), and a model with a real correction stays within 0.5% of its fp32 depth.
    model, images, prior, indices = residual
    with torch.autocast("cpu", dtype=torch.bfloat16):
        depth = model(indices, images, prior)
    assert depth.dtype == torch.float32
    torch.testing.assert_close(depth, prior, rtol=0, atol=0)
    with torch.no_grad():
        for layer in (model.head, model.refine[2]):
            layer.weight.normal_(0, 0.02)
    reference = model(indices, images, prior)
    assert (reference / prior).log().abs().mean() > 0.02  # a correction that is really there
    with torch.autocast("cpu", dtype=torch.bfloat16):
        depth = model(indices, images, prior)
    assert ((depth - reference).abs() / reference).max() < 0.005


@pytest.mark.parametrize("align_corners", [False, True])
@pytest.mark.parametrize(("shape", "size"), [((3, 2, 7, 9), (24, 40)), ((2, 1, 6, 10), (224, 384)),
                                             ((1, 1, 20, 30), (9, 13))])
def test_bilinear_resize_is_torchs_bilinear_interpolation_forward_and_backward(shape, size, align_corners):
    x = torch.randn(*shape, dtype=torch.float64, requires_grad=True)
    reference = torch.nn.functional.interpolate(x, size=size, mode="bilinear", align_corners=align_corners)
    weights = torch.randn_like(reference)
    (grad_reference,) = torch.autograd.grad((reference * weights).sum(), x)
    resized = bilinear_resize(x, size, align_corners=align_corners)
    (grad,) = torch.autograd.grad((resized * weights).sum(), x)
    torch.testing.assert_close(resized, reference, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(grad, grad_reference, rtol=1e-12, atol=1e-12)
    with torch.autocast("cpu", dtype=torch.bfloat16):  # fp32 whatever the autocast around it
        assert bilinear_resize(x.detach().to(torch.bfloat16), size, align_corners=align_corners).dtype == torch.float32


def test_shifted_filter_is_a_one_channel_correlation_forward_and_backward():
    torch.manual_seed(3)
    padded = torch.randn(3, 1, 20, 27)
    kernel = torch.randn(5, 5, requires_grad=True)
    reference = torch.nn.functional.conv2d(padded, kernel[None, None])  # conv2d correlates (no flip)
    weights = torch.randn_like(reference)
    (grad_reference,) = torch.autograd.grad((reference * weights).sum(), kernel)
    out = shifted_filter(padded, kernel)
    (grad,) = torch.autograd.grad((out * weights).sum(), kernel)
    assert out.shape == (3, 1, 16, 23)
    torch.testing.assert_close(out, reference, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(grad, grad_reference, rtol=1e-4, atol=1e-4)
    # an asymmetric kernel tells correlation from convolution: one off-centre tap picks a shifted pixel
    one = torch.zeros(5, 5)
    one[0, 4] = 1.0
    assert torch.equal(shifted_filter(padded, one)[0, 0], padded[0, 0, 0:16, 4:27])


def test_normalised_space_keeps_the_scene_as_it_is_and_squeezes_what_lies_beyond_it():
    """Coordinates within SPACE_LINEAR are (X - centre) / radius exactly; farther ones (the sky at 100x the
    radius) stay within SPACE_BOUND, in order and without a jump, so the periodic encoding never wraps them
    onto the scene (period 2: a coordinate of 1.5 would encode as -0.5)."""
    from dynadepth.model.scene_flow import SPACE_BOUND, SPACE_LINEAR

    normalizer = SceneNormalizer(centre=(1.0, -2.0, 3.0), radius=4.0, frames=10)
    centre = torch.tensor(normalizer.centre, dtype=torch.float64)
    inside = centre + 4.0 * (torch.rand(200, 3, dtype=torch.float64) * 1.8 - 0.9)
    assert torch.equal(normalizer.points(inside), (inside - centre) / 4.0)
    offsets = torch.tensor([0.9 - 1e-7, 0.9 + 1e-7, 0.95, 1.0, 1.5, 3.0, 100.0], dtype=torch.float64)
    far = centre + 4.0 * torch.stack([offsets, -offsets, torch.zeros_like(offsets)], dim=-1)
    x = normalizer.points(far)
    steps = x[:, 0].diff()  # in order; tanh saturates in float64 far out
    assert torch.all(steps[:4] > 0) and torch.all(steps >= 0)
    assert torch.equal(x[:, 1], -x[:, 0]) and torch.all(x[:, 2] == 0)
    assert x[:, 0].max() <= SPACE_BOUND and abs(float(x[1, 0] - x[0, 0])) < 1e-6  # no jump at SPACE_LINEAR
    assert x[-1, 0] > SPACE_LINEAR + 0.99 * (SPACE_BOUND - SPACE_LINEAR)
