"""The whole pre-processing from a video file, then a short optimisation (smoke preset)."""

import json
import logging

import numpy as np
import pytest
from PIL import Image

from dynadepth.cli import main
from dynadepth.io.errors import FormatError
from dynadepth.prepare.cameras import load_colmap, load_json, trajectory_errors
from dynadepth.synthetic import make_scene, render_clip, write_sintel_folder


@pytest.mark.slow
def test_video_to_depth_end_to_end_and_resumable(room_video_clip, room_video_folder, tmp_path, seed):
    """Intrinsics and motion masks are given here (the --masks path): on 20 frames of a mostly forward-moving
    camera the self-calibrated focal length and the automatic masks are not reliable at every seed (one
    seed gave 5-14% trajectory error), so this test checks the plumbing and the given-input path; the
    automatic masks have their own test, and benchmarks/bench_video.py measures the fully automatic case
    on the default 48-frame clip."""
    ws = tmp_path / "ws"
    K = room_video_clip.K[0]
    args = ["run", str(room_video_folder / "video.mp4"), "-o", str(ws), "--preset", "smoke",
            "--prior", f"folder:{room_video_folder / 'prior'}", "--gt", str(room_video_folder),
            "--intrinsics", f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}",
            "--masks", str(room_video_folder / "dynamic_mask"), "--threads", "1"]
    assert main(args) == 0
    runtime = json.loads((ws / "runtime.json").read_text())  # --threads 1 reached torch; smoke forces fp32
    assert runtime["machine"]["torch_threads"] == 1 and runtime["precision"]["threads"] == 1
    assert runtime["precision"]["source"] == "forced" and not runtime["precision"]["mlp_bf16"]
    cams = load_json(ws / "cameras.json")
    assert cams.source == "sfm" and cams.registered.mean() >= 0.95, f"seed {seed}"
    errors = trajectory_errors(cams.world_from_cam, room_video_clip.world_from_cam)
    assert errors["ate_fraction_of_path"] < 0.02 and errors["rotation_error_deg_max"] < 1.0, f"seed {seed}: {errors}"
    np.testing.assert_allclose(cams.K[0], K, atol=1e-6)  # given intrinsics stay fixed
    # After the scale stage the cameras are in the prior's units: s = mean_i median(prior / D_sfm) over the
    # SfM points, and D_sfm is the true depth times SfM's own scale, so the true path is 1 / c times ours
    # with c = mean_i median(prior / true depth) over the same points.
    clip = room_video_clip
    ratios = []
    for i, name in enumerate(cams.names):
        sparse = np.load(ws / "sfm" / "sparse" / f"{name}.npz")
        u, v = (np.rint(sparse["uv"][:, k]).astype(int) for k in (0, 1))
        static = ~clip.dynamic_mask[i][v, u]
        ratios.append(np.median(clip.prior[i][v, u][static] / clip.depth[i][v, u][static]))
    c = float(np.mean(ratios))
    assert abs(errors["scale"] * c - 1) < 0.03, f"seed {seed}: prior/true {c:.3f}, alignment {errors['scale']:.3f}"
    metrics = json.loads((ws / "metrics.json").read_text())
    assert {"full", "dynamic", "static"} <= set(metrics["final"])
    # the reported errors are those of the depth files against the exact depth, recomputed here: one median
    # scale for the clip, means over the pooled pixels of each region
    pred = np.stack([np.load(ws / "depth" / f"{name}.npz")["depth"] for name in cams.names]).astype(np.float64)
    truth = clip.depth.astype(np.float64)
    scale = np.median(truth / pred)
    error = np.abs(scale * pred - truth) / truth
    for region, mask in (("full", np.ones_like(clip.dynamic_mask)), ("dynamic", clip.dynamic_mask),
                         ("static", ~clip.dynamic_mask)):
        assert metrics["final"][region]["l1_rel"] == pytest.approx(error[mask].mean(), rel=1e-4), region
    assert metrics["cameras"] == "sfm" and metrics["flow"] == "dis" and metrics["precision"] == runtime["precision"]
    depth = np.load(ws / "depth" / "frame_0003.npz")["depth"]
    assert depth.shape == (128, 224) and np.all(depth > 0)

    assert main(["export", "cameras", str(ws), "--format", "colmap"]) == 0
    back = load_colmap(ws / "export" / "colmap", cams.names)
    np.testing.assert_allclose(back.world_from_cam, cams.world_from_cam, atol=1e-6)

    # Cameras from a file go through the same stage: the exported JSON comes back unchanged.
    assert main(["export", "cameras", str(ws), "--format", "json", "-o", str(tmp_path / "cams.json")]) == 0
    assert main(["run", str(room_video_folder / "video.mp4"), "-o", str(tmp_path / "ws2"), "--cameras",
                 str(tmp_path / "cams.json"), "--prior", f"folder:{room_video_folder / 'prior'}",
                 "--until", "cameras"]) == 0
    imported = load_json(tmp_path / "ws2" / "sfm" / "cameras_raw.json")  # the cameras stage's own file
    np.testing.assert_allclose(imported.world_from_cam, cams.world_from_cam, atol=1e-9)
    np.testing.assert_allclose(imported.K, cams.K, atol=1e-9)

    stages = json.loads((ws / "stages.json").read_text())
    flow_file = ws / "flow" / "0000_0004.npz"
    before = flow_file.stat().st_mtime_ns
    assert main(args) == 0  # everything up to date: nothing recomputed
    assert json.loads((ws / "stages.json").read_text()) == stages
    assert main([*args, "--force", "flow", "--until", "flow"]) == 0
    assert flow_file.stat().st_mtime_ns != before
    assert "masks" not in json.loads((ws / "stages.json").read_text())  # later stages must recompute



