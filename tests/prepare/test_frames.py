import numpy as np
import pytest
from PIL import Image

from dynadepth.io.errors import FormatError
from dynadepth.io.video import write_video
from dynadepth.prepare.frames import SIZE_SLACK, Selection, extract_frames, load_frames, working_size


def _frames(n=6, h=60, w=100, seed=0):
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 255, (h // 4, w // 4, 3)).astype(np.uint8)
    big = np.kron(base, np.ones((4, 4, 1), np.uint8))
    return np.stack([np.roll(big, k, axis=1) for k in range(n)])


@pytest.mark.parametrize(("size", "max_size"), [((480, 854), 448), ((1080, 1920), 448), ((1920, 1080), 448),
                                                ((480, 640), 448), ((1080, 1920), 640), ((720, 1280), 384),
                                                ((3024, 4032), 448), ((436, 1024), 448)])
def test_working_size_keeps_pixels_square(size, max_size):
    height, width = size
    h, w = working_size(height, width, max_size)
    assert int((1 - SIZE_SLACK) * max_size) <= max(h, w) <= max_size and (h > w) == (height > width)
    # one scale for both axes: fx / fy of the resized camera stays 1 (SfM's SIMPLE_PINHOLE assumes it)
    assert abs((h / height) / (w / width) - 1) < 1e-3, (h, w)


def test_working_size_never_upscales_and_is_exact_for_common_ratios():
    assert working_size(128, 224, 448) == (128, 224)
    assert working_size(1080, 1920, 448) == (252, 448)
    assert working_size(480, 854, 448) == (252, 448)  # 251.8 rows: 0.08% off square, within tolerance


def test_video_frames_are_selected_and_resized(tmp_path):
    frames = _frames(10, 64, 96)
    write_video(tmp_path / "in.mp4", frames, crf=0)
    meta = extract_frames(tmp_path / "in.mp4", tmp_path / "ws", Selection(start=2, end=9, stride=3, max_size=48))
    assert [r["source_index"] for r in meta["frames"]] == [2, 5, 8]
    out, names = load_frames(tmp_path / "ws")
    assert names == ["frame_0001", "frame_0002", "frame_0003"] and out.shape == (3, 32, 48, 3)
    import cv2

    from dynadepth.io.video import read_video

    decoded = read_video(tmp_path / "in.mp4")
    assert np.array_equal(out[1], cv2.resize(decoded[5], (48, 32), interpolation=cv2.INTER_AREA))


def test_image_folders_gray_16_bit_and_alpha_become_rgb8(tmp_path):
    folder = tmp_path / "imgs"
    folder.mkdir()
    gray = (np.arange(40 * 64).reshape(40, 64) % 256).astype(np.uint8)
    Image.fromarray(gray).save(folder / "a.png")
    Image.fromarray(gray.astype(np.uint16) * 257).save(folder / "b.png")
    rgba = np.dstack([np.stack([gray] * 3, -1), np.full_like(gray, 10)])
    Image.fromarray(rgba, "RGBA").save(folder / "c.png")
    extract_frames(folder, tmp_path / "ws", Selection())
    out, _ = load_frames(tmp_path / "ws")
    assert out.shape == (3, 40, 64, 3)
    for k in range(3):
        assert np.array_equal(out[k, ..., 0], gray) and np.array_equal(out[k, ..., 2], gray), k


@pytest.mark.parametrize("case", ["missing", "empty", "corrupt", "one_frame", "sizes"])
def test_bad_inputs_are_refused_naming_the_file(tmp_path, case):
    path = tmp_path / "in.mp4"
    if case == "empty":
        path.write_bytes(b"")
    elif case == "corrupt":
        path.write_bytes(np.random.default_rng(0).integers(0, 255, 5000).astype(np.uint8).tobytes())
    elif case == "one_frame":
        write_video(path, _frames(1))
    elif case == "sizes":
        path = tmp_path / "imgs"
        path.mkdir()
        Image.fromarray(_frames(1)[0]).save(path / "a.png")
        Image.fromarray(_frames(1, 64, 64)[0]).save(path / "b.png")
    error = FileNotFoundError if case == "missing" else FormatError
    with pytest.raises(error) as info:
        extract_frames(path, tmp_path / "ws", Selection())
    message = str(info.value)
    assert str(path) in message
    assert {"missing": "no such", "empty": "FFmpeg", "corrupt": "FFmpeg", "one_frame": "only one frame",
            "sizes": "different sizes"}[case] in message
    if case == "sizes":
        assert "b.png" in message


# -- undistortion ---------------------------------------------------------------------------------
# A smooth pattern defined on the pinhole (undistorted) image plane, photographed through a radial lens
# (OpenCV's / COLMAP's model: x_d = x (1 + k1 r^2) on normalised coordinates). The distorted image is made
# here by inverting that model numerically, independently of OpenCV.

LENS_K = np.array([[150.0, 0, 99.5], [0, 150.0, 59.5], [0, 0, 1]])  # 200 x 120 images
LENS_K1 = -0.2  # barrel: 14 px at the corners


def _pattern(u, v):
    return 127 + 100 * np.sin(2 * np.pi * u / 23) * np.cos(2 * np.pi * v / 17)


def _distorted_pattern(K=LENS_K, k1=LENS_K1, w=200, h=120):
    v, u = np.mgrid[0:h, 0:w].astype(float)
    xu, yu = u.copy(), v.copy()  # the undistorted pixel that the lens moves to (u, v), by fixed-point iteration
    for _ in range(60):
        x, y = (xu - K[0, 2]) / K[0, 0], (yu - K[1, 2]) / K[1, 1]
        s = 1 + k1 * (x * x + y * y)
        xu, yu = xu + u - (K[0, 0] * x * s + K[0, 2]), yu + v - (K[1, 1] * y * s + K[1, 2])
    image = np.clip(np.rint(_pattern(xu, yu)), 0, 255).astype(np.uint8)
    return np.repeat(image[..., None], 3, axis=2)


def _write_lens_frames(folder, n=2):
    folder.mkdir()
    for i in range(n):
        Image.fromarray(_distorted_pattern()).save(folder / f"frame_{i + 1:04d}.png")


def _pinhole_error(image, margin=8):
    v, u = np.mgrid[0:image.shape[0], 0:image.shape[1]].astype(float)
    inner = (slice(margin, -margin), slice(margin, -margin))
    return float(np.abs(image[..., 0].astype(float) - _pattern(u, v))[inner].mean())


def test_frames_are_undistorted_with_the_given_lens_and_its_k_rescaled_to_the_input(tmp_path):
    _write_lens_frames(tmp_path / "in")
    assert _pinhole_error(_distorted_pattern()) > 20  # the lens matters for this pattern
    lens = (LENS_K, np.array([LENS_K1, 0, 0, 0]))
    extract_frames(tmp_path / "in", tmp_path / "ws", Selection(max_size=200, undistort=lens))
    out, _ = load_frames(tmp_path / "ws")
    assert _pinhole_error(out[0]) < 2.5
    # The same lens given for 2x larger images (a COLMAP model made at the full resolution) is rescaled.
    K2 = LENS_K.copy()
    K2[:2] *= 2
    K2[:2, 2] += 0.5
    extract_frames(tmp_path / "in", tmp_path / "ws2",
                   Selection(max_size=200, undistort=(K2, lens[1]), undistort_size=(400, 240)))
    out2, _ = load_frames(tmp_path / "ws2")
    assert np.abs(out2.astype(int) - out.astype(int)).max() <= 1
    with pytest.raises(ValueError, match="aspect ratio"):
        extract_frames(tmp_path / "in", tmp_path / "ws3",
                       Selection(max_size=200, undistort=(K2, lens[1]), undistort_size=(400, 400)))


def test_jpeg_exif_orientation_is_applied(tmp_path):
    from PIL import Image

    # a landscape sensor image whose EXIF says "rotate 90 degrees clockwise to view" (orientation 6)
    pixels = np.zeros((40, 64, 3), np.uint8)
    pixels[:, :8] = 255  # a white band at the sensor's left edge: the top of the upright picture
    folder = tmp_path / "phone"
    folder.mkdir()
    for k in range(3):
        image = Image.fromarray(pixels)
        exif = image.getexif()
        exif[0x0112] = 6
        image.save(folder / f"img_{k}.jpg", exif=exif, quality=95)
    extract_frames(folder, tmp_path / "ws", Selection(max_size=448))
    out, _ = load_frames(tmp_path / "ws")
    assert out.shape == (3, 64, 40, 3)  # portrait, as the phone showed it
    assert out[0, :6].mean() > 200 and out[0, 20:].mean() < 30  # the band is on top


@pytest.mark.parametrize("rotation", [90, -90, 180])
def test_a_phone_clip_with_a_display_rotation_comes_out_upright(tmp_path, rotation):
    rng = np.random.default_rng(rotation % 360)
    upright = np.kron(rng.integers(0, 255, (3, 6, 4, 3)), np.ones((1, 8, 8, 1))).astype(np.uint8)  # portrait
    upright[:, :8, :8] = 255  # a white top-left corner: any turn or mirror moves it
    write_video(tmp_path / "phone.mp4", upright, rotation=rotation)  # stored turned, with the display matrix
    import av

    with av.open(str(tmp_path / "phone.mp4")) as container:
        stored = next(container.decode(video=0))
        assert stored.rotation % 360 == rotation % 360
        assert (stored.height, stored.width) == (upright.shape[1:3] if rotation % 180 == 0 else upright.shape[2:0:-1])
    extract_frames(tmp_path / "phone.mp4", tmp_path / "frames", Selection(max_size=64))
    frames, _ = load_frames(tmp_path / "frames")
    assert frames.shape == upright.shape
    assert np.abs(frames.astype(int) - upright).mean() < 6  # H.264's loss, not a turn
    assert frames[:, :6, :6].min() > 200
