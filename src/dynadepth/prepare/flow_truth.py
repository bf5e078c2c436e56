"""``--flow gt``: a Sintel-layout input's own flow (a synthetic folder's exact flow for every rendered pair,
else MPI Sintel's gap-1 ``.flo`` files with their occlusion masks), read for the selected frames' source
pairs and written as the flow stage's files."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from dynadepth.io.errors import MissingInput, UsageError
from dynadepth.io.flow_files import pair_path, save_flow_npz
from dynadepth.io.images import read_mask, resize_nearest
from dynadepth.io.sintel import EXACT_FLOW_DIR, pair_file, read_flo
from dynadepth.prepare.flow import frame_pairs, save_pair

log = logging.getLogger(__name__)


class GroundTruthFlow:
    """The ground-truth flow between two frames of a Sintel-layout folder, addressed by SOURCE frame
    index (``frames.json``'s ``source_index``, so that --start / --stride select the right pairs): a
    synthetic folder's exact flow (exact_flow/, written by ``dynadepth synth`` for the gaps it was
    rendered with), or MPI Sintel's flow/*.flo and occlusions/*.png for consecutive frames. The one
    reader of ground-truth flow (the flow stage, the method benchmark's inputs and the evaluation all use it).

    ``size`` is the working size; ``resize`` allows .flo files of another size (nearest, pixel centres
    aligned, vectors rescaled: for evaluation); exact flow must be at the working size.
    """

    def __init__(self, source: Path, size: tuple[int, int], resize: bool = False) -> None:
        self.source, self.size, self.resize = Path(source), (int(size[0]), int(size[1])), resize
        self.exact = self.source / EXACT_FLOW_DIR
        self.exact_size = _rendered_size(self.source) if self.exact.is_dir() else None
        if self.exact_size is not None and self.exact_size != self.size and not resize:
            raise UsageError(f"`flow=gt`: {source} is {self.exact_size[1]}x{self.exact_size[0]} but the working "
                             f"size is {size[1]}x{size[0]}; raise `max_size` to {max(self.exact_size)}")
        self.files = sorted((self.source / "flow").glob("*.flo"))
        if self.exact_size is None and not self.files:
            raise MissingInput(f"{self.source / 'flow'}: no .flo files for `flow=gt`; use `flow=dis`")

    @property
    def every_pair(self) -> bool:
        """True when pairs beyond i -> i + 1 have ground truth (a synthetic folder at the working size)."""
        return self.exact_size == self.size

    def pair(self, i: int, j: int) -> tuple[np.ndarray, np.ndarray] | None:
        """(flow (H, W, 2) float32, visible (H, W) bool) from source frame i to j, or None where none exists."""
        if self.every_pair:
            path = pair_file(self.exact, i, j)
            if not path.is_file():
                return None
            with np.load(path) as data:
                return data["flow"].astype(np.float32), data["visible"]
        if j != i + 1 or not 0 <= i < len(self.files):
            return None
        path = self.files[i]
        flow = read_flo(path).astype(np.float32)
        occlusion = self.source / "occlusions" / f"{path.stem}.png"
        visible = ~read_mask(occlusion) if occlusion.is_file() else np.ones(flow.shape[:2], bool)
        if flow.shape[:2] != self.size:
            if not self.resize:
                raise UsageError(f"`flow=gt`: {path} is {flow.shape[1]}x{flow.shape[0]}, the working size "
                                 f"{self.size[1]}x{self.size[0]}; raise `max_size` or use `flow=dis`")
            sy, sx = self.size[0] / flow.shape[0], self.size[1] / flow.shape[1]
            flow = resize_nearest(flow, self.size) * np.array([sx, sy], np.float32)
            visible = resize_nearest(visible, self.size)
        return flow, visible


def _rendered_size(source: Path) -> tuple[int, int] | None:
    """(H, W) of a synthetic folder (its meta.json), or None."""
    meta_path = source / "meta.json"
    if not meta_path.is_file():
        return None
    meta = json.loads(meta_path.read_text())
    return int(meta["height"]), int(meta["width"])


def ground_truth_flow(source: Path, out: Path, sources: list[int], gaps: tuple[int, ...],
                      size: tuple[int, int]) -> None:
    """Write the ground-truth flow of the workspace's frame pairs; ``sources[k]`` is workspace frame k's
    index in the input (frames.json's source_index). Pairs the input has no ground truth for are left out,
    named in a warning."""
    truth = GroundTruthFlow(source, size)
    n = len(sources)
    missing = set()
    for i, j in frame_pairs(n, gaps):
        if pair_path(out, i, j).is_file() and (not truth.every_pair or pair_path(out, j, i).is_file()):
            continue
        forward = truth.pair(sources[i], sources[j])
        backward = truth.pair(sources[j], sources[i]) if truth.every_pair else None
        if forward is None or (truth.every_pair and backward is None):
            missing.add(abs(sources[j] - sources[i]))
            continue
        if backward is not None:
            (fw, vf), (bw, vb) = forward, backward
            save_pair(out, i, j, fw, bw, np.float32, vf, vb)
        else:
            save_flow_npz(pair_path(out, i, j), flow=forward[0], valid=forward[1])
    if truth.every_pair:
        log.info("flow: exact ground truth for gaps %s from %s", gaps, truth.exact)
        if missing:
            log.warning("%s: no exact flow at input gaps %s (the selection's stride times the gaps); training goes "
                        "without those pairs (render with `dynadepth synth ... --flow-gaps` to include them)",
                        truth.exact, ", ".join(map(str, sorted(missing))))
    else:
        log.warning("%s: ground-truth flow exists only between consecutive input frames (gap 1, stride 1); "
                    "training uses those pairs only", source)