def test_until_stops_after_a_stage(room_video_folder, tmp_path):
    ws = tmp_path / "ws"
    assert main(["run", str(room_video_folder / "video.mp4"), "-o", str(ws), "--until", "flow", "--stride", "2"]) == 0
    assert (ws / "frames" / "frame_0010.png").is_file() and not (ws / "frames" / "frame_0011.png").exists()
    assert (ws / "flow" / "0000_0001.npz").is_file() and not (ws / "masks").exists()


def test_video_input_refuses_ground_truth_only_options(room_video_folder, tmp_path, capsys):
    assert main(["run", str(room_video_folder / "video.mp4"), "-o", str(tmp_path), "--cameras", "gt"]) == 2
    assert "Sintel-layout folder" in capsys.readouterr().err


def test_depth_model_init_depends_on_the_seed_only():
    """Runs of the same settings give the same result whatever drew random numbers before them (the
    residual model's hidden layers were built from the global RNG's state, so a run's depth depended on
    the pre-processing before it); another seed gives another initialisation."""
    import torch

    from dynadepth.config import make_config
    from dynadepth.optimize.depth_models import build_depth_model
    from dynadepth.optimize.inputs import ClipInputs

    inputs = ClipInputs(images=torch.rand(3, 3, 16, 24), prior=torch.rand(3, 1, 16, 24) + 1,
                        K=torch.eye(3).repeat(3, 1, 1), world_from_cam=torch.eye(4).repeat(3, 1, 1),
                        names=["a", "b", "c"])

    def weights(seed: int, draws: int) -> torch.Tensor:
        torch.rand(draws)  # whatever ran before
        model = build_depth_model(inputs, make_config("smoke", seed=seed), None)
        return torch.cat([p.detach().flatten() for p in model.parameters()])

    assert torch.equal(weights(0, 1), weights(0, 1000))
    assert not torch.equal(weights(0, 1), weights(1, 1))


def _colmap_model(folder, model, params, n=2, size=(400, 240)):
    folder.mkdir()
    (folder / "cameras.txt").write_text(f"1 {model} {size[0]} {size[1]} {' '.join(map(str, params))}\n")
    lines = [f"{i + 1} 1 0 0 0 {0.1 * i} 0 0 1 frame_{i + 1:04d}.png\n\n" for i in range(n)]
    (folder / "images.txt").write_text("".join(lines))
    (folder / "points3D.txt").write_text("")
    return folder


