"""The flow stage's computation and checks: forward and backward optical flow for every gap, with occlusion
masks, in WS/flow/ (the files' format: :mod:`dynadepth.io.flow_files`).

For estimated flow over gaps longer than 1, the direct flow is kept where it agrees within 1 px with the
chain of gap-1 flows from i to j, and replaced by that chain where it does not and the chain passes its own
forward-backward check (:func:`chain_check`).

The estimators and the ``--flow`` registry: :mod:`dynadepth.prepare.flow_estimators`; ``gt`` reads a
Sintel-layout input's flow (:mod:`dynadepth.prepare.flow_truth`).

A learned estimator's flow is refined by DIS by default (``--flow-refine``, :func:`refinement`,
:class:`DISRefiner`): DIS measures what motion the network's flow leaves, so the network's long-range
matches (moving objects, long gaps) are kept and DIS's sub-pixel patch fit on texture is added.
"""

from __future__ import annotations

import functools
import logging
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import cast

import cv2
import numpy as np

from dynadepth.io.atomic import atomic_write_json
from dynadepth.io.errors import FormatError, UsageError
from dynadepth.io.flow_files import load_flow, pair_path, require_flow, save_flow_npz
from dynadepth.prepare.flow_estimators import Cloneable, DISFlow, FlowEstimator, make_estimator, parse_flow, refinement
from dynadepth.progress import Progress
from dynadepth.runtime import cpu_workers

log = logging.getLogger(__name__)

FB_THRESHOLD = 1.0
"""Forward-backward disagreement (pixels) above which a pixel counts as occluded."""

CHAIN_THRESHOLD = 1.0
"""Disagreement (pixels) between a long-gap flow and the chain of gap-1 flows above which it is unreliable."""


def frame_pairs(n: int, gaps: tuple[int, ...]) -> list[tuple[int, int]]:
    """Forward pairs (i, i + k) for every gap k that fits in n frames."""
    return [(i, i + k) for k in sorted(set(gaps)) for i in range(n - k)]


