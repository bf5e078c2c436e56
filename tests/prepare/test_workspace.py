import logging
import os
import shutil
import stat
import subprocess
import sys

import numpy as np
import pytest

from dynadepth.cli import main
from dynadepth.io.atomic import atomic_path, atomic_write_json, save_npz
from dynadepth.prepare.workspace import OUTPUTS, Workspace, WorkspaceLayout, _Named


def _run(ws: Workspace, name: str, settings: dict, after=(), log=None) -> bool:
    with ws.stage(name, settings, after=after) as todo:
        if todo:
            ws.path(name).mkdir(exist_ok=True)
            (ws.path(name) / "out.txt").write_text(repr(settings))
            if log is not None:
                log.append(name)
    return todo


def test_finished_stages_are_skipped_and_changed_settings_recompute_downstream(tmp_path):
    ran = []
    ws = Workspace(tmp_path)
    _run(ws, "frames", {"a": 1}, log=ran)
    _run(ws, "flow", {"b": 1}, after=("frames",), log=ran)
    assert ran == ["frames", "flow"]
    ws = Workspace(tmp_path)  # a new process: everything up to date
    _run(ws, "frames", {"a": 1}, log=ran)
    _run(ws, "flow", {"b": 1}, after=("frames",), log=ran)
    assert ran == ["frames", "flow"]
    ws = Workspace(tmp_path)  # frames' settings change: frames and flow (which reads it) rerun
    _run(ws, "frames", {"a": 2}, log=ran)
    _run(ws, "flow", {"b": 1}, after=("frames",), log=ran)
    assert ran == ["frames", "flow", "frames", "flow"]


def test_force_recomputes_that_stage_and_later_ones_and_clears_old_outputs(tmp_path):
    ran = []
    ws = Workspace(tmp_path)
    for name in ("frames", "flow", "masks"):
        _run(ws, name, {}, log=ran)
    (ws.path("flow") / "stale.npz").write_text("x")
    ws = Workspace(tmp_path, force="flow")
    for name in ("frames", "flow", "masks"):
        _run(ws, name, {}, log=ran)
    assert ran == ["frames", "flow", "masks", "flow", "masks"]
    assert not (ws.path("flow") / "stale.npz").exists()


def test_force_reruns_a_stage_that_reads_the_forced_one_even_when_it_comes_earlier_in_the_list(tmp_path):
    # --prior sfm runs the prior after the cameras it densifies, though "prior" precedes "cameras" in
    # STAGES: forcing cameras must rebuild that prior too (it was kept, made from the old cameras).
    ran = []
    ws = Workspace(tmp_path)
    _run(ws, "frames", {}, log=ran)
    _run(ws, "cameras", {}, after=("frames",), log=ran)
    _run(ws, "prior", {"spec": "sfm"}, after=("frames", "cameras"), log=ran)
    (ws.path("prior") / "stale.npy").write_text("x")
    ws = Workspace(tmp_path, force="cameras")
    _run(ws, "frames", {}, log=ran)
    _run(ws, "cameras", {}, after=("frames",), log=ran)
    _run(ws, "prior", {"spec": "sfm"}, after=("frames", "cameras"), log=ran)
    assert ran == ["frames", "cameras", "prior", "cameras", "prior"]
    assert not (ws.path("prior") / "stale.npy").exists()
    ws = Workspace(tmp_path)  # and afterwards everything is up to date again
    for name, after in (("frames", ()), ("cameras", ("frames",)), ("prior", ("frames", "cameras"))):
        _run(ws, name, {"spec": "sfm"} if name == "prior" else {}, after=after, log=ran)
    assert ran == ["frames", "cameras", "prior", "cameras", "prior"]


def test_an_interrupted_stage_continues_and_keeps_what_it_wrote(tmp_path):
    ws = Workspace(tmp_path)
    with pytest.raises(KeyboardInterrupt):
        with ws.stage("flow", {"g": 1}) as todo:
            assert todo
            ws.path("flow").mkdir()
            (ws.path("flow") / "0000_0001.npz").write_text("done")
            raise KeyboardInterrupt
    ws = Workspace(tmp_path)
    with ws.stage("flow", {"g": 1}) as todo:
        assert todo  # not finished, so it runs again ...
        assert (ws.path("flow") / "0000_0001.npz").read_text() == "done"  # ... keeping its items
    assert Workspace(tmp_path).is_done("flow", ws.fingerprints["flow"])


def test_unknown_stage_names_are_refused(tmp_path):
    with pytest.raises(ValueError, match="stages: frames, flow"):
        Workspace(tmp_path, force="flwo")


def _holder(ws) -> subprocess.Popen:
    """Another process holding the workspace's lock (as a run does) until it is killed."""
    code = ("import sys, time; from pathlib import Path; from dynadepth.prepare.workspace import locked\n"
            "with locked(Path(sys.argv[1])):\n    print('held', flush=True); time.sleep(120)\n")
    process = subprocess.Popen([sys.executable, "-c", code, str(ws)], stdout=subprocess.PIPE, text=True)
    assert process.stdout.readline().strip() == "held"
    return process


def test_a_second_run_on_a_workspace_in_use_stops_naming_the_holder_and_a_killed_ones_lock_is_taken_over(
        room_folder, tmp_path, capsys, caplog):
    ws = tmp_path / "ws"
    holder = _holder(ws)
    try:
        assert main(["run", str(room_folder), "-o", str(ws), "--until", "frames"]) == 2
        err = capsys.readouterr().err
        assert f"process {holder.pid} on " in err and str(ws) in err and "-o" in err
        assert not (ws / "frames").exists() and not (ws / "stages.json").exists()  # nothing of it ran
    finally:
        holder.kill()  # SIGKILL: the holder cannot tidy up; the kernel releases its lock
        holder.wait()
    caplog.set_level(logging.INFO, logger="dynadepth.prepare.workspace")
    assert main(["run", str(room_folder), "-o", str(ws), "--until", "frames"]) == 0
    assert f"the lock left by process {holder.pid}" in caplog.text and (ws / "frames").is_dir()