def test_a_colmap_model_with_distortion_undistorts_the_frames(tmp_path):
    """COLMAP's default camera is SIMPLE_RADIAL: its k1 must reach the frames, or its pinhole K is wrong
    there. The model was made at twice the frames' resolution (COLMAP puts pixel centres at +0.5)."""
    from dynadepth.prepare.cameras import colmap_lens
    from tests.prepare.test_frames import LENS_K, LENS_K1, _pinhole_error, _write_lens_frames

    _write_lens_frames(tmp_path / "in")
    f, cx, cy = 2 * LENS_K[0, 0], 2 * (LENS_K[0, 2] + 0.5), 2 * (LENS_K[1, 2] + 0.5)
    model = _colmap_model(tmp_path / "model", "SIMPLE_RADIAL", [f, cx, cy, LENS_K1])
    lens = colmap_lens(model)
    np.testing.assert_allclose(lens.distortion, [LENS_K1, 0, 0, 0])
    np.testing.assert_allclose(lens.K[:2, 2], [cx - 0.5, cy - 0.5])
    assert lens.size == (400, 240) and lens.model == "SIMPLE_RADIAL"
    ws = tmp_path / "ws"
    assert main(["run", str(tmp_path / "in"), "-o", str(ws), "--cameras", str(model), "--until", "frames"]) == 0
    frame = np.asarray(Image.open(ws / "frames" / "frame_0001.png"))
    assert _pinhole_error(frame) < 2.5
    # A pinhole model leaves the frames as they are; a fisheye one is refused with the fix.
    assert colmap_lens(_colmap_model(tmp_path / "pinhole", "PINHOLE", [f, f, cx, cy])) is None
    with pytest.raises(FormatError, match="image_undistorter"):
        colmap_lens(_colmap_model(tmp_path / "fisheye", "OPENCV_FISHEYE", [f, f, cx, cy, 0.1, 0, 0, 0]))


def test_moved_footage_keeps_its_workspace_and_edited_frames_are_noticed(tmp_path):
    """The frames stage knows its input by content: a copy elsewhere (new path, new file times) is the same
    input, a frame whose pixels changed is not."""
    import os
    import shutil

    rng = np.random.default_rng(0)
    first = tmp_path / "footage"
    first.mkdir()
    for i in range(3):
        Image.fromarray(rng.integers(0, 255, (32, 48, 3), dtype=np.uint8)).save(first / f"{i:03d}.png")
    ws = tmp_path / "ws"

    def frames_stage(source):
        assert main(["run", str(source), "-o", str(ws), "--until", "frames"]) == 0
        record = json.loads((ws / "stages.json").read_text())["frames"]
        return record, (ws / "frames" / "frames.json").stat().st_mtime_ns

    record, written = frames_stage(first)
    moved = tmp_path / "elsewhere" / "footage"
    shutil.copytree(first, moved, copy_function=shutil.copyfile)  # new times
    os.utime(moved / "000.png", (1e9, 1e9))
    again, written_again = frames_stage(moved)
    assert written_again == written and again["fingerprint"] == record["fingerprint"]
    assert again["notes"]["input"] == str(first.resolve())  # where the skipped stage had found it
    Image.fromarray(rng.integers(0, 255, (32, 48, 3), dtype=np.uint8)).save(moved / "001.png")
    edited, written_edited = frames_stage(moved)
    assert edited["fingerprint"] != record["fingerprint"] and written_edited != written


