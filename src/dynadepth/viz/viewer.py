"""`dynadepth view WS`: a 4D recording for the rerun viewer (WS/out/scene.rrd).

Entities, on the timeline ``frame`` (the workspace's frame index):

- ``world``: view coordinates RDF (x right, y down, z forward: the project's camera convention);
- ``world/camera``: the camera pose (Transform3D, world_from_cam), ``world/camera/image``: its pinhole
  (K, size), the frame (Image) and our depth (DepthImage, world units per metre = 1);
- ``world/points``: the frame's pixels at our depth in world coordinates, coloured (every ``stride``-th);
- ``world/scene_flow``: arrows S_{i->i+1} from the points that move (|S| above ``min_motion`` of the
  scene's size), every ``flow_stride``-th pixel.

``rerun WS/out/scene.rrd`` opens it (the rerun CLI comes with the rerun-sdk package); ``--serve``
starts rerun's web viewer on the file.
"""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

import numpy as np

from dynadepth.export import load_results, world_points
from dynadepth.extras import require
from dynadepth.io.atomic import atomic_path

log = logging.getLogger(__name__)


def write_recording(ws: str | Path, path: str | Path | None = None, stride: int = 2, flow_stride: int = 8,
                    min_motion: float = 0.002) -> Path:
    rr = require("rerun", "dynadepth view")

    ws = Path(ws)
    results = load_results(ws)
    path = Path(path) if path else ws / "out" / "scene.rrd"
    n, height, width = results.depth.shape
    radius = float(np.percentile(results.depth, 95))
    with atomic_path(path) as tmp:
        rec = rr.RecordingStream("dynadepth", recording_id=f"dynadepth-{ws.resolve().name}")
        rec.save(str(tmp))
        rec.log("world", rr.ViewCoordinates.RDF, static=True)
        for i in range(n):
            rec.set_time("frame", sequence=i)
            pose = results.world_from_cam[i]
            rec.log("world/camera", rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
            rec.log("world/camera/image", rr.Pinhole(image_from_camera=results.K[i], resolution=[width, height]))
            rec.log("world/camera/image/rgb", rr.Image(results.images[i]))
            rec.log("world/camera/image/depth", rr.DepthImage(results.depth[i], meter=1.0))
            X = world_points(results.depth[i], results.K[i], pose)
            rec.log("world/points", rr.Points3D(X[::stride, ::stride].reshape(-1, 3),
                                                colors=results.images[i][::stride, ::stride].reshape(-1, 3),
                                                radii=rr.Radius.ui_points(1.5)))
            if results.scene_flow is not None and i < n - 1:
                S = results.scene_flow[i][::flow_stride, ::flow_stride].reshape(-1, 3)
                origins = X[::flow_stride, ::flow_stride].reshape(-1, 3)
                moving = np.linalg.norm(S, axis=1) > min_motion * radius
                rec.log("world/scene_flow", rr.Arrows3D(origins=origins[moving], vectors=S[moving],
                                                        colors=[255, 60, 60]))
        rec.flush()
        rec.disconnect()
    log.info("view: wrote %s (%d frames)", path, n)
    return path


def serve(path: Path) -> None:
    """Open the recording in rerun's web viewer (blocks until interrupted)."""
    rerun = Path(sys.executable).with_name("rerun")
    command = [str(rerun) if rerun.exists() else "rerun", "--web-viewer", str(path)]
    log.info("view: %s", " ".join(command))
    subprocess.run(command, check=False)