def test_a_run_removes_the_temporary_files_a_killed_writer_left_and_only_those(room_folder, tmp_path):
    ws = tmp_path / "ws"
    assert main(["run", str(room_folder), "-o", str(ws), "--until", "frames"]) == 0
    with atomic_path(ws / "depth" / "frame_0001.npz") as tmp:  # what a kill inside a write leaves
        left = ws / "depth" / f"{tmp.name}.kept"
        shutil.copyfile(tmp, left)
    left.rename(ws / "depth" / tmp.name)
    kept = [ws / "depth" / ".notes.txt", ws / "frames" / "frame_0001.tmp.png"]  # a user's files, not ours
    for path in kept:
        path.write_text("mine")
    assert main(["run", str(room_folder), "-o", str(ws), "--until", "frames"]) == 0
    assert not (ws / "depth" / tmp.name).exists() and all(path.read_text() == "mine" for path in kept)


def test_written_files_get_the_umasks_mode_not_the_temporary_files(tmp_path):
    old = os.umask(0o002)  # a studio's group-writable share
    try:
        atomic_write_json(tmp_path / "a.json", {"v": 1})
        save_npz(tmp_path / "b.npz", x=np.zeros(3))
    finally:
        os.umask(old)
    for name in ("a.json", "b.npz"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o664, name


def test_the_newest_cameras_are_the_scaled_ones_only_while_they_were_scaled_from_the_current_raw_ones(tmp_path):
    from dynadepth.prepare.cameras import Cameras
    from dynadepth.prepare.workspace import CAMERAS_FILE, RAW_CAMERAS_FILE, SCALED_FROM, cameras_path, file_digest

    def cams(x):
        poses = np.repeat(np.eye(4)[None], 2, axis=0)
        poses[1, 0, 3] = x
        return Cameras(np.repeat(np.eye(3)[None], 2, axis=0), poses, ["a", "b"], 8, 6)

    raw, scaled = tmp_path / RAW_CAMERAS_FILE, tmp_path / CAMERAS_FILE
    assert cameras_path(tmp_path) == scaled  # nothing yet: where they will be
    raw.parent.mkdir()
    cams(1.0).save(raw)
    assert cameras_path(tmp_path) == raw  # a run stopped after the cameras stage
    out = cams(2.0)
    out.extra[SCALED_FROM] = file_digest(raw)
    out.save(scaled)
    assert cameras_path(tmp_path) == scaled
    cams(1.5).save(raw)  # the cameras stage ran again (--until cameras): the scaled copy is stale
    assert cameras_path(tmp_path) == raw
    cams(2.0).save(scaled)  # written by an earlier version, which recorded no origin
    assert cameras_path(tmp_path) == scaled


def test_cameras_exported_after_the_cameras_stage_and_after_the_scale_stage(room_folder, tmp_path, caplog):
    import json

    from dynadepth.prepare.cameras import load_json

    ws = tmp_path / "ws"
    args = ["run", str(room_folder), "-o", str(ws), "--cameras", "gt", "--flow", "dis"]
    assert main([*args, "--until", "cameras"]) == 0
    assert not (ws / "cameras.json").exists()  # the scale stage's file
    caplog.set_level(logging.WARNING, logger="dynadepth")
    assert main(["export", "cameras", str(ws), "--format", "json", "-o", str(tmp_path / "raw.json")]) == 0
    assert "in their own units" in caplog.text
    raw = load_json(tmp_path / "raw.json")
    assert main([*args, "--until", "scale"]) == 0
    assert main(["export", "cameras", str(ws), "--format", "json", "-o", str(tmp_path / "scaled.json")]) == 0
    scaled = load_json(tmp_path / "scaled.json")
    s = json.loads((ws / "scale.json").read_text())["scale"]
    assert s != pytest.approx(1.0, abs=1e-3)  # the simulated prior is not in the true cameras' units
    np.testing.assert_allclose(scaled.world_from_cam[:, :3, 3], s * raw.world_from_cam[:, :3, 3], rtol=1e-6,
                               atol=1e-9)
    np.testing.assert_allclose(scaled.world_from_cam[:, :3, :3], raw.world_from_cam[:, :3, :3], atol=1e-9)
    stages = json.loads((ws / "stages.json").read_text())
    assert "cameras.json" in stages["scale"]["outputs"] and "cameras.json" not in stages["cameras"]["outputs"]


def test_every_named_path_of_the_layout_has_exactly_one_writing_stage(tmp_path):
    """Each named path lies under what one stage lists as its outputs (so a stage that starts over clears
    it and its digest is verified), but the record of the stages itself; naming the layout touches nothing."""
    named = {name: value.rel for name, value in vars(WorkspaceLayout).items() if isinstance(value, _Named)}
    assert {"frames_dir", "depth_dir", "scale_file", "runtime_file", "stages_file"} <= set(named)
    for name, rel in named.items():
        writers = [stage for stage, outputs in OUTPUTS.items()
                   if any(rel == out or rel.startswith(out + "/") for out in outputs)]
        assert len(writers) == (0 if name == "stages_file" else 1), (name, rel, writers)
    layout = WorkspaceLayout(tmp_path / "ws")
    assert layout.depth_dir == tmp_path / "ws" / "depth" and layout.cameras_file == tmp_path / "ws" / "cameras.json"
    assert not (tmp_path / "ws").exists()