def test_a_colmap_model_of_the_input_folder_matches_frames_by_the_files_names(tmp_path):
    """A model made by COLMAP from the user's own image folder names its images like the files (00003.png),
    not like the workspace's frames: with --stride 2 and a frame COLMAP did not register, each frame must
    still get its own file's pose."""
    from scipy.spatial.transform import Rotation

    from dynadepth.prepare.cameras import Cameras, export

    rng = np.random.default_rng(1)
    n = 8
    folder, priors = tmp_path / "footage", tmp_path / "prior"
    folder.mkdir()
    priors.mkdir()
    for i in range(n):
        Image.fromarray(rng.integers(0, 255, (32, 48, 3), dtype=np.uint8)).save(folder / f"{i:05d}.png")
        np.save(priors / f"{i:05d}.npy", np.full((32, 48), 2.0, np.float32))
    poses = np.repeat(np.eye(4)[None], n, axis=0)
    poses[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.1, (n, 3))).as_matrix()
    poses[:, :3, 3] = np.arange(n)[:, None] * np.array([0.1, 0.0, 0.02])
    K = np.array([[40.0, 0, 23.5], [0, 40.0, 15.5], [0, 0, 1]])
    stems = [f"{i:05d}" for i in range(n)]
    keep = [i for i in range(n) if i != 4]  # COLMAP did not register 00004
    model = export(Cameras(np.repeat(K[None], len(keep), 0), poses[keep], [stems[i] for i in keep], 48, 32),
                   "colmap", tmp_path / "model")
    ws = tmp_path / "ws"
    assert main(["run", str(folder), "-o", str(ws), "--cameras", str(model), "--stride", "2",
                 "--prior", f"folder:{priors}", "--until", "cameras"]) == 0
    cams = load_json(ws / "sfm" / "cameras_raw.json")
    assert len(cams) == 4 and not cams.registered[2]  # frames 00000, 00002, 00004 (interpolated), 00006
    for k, i in ((0, 0), (1, 2), (3, 6)):
        np.testing.assert_allclose(cams.world_from_cam[k], poses[i], atol=1e-6)


def test_priors_and_masks_recomputed_into_the_same_folder_are_noticed(tmp_path):
    """--prior folder:DIR and --masks DIR are known by their files' contents too: rewritten with the same
    values (new times) they are up to date, with new values the stage reruns and uses them."""
    rng = np.random.default_rng(2)
    footage, prior, masks = (tmp_path / name for name in ("footage", "prior", "masks"))
    for folder in (footage, prior, masks):
        folder.mkdir()
    for i in range(3):
        Image.fromarray(rng.integers(0, 255, (32, 48, 3), dtype=np.uint8)).save(footage / f"{i:03d}.png")
        np.save(prior / f"{i:03d}.npy", np.full((32, 48), 2.0, np.float32))
        Image.fromarray(np.zeros((32, 48), np.uint8)).save(masks / f"{i:03d}.png")
    ws = tmp_path / "ws"

    def run_until_masks():
        assert main(["run", str(footage), "-o", str(ws), "--prior", f"folder:{prior}", "--masks", str(masks),
                     "--until", "masks"]) == 0
        record = json.loads((ws / "stages.json").read_text())
        return record["prior"]["fingerprint"], record["masks"]["fingerprint"]

    first = run_until_masks()
    np.save(prior / "001.npy", np.full((32, 48), 2.0, np.float32))  # same values, new file time
    assert run_until_masks() == first
    np.save(prior / "001.npy", np.full((32, 48), 3.0, np.float32))
    moving = np.zeros((32, 48), np.uint8)
    moving[8:16, 8:24] = 255
    Image.fromarray(moving).save(masks / "002.png")
    second = run_until_masks()
    assert second[0] != first[0] and second[1] != first[1]
    assert np.allclose(np.load(ws / "prior" / "frame_0002.npy"), 3.0)
    assert np.asarray(Image.open(ws / "masks" / "frame_0003.png")).astype(bool).sum() == 8 * 16


