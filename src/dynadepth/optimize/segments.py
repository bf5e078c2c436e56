"""Long clips in overlapping segments: where the segments lie and how their outputs are cross-faded.

A clip longer than ``segment_frames`` is optimised as segments of equal length, neighbours sharing at
least ``segment_overlap`` frames; each has its own depth corrections and scene-flow MLP (the MLP's time
encoding then spans one segment: its highest frequency resolves motion changing over a few frames of a
segment, not of the whole clip). Across an overlap a frame's depth is the geometric mean of the two
segments' depths, weighted by a linear ramp from the earlier segment to the later one (scene flow: the
weighted mean), so the output moves from one segment's solution to the next over the overlap instead
of jumping at a seam.
"""

from __future__ import annotations

import math

import numpy as np


def segment_ranges(frames: int, length: int, overlap: int) -> list[range]:
    """As few ranges of at most ``length`` frames as cover ``range(frames)`` with neighbours sharing at least
    ``overlap`` frames (:func:`ramp_frames`), all of one length, spread evenly (so that hardly more than
    the overlaps is optimised twice); one range when ``length`` is 0 or the clip is no longer.

    >>> segment_ranges(10, 0, 2), segment_ranges(100, 40, 10)
    ([range(0, 10)], [range(0, 40), range(30, 70), range(60, 100)])
    """
    if length <= 0 or frames <= length:
        return [range(frames)]
    overlap = ramp_frames(length, overlap)
    count = math.ceil((frames - overlap) / (length - overlap))
    length = math.ceil((frames + (count - 1) * overlap) / count)  # as few frames twice as the overlap allows
    starts = [round(k * (frames - length) / (count - 1)) for k in range(count)]
    return [range(s, s + length) for s in starts]


def ramp_frames(length: int, overlap: int) -> int:
    """The overlap the segments are laid out with: ``overlap``, within 1 .. length // 2."""
    return max(1, min(overlap, length // 2))


def blend_weights(ranges: list[range], frames: int, ramp: int, provides=None) -> np.ndarray:
    """(K, frames) weights of each segment at each frame, summing to 1 where any segment provides the
    frame. Each segment's weight is a trapezoid: rising linearly over its first ``ramp`` frames, 1 in its
    middle, falling over its last ``ramp`` (not at the clip's own ends); where segments overlap the weights
    are renormalised, so across an overlap of ``ramp`` frames the output moves linearly from one segment to
    the next, and a frame only one segment covers gets exactly that segment's value. ``provides(k, i)``
    (default: frame i in segment k) restricts which segments give frame i a value (scene flow S_{i->i+1}
    needs i + 1 in the segment too)."""
    provides = provides or (lambda k, i: i in ranges[k])
    raw = np.zeros((len(ranges), frames))
    for k, r in enumerate(ranges):
        i = np.arange(r.start, r.stop)
        rise = (i - r.start + 1) / (ramp + 1) if r.start > 0 else np.ones(len(i))
        fall = (r.stop - i) / (ramp + 1) if r.stop < frames else np.ones(len(i))
        keep = np.array([provides(k, int(f)) for f in i], dtype=bool)
        raw[k, r.start:r.stop] = np.minimum(1.0, np.minimum(rise, fall)) * keep
    total = raw.sum(axis=0, keepdims=True)
    return np.divide(raw, total, out=np.zeros_like(raw), where=total > 0)


class Blend:
    """Per-frame outputs arriving one segment after another, blended with the weights of
    :func:`blend_weights`: in log space (depth) or linearly (scene flow). A frame with one segment keeps
    that segment's value exactly; :meth:`add` returns the frames that are complete."""

    def __init__(self, weights: np.ndarray, log_space: bool) -> None:
        self.weights, self.log_space = weights, log_space
        self.pending: dict[int, tuple[np.ndarray, float]] = {}
        self.remaining = (weights > 0).sum(axis=0)

    def add(self, k: int, i: int, value: np.ndarray) -> np.ndarray | None:
        """Segment k's value at frame i; the blended value once every segment providing frame i has
        given its own (a running weighted mean), else None."""
        w = float(self.weights[k, i])
        if w <= 0:
            return None
        if i in self.pending:
            before, w_before = self.pending.pop(i)
            share = w / (w + w_before)
            if self.log_space:
                value = np.exp((1 - share) * np.log(before) + share * np.log(value)).astype(value.dtype)
            else:
                value = ((1 - share) * before + share * value).astype(value.dtype)
            w = w + w_before
        self.remaining[i] -= 1
        if self.remaining[i] > 0:
            self.pending[i] = (value, w)
            return None
        return value
