"""The sparse depth of each registered frame, WS/sfm/sparse/frame_0001.npz (``uv`` (M, 2) pixel coordinates,
``depth`` (M,)), and a reconstruction's cameras."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from dynadepth.io.atomic import save_npz
from dynadepth.prepare.cameras import Cameras, from_colmap, from_reconstruction

log = logging.getLogger(__name__)


def cameras_from_reconstruction(recon, names: list[str]) -> Cameras:
    cams = from_reconstruction(recon, names, source="sfm")
    missing = [names[i] for i in np.flatnonzero(~cams.registered)]
    if missing:
        log.warning("sfm: %d frames not registered: %s", len(missing), ", ".join(missing[:10]))
    return cams


def write_sparse_depth(recon, names: list[str], folder: Path, keep: set[int] | None = None) -> None:
    """Each registered frame's depth at its observed 3D points (only the point ids in ``keep`` when given)."""
    by_name = {im.name: im for im in recon.images.values()}
    for name in names:
        image = by_name.get(f"{name}.png")
        if image is None or not image.has_pose:
            continue
        T = np.array(image.cam_from_world().matrix())
        uv, depth = [], []
        for p in image.points2D:
            if p.has_point3D() and (keep is None or p.point3D_id in keep):
                X = recon.points3D[p.point3D_id].xyz
                z = T[2, :3] @ X + T[2, 3]
                if z > 0:
                    uv.append(from_colmap(p.xy))
                    depth.append(z)
        save_npz(folder / f"{name}.npz", uv=np.array(uv, np.float32).reshape(-1, 2),
                 depth=np.array(depth, np.float32))


def read_sparse_depth(folder: Path, name: str) -> tuple[np.ndarray, np.ndarray] | None:
    path = folder / f"{name}.npz"
    if not path.is_file():
        return None
    with np.load(path) as data:
        return data["uv"], data["depth"]
