import numpy as np
import pytest

from dynadepth.io import FormatError, atomic_path, atomic_write_json
from dynadepth.io.atomic import save_npz
from dynadepth.io.images import read_image, read_png16, write_image, write_png16
from dynadepth.io.video import read_video, write_video


def test_atomic_write_failure_keeps_old_file(tmp_path):
    target = tmp_path / "a.json"
    atomic_write_json(target, {"v": 1})
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half written")
        raise RuntimeError("interrupted")
    assert target.read_text().strip().startswith("{") and '"v": 1' in target.read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]  # no temp debris


def test_npz_round_trip_compressed_and_stored(tmp_path):
    # several arrays of different dtypes and shapes come back bit for bit; compressed, a smooth field
    # takes far less room than stored, and nothing is left beside the file
    rng = np.random.default_rng(0)
    smooth = np.cumsum(rng.normal(size=(64, 96, 3)), axis=1).astype(np.float32).round(2)
    arrays = {"scene_flow": smooth, "valid": rng.random((64, 96)) > 0.5, "index": np.arange(7, dtype=np.int64)}
    for compressed in (True, False):
        path = tmp_path / f"{compressed}.npz"
        save_npz(path, compressed=compressed, **arrays)
        with np.load(path) as loaded:
            assert sorted(loaded.files) == sorted(arrays)
            for key, value in arrays.items():
                assert loaded[key].dtype == value.dtype and np.array_equal(loaded[key], value)
    assert (tmp_path / "True.npz").stat().st_size < 0.7 * (tmp_path / "False.npz").stat().st_size
    assert sorted(p.name for p in tmp_path.iterdir()) == ["False.npz", "True.npz"]


def test_png16_round_trip(tmp_path):
    image = np.random.default_rng(0).integers(0, 65536, (6, 5), dtype=np.uint16)
    write_png16(tmp_path / "d.png", image)
    np.testing.assert_array_equal(read_png16(tmp_path / "d.png"), image)


def test_image_round_trip_and_corrupt(tmp_path):
    image = np.random.default_rng(0).integers(0, 256, (6, 5, 3), dtype=np.uint8)
    write_image(tmp_path / "c.png", image)
    np.testing.assert_array_equal(read_image(tmp_path / "c.png"), image)
    (tmp_path / "bad.png").write_bytes(b"not a png")
    with pytest.raises(FormatError, match=r"bad\.png"):
        read_image(tmp_path / "bad.png")


def test_video_round_trip(tmp_path):
    """H.264 is lossy: decoded frames are close to, not equal to, the input; count and size exact."""
    v, u = np.mgrid[0:32, 0:48]
    frames = np.stack([np.stack([(u * 5 + 7 * k) % 256, (v * 7) % 256, np.full_like(u, 128)], -1)
                       for k in range(6)]).astype(np.uint8)
    write_video(tmp_path / "v.mp4", frames, fps=10)
    back = read_video(tmp_path / "v.mp4")
    assert back.shape == frames.shape
    assert np.abs(back.astype(float) - frames).mean() < 6.0


def test_video_corrupt(tmp_path):
    (tmp_path / "v.mp4").write_bytes(b"\x00" * 100)
    with pytest.raises(FormatError, match=r"v\.mp4"):
        read_video(tmp_path / "v.mp4")


def test_nearest_resize_is_pixel_centre_aligned():
    from dynadepth.io.images import resize_nearest

    # each pixel holds its own row index; output row i's centre lies at source row (i + 0.5) * ratio - 0.5
    rows = np.repeat(np.arange(1024, dtype=np.float32)[:, None], 16, axis=1)
    out = resize_nearest(rows, (448, 16))
    centres = (np.arange(448) + 0.5) * 1024 / 448 - 0.5
    picked = out[:, 0]
    assert np.all(np.abs(picked - centres) <= 0.5 + 1e-6), np.abs(picked - centres).max()
    assert picked.mean() - centres.mean() == pytest.approx(0.0, abs=0.1)  # no half-pixel shift up-left
    mask = np.zeros((8, 8), bool)
    mask[1::2] = True
    assert resize_nearest(mask, (4, 4)).dtype == bool and resize_nearest(mask, (4, 4)).all()  # rows 1, 3, 5, 7
