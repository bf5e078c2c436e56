import numpy as np
import pytest

from dynadepth.prepare.scale import calibrate, triangulate_from_flow


def test_triangulated_points_have_the_true_depth(room_video_clip):
    clip = room_video_clip
    flow, visible = clip.flow(2, 10)
    static = visible & ~clip.dynamic_mask[2]
    uv, depth = triangulate_from_flow(flow, static, clip.K[2], clip.world_from_cam[2], clip.K[10],
                                      clip.world_from_cam[10], np.random.default_rng(0))
    assert len(depth) > 200
    truth = clip.depth[2][np.rint(uv[:, 1]).astype(int), np.rint(uv[:, 0]).astype(int)]
    assert np.median(np.abs(depth / truth - 1)) < 1e-3


def test_scale_is_the_mean_of_per_frame_median_ratios():
    rng = np.random.default_rng(0)
    prior = rng.uniform(1, 5, (3, 20, 30)).astype(np.float32)
    sparse = []
    for i, ratio in enumerate((2.0, 3.0, 4.0)):
        uv = np.stack([rng.integers(0, 30, 50), rng.integers(0, 20, 50)], 1).astype(np.float32)
        sparse.append((uv, prior[i][uv[:, 1].astype(int), uv[:, 0].astype(int)] / ratio))
    assert calibrate(prior, [*sparse, None])["scale"] == pytest.approx(3.0)
    with pytest.raises(ValueError, match="enough sparse points"):
        calibrate(prior, [None, None, None])


def _relative(depth, rng, shift=(0.1, 0.3)):
    """What a relative network gives: disparity with its own scale and a shift of 10-30% of its median, per frame."""
    out = []
    for d in depth:
        a = rng.uniform(5, 50)
        out.append(a / d + rng.uniform(*shift) * np.median(a / d))
    return np.stack(out)


def _sparse(depth, rng, count=300, outliers=0.15):
    """Sparse points with the true depth at random pixels, a share of them wrong by a factor 0.3-3."""
    n, h, w = depth.shape
    out = []
    for i in range(n):
        uv = np.stack([rng.uniform(0, w - 1, count), rng.uniform(0, h - 1, count)], axis=1).astype(np.float32)
        from dynadepth.prepare.scale import sample_depth

        d = sample_depth(depth[i], uv).astype(np.float64)
        bad = rng.random(count) < outliers
        d[bad] *= rng.uniform(0.3, 3.0, bad.sum())
        out.append((uv, d.astype(np.float32)))
    return out


def test_a_robust_line_fit_ignores_outliers(seed):
    from dynadepth.prepare.scale import fit_scale_shift

    rng = np.random.default_rng(seed)
    x = rng.uniform(0.1, 2.0, 400)
    y = 3.0 * x + 0.7 + rng.normal(0, 0.01, 400)
    bad = rng.random(400) < 0.2
    y[bad] += rng.uniform(1, 5, bad.sum())
    a, b, kept = fit_scale_shift(x, y)
    assert a == pytest.approx(3.0, rel=0.01) and b == pytest.approx(0.7, abs=0.02), f"seed {seed}"
    # it keeps the true points, at most a few of their noisiest (over 300 seeds 0-1.75% fewer): the bound
    # follows this draw's share of outliers, itself 20% +- 2% (a fixed 0.75-0.85 failed at 0.855)
    assert 1 - bad.mean() - 0.03 < kept <= 1 - bad.mean() + 1e-9, f"seed {seed}"


def test_scale_and_shift_alignment_recovers_depth_that_a_scale_alone_cannot(room_clip, seed):
    from dynadepth.prepare.scale import align_disparity

    rng = np.random.default_rng(seed)
    depth = room_clip.depth.astype(np.float64)
    prior = 1.0 / _relative(depth, rng)  # the relative network's disparity as depth, as the priors store it
    sparse = _sparse(depth, rng)
    sparse[3] = None  # a frame without points borrows its neighbour's fit
    sparse[4] = (sparse[4][0][:5], sparse[4][1][:5])  # too few points
    aligned, record = align_disparity(prior.astype(np.float32), sparse)
    assert record["3"]["from_frame"] in (2, 5) and record["4"]["from_frame"] in (2, 5, 3)

    def error(d, frames):
        return np.median(np.abs(d[frames] - depth[frames]) / depth[frames])

    fitted = [i for i in range(len(depth)) if i not in (3, 4)]
    assert error(aligned, fitted) < 0.01, f"seed {seed}"
    scale_only = prior * np.median(depth / prior, axis=(1, 2), keepdims=True)  # the best single factor per frame
    # a room spans about 1:3 in depth, so a 10-30% shift bends it by a few percent: 3x the aligned error at least
    assert error(scale_only, fitted) > max(0.015, 3 * error(aligned, fitted)), f"seed {seed}"


