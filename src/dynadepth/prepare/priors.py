"""The prior stage's kinds (the --prior registry, :data:`PRIORS`) and computations: one single-frame depth
map per frame, WS/prior/frame_0001.npy (float32, positive).

``--prior SPEC``:

- ``hf:MODEL``: a Hugging Face model id or local directory, through transformers'
  AutoModelForDepthEstimation (Depth Anything V2 Small/Base/Large, DPT / MiDaS such as
  Intel/dpt-hybrid-midas). Relative models predict disparity; it becomes depth with a positive clamp.
- ``midas:CHECKPOINT``: an original MiDaS v2 or v2.1-small ``.pt`` checkpoint (the paper's prior),
  built with timm (:mod:`dynadepth.model.midas`).
- ``onnx:FILE``: any single-frame depth network exported to ONNX, through onnxruntime
  (:mod:`dynadepth.model.onnx_depth`): input layout, size and normalisation from the model, else
  ``--prior-size`` / ``--prior-normalize``; ``--prior-kind`` says whether it predicts depth or disparity.
- ``folder:DIR``: precomputed per-frame depth or disparity (npy, npz, 16-bit PNG, EXR), with
  ``--prior-kind depth|disparity``; files matched by frame name, else by position.
- ``sfm``: no network: each frame's sparse SfM depth densified by an edge-aware, image-guided
  interpolation, moving regions filled from their surroundings.
- ``simulated``: the synthetic scenes' simulated prior (a Sintel-layout input's prior/ folder).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from dynadepth.extras import available, install_hint, require
from dynadepth.geometry import resize_pixels
from dynadepth.io.atomic import save_npy
from dynadepth.io.errors import CannotRun, FormatError, MissingInput, UsageError
from dynadepth.model.depth_maps import check_depth, disparity_to_depth
from dynadepth.model.onnx_depth import OnnxDepth, OnnxNetwork
from dynadepth.model.onnx_torch import convert
from dynadepth.model.pretrained import hf_cache, hf_depth_models, load_network
from dynadepth.prepare.masks import final_masks
from dynadepth.prepare.sfm.sparse import read_sparse_depth
from dynadepth.prepare.workspace import Workspace, WorkspaceLayout, content_digest
from dynadepth.progress import Progress

log = logging.getLogger(__name__)

DEFAULT_VIDEO_PRIOR = "hf:depth-anything/Depth-Anything-V2-Small-hf"

DEPTH_SUFFIXES = (".npy", ".npz", ".png", ".exr", ".pfm", ".tif", ".tiff")


def starting_prior_folder(root: Path, names: list[str]) -> Path:
    """The prior a workspace's training starts from: WS/prior_aligned/ when the scale stage aligned a relative
    prior in scale and shift (every frame there), else WS/prior/."""
    aligned = root / "prior_aligned"
    return aligned if all((aligned / f"{n}.npy").is_file() for n in names) else root / "prior"


@dataclass(frozen=True)
class PriorContext:
    """What computing a prior reads and where it writes: the working frames, their names and indices in the
    input, the working size, the device, WS/prior/ (``out``), the workspace, the input, and the --prior-*
    options (``kind``: depth or disparity for folders and ONNX models; ONNX's size and normalisation)."""

    frames: np.ndarray | None  # None where only the options are read (the stage's fingerprint)
    names: list[str]
    sources: list[int]
    size: tuple[int, int]
    device: str
    out: Path
    root: Path
    source: Path
    kind: str | None = None
    onnx_size: int | None = None
    onnx_normalize: str | None = None

    @property
    def images(self) -> np.ndarray:
        """The frames, for a computation (a context made for the fingerprint has none)."""
        if self.frames is None:
            raise ValueError("this prior context holds no frames (it was made for the stage's fingerprint)")
        return self.frames

    @property
    def onnx_options(self) -> dict:
        return {"size": self.onnx_size, "normalize": self.onnx_normalize, "kind": self.kind}


@dataclass(frozen=True)
class PriorKind:
    """One ``--prior`` choice: what the CLI, the checks before any stage, the prior stage (its fingerprint
    and its computation), the stage order and ``--depth-model finetune`` need to know of it."""

    name: str  # what --prior starts with (before ':ARG')
    syntax: str  # as the help writes it, e.g. "onnx:FILE"
    compute: Callable[[str | None, PriorContext], bool]
    """Writes ctx.out/NAME.npy for every frame not yet written; returns whether the prior is relative
    (disparity up to scale and shift)."""
    example: str | None = None  # the argument it needs, as an error suggests it (None: it takes none)
    check: Callable[[str | None, str], None] = field(default=lambda arg, spec: None)
    """(arg, the whole spec): raises when its weights, files or extra cannot be had, before any stage runs."""
    settings: Callable[[str | None, PriorContext], dict] = field(default=lambda arg, ctx: {})
    """What else the prior stage's fingerprint holds for it (a folder's or a model file's digest, ...)."""
    after_cameras: bool = False  # it reads the cameras stage's results (the sfm prior): its stage runs after
    needs_sintel: bool = False  # it reads the input's Sintel-layout folders (the simulated prior)
    network: Callable[[str, dict], torch.nn.Module] | None = None
    """(arg, ONNX options) -> the network itself, for --depth-model finetune (None: a stand-in is trained)."""
    check_finetune: Callable[[str | None], object] = field(default=lambda arg: None)
    ready: Callable[[list[Path]], tuple[bool, str]] | None = None
    """``dynadepth doctor``'s row: (the weights files given to it) -> (whether it can run here, a note); None:
    not listed (a prior of synthetic data only)."""
    adjustments: dict[str, dict] = field(default_factory=dict)
    """Training fields a preset changes for this prior (preset -> fields), before the fields and --set given."""


PRIORS: dict[str, PriorKind] = {}
"""Every --prior choice, by name, in the order the help lists them."""


def register_prior(kind: PriorKind) -> PriorKind:
    """Add a --prior choice (a later one of the same name replaces it)."""
    PRIORS[kind.name] = kind
    return kind


def prior_choices() -> str:
    return ", ".join(k.syntax for k in PRIORS.values())


def parse_prior(spec: str) -> tuple[PriorKind, str | None]:
    """``NAME[:ARG]`` -> (its PriorKind, ARG); an unknown name or a missing argument is a ValueError.

    >>> kind, arg = parse_prior("onnx:depth.onnx"); kind.name, arg, kind.after_cameras
    ('onnx', 'depth.onnx', False)
    >>> parse_prior("onnx")
    Traceback (most recent call last):
    dynadepth.io.errors.UsageError: `prior=onnx`: onnx needs an argument, e.g. onnx:depth_model.onnx
    """
    name, _, arg = spec.partition(":")
    if name not in PRIORS:
        raise UsageError(f"`prior={spec}`: unknown prior; use {prior_choices()}")
    kind = PRIORS[name]
    if kind.example is not None and not arg:
        raise UsageError(f"`prior={spec}`: {name} needs an argument, e.g. {name}:{kind.example}")
    return kind, arg or None


def _given(arg: str | None) -> str:
    """The argument of a kind that needs one (parse_prior refuses a spec without it)."""
    if arg is None:
        raise ValueError("a prior kind that takes an argument was called without one")
    return arg


def check_finetunable(spec: str) -> None:
    """Fail before any stage runs when ``--depth-model finetune`` cannot fine-tune this prior's network:
    an ONNX graph is converted once here, so a missing ``onnx`` package or an unsupported operator is
    named now, not after the flow and the prior were computed."""
    kind, arg = parse_prior(spec)
    kind.check_finetune(arg)


def check_available(spec: str) -> None:
    """Fail before any stage runs when the prior's weights or files cannot be had (a network prior would
    otherwise fail only after the frames and the flow were computed)."""
    kind, arg = parse_prior(spec)
    kind.check(arg, spec)


def _check_midas(arg: str | None, spec: str) -> None:
    arg = _given(arg)
    require("timm", f"`prior={spec}`")
    if not Path(arg).is_file():
        raise MissingInput(f"`prior={spec}`: no checkpoint file {arg}; download the MiDaS weights (README, "
                                "priors) and give their path")


def _check_onnx(arg: str | None, spec: str) -> None:
    arg = _given(arg)
    if not Path(arg).is_file():
        raise MissingInput(f"`prior={spec}`: no such file; give the path of a depth model exported to ONNX")
    require("onnxruntime", f"`prior={spec}`")


def _check_folder(arg: str | None, spec: str) -> None:
    arg = _given(arg)
    if not Path(arg).is_dir():
        raise MissingInput(f"`prior={spec}`: no folder {arg}")


def _check_hf(arg: str | None, spec: str) -> None:
    arg = _given(arg)
    require("transformers", f"`prior={spec}`")
    local = Path(arg)
    if local.is_dir():
        if not (local / "config.json").is_file():
            raise MissingInput(f"`prior={spec}`: {local} has no config.json; it should be a folder saved with "
                                    "save_pretrained (or downloaded from the Hugging Face hub)")
        return
    if arg.startswith((".", "/", "~")):
        raise MissingInput(f"`prior={spec}`: no folder {arg}")
    try:
        from huggingface_hub import hf_hub_download, try_to_load_from_cache

        if isinstance(try_to_load_from_cache(arg, "config.json"), str):
            return  # downloaded before: no network needed
        hf_hub_download(arg, "config.json")  # a small download
    except Exception as exc:  # offline, unknown model, no access: say so now, not after the flow stage
        raise CannotRun(f"`prior={spec}`: the model's files cannot be had here ({type(exc).__name__}: "
                           f"{str(exc).splitlines()[0][:200]}); on a machine with internet run "
                           f"`huggingface-cli download {arg} --local-dir DIR` and pass `prior=hf:DIR`, or use "
                           "`prior=sfm` (no network) or `prior=folder:DIR`") from None


def read_depth_file(path: Path) -> np.ndarray:
    """One (H, W) float map from npy, npz (key depth, disparity or the first array), 16-bit PNG, EXR, PFM, TIFF."""
    suffix = path.suffix.lower()
    if suffix == ".npy":
        data = np.load(path)
    elif suffix == ".npz":
        with np.load(path) as z:
            key = next((k for k in ("depth", "disparity", "prior") if k in z.files), z.files[0] if z.files else None)
            if key is None:
                raise FormatError(path, "the npz holds no arrays", "save the map with np.savez(path, depth=...)")
            data = z[key]
    elif suffix == ".exr":
        data = read_exr(path)
    else:
        data = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if data is None:
            raise FormatError(path, "cannot decode it", "depth images are 16-bit PNG, EXR, PFM or TIFF")
    data = np.asarray(data, dtype=np.float32).squeeze()
    if data.ndim == 3:
        data = data[..., 0]
    if data.ndim != 2:
        raise FormatError(path, f"expected an (H, W) map, got shape {data.shape}")
    return data


def read_exr(path: Path) -> np.ndarray:
    """The depth channel of an OpenEXR file (Z, depth, Y, R or the first channel)."""
    import OpenEXR

    try:
        channels = OpenEXR.File(str(path)).channels()
    except Exception as exc:  # OpenEXR raises RuntimeError / OSError for bad files
        raise FormatError(path, f"cannot read it as OpenEXR ({exc})", "is it an EXR file?") from exc
    for key in ("Z", "depth", "Y", "R", "RGB", "RGBA"):
        if key in channels:
            return np.asarray(channels[key].pixels, np.float32)
    return np.asarray(next(iter(channels.values())).pixels, np.float32)


def folder_prior(folder: Path, names: list[str], source_indices: list[int], kind: str) -> list[tuple[Path, np.ndarray]]:
    if kind not in ("depth", "disparity"):
        raise UsageError(f"`prior_kind={kind}`: use depth or disparity")
    if not folder.is_dir():
        raise MissingInput(f"`prior=folder:{folder}`: no such folder")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in DEPTH_SUFFIXES)
    if not files:
        raise FormatError(folder, "no depth files (npy, npz, png, exr, pfm, tif)", "check the folder")
    by_stem = {p.stem: p for p in files}
    out = []
    for k, name in enumerate(names):
        path = by_stem.get(name)
        if path is None:
            if len(files) == len(names):
                path = files[k]
            elif source_indices[k] < len(files):
                path = files[source_indices[k]]
            else:
                raise FormatError(folder, f"no prior for frame {name} ({len(files)} files for {len(names)} frames)",
                                  "name the files like the frames or give one per input frame, in order")
        data = read_depth_file(path)
        if not np.all(np.isfinite(data)):
            raise FormatError(path, f"the prior has {int((~np.isfinite(data)).sum())} NaN or inf values",
                              "recompute it, or use another `prior`")
        out.append((path, disparity_to_depth(data) if kind == "disparity" else check_depth(data, path)))
    return out