def test_run_settings_do_not_rerun_a_finished_optimisation(room_folder, tmp_path):
    ws = tmp_path / "ws"
    assert main(["run", str(room_folder), "-o", str(ws), "--preset", "smoke"]) == 0
    finished = json.loads((ws / "stages.json").read_text())["optimize"]
    depth = np.load(ws / "depth" / "frame_0003.npz")["depth"]
    # how often it saves, and where it runs, are not what it computes: the stage is up to date
    assert main(["run", str(room_folder), "-o", str(ws), "--preset", "smoke", "--set", "checkpoint_minutes=1",
                 "--set", "device=cpu"]) == 0
    assert json.loads((ws / "stages.json").read_text())["optimize"] == finished
    np.testing.assert_array_equal(np.load(ws / "depth" / "frame_0003.npz")["depth"], depth)
    # what it computes is: another alpha trains again
    assert main(["run", str(room_folder), "-o", str(ws), "--preset", "smoke", "--set", "alpha=0.5"]) == 0
    assert json.loads((ws / "stages.json").read_text())["optimize"] != finished


@pytest.mark.slow
@pytest.mark.needs("onnxruntime")
def test_real_networks_from_the_cli_onnx_prior_and_gmflow(room_folder, tmp_path, real_model):
    """--prior onnx:FILE and --flow gmflow:FILE through the stages: the prior files are FastDepth's maps of
    the frames, the flow is GMFlow's (close to the exact flow on most static pixels), and the settings
    record what ran."""
    from dynadepth.io.flow_files import load_flow
    from dynadepth.io.images import read_image
    from dynadepth.model.onnx_depth import OnnxDepth
    from dynadepth.prepare.flow_truth import GroundTruthFlow

    fastdepth, gmflow = real_model("fastdepth_7.onnx"), real_model("gmflow-with-refine.pkl")
    ws = tmp_path / "ws"
    assert main(["run", str(room_folder), "-o", str(ws), "--prior", f"onnx:{fastdepth}", "--flow", f"gmflow:{gmflow}",
                 "--flow-size", "192", "--end", "4", "--until", "prior"]) == 0
    stages = json.loads((ws / "stages.json").read_text())
    assert stages["flow"]["settings"]["estimator"] == f"gmflow:{gmflow}"
    assert stages["flow"]["settings"]["network_short_side"] == 192
    frame = read_image(ws / "frames" / "frame_0002.png")
    np.testing.assert_allclose(np.load(ws / "prior" / "frame_0002.npy"), OnnxDepth(fastdepth)(frame), rtol=1e-5)
    flow, valid = load_flow(ws / "flow", 1, 2)
    truth, visible = GroundTruthFlow(room_folder, flow.shape[:2]).pair(1, 2)
    error = np.linalg.norm(flow - truth, axis=-1)[visible & valid]
    assert valid.mean() > 0.5 and float(np.median(error)) < 1.0


def test_a_learned_flow_without_weights_fails_before_any_stage(room_folder, tmp_path, capsys):
    ws = tmp_path / "ws"
    assert main(["run", str(room_folder), "-o", str(ws), "--flow", "gmflow"]) == 2
    assert "official GMFlow release" in capsys.readouterr().err
    assert not (ws / "frames").exists()
    assert main(["run", str(room_folder), "-o", str(ws), "--prior", "onnx:nowhere.onnx"]) == 2
    assert "no such file" in capsys.readouterr().err and not (ws / "frames").exists()


def test_scene_flow_is_scored_against_the_exact_one(room_folder, tmp_path):
    """With ground-truth cameras the run scores its scene flow at gaps 1 and 8 (metrics.json): the static
    motion model predicts no motion, which scores 0 on static pixels and exactly the true motion (1) on
    moving ones; the MLP's scene flow is scored too."""
    ws = tmp_path / "static"
    assert main(["run", str(room_folder), "-o", str(ws), "--preset", "smoke", "--motion", "static"]) == 0
    flow = json.loads((ws / "metrics.json").read_text())["scene_flow"]
    assert set(flow) == {"gap_1", "gap_8"}
    for gap in flow.values():
        assert gap["static"] == 0 and gap["moving_relative"] == pytest.approx(1.0) and gap["true_motion"] > 0
    assert flow["gap_8"]["true_motion"] > flow["gap_1"]["true_motion"]
    ws = tmp_path / "mlp"
    assert main(["run", str(room_folder), "-o", str(ws), "--preset", "smoke"]) == 0
    flow = json.loads((ws / "metrics.json").read_text())["scene_flow"]
    for gap in flow.values():  # moving points carried about as far as no motion at all, static ones barely moved
        assert 0 < gap["static"] < 0.3 * gap["true_motion"] and gap["moving_relative"] < 1.05, flow


