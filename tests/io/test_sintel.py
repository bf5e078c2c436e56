import numpy as np
import pytest

from dynadepth.io import FormatError
from dynadepth.io.sintel import TAG_FLOAT, read_cam, read_dpt, read_flo, write_cam, write_dpt, write_flo

SIZED_FORMATS = [(read_dpt, write_dpt, np.ones((3, 4), np.float32)),
                 (read_flo, write_flo, np.ones((3, 4, 2), np.float32))]


@pytest.fixture
def rng():
    return np.random.default_rng(7)


def test_dpt_round_trip(tmp_path, rng):
    depth = rng.uniform(0.1, 90.0, (5, 7)).astype(np.float32)
    write_dpt(tmp_path / "a.dpt", depth)
    back = read_dpt(tmp_path / "a.dpt")
    assert back.shape == (5, 7) and back.dtype == np.float32
    np.testing.assert_array_equal(back, depth)


def test_dpt_byte_layout(tmp_path):
    """The documented layout: tag, int32 width, int32 height, row-major float32."""
    depth = np.arange(6, dtype=np.float32).reshape(2, 3)
    write_dpt(tmp_path / "a.dpt", depth)
    raw = (tmp_path / "a.dpt").read_bytes()
    assert np.frombuffer(raw[:4], "<f4")[0] == np.float32(TAG_FLOAT)
    assert np.frombuffer(raw[4:12], "<i4").tolist() == [3, 2]
    assert np.frombuffer(raw[12:], "<f4").tolist() == [0, 1, 2, 3, 4, 5]


def test_cam_round_trip(tmp_path, rng):
    K = np.array([[500.0, 0, 320.5], [0, 501.0, 240.25], [0, 0, 1]])
    extrinsic = rng.normal(size=(3, 4))
    write_cam(tmp_path / "a.cam", K, extrinsic)
    K2, ext2 = read_cam(tmp_path / "a.cam")
    np.testing.assert_array_equal(K2, K)
    np.testing.assert_array_equal(ext2, extrinsic)
    assert (tmp_path / "a.cam").stat().st_size == 4 + 8 * 21


def test_cam_accepts_4x4(tmp_path):
    pose = np.eye(4)
    pose[:3, 3] = [1, 2, 3]
    write_cam(tmp_path / "a.cam", np.eye(3), pose)
    np.testing.assert_array_equal(read_cam(tmp_path / "a.cam")[1], pose[:3])


def test_flo_round_trip(tmp_path, rng):
    flow = rng.normal(scale=20, size=(4, 9, 2)).astype(np.float32)
    write_flo(tmp_path / "a.flo", flow)
    np.testing.assert_array_equal(read_flo(tmp_path / "a.flo"), flow)
    raw = (tmp_path / "a.flo").read_bytes()
    # interleaved (u, v): the first two floats after the header are pixel (0, 0)'s u and v
    np.testing.assert_array_equal(np.frombuffer(raw[12:20], "<f4"), flow[0, 0])


@pytest.mark.parametrize("reader, writer, payload", SIZED_FORMATS)
def test_wrong_tag(tmp_path, reader, writer, payload):
    path = tmp_path / "x.bin"
    writer(path, payload)
    raw = bytearray(path.read_bytes())
    raw[:4] = np.array([1.5], "<f4").tobytes()
    path.write_bytes(bytes(raw))
    with pytest.raises(FormatError, match="wrong tag") as info:
        reader(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize("reader, writer, payload", SIZED_FORMATS)
def test_truncated(tmp_path, reader, writer, payload):
    path = tmp_path / "x.bin"
    writer(path, payload)
    path.write_bytes(path.read_bytes()[:-5])
    with pytest.raises(FormatError, match="truncated") as info:
        reader(path)
    assert str(path) in str(info.value)


def test_size_mismatch(tmp_path):
    """A header that claims more (or fewer) pixels than the file holds is refused."""
    path = tmp_path / "a.dpt"
    write_dpt(path, np.ones((3, 4), np.float32))
    raw = bytearray(path.read_bytes())
    raw[4:12] = np.array([5, 3], "<i4").tobytes()  # claims 5x3 = 15 values, holds 12
    path.write_bytes(bytes(raw))
    with pytest.raises(FormatError, match="5x3"):
        read_dpt(path)
    raw[4:12] = np.array([2, 3], "<i4").tobytes()  # claims 6 values, holds 12
    path.write_bytes(bytes(raw))
    with pytest.raises(FormatError, match="longer than its header"):
        read_dpt(path)


def test_truncated_cam_and_empty_file(tmp_path):
    path = tmp_path / "a.cam"
    write_cam(path, np.eye(3), np.eye(4))
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(FormatError, match="truncated"):
        read_cam(path)
    path.write_bytes(b"")
    with pytest.raises(FormatError, match="too short"):
        read_cam(path)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nope\.dpt"):
        read_dpt(tmp_path / "nope.dpt")