def resize_depth(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize a depth map (in disparity, which interpolates across edges more gracefully)."""
    if depth.shape == tuple(size):
        return depth.astype(np.float32)
    disparity = cv2.resize(1.0 / depth, size[::-1], interpolation=cv2.INTER_AREA if depth.shape[0] > size[0]
                           else cv2.INTER_LINEAR)
    return (1.0 / np.maximum(disparity, 1e-12)).astype(np.float32)


class NetworkPrior:
    """A pretrained network (:mod:`dynadepth.model.pretrained`) run frame by frame: uint8 RGB -> depth."""

    def __init__(self, kind: str, arg: str, device: str = "cpu") -> None:
        try:
            self.net = load_network(kind, arg).eval().to(device)
        except (OSError, ValueError) as exc:
            if kind != "hf":
                raise
            local = Path(arg).is_dir()
            where = "the folder" if local else "the Hugging Face hub (or your HF cache)"
            raise CannotRun(
                f"`prior=hf:{arg}`: cannot load the model from {where} ({str(exc).splitlines()[0][:200]}). "
                "Download it once where there is internet (huggingface-cli download "
                f"{arg if not local else 'MODEL'}, or save_pretrained to a folder and give `prior=hf:FOLDER`), "
                "or use `prior=sfm`, which needs no network") from exc
        self.device = device

    @torch.no_grad()
    def __call__(self, image: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(image).permute(2, 0, 1)[None].float().to(self.device) / 255.0
        return self.net(x)[0, 0].cpu().numpy().astype(np.float32)


def network_prior(spec_kind: str, arg: str, frames: np.ndarray, names: list[str], out: Path, device: str,
                  onnx_options: dict | None = None) -> bool:
    """Run a network prior (hf, midas or onnx) on every frame not yet written; ``onnx_options`` are
    :class:`~dynadepth.model.onnx_depth.OnnxDepth`'s size, normalize and kind. Returns whether the network
    is relative (disparity up to scale and shift: MiDaS, relative Depth Anything / DPT, an ONNX model
    giving disparity) rather than metric."""
    net: OnnxDepth | NetworkPrior
    if spec_kind == "onnx":
        net = OnnxDepth(arg, device=device, **(onnx_options or {}))
        relative = net.kind == "disparity"
    else:
        net = NetworkPrior(spec_kind, arg, device)
        relative = not getattr(net.net, "metric", False)
    todo = [i for i, n in enumerate(names) if not (out / f"{n}.npy").is_file()]
    with Progress(f"prior ({spec_kind})", len(todo), "frames", log) as bar:
        for i in todo:
            depth = net(frames[i])
            save_npy(out / f"{names[i]}.npy", check_depth(depth, out / f"{names[i]}.npy"))
            bar.update()
        bar.close(f"{spec_kind}:{arg}")
    return relative


SPARSE_OUTLIER_RATIO = 20.0
"""Sparse SfM depths more than this factor from the frame's median depth are dropped before densifying."""

def densify(image: np.ndarray, uv: np.ndarray, depth: np.ndarray, moving: np.ndarray | None,
            downscale: int = 2, smooth: float = 1.0, sigma: float = 0.06,
            outlier_ratio: float = SPARSE_OUTLIER_RATIO) -> np.ndarray:
    """Edge-aware interpolation of sparse depth: minimise, over log depth z on a (downscaled) pixel grid,
    sum_points (z_p - log d_p)^2 + smooth * sum_neighbours w_pq (z_p - z_q)^2 with w_pq =
    exp(-|I_p - I_q|^2 / sigma^2), so depth follows the image's edges; moving pixels carry no data and are
    filled from their surroundings.

    Points whose depth is more than ``outlier_ratio`` times from the median are dropped first: the
    interpolation never leaves the range of its data, so a single badly triangulated point (on
    lady-running, one at 3e-8 of the median, 2400 pixels of a frame filled with it) would otherwise
    spread a near-zero depth whose disparity swamps L_disp."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    H, W = image.shape[:2]
    h, w = max(2, H // downscale), max(2, W // downscale)
    small = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA).astype(np.float64) / 255.0
    n = h * w
    idx = np.arange(n).reshape(h, w)
    rows, cols, vals = [], [], []
    for dy, dx in ((0, 1), (1, 0)):
        a = idx[: h - dy, : w - dx].ravel()
        b = idx[dy:, dx:].ravel()
        diff = small[: h - dy, : w - dx] - small[dy:, dx:]
        wgt = smooth * (np.exp(-np.sum(diff ** 2, axis=-1) / sigma ** 2).ravel() + 1e-3)
        rows += [a, b, a, b]
        cols += [a, b, b, a]
        vals += [wgt, wgt, -wgt, -wgt]
    p = np.clip(np.rint(resize_pixels(uv, w / W, h / H)).astype(int), 0, [w - 1, h - 1])
    keep = depth > 0
    if keep.any():
        median = float(np.median(depth[keep]))
        keep &= (depth >= median / outlier_ratio) & (depth <= median * outlier_ratio)
    if moving is not None:
        rows_, cols_ = (np.clip(np.rint(uv[:, k]).astype(int), 0, top) for k, top in ((1, H - 1), (0, W - 1)))
        keep &= ~moving[rows_, cols_]
    if keep.sum() < 3:
        raise UsageError("fewer than 3 sparse points")
    cells = p[keep, 1] * w + p[keep, 0]
    data_w = np.bincount(cells, minlength=n).astype(np.float64)
    data_b = np.bincount(cells, weights=np.log(depth[keep]), minlength=n)
    A = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    A = A + sp.diags(data_w + 1e-6)
    z = spsolve(A.tocsc(), data_b + 1e-6 * np.log(np.median(depth[keep])))
    dense = np.exp(z.reshape(h, w)).astype(np.float32)
    return resize_depth(dense, (H, W))


def sfm_prior(frames: np.ndarray, names: list[str], sparse_dir: Path, masks: np.ndarray | None, out: Path) -> None:
    available = {n: points for n in names if (points := read_sparse_depth(sparse_dir, n)) is not None}
    registered = [n for n in names if n in available and len(available[n][1]) >= 3]
    if not registered:
        raise UsageError(f"`prior=sfm`: no frame has sparse SfM depth in {sparse_dir}; it needs `cameras=sfm`")
    todo = [i for i, name in enumerate(names) if not (out / f"{name}.npy").is_file()]
    with Progress("prior (sfm)", len(todo), "frames", log) as bar:
        for i in todo:
            name = names[i]
            source = name if name in registered else min(registered, key=lambda r: abs(names.index(r) - i))
            uv, depth = available[source]
            save_npy(out / f"{name}.npy", densify(frames[i], uv, depth, None if masks is None else masks[i]))
            bar.update()
        bar.close()
    log.info("prior: sparse SfM depth densified for %d frames", len(names))


PRIOR_INFO = "prior.json"
"""WS/prior/prior.json: the prior's spec and whether it is relative (disparity up to scale and shift)."""


def prior_is_relative(ws: Workspace) -> bool:
    path = ws.prior_dir / PRIOR_INFO
    return bool(json.loads(path.read_text()).get("relative")) if path.is_file() else False


def load_prior(ws: Workspace, names: list[str], aligned: bool = True) -> np.ndarray:
    """The prior the training starts from: WS/prior_aligned/ when the scale stage aligned it in scale and
    shift (``aligned``), else WS/prior/."""
    folder = starting_prior_folder(ws.root, names) if aligned else ws.prior_dir
    return np.stack([np.load(folder / f"{n}.npy") for n in names])


def fit_size(depth: np.ndarray, size: tuple[int, int], path: Path) -> np.ndarray:
    """A given prior map at the working ``size`` (resized in disparity); another aspect ratio is an error."""
    if depth.shape != tuple(size):
        ratio = (depth.shape[0] / depth.shape[1]) / (size[0] / size[1])
        if abs(ratio - 1) > 0.02:
            raise FormatError(path, f"the prior is {depth.shape[1]}x{depth.shape[0]}, a different aspect ratio from "
                              f"the frames ({size[1]}x{size[0]})", "give priors computed on the same frames")
        depth = resize_depth(depth, size)
    return depth


def _given_maps(folder: Path, kind: str, ctx: PriorContext) -> None:
    for name, (path, depth) in zip(ctx.names, folder_prior(folder, ctx.names, ctx.sources, kind), strict=True):
        save_npy(ctx.out / f"{name}.npy", fit_size(depth, ctx.size, path).astype(np.float32))


def _simulated(arg: str | None, ctx: PriorContext) -> bool:
    folder = ctx.source / "prior"
    if not folder.is_dir():
        raise MissingInput(f"{folder}: no simulated prior here; `prior=simulated` is for folders written "
                                "by `dynadepth synth`")
    _given_maps(folder, "depth", ctx)
    return False


def _folder(arg: str | None, ctx: PriorContext) -> bool:
    _given_maps(Path(_given(arg)), ctx.kind or "depth", ctx)
    return ctx.kind == "disparity"


def _sfm(arg: str | None, ctx: PriorContext) -> bool:
    sfm = WorkspaceLayout(ctx.root).sfm_dir
    if not (sfm / "sparse").is_dir():
        raise UsageError("`prior=sfm` needs SfM cameras (`cameras=sfm`): it densifies their sparse points")
    # with the pose refinement, its widely triangulated flow-track points too (prepare/refine.py)
    points = "sparse_tracks" if (sfm / "sparse_tracks").is_dir() else "sparse"
    sfm_prior(ctx.images, ctx.names, sfm / points, final_masks(ctx.root, ctx.names), ctx.out)
    return False


def _network(name: str) -> Callable[[str | None, PriorContext], bool]:
    return lambda arg, ctx: network_prior(name, _given(arg), ctx.images, ctx.names, ctx.out, ctx.device,
                                          ctx.onnx_options)


def _folder_digest(folder: Path) -> dict:
    return {"content": content_digest(folder)} if folder.is_dir() else {}  # recomputed maps in it are noticed


def _hf_ready(given: list[Path]) -> tuple[bool, str]:
    if not available("transformers"):
        return False, install_hint("hf")
    models = hf_depth_models()
    return bool(models), (f"cached: {', '.join(models)}" if models else
                          f"no depth model in {hf_cache()}: download one where there is internet "
                          "(e.g. depth-anything/Depth-Anything-V2-Small-hf) or give a saved folder")


def _midas_ready(given: list[Path]) -> tuple[bool, str]:
    return (True, "give the checkpoint file") if available("timm") else (False, install_hint("hf"))


def _onnx_ready(given: list[Path]) -> tuple[bool, str]:
    if not available("onnxruntime"):
        return False, install_hint("onnx")
    files = [str(p) for p in given if p.is_file() and p.suffix.lower() == ".onnx"]
    return bool(files), f"given: {', '.join(files)}" if files else "give a depth model exported to ONNX"


register_prior(PriorKind("hf", "hf:MODEL", _network("hf"), example="depth-anything/Depth-Anything-V2-Small-hf",
                         check=_check_hf, network=lambda arg, options: load_network("hf", arg), ready=_hf_ready))
register_prior(PriorKind("midas", "midas:CHECKPOINT", _network("midas"), example="midas_v21_small_256.pt",
                         check=_check_midas, network=lambda arg, options: load_network("midas", arg),
                         ready=_midas_ready))
register_prior(PriorKind(
    "onnx", "onnx:FILE", _network("onnx"), example="depth_model.onnx", check=_check_onnx, ready=_onnx_ready,
    # another model file under the same name is noticed; frames resized by weight matrices, as fine-tuning does
    settings=lambda arg, ctx: {"size": ctx.onnx_size, "normalize": ctx.onnx_normalize,
                               "content": content_digest(Path(_given(arg))), "resize": "weights"},
    network=lambda arg, options: OnnxNetwork(OnnxDepth(arg, **options)),
    check_finetune=lambda arg: convert(_given(arg))))
register_prior(PriorKind("folder", "folder:DIR", _folder, example="DIR", check=_check_folder,
                         settings=lambda arg, ctx: _folder_digest(Path(_given(arg))),
                         ready=lambda given: (True, "depth or disparity maps you computed (npy, npz, png, exr)")))
# The `sfm` prior is densified from the SfM points, so it starts consistent with the cameras and the flow;
# fast's depth rates, 20x the paper's to correct a flickering prior in few steps, then make the depth follow
# DIS's noise (lady-running's static background less consistent than the prior; on the synthetic room with
# this prior Full L1 rel 0.195 -> 0.663, its moving objects pushed away). The paper's 1e-6 (MiDaS-like init)
# is what this is closest to (README, "Presets").
register_prior(PriorKind("sfm", "sfm", _sfm, after_cameras=True,
                         ready=lambda given: (True, "SfM points densified; needs no weights"),
                         adjustments={"fast": {"static_mask": True, "lr_depth": 3e-5, "lr_scale": 3e-4}}))
register_prior(PriorKind("simulated", "simulated", _simulated, needs_sintel=True,
                         settings=lambda arg, ctx: _folder_digest(ctx.source / "prior")))