def test_the_pipeline_aligns_a_disparity_prior_and_keeps_a_depth_prior_scale_only(room_clip, room_folder, tmp_path,
                                                                                     seed):
    import json

    from dynadepth.cli import main
    from dynadepth.io.atomic import save_npy

    rng = np.random.default_rng(seed)
    disparity = _relative(room_clip.depth.astype(np.float64), rng)
    folder = tmp_path / "disparity"
    for i, d in enumerate(disparity):
        save_npy(folder / f"frame_{i + 1:04d}.npy", d.astype(np.float32))
    base = ["run", str(room_folder), "--until", "scale", "--prior", f"folder:{folder}"]
    assert main([*base, "-o", str(tmp_path / "ws"), "--prior-kind", "disparity"]) == 0
    names = [f"frame_{i + 1:04d}" for i in range(room_clip.frames)]
    aligned = np.stack([np.load(tmp_path / "ws" / "prior_aligned" / f"{n}.npy") for n in names])
    scale = json.loads((tmp_path / "ws" / "scale.json").read_text())
    assert "alignment" in scale
    # the aligned prior, in the cameras' units (cameras.json = GT cameras x scale), is the true depth x scale
    rel = np.median(np.abs(aligned / scale["scale"] - room_clip.depth) / room_clip.depth)
    assert rel < 0.02, f"seed {seed}: {rel}"

    assert main([*base, "-o", str(tmp_path / "ws_scale"), "--prior-kind", "disparity",
                 "--prior-alignment", "scale"]) == 0
    assert not (tmp_path / "ws_scale" / "prior_aligned").exists()
    raw = np.stack([np.load(tmp_path / "ws_scale" / "prior" / f"{n}.npy") for n in names])
    scale_only = json.loads((tmp_path / "ws_scale" / "scale.json").read_text())["scale"]
    assert np.median(np.abs(raw / scale_only - room_clip.depth) / room_clip.depth) > 0.05

    depth_folder = tmp_path / "depth"
    for i, d in enumerate(room_clip.depth):
        save_npy(depth_folder / f"frame_{i + 1:04d}.npy", d.astype(np.float32))
    assert main(["run", str(room_folder), "--until", "scale", "--prior", f"folder:{depth_folder}",
                 "-o", str(tmp_path / "ws_depth")]) == 0
    assert not (tmp_path / "ws_depth" / "prior_aligned").exists()
    assert "alignment" not in json.loads((tmp_path / "ws_depth" / "scale.json").read_text())


def test_a_slow_camera_is_calibrated_through_chained_flow(tmp_path):
    """A camera sliding 4 mm a frame past a wall 5 m away: the widest flow pair (8 frames, 0.37 degrees of
    parallax) triangulates nothing above the 1 degree minimum, so the scale stage follows the pixels
    through chained flow fields to a frame far enough away and recovers the wall's depth."""
    from dynadepth.io import flow_files
    from dynadepth.io.atomic import save_npz
    from dynadepth.prepare.cameras import Cameras
    from dynadepth.prepare.scale import MIN_POINTS, triangulated_points
    from dynadepth.prepare.workspace import Workspace

    n, h, w, f, depth, speed = 40, 48, 80, 60.0, 5.0, 0.004
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
    poses = np.repeat(np.eye(4)[None], n, axis=0)
    poses[:, 0, 3] = speed * np.arange(n)
    ws = Workspace(tmp_path / "ws")
    for i in range(n):
        for k in (1, 2, 4, 8):
            for j in (i + k, i - k):
                if 0 <= j < n:  # the camera moves +x: the wall moves -x in the image, f b / Z pixels
                    flow = np.zeros((h, w, 2), np.float32)
                    flow[..., 0] = -f * speed * (j - i) / depth
                    save_npz(flow_files.pair_path(ws.path("flow"), i, j), flow=flow.astype(np.float16),
                             valid=np.ones((h, w), bool))
    cams = Cameras(np.repeat(K[None], n, axis=0), poses, [f"{i:05d}" for i in range(n)], w, h)
    sparse = triangulated_points(ws.path("flow"), cams, None)
    used = [entry for entry in sparse if entry is not None and len(entry[1]) >= MIN_POINTS]
    assert len(used) >= n // 2  # every frame with a frame 8 x 3 = 24 later (or earlier) reachable
    assert np.median(np.concatenate([d for _, d in used])) == pytest.approx(depth, rel=0.01)
