"""Optional parts of dynadepth and the clear error a missing one gives.

The core (a video with ``--prior sfm`` or a folder prior, DIS flow, exports, pictures, the report) needs
no extra. Network priors, ONNX models, the 4D viewer and the editing apps' file formats each come with an
extra of the package; ``require`` imports a module of one and names the ``pip install`` line when it is
missing.
"""

from __future__ import annotations

import importlib
import importlib.util
from types import ModuleType

from dynadepth.io.errors import DynadepthError

# extra -> (import name, pip distribution, what it serves)
EXTRAS: dict[str, tuple[tuple[str, str, str], ...]] = {
    "hf": (("transformers", "transformers", "Depth Anything V2 / DPT priors"),
           ("timm", "timm", "MiDaS priors")),
    "onnx": (("onnxruntime", "onnxruntime", "`prior=onnx:FILE` (onnxruntime-gpu instead for CUDA)"),
             ("onnx", "onnx", "fine-tuning an ONNX network (`prior=onnx:FILE` `depth_model=finetune`)")),
    "viewer": (("rerun", "rerun-sdk", "dynadepth view (4D recordings)"),),
    "apps": (("trimesh", "trimesh", "mesh files for apps insert"),
             ("yaml", "pyyaml", "YAML proxy and trajectory files")),
    "batch": (("ray", "ray", "dynadepth batch and eval `jobs` (Ray)"),),
    "render": (("mitsuba", "mitsuba", "physically rendered scenes (dynadepth synth, synth-suite `kind=photoreal`)"),
               ("pyoidn", "pyoidn", "denoising the physically rendered frames")),
}


class MissingExtra(DynadepthError, ImportError):
    """An optional dependency is not installed; the message names the extra that brings it."""


def install_hint(extra: str) -> str:
    return f"pip install 'dynadepth[{extra}]'"


def _entry(module: str) -> tuple[str, str, str, str]:
    for extra, entries in EXTRAS.items():
        for name, dist, purpose in entries:
            if name == module:
                return extra, name, dist, purpose
    raise KeyError(f"{module} is not an optional dependency of dynadepth")


def available(module: str) -> bool:
    """Whether an optional module can be imported here (without importing it)."""
    _entry(module)
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def require(module: str, what: str | None = None) -> ModuleType:
    """Import an optional module, or raise MissingExtra saying which extra to install for ``what``."""
    extra, name, dist, purpose = _entry(module)
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        raise MissingExtra(f"{what or purpose} needs {dist}, which is not installed: {install_hint(extra)}"
                           f" ({exc})") from exc
