"""File formats, images, video and workspace I/O."""

from dynadepth.io.atomic import atomic_path, atomic_write_bytes, atomic_write_json, save_npy, save_npz
from dynadepth.io.errors import FormatError

__all__ = ["FormatError", "atomic_path", "atomic_write_bytes", "atomic_write_json", "save_npy", "save_npz"]
