import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from dynadepth.io.errors import FormatError
from dynadepth.io.flow_files import load_flow, pair_path
from dynadepth.prepare.flow import (
    SCALE_CHECK_RANGE,
    DISRefiner,
    check_against_dis,
    compute_flow,
    consistency,
    frame_pairs,
    save_pair,
)
from dynadepth.prepare.flow_estimators import DISFlow, RAFTFlow, make_estimator, refinement
from dynadepth.stages import flow as flow_stage
from dynadepth.stages.base import ResolvedOptions


def test_dis_flow_matches_the_exact_flow(room_video_clip, seed):
    clip = room_video_clip
    frames = np.rint(clip.rgb * 255).astype(np.uint8)
    flow, visible = clip.flow(3, 4)
    estimate = DISFlow()(frames[3], frames[4])
    error = np.linalg.norm(estimate - flow, axis=-1)[visible]
    assert np.median(error) < 0.5, f"seed {seed}: median endpoint error {np.median(error):.2f} px"


def test_a_learned_flow_that_reads_motions_short_is_caught_against_dis(room_video_clip, tmp_path, caplog):
    """The exact flow passes the check; the same flow at half its length (consistent forward and backward,
    so its own check cannot see it) is reported with its ratio, and the record is written."""
    clip = room_video_clip
    frames = np.rint(clip.rgb * 255).astype(np.uint8)
    ratios = {}
    for factor in (1.0, 0.5):
        out = tmp_path / f"flow_{factor}"
        for i in range(clip.frames - 1):
            (forward, _), (backward, _) = clip.flow(i, i + 1), clip.flow(i + 1, i)
            save_pair(out, i, i + 1, factor * forward, factor * backward)
        caplog.clear()
        ratios[factor] = check_against_dis(frames, out, f"scaled-{factor}")
        warned = "reads motions short" in caplog.text
        assert warned == (factor == 0.5), caplog.text
        record = json.loads((out / "dis_check.json").read_text())
        assert record["median_length_ratio"] == pytest.approx(ratios[factor]) and len(record["pairs"]) >= 3
    assert SCALE_CHECK_RANGE[0] < ratios[1.0] < SCALE_CHECK_RANGE[1] and abs(ratios[1.0] - 1) < 0.1
    assert abs(ratios[0.5] - 0.5) < 0.05


def test_dis_refinement_keeps_a_learned_flows_long_matches_and_adds_dis_precision(room_video_clip, seed):
    """Gap 8 of the room, where DIS alone loses the fast moving objects. A network's flow that reads every
    motion 25% short (as the tested GMFlow weights do) comes out sub-pixel on the static scene and keeps the
    objects it matched; the exact flow comes out near exact: the refinement does not undo long matches."""
    clip = room_video_clip
    frames = np.rint(clip.rgb * 255).astype(np.uint8)
    refine, dis = DISRefiner(), DISFlow()
    errors = {k: {"static": [], "moving": []} for k in ("short", "refined short", "refined exact", "dis")}
    for i in (2, 6, 10):
        j = i + 8
        flow, visible = clip.flow(i, j)
        flow = flow.astype(np.float32)
        moving = visible & clip.dynamic_mask[i]
        static = visible & ~clip.dynamic_mask[i]
        short = 0.75 * flow
        for name, estimate in (("short", short), ("refined short", refine(frames[i], frames[j], short)),
                               ("refined exact", refine(frames[i], frames[j], flow)),
                               ("dis", dis(frames[i], frames[j]))):
            error = np.linalg.norm(estimate - flow, axis=-1)
            errors[name]["static"].append(error[static])
            errors[name]["moving"].append(error[moving])
    e = {k: {r: np.concatenate(v) for r, v in d.items()} for k, d in errors.items()}
    report = f"seed {seed}: " + ", ".join(f"{k} static median {np.median(v['static']):.2f} moving mean "
                                          f"{v['moving'].mean():.2f} px" for k, v in e.items())
    assert np.median(e["refined short"]["static"]) < min(0.3, 0.25 * np.median(e["short"]["static"])), report
    assert (e["refined short"]["moving"] > 3).mean() < (e["short"]["moving"] > 3).mean(), report
    assert e["dis"]["moving"].mean() > 5, report  # the case for a learned flow: DIS alone loses the objects
    assert e["refined short"]["moving"].mean() < 0.5 * e["dis"]["moving"].mean(), report
    assert e["refined exact"]["moving"].mean() < 1.5 and np.median(e["refined exact"]["static"]) < 0.15, report