def test_a_stage_s_version_reruns_it_and_what_reads_it(room_folder, tmp_path, monkeypatch):
    """A stage whose version is bumped (what it computes changed) recomputes, and so do the stages that read
    it; the others stay up to date."""
    import dataclasses

    from dynadepth.stages import flow

    ws = tmp_path / "ws"
    args = ["run", str(room_folder), "-o", str(ws), "--until", "masks", "--end", "6"]
    assert main(args) == 0
    before = json.loads((ws / "stages.json").read_text())
    assert before["flow"]["settings"]["version"] == flow.STAGE.version
    monkeypatch.setattr(flow, "STAGE", dataclasses.replace(flow.STAGE, version=flow.STAGE.version + 1))
    assert main(args) == 0
    after = json.loads((ws / "stages.json").read_text())
    assert after["frames"]["fingerprint"] == before["frames"]["fingerprint"]
    assert after["flow"]["settings"]["version"] == flow.STAGE.version
    assert after["flow"]["fingerprint"] != before["flow"]["fingerprint"]
    assert after["masks"]["fingerprint"] != before["masks"]["fingerprint"]  # it reads the flow
    assert after["prior"]["fingerprint"] == before["prior"]["fingerprint"]  # it reads the frames only


@pytest.mark.parametrize("damage", ["truncated flow file", "flow of another shape", "edited cameras.json",
                                    "flipped byte in the checkpoint"])
