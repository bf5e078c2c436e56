"""Long clips in segments: the layout, the cross-fade weights, and a two-segment run."""

import itertools
import json

import numpy as np
import pytest

from dynadepth.config import make_config
from dynadepth.optimize.segments import Blend, blend_weights, ramp_frames, segment_ranges


@pytest.mark.parametrize("frames,length,overlap", [(100, 40, 10), (75, 40, 10), (41, 40, 8), (1000, 150, 16),
                                                   (301, 150, 100)])
def test_segments_cover_the_clip_with_equal_lengths_and_the_overlap_asked_for(frames, length, overlap):
    ranges = segment_ranges(frames, length, overlap)
    assert ranges[0].start == 0 and ranges[-1].stop == frames
    assert len({len(r) for r in ranges}) == 1 and len(ranges[0]) <= length
    assert sum(map(len, ranges)) <= frames + len(ranges) * (ramp_frames(length, overlap) + 1)  # little twice
    shared = [a.stop - b.start for a, b in itertools.pairwise(ranges)]
    assert min(shared) >= ramp_frames(length, overlap) and ramp_frames(length, overlap) <= length // 2
    assert len(ranges) == 1 + int(np.ceil((frames - length) / (length - ramp_frames(length, overlap))))


def test_cross_fade_weights_sum_to_one_and_ramp_linearly_over_an_overlap():
    ranges = segment_ranges(100, 40, 10)  # 0-39, 30-69, 60-99: overlaps of exactly 10
    w = blend_weights(ranges, 100, 10)
    assert np.allclose(w.sum(axis=0), 1.0)
    assert np.array_equal(w[0, :30], np.ones(30)) and np.array_equal(w[1, 40:60], np.ones(20))
    assert np.allclose(np.diff(w[1, 29:41]), 1 / 11)  # 0 before the overlap, 1 after: a straight line
    flow = blend_weights(ranges, 100, 10, provides=lambda k, i: i + 1 in ranges[k])
    assert flow[0, 39] == 0 and flow[1, 39] == 1 and flow[:, 99].sum() == 0  # S_{39->40}: only segment 1 has both


def test_the_blend_moves_from_one_segment_to_the_next_without_a_jump():
    """Two segments whose depths differ by a factor 2 everywhere: across their overlap the output's log
    depth steps by log 2 / (overlap + 1) per frame, never more, and outside it is each segment's own."""
    ranges = segment_ranges(30, 18, 6)
    blend = Blend(blend_weights(ranges, 30, 6), log_space=True)
    out = {}
    for k, depth in ((0, 1.5), (1, 3.0)):
        for i in ranges[k]:
            value = blend.add(k, i, np.full((2, 2), depth, np.float32))
            if value is not None:
                out[i] = value[0, 0]
    assert sorted(out) == list(range(30)) and not blend.pending
    log_depth = np.log([out[i] for i in range(30)])
    steps = np.diff(log_depth)
    assert np.allclose(steps[steps > 1e-9], np.log(2) / 7, rtol=1e-5)
    assert out[0] == 1.5 and out[29] == 3.0 and 1.5 < out[14] < 3.0


def test_pairs_per_frame_makes_the_schedule_grow_with_the_clip():
    config = make_config("smoke", pairs_per_epoch=48, pairs_per_frame=4.0)
    short, long = config.for_clip(10), config.for_clip(100)
    assert short.schedule.pairs_per_epoch == 48  # the floor for short clips
    assert long.schedule.pairs_per_epoch == 400 and long.for_clip(100) == long
    assert config.for_clip(1000).total_steps() / long.total_steps() == pytest.approx(10.0, rel=0.05)  # linear
    assert make_config("smoke").identity() == make_config("smoke").for_clip(1000).identity()  # 0: off


def test_a_clip_cut_into_two_segments_gives_every_output(room_folder, tmp_path):
    """The pipeline on the room clip (12 frames) in segments of 8 frames sharing 4: one checkpoint and one
    loss curve each, every frame's depth and scene flow, an error close to the one-segment run's (the
    blend's continuity: the test above; the seam flicker of long clips: benchmarks/bench_long.py)."""
    from dynadepth.pipeline import run

    metrics = {}
    for name, fields in (("one", {}), ("two", {"segment_frames": 8, "segment_overlap": 4})):
        config = make_config("smoke", gaps=(1, 2, 4), **fields)
        metrics[name] = run(room_folder, tmp_path / name, config)
    ws = tmp_path / "two"
    assert metrics["two"]["segments"] == [[0, 8], [4, 12]] and metrics["one"]["segments"] == [[0, 12]]
    assert (ws / "checkpoints" / "segment_000.pt").is_file() and (ws / "checkpoints" / "segment_001.pt").is_file()
    assert len(list((ws / "depth").glob("*.npz"))) == 12 and len(list((ws / "scene_flow").glob("*.npz"))) == 11
    curves = json.loads((ws / "loss_curves.json").read_text())
    assert {r["segment"] for r in curves} == {0, 1}
    one, two = (metrics[n]["final"]["full"]["l1_rel"] for n in ("one", "two"))
    init = metrics["two"]["init"]["full"]["l1_rel"]
    # the short training moves L1 rel by under 0.001 here (0.23-0.27 at seeds 1-4): a seam that mixed up
    # frames or segments' scales would show beyond these bounds (one segment's depth 10% off: +2%)
    assert two <= 1.01 * one and two <= 1.005 * init, f"one segment {one:.4f}, two {two:.4f}, prior {init:.4f}"
    assert metrics["two"]["final"]["full"]["l1_rel"] != metrics["two"]["init"]["full"]["l1_rel"]  # trained