def test_learned_flows_are_refined_by_default_and_the_choice_is_part_of_the_flow_stage(tmp_path):
    assert refinement("gmflow:weights.pkl") == refinement("raft") == refinement("raft-small:w.pth") == "dis"
    assert refinement("dis") == refinement("dis-medium") == refinement("gt") == "none"
    assert refinement("gmflow:weights.pkl", "none") == "none"
    with pytest.raises(ValueError, match="`flow_refine=dis` refines a learned flow"):
        refinement("dis", "dis")
    with pytest.raises(ValueError, match="`flow_refine=bogus`"):
        refinement("raft", "bogus")

    def settings(**options):
        return flow_stage.settings(SimpleNamespace(options=ResolvedOptions(**options), gaps=(1, 2)))

    assert "refine" not in settings(flow="dis")  # DIS workspaces keep their fingerprints
    assert settings(flow="raft")["refine"] == "dis"
    assert "refine" not in settings(flow="raft", flow_refine="none")


def test_forward_backward_check_finds_the_occlusions(room_video_clip, seed):
    (fw, vis_f), (bw, _) = room_video_clip.flow(5, 9), room_video_clip.flow(9, 5)
    valid = consistency(fw, bw)
    agree = (valid == vis_f).mean()
    assert agree > 0.97, f"seed {seed}: forward-backward validity agrees with true visibility on {agree:.3f}"
    assert (~vis_f).any() and not valid[~vis_f].mean() > 0.5


def test_long_gap_flow_is_checked_against_and_filled_from_the_chained_gap_1_flows(room_video_clip, tmp_path, seed):
    import shutil

    from dynadepth.prepare.flow import chain_check

    clip = room_video_clip
    frames = np.rint(clip.rgb[:10] * 255).astype(np.uint8)
    compute_flow(frames, tmp_path / "filled", "dis", gaps=(1, 8))
    shutil.copytree(tmp_path / "filled", tmp_path / "checked")
    for pair in [(0, 8), (8, 0), (1, 9), (9, 1)]:  # back to the direct flows, then the check alone
        direct = DISFlow()(frames[pair[0]], frames[pair[1]]), DISFlow()(frames[pair[1]], frames[pair[0]])
        np.savez(pair_path(tmp_path / "checked", *pair), flow=direct[0].astype(np.float16),
                 valid=consistency(*direct))
    chain_check(tmp_path / "checked", 10, (1, 8), fill=False)
    for i, j in ((0, 8), (1, 9), (8, 0), (9, 1)):
        truth, visible = clip.flow(i, j)
        moving, static = clip.dynamic_mask[i] & visible, ~clip.dynamic_mask[i] & visible
        direct = DISFlow()(frames[i], frames[j])
        direct_valid = consistency(direct, DISFlow()(frames[j], frames[i]))
        direct_bad = (np.linalg.norm(direct - truth, axis=-1)[direct_valid & moving] > 3).mean()
        checked, checked_valid = load_flow(tmp_path / "checked", i, j)
        filled, filled_valid = load_flow(tmp_path / "filled", i, j)
        checked_error = np.linalg.norm(checked - truth, axis=-1)
        filled_error = np.linalg.norm(filled - truth, axis=-1)
        # The check alone only removes pixels, and of the moving ones it keeps fewer are > 3 px off.
        assert not (checked_valid & ~direct_valid).any()
        assert (checked_error[checked_valid & moving] > 3).mean() < direct_bad, f"seed {seed}: {(i, j)}"
        # Filling from the chain keeps at least as many moving pixels as the check, most of them right,
        # and the static scene stays reliable.
        assert filled_valid[moving].mean() >= checked_valid[moving].mean(), f"seed {seed}: {(i, j)}"
        assert (filled_error[filled_valid & moving] > 3).mean() < 0.15, f"seed {seed}: {(i, j)}"
        assert (filled_error[filled_valid & static] > 3).mean() < 0.02, f"seed {seed}: {(i, j)}"


def test_a_chain_check_stopped_between_a_pairs_two_files_finishes_as_an_uninterrupted_one(room_video_clip,
                                                                                           tmp_path):
    """The check rewrites i -> j, then j -> i; a kill between them left j -> i unchecked for good."""
    import shutil

    from dynadepth.prepare.flow import chain_check

    frames = np.rint(room_video_clip.rgb[:10] * 255).astype(np.uint8)
    compute_flow(frames, tmp_path / "whole", "dis", gaps=(1, 8))
    shutil.copytree(tmp_path / "whole", tmp_path / "cut")
    direct = DISFlow()(frames[8], frames[0]), DISFlow()(frames[0], frames[8])  # 8 -> 0 as before its check
    np.savez(pair_path(tmp_path / "cut", 8, 0), flow=direct[0].astype(np.float16), valid=consistency(*direct))
    chain_check(tmp_path / "cut", 10, (1, 8))
    for name in sorted(p.name for p in (tmp_path / "whole").iterdir()):
        with np.load(tmp_path / "whole" / name) as a, np.load(tmp_path / "cut" / name) as b:
            assert a.files == b.files and all(np.array_equal(a[k], b[k]) for k in a.files), name


