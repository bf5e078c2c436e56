import numpy as np
import pytest

from dynadepth.metrics import evaluate_sequence
from dynadepth.synthetic import PriorConfig, make_scene, simulate_prior


def _truth(name, seed, frames=48):
    scene = make_scene(name, frames=frames, seed=seed)  # default size 128x224: ground truth only, no colour
    depth = np.stack([scene.depth(i) for i in range(frames)])
    index = np.stack([scene.truth(i).object_index for i in range(frames)])
    dynamic = np.stack([scene.dynamic_mask(i) for i in range(frames)])
    return scene, depth, index, dynamic


@pytest.mark.parametrize("name", ["cube", "room"])
def test_default_error_is_that_of_a_real_network(name, seed):
    """L1 rel between 0.2 and 0.6 in static and dynamic regions (MiDaS on Sintel: 0.45)."""
    scene, depth, index, dynamic = _truth(name, seed)
    prior, info = simulate_prior(depth, index, scene.moving_objects, seed)
    metrics = evaluate_sequence(prior, depth, dynamic)
    for region in ("full", "dynamic", "static"):
        assert 0.2 <= metrics[region]["l1_rel"] <= 0.6, f"seed {seed} {region}: {metrics[region]['l1_rel']:.3f}"
    assert info["label"] == "simulated"


def test_strength_zero_is_ground_truth_and_strength_grows_error(seed):
    scene, depth, index, _ = _truth("room", seed, frames=8)
    exact, _ = simulate_prior(depth, index, scene.moving_objects, seed, PriorConfig(strength=0.0))
    np.testing.assert_allclose(exact, depth, rtol=1e-6)
    errors = [evaluate_sequence(simulate_prior(depth, index, scene.moving_objects, seed,
                                               PriorConfig(strength=s))[0], depth)["full"]["l1_rel"]
              for s in (0.25, 0.5, 1.0)]
    assert errors[0] < errors[1] < errors[2], f"seed {seed}: {errors}"


def test_flicker_is_per_frame_and_seeded(seed):
    scene, depth, index, _ = _truth("cube", seed, frames=16)
    a, info = simulate_prior(depth, index, scene.moving_objects, seed)
    b, _ = simulate_prior(depth, index, scene.moving_objects, seed)
    c, _ = simulate_prior(depth, index, scene.moving_objects, seed + 1)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert np.all(np.isfinite(a)) and np.all(a > 0)
    gains = np.array(info["disparity_gain"])
    assert gains.std() > 0.02 and len(gains) == 16  # independent per frame
    for factors in info["object_depth_factor"].values():
        assert all(0.7 - 1e-9 <= f <= 1.4 + 1e-9 for f in factors)
        assert max(abs(np.log(f)) for f in factors) > np.log(1.1)


def test_moving_object_depth_is_misjudged(seed):
    """With only the object term on, static pixels are exact and each object is off by its factor."""
    scene, depth, index, dynamic = _truth("room", seed, frames=6)
    config = PriorConfig(affine_scale_std=0, affine_shift_std=0, spatial_amplitude=0, edge_blur_sigma=0,
                         noise_std=0)
    prior, info = simulate_prior(depth, index, scene.moving_objects, seed, config)
    np.testing.assert_allclose(prior[~dynamic], depth[~dynamic], rtol=1e-6)
    for key, factors in info["object_depth_factor"].items():
        sel = index[0] == int(key)
        if sel.any():
            np.testing.assert_allclose(prior[0][sel] / depth[0][sel], factors[0], rtol=1e-5)
