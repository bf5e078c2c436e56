"""`dynadepth eval` on tiny sequences: the table's numbers against metrics computed here, independently."""

import csv
import dataclasses
import json
import shutil

import numpy as np
import pytest

from dynadepth.evaluate import harness, tables
from dynadepth.evaluate.harness import EvalSettings, evaluate_all
from dynadepth.evaluate.sequences import find_sequences
from dynadepth.io.images import read_mask
from dynadepth.io.sintel import read_dpt

SMOKE = EvalSettings(methods=("prior", "ours"), flow="dis", preset="smoke")


def _truth(folder):
    gt = np.stack([read_dpt(p) for p in sorted((folder / "depth").glob("*.dpt"))]).astype(np.float64)
    moving = np.stack([read_mask(p) for p in sorted((folder / "dynamic_mask").glob("*.png"))])
    return gt, moving


def _metrics_by_hand(pred, gt, region):
    use = region & (gt > 0) & (gt <= 80)
    d, t = pred[use], gt[use]
    return {"l1_rel": np.mean(np.abs(d - t) / t), "log_rmse": np.sqrt(np.mean(np.log(d / t) ** 2)),
            "rmse": np.sqrt(np.mean((d - t) ** 2)), "delta1": np.mean(np.maximum(d / t, t / d) < 1.25)}