def test_chains_compose_the_gap_1_flows_and_stop_at_a_missing_pair(tmp_path):
    """A camera panning 1 px right and 0.5 px down a frame: the chain of gap-1 flows over k frames is
    k times that step. Long-gap flows of zero disagree with it and are replaced by it (where the chain
    stays inside the frame); pairs whose chain would cross the missing gap-1 pair 3 -> 4 are left as they are."""
    from dynadepth.prepare.flow import chain_check, save_pair

    n, (h, w), shift = 8, (20, 30), np.array([1.0, 0.5], np.float32)
    for i in range(n - 1):
        if i != 3:
            save_pair(tmp_path, i, i + 1, np.broadcast_to(shift, (h, w, 2)), np.broadcast_to(-shift, (h, w, 2)))
    long_pairs = [(i, i + k) for k in (2, 4) for i in range(n - k)]
    zero = np.zeros((h, w, 2), np.float32)
    for i, j in long_pairs:
        save_pair(tmp_path, i, j, zero, zero)
    chain_check(tmp_path, n, (1, 2, 4))
    for i, j in long_pairs:
        crosses = i <= 3 < j
        for a, b in ((i, j), (j, i)):
            with np.load(pair_path(tmp_path, a, b)) as data:
                assert ("chain_checked" in data.files) == (not crosses), (a, b)
            flow, valid = load_flow(tmp_path, a, b)
            if crosses:
                assert not flow.any() and valid.all()
                continue
            k = b - a  # signed: the backward chain moves the other way
            ys, xs = np.mgrid[0:h, 0:w]
            inside = (xs + k * shift[0] <= w - 1) & (xs + k * shift[0] >= 0) & \
                (ys + k * shift[1] <= h - 1) & (ys + k * shift[1] >= 0)
            assert np.array_equal(valid, inside), (a, b)
            assert np.allclose(flow[inside], k * shift, atol=1e-2), (a, b)  # float16 storage


def test_dis_pairs_side_by_side_give_the_flow_of_one_pair_after_another(room_video_clip, tmp_path, monkeypatch):
    from dynadepth.prepare import flow as flow_module

    frames = np.rint(room_video_clip.rgb[:7] * 255).astype(np.uint8)
    for workers in (1, 3):
        monkeypatch.setattr(flow_module, "cpu_workers", lambda workers=workers: workers)
        compute_flow(frames, tmp_path / str(workers), "dis", gaps=(1, 2))
    files = sorted(p.name for p in (tmp_path / "1").iterdir())
    assert files == sorted(p.name for p in (tmp_path / "3").iterdir()) and len(files) == 2 * (6 + 5)
    for name in files:
        with np.load(tmp_path / "1" / name) as one, np.load(tmp_path / "3" / name) as side_by_side:
            assert all(np.array_equal(one[k], side_by_side[k]) for k in ("flow", "valid")), name


def test_flow_is_stored_as_float16_for_every_gap_and_direction(tmp_path):
    rng = np.random.default_rng(0)
    base = np.kron(rng.integers(0, 255, (12, 20, 3)), np.ones((4, 4, 1))).astype(np.uint8)
    frames = np.stack([np.roll(base, 2 * k, axis=1) for k in range(5)])
    compute_flow(frames, tmp_path, "dis", gaps=(1, 2))
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [pair_path(tmp_path, i, j).name for i, j in frame_pairs(5, (1, 2))]
        + [pair_path(tmp_path, j, i).name for i, j in frame_pairs(5, (1, 2))])
    with np.load(pair_path(tmp_path, 1, 3)) as data:
        assert data["flow"].dtype == np.float16 and data["valid"].dtype == bool
    flow, valid = load_flow(tmp_path, 1, 3)
    inner = valid.copy()
    inner[:, :8] = inner[:, -8:] = False
    assert np.median(flow[inner][:, 0]) == pytest.approx(4.0, abs=0.25)  # two frames of a 2 px/frame pan
    assert np.median(load_flow(tmp_path, 3, 1)[0][inner][:, 0]) == pytest.approx(-4.0, abs=0.25)


def test_raft_loads_a_weights_file_through_the_user_path(tmp_path):
    from torchvision.models.optical_flow import raft_small

    torch.manual_seed(0)
    model = raft_small(weights=None).eval()  # the real architecture, untrained: no download
    torch.save(model.state_dict(), tmp_path / "raft_small.pth")
    estimator = make_estimator(f"raft-small:{tmp_path / 'raft_small.pth'}")
    assert isinstance(estimator, RAFTFlow)
    rng = np.random.default_rng(1)
    a, b = (rng.integers(0, 255, (64, 96, 3)).astype(np.uint8) for _ in range(2))
    flow = estimator(a, b)
    assert flow.shape == (64, 96, 2)
    with torch.no_grad():  # RAFT needs >= 128 px: the estimator pads by replication and crops
        t = [torch.nn.functional.pad(torch.from_numpy(x).permute(2, 0, 1)[None].float() / 127.5 - 1,
                                     (0, 32, 0, 64), mode="replicate") for x in (a, b)]
        direct = model(*t, num_flow_updates=12)[-1][0, :, :64, :96].permute(1, 2, 0).numpy()
    np.testing.assert_allclose(flow, direct, atol=1e-4)