def test_damaged_intermediate_files_are_noticed_and_computed_again_to_the_same_result(room_folder, tmp_path, damage,
                                                                                      caplog):
    ws = tmp_path / "ws"
    args = ["run", str(room_folder), "-o", str(ws), "--preset", "smoke", "--flow", "dis", "--cameras", "gt",
            "--threads", "1"]
    assert main(args) == 0
    depth = {p.name: np.load(p)["depth"] for p in sorted((ws / "depth").glob("*.npz"))}
    flow_file = ws / "flow" / "0002_0003.npz"
    if damage == "truncated flow file":
        flow_file.write_bytes(flow_file.read_bytes()[:1000])
        stage = "flow"
    elif damage == "flow of another shape":
        with np.load(flow_file) as data:
            np.savez(flow_file, flow=data["flow"][:-4], valid=data["valid"][:-4])
        stage = "flow"
    elif damage == "edited cameras.json":
        cams = json.loads((ws / "cameras.json").read_text())
        cams["frames"][3]["world_from_cam"][0][3] += 0.5
        (ws / "cameras.json").write_text(json.dumps(cams))
        stage = "scale"  # the file as the scale stage wrote it (the cameras in the prior's units)
    else:
        checkpoint = ws / "checkpoints" / "last.pt"
        data = bytearray(checkpoint.read_bytes())
        data[len(data) // 2] ^= 0x01
        checkpoint.write_bytes(bytes(data))
        stage = "optimize"
    caplog.set_level(logging.WARNING, logger="dynadepth")
    assert main(args) == 0
    assert f"stage {stage}: 1 of its files changed or went missing" in caplog.text
    for name, value in depth.items():
        np.testing.assert_array_equal(np.load(ws / "depth" / name)["depth"], value, err_msg=name)
    caplog.clear()
    assert main(args) == 0 and "changed or went missing" not in caplog.text  # the new files' digests recorded


@pytest.mark.slow
def test_the_readme_path_from_an_mp4_with_the_defaults_and_the_sfm_prior(tmp_path, seed):
    """`dynadepth run clip.mp4 --prior sfm` as the README gives it: self-calibrated focal length, automatic
    masks, two-pass SfM, the flow-track refinement, a shortened `fast` training (150 steps instead of 800);
    scored against the exact truth. Measured at seeds 3 / 4 / 946615 / 620818: static L1 rel 0.052 -> 0.048 /
    0.039 -> 0.035 / 0.0465 -> 0.0456 / 0.0387 -> 0.0364 (2-12% better: short training), Full 0.167 -> 0.165 /
    0.170 -> 0.168 / 0.1768 -> 0.1762 / 0.16444 -> 0.16450, Dynamic 0.865 -> 0.879 / 0.932 -> 0.944 / 0.931 ->
    0.932 / 0.897 -> 0.911 (the sfm prior fills the movers from the
    background behind them and the training does not bring them forward). A run that did not train, or whose
    cameras or flow had gone wrong, would not be better than the prior on the static scene."""
    clip = render_clip(make_scene("room", frames=24, height=128, width=224, seed=seed))
    folder = write_sintel_folder(clip, tmp_path / "room")
    ws = tmp_path / "ws"
    assert main(["run", str(folder / "video.mp4"), "-o", str(ws), "--prior", "sfm", "--gt", str(folder),
                 "--set", "joint_epochs=2"]) == 0
    cams = load_json(ws / "cameras.json")
    assert cams.source == "sfm" and cams.registered.all(), f"seed {seed}"
    assert abs(cams.K[0, 0, 0] / clip.K[0, 0, 0] - 1) < 0.03, f"seed {seed}: focal {cams.K[0, 0, 0]:.1f}"
    errors = trajectory_errors(cams.world_from_cam, clip.world_from_cam)
    assert errors["ate_fraction_of_path"] < 0.02 and errors["rotation_error_deg_max"] < 1.0, f"seed {seed}: {errors}"
    metrics = json.loads((ws / "metrics.json").read_text())
    init, final = ({r: metrics[k][r]["l1_rel"] for r in ("full", "dynamic", "static")} for k in ("init", "final"))
    report = f"seed {seed}: prior {init} -> ours {final}"
    assert final["static"] <= 0.995 * init["static"], report
    # the movers get slightly worse (+0.1-1.6% Dynamic), so the whole frame can go either way by a hair
    assert final["full"] <= 1.01 * init["full"] and final["dynamic"] <= 1.05 * init["dynamic"], report


@pytest.mark.parametrize("segmented", [False, True])
def test_the_config_fingerprinted_is_the_config_trained(room_folder, tmp_path, segmented):
    """The optimize stage's fingerprint holds exactly the config each checkpoint was trained with: for one
    segment the same, for a clip in segments each segment's own length resolved from it (TrainConfig.for_clip),
    and pairs_per_frame turned into pairs per epoch for the clip's length."""
    from dynadepth.config import identity_of
    from dynadepth.optimize.checkpoints import read_checkpoint

    ws = tmp_path / "ws"
    sets = ["pairs_per_frame=6", "pairs_per_epoch=8"] + (["segment_frames=8", "segment_overlap=4"] if segmented else [])
    args = ["run", str(room_folder), "-o", str(ws), "--preset", "smoke", "--flow", "dis", "--threads", "1"]
    assert main([*args, *[x for item in sets for x in ("--set", item)]]) == 0
    fingerprinted = json.loads((ws / "stages.json").read_text())["optimize"]["settings"]["config"]
    checkpoints = sorted((ws / "checkpoints").glob("segment_*.pt" if segmented else "last.pt"))
    assert len(checkpoints) == (2 if segmented else 1)
    for path in checkpoints:
        trained = identity_of(read_checkpoint(path)["config"])
        if not segmented:
            assert trained == fingerprinted
            assert trained["pairs_per_epoch"] == 72  # 12 frames x 6 pairs, above the floor of 8
        else:
            assert fingerprinted["segment_frames"] == 8 and "segment_frames" not in trained  # neutral: one segment
            assert trained["pairs_per_epoch"] == 48  # a segment's 8 frames x 6
            assert {k: v for k, v in trained.items() if k not in ("pairs_per_epoch", "pairs_per_frame")} == {
                k: v for k, v in fingerprinted.items()
                if k not in ("pairs_per_epoch", "pairs_per_frame", "segment_frames", "segment_overlap")}