@pytest.fixture(scope="module")
def evaluated(room_folder, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval")
    broken = tmp_path_factory.mktemp("broken") / "no_cameras"
    shutil.copytree(room_folder, broken)
    shutil.rmtree(broken / "camdata_left")
    return out, broken, evaluate_all([room_folder, broken], out, SMOKE)


def test_table_numbers_are_the_metrics_of_the_written_depth(evaluated, room_folder, seed):
    out, _, results = evaluated
    seq = room_folder.name
    gt, moving = _truth(room_folder)
    s = json.loads((out / "runs" / seq / "prep" / "scale.json").read_text())["scale"]
    prior = np.stack([np.load(p) for p in sorted((room_folder / "prior").glob("*.npy"))]).astype(np.float64)
    ours = np.stack([np.load(p)["depth"] for p in sorted((out / "runs" / seq / "ours" / "depth").glob("*.npz"))])
    for method, depth in (("prior", prior), ("ours", ours.astype(np.float64))):
        # The protocol's one scale per sequence: the calibration's (depth is in the prior's units, s).
        for region, mask in (("full", np.ones_like(moving)), ("dynamic", moving), ("static", ~moving)):
            expected = _metrics_by_hand(depth / s, gt, mask)
            got = results["methods"][method]["sequences"][seq][region]
            for name, value in expected.items():
                assert got[name] == pytest.approx(value, rel=1e-5), f"seed {seed}: {method} {region} {name}"
    # The smoke run trains a little, so its depth differs from the prior's: the numbers are not a copy.
    assert results["methods"]["ours"]["sequences"][seq]["full"]["l1_rel"] != \
        results["methods"]["prior"]["sequences"][seq]["full"]["l1_rel"]


def test_the_scene_flow_is_scored_against_the_exact_one_from_the_written_scene_flow(evaluated, room_folder):
    out, _, results = evaluated
    seq = room_folder.name
    ws = out / "runs" / seq / "ours"
    s = json.loads((ws / "scale.json").read_text())["scale"]  # the run's world is the prior's units
    _, moving = _truth(room_folder)
    static_err, moving_err, magnitude = [], [], []
    for i, path in enumerate(sorted((ws / "scene_flow").glob("*.npz"))):  # S_{i->i+1}, the gap-1 output
        pred = np.load(path)["scene_flow"].astype(np.float64) / s
        truth = np.load(room_folder / "exact_scene_flow" / f"{i:04d}_{i + 1:04d}.npz")["scene_flow"]
        error = np.linalg.norm(pred - truth, axis=-1)
        static_err.append(error[~moving[i]])
        moving_err.append(error[moving[i]])
        magnitude.append(np.linalg.norm(truth, axis=-1)[moving[i]])
    got = results["methods"]["ours"]["sequences"][seq]["scene_flow"]
    assert got["gap_1"]["static"] == pytest.approx(np.concatenate(static_err).mean(), rel=1e-4)
    assert got["gap_1"]["moving"] == pytest.approx(np.concatenate(moving_err).mean(), rel=1e-4)
    assert got["gap_1"]["moving_relative"] == pytest.approx(
        np.concatenate(moving_err).mean() / np.concatenate(magnitude).mean(), rel=1e-4)
    assert got["gap_8"]["moving"] is not None  # the MLP carried 8 steps, scored too
    assert "scene_flow" not in results["methods"]["prior"]["sequences"][seq]  # a prior has no scene flow
    table = (out / "table.md").read_text().split("## Scene flow")[1]
    assert f"{got['gap_1']['moving_relative']:.4f}" in table and f"{got['gap_8']['static']:.4f}" in table
    with open(out / "table.csv") as handle:
        rows = {(r["sequence"], r["method"]): r for r in csv.DictReader(handle)}
    assert float(rows[(seq, "ours")]["scene_flow_gap_8_moving"]) == pytest.approx(got["gap_8"]["moving"])


def test_a_failed_sequence_is_reported_and_the_mean_is_over_the_others(evaluated, room_folder):
    out, broken, results = evaluated
    seq = room_folder.name
    for method in ("prior", "ours"):
        entry = results["methods"][method]
        assert "camdata_left" in entry["sequences"][broken.name]["error"]
        assert entry["scored"] == 1
        for region in ("full", "dynamic", "static"):
            assert entry["mean"][region] == {k: entry["sequences"][seq][region][k] for k in tables.METRICS}
    table = (out / "table.md").read_text()
    assert "failed: pre-processing failed" in table and "(1 of 2)" in table
    assert f"{results['methods']['ours']['mean']['full']['l1_rel']:.4f}" in table
    assert "dis" in table.split("##")[0]  # the header names the flow estimator
    with open(out / "table.csv") as handle:
        rows = {(r["sequence"], r["method"]): r for r in csv.DictReader(handle)}
    assert float(rows[(seq, "ours")]["static_rmse"]) == pytest.approx(
        results["methods"]["ours"]["sequences"][seq]["static"]["rmse"])
    assert rows[(broken.name, "prior")]["error"]
    assert json.loads((out / "results.json").read_text())["methods"]["ours"]["mean"] == \
        results["methods"]["ours"]["mean"]


def test_finished_runs_are_not_run_again(evaluated, room_folder, monkeypatch):
    out, broken, results = evaluated

    def refuse(*args, **kwargs):
        raise AssertionError("a finished (sequence, method) ran again")

    monkeypatch.setattr(harness, "run_method", refuse)
    again = evaluate_all([room_folder, broken], out, SMOKE)
    seq = room_folder.name
    assert again["methods"]["ours"]["sequences"][seq] == results["methods"]["ours"]["sequences"][seq]
    # The broken sequence is still reported (its pre-processing fails again, fast), not cached as done.
    assert "error" in again["methods"]["ours"]["sequences"][broken.name]


def test_another_scale_scores_the_finished_runs_again_without_training_them(evaluated, room_folder, monkeypatch):
    """--scale median after a table with the calibration: no run trains again, and each method's figures
    are those of its written depth under one median scale."""
    out, _, results = evaluated

    def refuse(*args, **kwargs):
        raise AssertionError("a finished (sequence, method) ran again")

    monkeypatch.setattr(harness, "run_method", refuse)
    median = dataclasses.replace(SMOKE, scale="median")
    again = evaluate_all([room_folder], out, median)
    seq = room_folder.name
    gt, moving = _truth(room_folder)
    depth = np.stack([np.load(p)["depth"] for p in sorted((out / "runs" / seq / "ours" / "depth").glob("*.npz"))])
    use = (gt > 0) & (gt <= 80)
    scaled = depth * np.median(gt[use] / depth[use])
    expected = _metrics_by_hand(scaled, gt, np.ones_like(moving))["l1_rel"]
    assert again["methods"]["ours"]["sequences"][seq]["full"]["l1_rel"] == pytest.approx(expected, rel=1e-4)
    calibrated = results["methods"]["ours"]["sequences"][seq]["full"]["l1_rel"]
    assert abs(calibrated - expected) > 1e-4  # the two scales differ here, so the figure did change
    assert evaluate_all([room_folder], out, median)["methods"]["ours"]["sequences"][seq] == \
        again["methods"]["ours"]["sequences"][seq]  # and is kept under the new scale


def test_an_mpi_sintel_split_is_found_and_scored_like_the_same_sequence_in_sintel_layout(evaluated, room_folder,
                                                                                           tmp_path):
    _, _, results = evaluated
    root = tmp_path / "MPI-Sintel" / "training"
    for sub, target in (("clean", "clean"), ("depth", "depth"), ("camdata_left", "camdata_left"), ("flow", "flow"),
                        ("occlusions", "occlusions"), ("dynamic_mask", "rigidity")):
        shutil.copytree(room_folder / sub, root / target / "alley_9")
    sequences = find_sequences([root], tmp_path / "out")
    assert list(sequences) == ["alley_9"]
    view = sequences["alley_9"]
    assert (view / "dynamic_mask").resolve() == (root / "rigidity" / "alley_9").resolve()
    settings = EvalSettings(methods=("prior",), flow="dis", preset="smoke", prior=f"folder:{room_folder / 'prior'}")
    split = evaluate_all([root], tmp_path / "out", settings)
    # Same frames, cameras, prior and masks; temporal from the split's .flo files instead of the exact
    # scene: every number agrees with the Sintel-layout run's.
    mine = split["methods"]["prior"]["sequences"]["alley_9"]
    theirs = results["methods"]["prior"]["sequences"][room_folder.name]
    for region in ("full", "dynamic", "static"):
        for name in tables.METRICS:
            assert mine[region][name] == pytest.approx(theirs[region][name], rel=1e-4), (region, name)


def test_unknown_methods_and_folders_are_refused_with_the_names(tmp_path):
    with pytest.raises(ValueError, match="ours-typo"):
        evaluate_all([tmp_path], tmp_path / "out", EvalSettings(methods=("ours-typo",)))
    with pytest.raises(FileNotFoundError, match="nowhere"):
        find_sequences([tmp_path / "nowhere"], tmp_path / "out")
    with pytest.raises(ValueError, match="neither a Sintel-layout sequence"):
        find_sequences([tmp_path], tmp_path / "out")


@pytest.mark.slow
@pytest.mark.needs("ray")
def test_runs_in_parallel_give_the_same_table_as_one_after_the_other(room_folder, tmp_path):
    # Two sequences (the room and a renamed copy) and two trained methods: four runs, finishing in an
    # order of their own as Ray tasks, two at a time. With the same thread count every run must give the
    # same numbers as in the sequential loop (to rounding), land in its own (sequence, method) cell, and the table
    # and CSV keep the sequences' order.
    twin = tmp_path / "data" / "twin"
    shutil.copytree(room_folder, twin)
    settings = EvalSettings(methods=("prior", "cvd", "ours"), flow="dis", preset="smoke")
    one = evaluate_all([room_folder, twin], tmp_path / "one", settings, jobs=1, threads=1)
    two = evaluate_all([room_folder, twin], tmp_path / "two", settings, jobs=2, threads=1)
    for method in settings.methods:
        for seq in (room_folder.name, "twin"):
            mine, theirs = two["methods"][method]["sequences"][seq], one["methods"][method]["sequences"][seq]
            for region in ("full", "dynamic", "static"):
                # the same to rounding: Ray's workers run numpy's BLAS on their own CPUs' threads, which changes
                # the order of a few float sums (differences of 1e-9 seen)
                assert {k: mine[region][k] for k in tables.METRICS} == \
                    pytest.approx({k: theirs[region][k] for k in tables.METRICS}, rel=1e-6), (method, seq, region)
            assert (tmp_path / "two" / "runs" / seq / method / "result.json").is_file()
    # The methods differ, so a result put in the wrong cell would show.
    cells = {two["methods"][m]["sequences"]["twin"]["full"]["l1_rel"] for m in settings.methods}
    assert len(cells) == 3
    assert list(two["methods"]["ours"]["sequences"]) == [room_folder.name, "twin"]
    with open(tmp_path / "two" / "table.csv") as handle:
        order = [r["sequence"] for r in csv.DictReader(handle) if r["method"] == "cvd"]
    assert order == ["mean", room_folder.name, "twin"]
    with pytest.raises(ValueError, match="`jobs=0`"):
        evaluate_all([room_folder], tmp_path / "three", settings, jobs=0)


def test_a_thread_count_given_to_eval_is_the_runs_explicit_choice():
    # An explicit count, as --threads sets it: the trainer's precision step keeps it instead of the machine's
    # measured (cached) choice, and the flow's side-by-side workers follow it too.
    import torch

    from dynadepth import runtime

    before, explicit = torch.get_num_threads(), runtime.explicit_threads()
    with harness._run_threads(1):
        assert runtime.explicit_threads() == 1
        assert torch.get_num_threads() == 1 and runtime.cpu_workers() == 1
    assert runtime.explicit_threads() == explicit and torch.get_num_threads() == before


def test_the_fields_metrics_are_those_of_the_written_depth(evaluated, room_folder, seed):
    """Scale and shift in disparity fitted here with numpy's own least squares, TAE from the .cam and
    exact-flow files with scipy's sampling: the table's values."""
    from scipy.ndimage import map_coordinates

    from dynadepth.io.sintel import read_cam

    out, _, results = evaluated
    seq = room_folder.name
    gt, moving = _truth(room_folder)
    s = json.loads((out / "runs" / seq / "prep" / "scale.json").read_text())["scale"]
    prior = np.stack([np.load(p) for p in sorted((room_folder / "prior").glob("*.npy"))]).astype(np.float64) / s
    field = results["methods"]["prior"]["sequences"][seq]["field"]
    valid = (gt > 0) & (gt <= 80)
    slope, intercept = np.polyfit(1 / prior[valid], 1 / gt[valid], 1)
    aligned = 1 / (slope / prior + intercept)
    for region, mask in (("full", valid), ("dynamic", valid & moving), ("static", valid & ~moving)):
        expected = np.mean(np.abs(aligned[mask] - gt[mask]) / gt[mask])
        assert field["ssi"][region]["abs_rel"] == pytest.approx(expected, rel=1e-6), f"seed {seed}: {region}"
    cams = [read_cam(p) for p in sorted((room_folder / "camdata_left").glob("*.cam"))]
    per_pair = []
    height, width = gt.shape[1:]
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    for i in range(len(gt) - 1):
        for a, b in ((i, i + 1), (i + 1, i)):
            exact = np.load(room_folder / "exact_flow" / f"{a:04d}_{b:04d}.npz")
            use = exact["visible"] & ~moving[a]
            (K_a, cw_a), (_, cw_b) = cams[a], cams[b]
            rays = np.linalg.inv(K_a) @ np.stack([xs[use], ys[use], np.ones(use.sum())])
            world = cw_a[:, :3].T @ (rays * prior[a][use] - cw_a[:, 3:])
            z = (cw_b[:, :3] @ world + cw_b[:, 3:])[2]
            tx, ty = xs[use] + exact["flow"][..., 0][use], ys[use] + exact["flow"][..., 1][use]
            target = map_coordinates(prior[b], [ty, tx], order=1, mode="nearest")
            per_pair.append(np.mean(np.abs(z - target) / target))
    assert field["tae"] == pytest.approx(np.mean(per_pair), rel=1e-5), f"seed {seed}"
    assert field["cameras"]["ate_rmse"] < 1e-6  # the data's own cameras, scaled and aligned back
    assert field["masks"] == {"precision": 1.0, "recall": 1.0, "iou": 1.0}  # the data's own masks, given
    assert "## The field's metrics" in (out / "table.md").read_text()


def test_finished_runs_are_reused_only_under_the_same_settings_and_method_version(monkeypatch):
    from dynadepth.evaluate.harness import results_key
    from dynadepth.stages import optimize

    key = results_key(SMOKE)
    assert results_key(EvalSettings(methods=("ours",), flow="dis", preset="smoke")) == key  # the list is not
    assert results_key(EvalSettings(methods=SMOKE.methods, flow="gt", preset="smoke")) != key
    newer = dataclasses.replace(optimize.STAGE, version=(optimize.STAGE.version or 0) + 1)
    monkeypatch.setattr(optimize, "STAGE", newer)
    assert results_key(SMOKE) != key


def test_a_table_written_while_runs_go_on_says_which_are_not_run_yet(evaluated, room_folder, tmp_path):
    import copy

    _, broken, results = evaluated
    partial = copy.deepcopy(results)
    del partial["methods"]["ours"]["sequences"][room_folder.name]
    tables.write_tables(partial, tmp_path)
    text = (tmp_path / "table.md").read_text()
    section = text.split(f"## {room_folder.name}\n")[1].split("\n## ")[0]
    ours = next(line for line in section.splitlines() if line.startswith("| ours |"))
    assert "not run yet" in ours and "failed" not in ours
    assert "failed" in text.split(f"## {broken.name}\n")[1].split("\n## ")[0]  # a real failure still says so
    assert "(estimated by the flow stage)" in text  # this table's flow is DIS


def test_from_the_video_alone_the_frames_are_the_mp4s_and_the_datas_masks_are_not_read(room_video_folder, tmp_path):
    from dynadepth.io.images import read_image

    settings = EvalSettings(methods=("prior",), flow="dis", cameras="sfm", prior="sfm", preset="smoke",
                            frames="video")
    results = evaluate_all([room_video_folder], tmp_path, settings)
    assert "error" not in results["methods"]["prior"]["sequences"][room_video_folder.name]
    prep = tmp_path / "runs" / room_video_folder.name / "prep"
    stages = json.loads((prep / "stages.json").read_text())
    assert stages["masks"]["settings"]["masks"] == "auto"  # estimated, not the data's dynamic_mask/
    decoded = np.stack([read_image(p) for p in sorted((prep / "frames").glob("*.png"))]).astype(np.float64)
    clean = np.stack([read_image(p) for p in sorted((room_video_folder / "clean").glob("*.png"))]).astype(np.float64)
    difference = np.abs(decoded - clean).mean()
    assert 0 < difference < 8, difference  # the video's lossy frames: near the clean ones, not equal to them
    # the masks the cameras used, against the data's: counted here from the two folders' PNGs
    recorded = json.loads((prep / "cameras.json").read_text()).get("masks") or "masks"
    used = np.stack([read_image(p) > 127 for p in sorted((prep / recorded).glob("frame_*.png"))])
    used = used if used.ndim == 3 else used[..., 0]
    _, moving = _truth(room_video_folder)
    both = (used & moving).sum()
    agreement = results["methods"]["prior"]["sequences"][room_video_folder.name]["field"]["masks"]
    assert agreement["precision"] == pytest.approx(both / used.sum()), recorded
    assert agreement["recall"] == pytest.approx(both / moving.sum())
    assert agreement["iou"] == pytest.approx(both / (used | moving).sum())
    assert agreement["recall"] < 1  # estimated: not the data's masks


def test_from_the_video_alone_the_datas_truth_is_refused_as_an_input_before_any_run(room_folder, tmp_path):
    with pytest.raises(ValueError, match="`cameras=sfm`"):
        evaluate_all([room_folder], tmp_path, EvalSettings(methods=("prior",), frames="video", flow="dis"))
    assert not (tmp_path / "runs").exists()
    bare = tmp_path / "bare"
    shutil.copytree(room_folder, bare, ignore=shutil.ignore_patterns("video.mp4"))
    with pytest.raises(FileNotFoundError, match=r"bare/video\.mp4: no such file"):
        find_sequences([bare], tmp_path / "out", "video")


def test_the_cli_names_a_failed_sequences_fix_as_its_own_flag(room_folder, tmp_path, capsys):
    from dynadepth.cli import main

    broken = tmp_path / "no_cameras"
    shutil.copytree(room_folder, broken, ignore=shutil.ignore_patterns("camdata_left"))
    assert main(["eval", str(broken), "-o", str(tmp_path / "out"), "--methods", "prior", "--preset", "smoke"]) == 1
    failure = [line for line in capsys.readouterr().err.splitlines() if line.startswith("failed: no_cameras")]
    assert len(failure) == 1 and "(use --cameras sfm)" in failure[0] and "`" not in failure[0], failure


def test_fields_set_by_hand_reach_the_runs_so_no_automatic_adjustment_replaces_them(tmp_path):
    # `eval --set deformation_grid=24,42 --flow dis`: the estimated flow's coarser grid must not replace it
    from dynadepth.optimize.train_config import trained_config
    from dynadepth.prepare.cameras import Cameras

    settings = EvalSettings(methods=("ours",), flow="dis", overrides=["deformation_grid=24,42", "losses.beta=10"])
    options = harness._prep_options(tmp_path, settings)
    cams = Cameras(np.repeat(np.eye(3)[None], 4, 0), np.repeat(np.eye(4)[None], 4, 0),
                   [f"frame_{i + 1:04d}" for i in range(4)], 64, 48, source="sfm")
    config = harness.requested_config(settings.preset, settings.overrides)
    trained = trained_config(config, cams, options.fields_set, settings.flow, settings.preset)
    assert tuple(trained.depth.deformation_grid) == (24, 42)
    plain = trained_config(harness.requested_config(settings.preset, []), cams, (), settings.flow, settings.preset)
    assert tuple(plain.depth.deformation_grid) != (24, 42)  # the adjustment is real: it applies without the --set


def test_the_flows_refinement_and_size_reach_the_runs_and_key_the_results(tmp_path):
    from dynadepth.evaluate.harness import results_key

    given = EvalSettings(methods=("ours",), flow="gmflow:weights.pkl", flow_refine="none", flow_size=256)
    options = harness._prep_options(tmp_path, given)
    assert (options.flow, options.flow_refine, options.flow_size) == ("gmflow:weights.pkl", "none", 256)
    plain = EvalSettings(methods=("ours",), flow="gmflow:weights.pkl")
    keys = {results_key(s) for s in (plain, given, dataclasses.replace(given, flow_size=None))}
    assert len(keys) == 3  # each setting keys the results: a run with the other flow is not reused
    # a refinement that does not fit the flow is refused before any run, naming both
    with pytest.raises(ValueError, match=r"`flow_refine=dis`.*`flow=dis`"):
        evaluate_all([tmp_path], tmp_path / "out", EvalSettings(flow="dis", flow_refine="dis"))
    assert not (tmp_path / "out").exists()