def test_raft_errors_name_the_file_and_suggest_dis(tmp_path):
    with pytest.raises(FileNotFoundError, match="`flow=dis`"):
        make_estimator(f"raft:{tmp_path / 'missing.pth'}")
    (tmp_path / "bad.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(FormatError, match=r"bad\.pth"):
        make_estimator(f"raft:{tmp_path / 'bad.pth'}")
    with pytest.raises(ValueError, match="unknown estimator"):
        make_estimator("farneback")


def test_ground_truth_flow_follows_the_frame_selection(room_folder, room_clip, tmp_path):
    from dynadepth.cli import main
    from dynadepth.io.flow_files import load_flow

    ws = tmp_path / "ws"
    assert main(["run", str(room_folder), "-o", str(ws), "--flow", "gt", "--start", "2", "--stride", "2",
                 "--until", "flow", "--preset", "smoke"]) == 0
    # workspace frames 0, 1, 2, ... are the input's frames 2, 4, 6, ...: pair (0, 1) is the input's (2, 4)
    for (i, j), (a, b) in (((0, 1), (2, 4)), ((1, 0), (4, 2)), ((1, 3), (4, 8))):
        flow, valid = load_flow(ws / "flow", i, j)
        truth, visible = room_clip.flow(a, b)
        np.testing.assert_allclose(flow, truth, atol=1e-2)  # stored as float16
        np.testing.assert_array_equal(valid, visible)


def test_ground_truth_flow_the_folder_does_not_hold_is_named(room_folder, room_clip, tmp_path):
    """At --stride 3 the workspace's gaps 1 and 2 are the input's 3 and 6: 6 was rendered, 3 was not
    (exact_flow/ holds gaps 1, 2, 4, 6, 8): the run goes without those pairs and says which gaps are missing."""
    from dynadepth.cli import main
    from dynadepth.io.flow_files import load_flow

    ws = tmp_path / "ws"
    assert main(["run", str(room_folder), "-o", str(ws), "--flow", "gt", "--stride", "3", "--until", "flow"]) == 0
    assert "no exact flow at input gaps 3 (" in (ws / "run.log").read_text()
    assert load_flow(ws / "flow", 0, 1) is None
    flow, valid = load_flow(ws / "flow", 0, 2)  # input frames 0 and 6
    truth, visible = room_clip.flow(0, 6)
    np.testing.assert_allclose(flow, truth, atol=1e-4)
    np.testing.assert_array_equal(valid, visible)


class _ZerosFlow:
    """A flow estimator a test adds: no motion anywhere (the FlowEstimator protocol, nothing else)."""

    name, batch, side_by_side = "zeros", 2, False

    def both(self, firsts, seconds):
        return [(np.zeros((*a.shape[:2], 2), np.float32),) * 2 for a in firsts]


def test_a_flow_estimator_is_added_with_one_registry_entry(room_folder, tmp_path, monkeypatch, capsys):
    from dynadepth.cli import main
    from dynadepth.prepare import flow_estimators

    kind = flow_estimators.FlowKind("zeros", "zeros", lambda arg, device, size: _ZerosFlow())
    monkeypatch.setitem(flow_estimators.FLOWS, "zeros", kind)
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    assert "zeros" in capsys.readouterr().out  # the CLI's help lists it
    from dynadepth import doctor

    assert doctor.capabilities([])["flows"]["zeros"] == {"ready": True, "note": "needs no weights"}  # and doctor
    ws = tmp_path / "ws"
    assert main(["run", str(room_folder), "-o", str(ws), "--flow", "zeros", "--until", "flow"]) == 0
    flows = sorted((ws / "flow").glob("*.npz"))
    assert len(flows) == 2 * len(frame_pairs(12, (1, 2, 4, 6, 8)))
    for path in flows:
        with np.load(path) as data:
            assert not data["flow"].any() and data["valid"].mean() > 0.5  # zero flow returns to itself
    stages = json.loads((ws / "stages.json").read_text())
    assert stages["flow"]["settings"]["estimator"] == "zeros" and "refine" not in stages["flow"]["settings"]
    monkeypatch.delitem(flow_estimators.FLOWS, "zeros")
    assert main(["run", str(room_folder), "-o", str(tmp_path / "gone"), "--flow", "zeros", "--until", "flow"]) == 2
    assert "unknown estimator" in capsys.readouterr().err
