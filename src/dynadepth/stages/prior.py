"""The prior stage: single-frame depth for every frame (WS/prior/), from a network, a folder, a synthetic
folder's simulated prior, or SfM's points densified (the ``sfm`` prior: after the cameras stage)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dynadepth.io.atomic import atomic_write_json, save_npy
from dynadepth.io.errors import FormatError
from dynadepth.prepare import masks as mask_io
from dynadepth.prepare import priors
from dynadepth.prepare.workspace import content_digest
from dynadepth.stages.base import Run, Stage


def settings(run: Run) -> dict:
    options = run.options
    kind, arg = priors.parse_spec(options.prior)
    out = {"spec": options.prior, "kind": options.prior_kind or "depth"}
    folder = _folder(run, kind, arg)
    if folder is not None and folder.is_dir():  # recomputed priors in the same folder are noticed
        out["content"] = content_digest(folder)
    if kind == "onnx":  # another model file under the same name is noticed
        out |= {"size": options.prior_size, "normalize": options.prior_normalize, "content": content_digest(Path(arg)),
                "resize": "weights"}  # frames resized by weight matrices, as the fine-tuned network does
    return out


def after(run: Run) -> tuple[str, ...]:
    return ("frames", "cameras", "masks") if run.prior_after_cameras else ("frames",)


def _folder(run: Run, kind: str, arg: str) -> Path | None:
    return run.source / "prior" if kind == "simulated" else Path(arg) if kind == "folder" else None


def compute(run: Run) -> None:
    options, ws, names = run.options, run.ws, run.names
    kind, arg = priors.parse_spec(options.prior)
    out = ws.path("prior")
    if kind in ("simulated", "folder"):
        folder = _folder(run, kind, arg)
        if kind == "simulated" and not folder.is_dir():
            raise FileNotFoundError(f"{folder}: no simulated prior here; --prior simulated is for folders written "
                                    "by `dynadepth synth`")
        loaded = priors.folder_prior(folder, names, run.sources,
                                     "depth" if kind == "simulated" else options.prior_kind or "depth")
        for name, (path, depth) in zip(names, loaded, strict=True):
            save_npy(out / f"{name}.npy", _fit_size(depth, run.size, path).astype(np.float32))
        relative = kind == "folder" and options.prior_kind == "disparity"
    elif kind == "sfm":
        if not ws.path("sfm", "sparse").is_dir():
            raise ValueError("--prior sfm needs SfM cameras (--cameras sfm): it densifies their sparse points")
        # with the pose refinement, its widely triangulated flow-track points too (prepare/refine.py)
        points = "sparse_tracks" if ws.path("sfm", "sparse_tracks").is_dir() else "sparse"
        priors.sfm_prior(run.frames, names, ws.path("sfm", points), mask_io.final_masks(ws.root, names), out)
        relative = False
    else:
        onnx_options = {"size": options.prior_size, "normalize": options.prior_normalize, "kind": options.prior_kind}
        relative = priors.network_prior(kind, arg, run.frames, names, out, run.device, onnx_options)
    atomic_write_json(out / priors.PRIOR_INFO, {"spec": options.prior, "relative": relative})


def _fit_size(depth: np.ndarray, size: tuple[int, int], path: Path) -> np.ndarray:
    if depth.shape != tuple(size):
        ratio = (depth.shape[0] / depth.shape[1]) / (size[0] / size[1])
        if abs(ratio - 1) > 0.02:
            raise FormatError(path, f"the prior is {depth.shape[1]}x{depth.shape[0]}, a different aspect ratio from "
                              f"the frames ({size[1]}x{size[0]})", "give priors computed on the same frames")
        depth = priors.resize_depth(depth, size)
    return depth


STAGE = Stage("prior", settings, after, compute, version=2)