def sample(field: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear lookup of an (H, W, C) field at float pixel coordinates (border clamped)."""
    return cv2.remap(field.astype(np.float32), x.astype(np.float32), y.astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)


@functools.lru_cache(maxsize=4)
def _pixel_grid(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """(ys, xs) float32 pixel coordinates of an h x w frame (read-only: shared by every call)."""
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    ys.flags.writeable = xs.flags.writeable = False
    return ys, xs


def vector_length(v: np.ndarray) -> np.ndarray:
    """(..., 2) -> (...) lengths, as np.linalg.norm(v, axis=-1) computes them (the same sums, 3x faster)."""
    return np.sqrt(v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1])


def consistency(forward: np.ndarray, backward: np.ndarray, threshold: float = FB_THRESHOLD) -> np.ndarray:
    """(H, W) bool: the forward flow's target is inside the frame and the backward flow returns within
    ``threshold`` pixels."""
    h, w = forward.shape[:2]
    ys, xs = _pixel_grid(h, w)
    tx, ty = xs + forward[..., 0], ys + forward[..., 1]
    inside = (tx >= 0) & (tx <= w - 1) & (ty >= 0) & (ty <= h - 1)
    back = sample(backward, tx, ty)
    error = vector_length(forward + back)
    return inside & (error <= threshold)


class DISRefiner:
    """``--flow-refine dis``: another estimator's flow a -> b corrected by DIS on what it leaves. Frame b is
    warped onto a by the flow (bicubic), DIS measures the residual motion r between a and the warped b,
    and the result is r(x) + flow(x + r(x)). The residual is small wherever the flow is about right, so
    DIS's coarse-to-fine search stays local: long-range matches the network made (a fast object, a long
    gap) are kept and DIS's sub-pixel patch fit corrects them. Starting DIS itself from the flow instead
    (OpenCV's initial-flow input) re-searches at its coarse scales and loses fast objects again: from the
    exact flow at gap 8 on the synthetic room, 8.9 px mean error on moving pixels against 0.4 px here."""

    def __init__(self) -> None:
        self.dis = DISFlow()

    def __call__(self, a: np.ndarray, b: np.ndarray, flow: np.ndarray) -> np.ndarray:
        h, w = a.shape[:2]
        if flow.shape != (h, w, 2):
            raise UsageError(f"a flow of shape {flow.shape} to refine for frames of {w}x{h}")
        ys, xs = _pixel_grid(h, w)
        flow = flow.astype(np.float32)
        warped = cv2.remap(b, xs + flow[..., 0], ys + flow[..., 1], cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        residual = self.dis(a, warped)
        return residual + sample(flow, xs + residual[..., 0], ys + residual[..., 1])


def compute_flow(frames: np.ndarray, out: Path, spec: str, gaps: tuple[int, ...], device: str = "cpu",
                 size: int | None = None, refine: str = "auto") -> None:
    """Estimate flow for every forward pair and its backward pair; skips pairs already written (an
    interrupted stage continues where it stopped). Estimators that give both directions at once
    (GMFlow) get the pairs in batches; ``refine`` (:func:`refinement`) says what refines each flow."""
    estimator = make_estimator(spec, device, size)
    refiner = DISRefiner() if refinement(spec, refine) == "dis" else None
    pairs = [p for p in frame_pairs(len(frames), gaps)
             if not (pair_path(out, *p).is_file() and pair_path(out, p[1], p[0]).is_file())]
    workers = cpu_workers()
    with Progress(f"flow ({spec})", len(pairs), "pairs", log) as bar:
        if estimator.side_by_side and refiner is None and workers > 1:
            _side_by_side(estimator, frames, out, pairs, workers, bar)
            pairs = []
        for s in range(0, len(pairs), estimator.batch):
            chunk = pairs[s:s + estimator.batch]
            both = estimator.both([frames[i] for i, _ in chunk], [frames[j] for _, j in chunk])
            for (i, j), (forward, backward) in zip(chunk, both, strict=True):
                if refiner is not None:
                    forward, backward = refiner(frames[i], frames[j], forward), refiner(frames[j], frames[i], backward)
                save_pair(out, i, j, forward, backward, np.float16)
            bar.update(len(chunk))
        bar.close(f"both directions, gaps {', '.join(map(str, gaps))}" + (", refined by DIS" if refiner else ""))
    if parse_flow(spec).kind.learned:
        check_against_dis(frames, out, spec)
    chain_check(out, len(frames), gaps)


def _side_by_side(estimator: FlowEstimator, frames: np.ndarray, out: Path, pairs: list[tuple[int, int]], workers: int,
                  bar: Progress) -> None:
    """A ``side_by_side`` estimator (DIS) on ``workers`` pairs at once, each on one OpenCV thread with its own
    clone (with more threads, DIS alone ran no faster: it parallelises little of its work; two pairs side by
    side on 2 cores took 0.5-0.65x the time), each pair written as soon as it is done; the same flow as one
    pair after another (DIS is deterministic)."""
    local = threading.local()

    def both(pair: tuple[int, int]) -> tuple[int, int]:
        if not hasattr(local, "estimator"):
            local.estimator = cast(Cloneable, estimator).clone()
        i, j = pair
        (forward, backward), = local.estimator.both([frames[i]], [frames[j]])
        save_pair(out, i, j, forward, backward)
        return pair

    before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    pool = ThreadPoolExecutor(workers)
    try:
        for _ in pool.map(both, pairs):
            bar.update(1)
    finally:  # an interrupt waits for the pairs under way only; those written are kept and skipped next time
        pool.shutdown(wait=True, cancel_futures=True)
        cv2.setNumThreads(before)


SCALE_CHECK_PAIRS, SCALE_CHECK_MIN_PX, SCALE_CHECK_RANGE = 5, 0.5, (0.8, 1.25)
"""A learned flow's sanity check: on this many gap-1 pairs spread over the clip, the median ratio of its
length to DIS's, where DIS moves at least SCALE_CHECK_MIN_PX and both flows pass their forward-backward
checks, is to lie in SCALE_CHECK_RANGE."""


def check_against_dis(frames: np.ndarray, out: Path, spec: str) -> float | None:
    """How long the written gap-1 flows are against DIS's on the same frames (WS/flow/dis_check.json); a
    warning when the ratio leaves SCALE_CHECK_RANGE. DIS is near exact on textured static pixels at gap 1
    (0.04 px median on the synthetic room); a network that reads motions short or long shows here, not in
    its own forward-backward check (the GMFlow weights of the GMFSS package read a 1-pixel shift as
    0.15 px, forward and backward alike). After the DIS refinement (the default for learned flows) the
    ratio is about 1 whatever the network; with ``--flow-refine none`` it is the network's own. None when
    no pair has enough motion to tell."""
    n = len(frames)
    spread = max(SCALE_CHECK_PAIRS - 1, 1)
    starts = sorted({round(k * (n - 2) / spread) for k in range(SCALE_CHECK_PAIRS)}) if n > 1 else []
    dis, ratios = DISFlow(), {}
    for i in starts:
        pair = load_flow(out, i, i + 1)
        if pair is None:
            continue
        learned, valid = pair
        forward, backward = dis(frames[i], frames[i + 1]), dis(frames[i + 1], frames[i])
        length = np.linalg.norm(forward, axis=-1)
        use = valid & consistency(forward, backward) & (length >= SCALE_CHECK_MIN_PX)
        if use.sum() >= 100:
            ratios[i] = float(np.median(np.linalg.norm(learned, axis=-1)[use] / length[use]))
    ratio = float(np.median(list(ratios.values()))) if ratios else None
    atomic_write_json(out / "dis_check.json", {"estimator": spec, "median_length_ratio": ratio,
                                               "pairs": {f"{i}-{i + 1}": r for i, r in ratios.items()},
                                               "expected": list(SCALE_CHECK_RANGE)})
    if ratio is None:
        log.info("flow: too little motion at gap 1 to compare %s with DIS", spec)
    elif not SCALE_CHECK_RANGE[0] <= ratio <= SCALE_CHECK_RANGE[1]:
        log.warning("flow: %s's motions are %.2fx as long as DIS's on the same frames (median of %d gap-1 pairs, "
                    "%s): the network %s; check its weights, or run with `flow=dis` (%s)", spec, ratio, len(ratios),
                    ", ".join(f"{r:.2f}" for r in ratios.values()),
                    "reads motions short" if ratio < 1 else "reads motions long", out / "dis_check.json")
    else:
        log.info("flow: %s's motions %.2fx as long as DIS's (median of %d gap-1 pairs)", spec, ratio, len(ratios))
    return ratio


def compose(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """Flow i -> k from flows i -> j and j -> k: v_ik(x) = v_ij(x) + v_jk(x + v_ij(x)) (bilinear)."""
    ys, xs = _pixel_grid(*first.shape[:2])
    return first + sample(second, xs + first[..., 0], ys + first[..., 1])


def chain_check(out: Path, n: int, gaps: tuple[int, ...], threshold: float = CHAIN_THRESHOLD,
                fill: bool = True) -> None:
    """Check long-gap flow against the chain of gap-1 flows, and fill it from the chain where it fails.

    The forward-backward check misses flow that is wrong the same way in both directions: on small or
    fast moving objects, DIS at gaps of 6-8 frames often follows the background in both. Chaining the
    gap-1 flows, which track such objects well, exposes it: a long-gap flow more than ``threshold``
    px from its chain is not kept. With ``fill`` (the default) such pixels, and those the direct flow's
    forward-backward check rejected, take the chained flow instead wherever the forward and backward
    chains agree within ``threshold / 2`` px, so that moving objects keep long-gap constraints.
    Measured on the suite's room (32 frames, 112x192, DIS, against exact flow), at gap 8, kept moving
    pixels more than 3 px off / share of the moving pixels kept: 32% / 39% with the forward-backward
    check only, 3% / 34% with the chain check, 7% / 71% with check and fill; static pixels more than
    3 px off stay under 0.3%. With a looser fill (chains agreeing within 1 px: 10% / 85%) the trained
    depth on the room's moving objects improved from L1 rel 0.35 to 0.28 (median scale; static 0.052
    -> 0.058). Each pair is marked done in its file, so an interrupted check continues.
    """
    step = {}
    for i in range(n - 1):
        for a, b in ((i, i + 1), (i + 1, i)):
            pair = load_flow(out, a, b)
            if pair is not None:
                step[(a, b)] = pair[0]

    def chains_from(a: int, ends: list[int]) -> dict[int, np.ndarray]:
        """The gap-1 flows chained from frame a to each of ``ends`` (all on one side of a), one composition
        a frame: the chain to a far end passes through the nearer ones. An end past a missing gap-1
        pair has none."""
        direction = 1 if ends[0] > a else -1
        chains: dict[int, np.ndarray] = {}
        flow: np.ndarray | None = None
        m = a
        for end in sorted(ends, key=lambda e: abs(e - a)):
            while m != end:
                if (m, m + direction) not in step:
                    return chains
                flow = step[(m, m + direction)] if flow is None else compose(flow, step[(m, m + direction)])
                m += direction
            if flow is not None:
                chains[end] = flow
        return chains

    def unchecked(path: Path) -> bool:
        with np.load(path) as data:
            return "chain_checked" not in data.files

    def todo(i: int, j: int) -> bool:  # either direction still unchecked (a stop can fall between the two)
        paths = pair_path(out, i, j), pair_path(out, j, i)
        return all(p.is_file() for p in paths) and any(unchecked(p) for p in paths)

    long_gaps = sorted(k for k in set(gaps) if k >= 2)
    pending = {(i, i + k) for k in long_gaps for i in range(n - k) if todo(i, i + k)}
    backward: dict[tuple[int, int], np.ndarray] = {}  # (j, i) -> chain j -> i, kept until pair (i, j) is done
    chained_from: set[int] = set()  # the frames whose backward chains are in ``backward`` (or were)
    checked = 0
    for i in range(n):
        targets = [i + k for k in long_gaps if (i, i + k) in pending]
        if not targets:
            continue
        forward = chains_from(i, targets)
        for j in targets:
            if j not in chained_from:
                ends = [j - k for k in long_gaps if (j - k, j) in pending]
                backward.update({(j, e): chain for e, chain in chains_from(j, ends).items()})
                chained_from.add(j)
            chains = forward.get(j), backward.pop((j, i), None)
            if chains[0] is None or chains[1] is None:
                continue
            paths = pair_path(out, i, j), pair_path(out, j, i)
            for (a, b), path, chain, back in (((i, j), paths[0], chains[0], chains[1]),
                                              ((j, i), paths[1], chains[1], chains[0])):
                if not unchecked(path):  # checked before the stop: the check is not to be applied twice
                    continue
                flow, valid = require_flow(out, a, b)
                agree = valid & (vector_length(flow - chain) <= threshold)
                if fill:  # where the direct flow fails, a chain that passes its own forward-backward check
                    use = ~agree & consistency(chain, back, threshold=threshold / 2)
                    flow = np.where(use[..., None], chain, flow)
                    agree = agree | use
                save_flow_npz(path, flow=flow.astype(np.float16), valid=agree, chain_checked=np.array(True))
            checked += 2
    if checked:
        log.info("flow: %d long-gap flows checked against chained gap-1 flows", checked)


def save_pair(out: Path, i: int, j: int, forward: np.ndarray, backward: np.ndarray, dtype=np.float16,
              valid_ij: np.ndarray | None = None, valid_ji: np.ndarray | None = None) -> None:
    if not (np.all(np.isfinite(forward)) and np.all(np.isfinite(backward))):
        raise FormatError(pair_path(out, i, j), "the flow estimator returned NaN or inf", "try `flow=dis`")
    if valid_ij is None:
        valid_ij = consistency(forward, backward)
    if valid_ji is None:
        valid_ji = consistency(backward, forward)
    save_flow_npz(pair_path(out, j, i), flow=backward.astype(dtype), valid=valid_ji)
    save_flow_npz(pair_path(out, i, j), flow=forward.astype(dtype), valid=valid_ij)
