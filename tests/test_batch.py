"""dynadepth batch on an embedded Ray with 2 CPUs: clips side by side, a broken one failing alone, and a
killed worker's clip finishing from its checkpoint."""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import pytest

from dynadepth.synthetic import make_scene, render_clip, write_sintel_folder

pytestmark = pytest.mark.needs("ray")


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
    root = tmp_path_factory.mktemp("clips")
    for name, scene in (("room", "room"), ("cube", "cube"), ("walker", "walker")):
        write_sintel_folder(render_clip(make_scene(scene, frames=6, height=32, width=48, seed=1)), root / name)
    broken = root / "broken"
    (broken / "clean").mkdir(parents=True)
    (broken / "clean" / "frame_0001.png").write_bytes(b"not a png")
    return root


@pytest.fixture
def ray_cluster():
    import ray

    from dynadepth import engine

    assert engine.start(cpus=2)
    yield ray
    engine.stop()


def test_inputs_expand_from_folders_and_lists_and_a_missing_one_is_named(clips, tmp_path):
    from dynadepth.batch import expand_inputs, workspace_names

    listing = tmp_path / "clips.txt"
    listing.write_text(f"# the synthetic clips\n{clips / 'room'}\n{clips / 'cube'}  # a comment\n\n{clips / 'room'}\n")
    assert expand_inputs([listing, clips / "walker"]) == [clips / "room", clips / "cube", clips / "walker"]
    videos = tmp_path / "videos"
    videos.mkdir()
    for name in ("b.mp4", "a.MOV", "notes.txt"):
        (videos / name).write_text("")
    assert expand_inputs([videos]) == [videos / "a.MOV", videos / "b.mp4"]
    assert workspace_names([tmp_path / "x" / "clip.mp4", tmp_path / "y" / "clip.mp4"]) == ["x_clip", "y_clip"]
    with pytest.raises(FileNotFoundError, match=r"nowhere\.mp4 \(listed in .*bad\.txt\)"):
        (tmp_path / "bad.txt").write_text("nowhere.mp4\n")
        expand_inputs([tmp_path / "bad.txt"])


def test_a_batch_runs_every_clip_and_a_broken_one_fails_alone(clips, tmp_path, ray_cluster):
    from dynadepth.batch import batch
    from dynadepth.cli import run_clip

    out = tmp_path / "out"
    rows = batch([clips / "room", clips / "broken", clips / "cube"], out, ["--until", "flow"], run_clip, cpus=1)
    by_name = {os.path.basename(r["clip"]): r for r in rows}
    assert by_name["room"]["status"] == by_name["cube"]["status"] == "done"
    assert by_name["room"]["frames"] == 6 and (out / "room" / "flow" / "0000_0001.npz").is_file()
    assert by_name["broken"]["status"] == "failed" and "frame_0001.png" in by_name["broken"]["error"]
    summary = json.loads((out / "batch.json").read_text())
    assert [os.path.basename(r["clip"]) for r in summary] == ["room", "broken", "cube"]  # input order
    table = (out / "batch.md").read_text()
    assert "| room | 6 |" in table and "| broken | - |" in table and "failed" in table


def test_the_cli_refuses_bad_run_options_before_starting(clips, tmp_path, capsys):
    from dynadepth.cli import main

    assert main(["batch", str(clips / "room"), "-o", str(tmp_path / "out"), "--", "--preset"]) == 2
    assert "not valid for dynadepth run" in capsys.readouterr().err
    assert main(["batch", str(clips / "room"), "-o", str(tmp_path / "out"), "--", "-o", "x"]) == 2
    assert not (tmp_path / "out" / "room").exists()


def _worker_pid(ws, deadline: float) -> int | None:
    """The process running the clip: the one whose pid its workspace's lock file names (no match by name,
    which could hit another run's worker)."""
    while time.time() < deadline:
        try:
            return int(json.loads((ws / ".lock").read_text())["pid"])
        except (OSError, ValueError, KeyError):
            time.sleep(0.05)
    return None


@pytest.mark.parametrize("how, when", [("SIGKILL", "training"), ("SIGTERM", "training"), ("SIGTERM", "start")])
def test_a_killed_or_preempted_worker_s_clip_finishes_from_what_it_left(clips, tmp_path, ray_cluster, how, when):
    from dynadepth.batch import batch
    from dynadepth.cli import run_clip

    out = tmp_path / "out"
    result = {}
    args = ["--preset", "smoke", "--set", "joint_epochs=40", "--set", "checkpoint_minutes=0.02"]  # one every 1.2 s
    worker = threading.Thread(
        target=lambda: result.update(rows=batch([clips / "room"], out, args, run_clip, retries=2)))
    worker.start()
    deadline = time.time() + 240
    checkpoint = out / "room" / "checkpoints" / "last.pt"
    if when == "training":
        while not checkpoint.is_file() and time.time() < deadline and worker.is_alive():
            time.sleep(0.2)
        assert checkpoint.is_file(), "the optimisation never wrote a checkpoint"
    pid = _worker_pid(out / "room", deadline)
    assert pid is not None and pid != os.getpid(), "no worker running the clip"
    os.kill(pid, getattr(signal, how))
    worker.join(timeout=600)
    assert not worker.is_alive()
    row = result["rows"][0]
    assert row["status"] == "done", row
    log = (out / "room" / "run.log").read_text()
    if when == "training":
        assert "resuming from" in log  # the retry continued the stopped run's optimisation
    history = json.loads((out / "room" / "loss_curves.json").read_text())
    assert [h["step"] for h in history] == list(range(1, len(history) + 1))  # every step once, none lost or twice


def test_ray_leaves_the_signal_handlers_as_it_found_them():
    from dynadepth import engine

    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    assert engine.start(cpus=1)
    engine.stop()
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before


def _niceness():
    return os.nice(0)


def test_an_embedded_clusters_workers_run_at_the_users_priority():
    # Ray's default puts its workers at niceness 15, where any other busy program takes their CPU
    import ray

    from dynadepth import engine

    assert engine.start(cpus=1)
    try:
        assert ray.get(ray.remote(_niceness).remote()) == os.nice(0)
    finally:
        engine.stop()


def _answer(value):
    return {"value": value} if value else {"error": "no value"}


def test_the_progress_lines_name_each_task_by_its_label_and_say_how_it_ended(monkeypatch, caplog):
    """A caller that takes the status out of a result (eval keeps only the metrics) still has it logged, and a
    task keyed by a tuple is named by its label."""
    from dynadepth import engine, progress

    monkeypatch.setattr(progress, "PROGRESS_SECONDS", 0)
    tasks = [engine.Task(("room", "ours", 1), _answer, (1,), info={"label": "room / ours"}),
             engine.Task(("cube", "ours", 2), _answer, (0,), info={"label": "cube / ours"}),
             engine.Task(("hall", "ours", 3), _answer, (3,), info={"label": "hall / ours"})]
    seen = {}
    assert engine.start(cpus=1)
    try:
        with caplog.at_level("INFO", logger="dynadepth.engine"):
            engine.run_tasks(tasks, lambda task, result: seen.update({task.key[0]: result.pop("status")}))
    finally:
        engine.stop()
    assert seen == {"room": "done", "cube": "done", "hall": "done"}  # a task's own error is still its answer
    lines = [r.getMessage() for r in caplog.records if " / 3 tasks" in r.getMessage()]
    assert len(lines) == 2, lines  # every task but the last (the closing line stands for it)
    named = {line.split("(")[-1].rstrip(")") for line in lines}
    assert named <= {"room / ours: done", "cube / ours: failed", "hall / ours: done"}, named
