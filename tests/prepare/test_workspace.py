import pytest

from dynadepth.prepare.workspace import Workspace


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
