"""Long work is readable from a log file: a line at least every PROGRESS_SECONDS with the count, the time to
go and the losses, a closing line per stage, and everything in WS/run.log."""

from __future__ import annotations

import logging
import re

import pytest

from dynadepth import progress
from dynadepth.cli import main
from dynadepth.config import make_config
from dynadepth.optimize.objective import TERMS
from dynadepth.optimize.trainer import Trainer

LINE = re.compile(r"optimize \(mlp\): (\d+) / (\d+) steps, (.+) elapsed, about (.+) to go \((warmup|joint): (.+)\)")


@pytest.fixture(scope="module")
def trainer_inputs(room_folder, clip_inputs):
    return clip_inputs(room_folder, (1, 2))


def _trainer(inputs):
    return Trainer(inputs, make_config("smoke", gaps=(1, 2), window=4, pairs_per_epoch=8, warmup_epochs=1,
                                       joint_epochs=1))


def test_training_logs_each_step_with_its_losses_when_the_period_is_zero(trainer_inputs, caplog, monkeypatch):
    monkeypatch.setattr(progress, "PROGRESS_SECONDS", 0.0)
    trainer = _trainer(trainer_inputs)
    with caplog.at_level(logging.INFO, logger="dynadepth"):
        trainer.train()
    total = trainer.total_steps
    lines = [m for m in (LINE.search(r.getMessage()) for r in caplog.records) if m]
    assert [int(m[1]) for m in lines] == list(range(1, total))  # every step but the last, which closes
    assert all(int(m[2]) == total for m in lines)
    for m in lines:
        record = trainer.history[int(m[1]) - 1]
        assert m[5] == record["phase"]
        assert m[6] == ", ".join(f"{k} {record[k]:.4g}" for k in TERMS)
    closing = [r.getMessage() for r in caplog.records if r.getMessage().startswith(f"optimize (mlp): {total} steps in")]
    assert len(closing) == 1


def test_a_long_period_leaves_only_the_closing_line(trainer_inputs, caplog, monkeypatch):
    monkeypatch.setattr(progress, "PROGRESS_SECONDS", 1e9)
    trainer = _trainer(trainer_inputs)
    with caplog.at_level(logging.INFO, logger="dynadepth"):
        trainer.train()
    messages = [r.getMessage() for r in caplog.records if r.getMessage().startswith("optimize (mlp)")]
    assert len(messages) == 1 and f"{trainer.total_steps} steps in" in messages[0]


def test_the_time_to_go_is_the_rate_so_far_times_what_is_left(monkeypatch, caplog):
    clock = iter([0.0, 10.0, 20.0, 40.0, 50.0])  # start, then one reading per update and the close
    monkeypatch.setattr(progress.time, "monotonic", lambda: next(clock))
    monkeypatch.setattr(progress, "PROGRESS_SECONDS", 15.0)
    log = logging.getLogger("dynadepth.test")
    with caplog.at_level(logging.INFO, logger="dynadepth"):
        bar = progress.Progress("work", 10, "items", log)
        bar.update(1)  # t=10: under 15 s since the start, no line
        bar.update(1)  # t=20: 2 done in 20 s -> 8 left at 10 s each
        bar.update(2)  # t=40: 20 s since the last line: 4 done in 40 s -> 6 left at 10 s each
        bar.close()
    assert [r.getMessage() for r in caplog.records] == [
        "work: 2 / 10 items, 20 s elapsed, about 1 min 20 s to go",
        "work: 4 / 10 items, 40 s elapsed, about 1 min 00 s to go",
        "work: 4 items in 50 s"]


def test_a_run_writes_its_log_into_the_workspace_and_a_rerun_appends(room_video_folder, tmp_path):
    ws = tmp_path / "ws"
    video = str(room_video_folder / "video.mp4")
    assert main(["run", video, "-o", str(ws), "--until", "flow", "--stride", "2"]) == 0
    text = (ws / "run.log").read_text()
    assert re.search(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d+ INFO dynadepth\.prepare\.workspace: stage frames: done",
                     text, re.M)
    pairs = len(list((ws / "flow").glob("*.npz"))) // 2
    assert re.search(rf"flow \(dis\): {pairs} pairs in \d+ s \(both directions", text)
    assert main(["run", video, "-o", str(ws), "--until", "flow", "--stride", "2"]) == 0
    again = (ws / "run.log").read_text()
    assert again.startswith(text) and "stage flow: up to date, skipped" in again[len(text):]


def test_the_run_log_does_not_make_the_console_more_verbose(room_video_folder, tmp_path, capsys):
    """A caller that configured WARNING sees no INFO lines on its console, while run.log gets them."""
    import logging

    from dynadepth.config import make_config
    from dynadepth.pipeline import RunOptions, run

    root = logging.getLogger()
    handler = logging.StreamHandler()  # the caller's console, at WARNING
    before = root.level, list(root.handlers)
    root.handlers, root.level = [handler], logging.WARNING
    try:
        run(room_video_folder / "video.mp4", tmp_path / "ws", make_config("smoke"),
            options=RunOptions(until="frames"))
    finally:
        root.level, root.handlers = before
    assert "stage frames: done" in (tmp_path / "ws" / "run.log").read_text()
    assert "stage frames" not in capsys.readouterr().err
    assert not handler.filters  # nothing left behind
