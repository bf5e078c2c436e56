"""Shared fixtures: tiny synthetic clips with exact ground truth.

Seeds for the property tests are drawn fresh every run ("seeds nobody chose in advance"); the seed
is part of every failure message, and DYNADEPTH_TEST_SEED=N replays a run.
"""

from __future__ import annotations

import os
import random
import sys

import pytest

from dynadepth.synthetic import make_scene, render_clip, write_sintel_folder


def _fresh_seed() -> int:
    if "DYNADEPTH_TEST_SEED" in os.environ:
        return int(os.environ["DYNADEPTH_TEST_SEED"])
    return random.SystemRandom().randrange(1, 1_000_000)


@pytest.fixture(scope="session", autouse=True)
def _precision_cache(tmp_path_factory):
    """The per-machine precision cache of every test run lives in the run's temp folder, not the user's."""
    from dynadepth.runtime import CACHE_ENV

    before = os.environ.get(CACHE_ENV)
    os.environ[CACHE_ENV] = str(tmp_path_factory.mktemp("cache"))
    yield
    if before is None:
        os.environ.pop(CACHE_ENV, None)
    else:
        os.environ[CACHE_ENV] = before


@pytest.fixture(autouse=True)
def _threads_back():
    """--threads, or a run's measured choice of one thread, set for one test does not slow the others."""
    yield
    from dynadepth.runtime import set_threads

    set_threads(None)


_SEED: list[int] = []  # the run's seed, once a test asked for it


@pytest.fixture(scope="session")
def seed() -> int:
    value = _fresh_seed()
    _SEED.append(value)
    print(f"\nsynthetic scene seed for this run: {value} (replay with DYNADEPTH_TEST_SEED={value})")
    return value


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """Every failing test's report names the run's seed (a seeded fixture may have been made for another test,
    so its own captured output would not show it)."""
    outcome = yield
    report = outcome.get_result()
    if report.failed and _SEED:
        report.sections.append(("synthetic scene seed", f"{_SEED[0]} (replay with DYNADEPTH_TEST_SEED={_SEED[0]})"))


@pytest.fixture(scope="session")
def room_clip(seed):
    """A short, small room clip (12 frames, 48x80) at a fresh seed."""
    return render_clip(make_scene("room", frames=12, height=48, width=80, seed=seed))


@pytest.fixture(scope="session")
def cube_clip(seed):
    return render_clip(make_scene("cube", frames=12, height=48, width=80, seed=seed))


@pytest.fixture(scope="session")
def room_folder(room_clip, tmp_path_factory):
    """The room clip written in Sintel layout."""
    return write_sintel_folder(room_clip, tmp_path_factory.mktemp("room"), previews=True)


@pytest.fixture(scope="session")
def room_video_clip(seed):
    """A room clip large enough for SIFT and DIS (20 frames, 128x224)."""
    return render_clip(make_scene("room", frames=20, height=128, width=224, seed=seed))


@pytest.fixture(scope="session")
def room_video_folder(room_video_clip, tmp_path_factory):
    """The 20-frame room in Sintel layout with its video."""
    return write_sintel_folder(room_video_clip, tmp_path_factory.mktemp("room_video"))


@pytest.fixture(scope="session")
def clip_inputs(tmp_path_factory):
    """clip_inputs(folder, gaps) -> ClipInputs of a Sintel-layout folder as every run trains on it: the
    pipeline's stages up to the scale stage, then the one workspace loader. Cached per (folder, gaps)."""
    from dynadepth.config import make_config
    from dynadepth.pipeline import training_inputs

    workspaces = {}

    def load(folder, gaps):
        key = (str(folder), tuple(gaps))
        if key not in workspaces:
            workspaces[key] = tmp_path_factory.mktemp("inputs")
        return training_inputs(folder, workspaces[key], make_config("smoke", gaps=tuple(gaps)), gt=str(folder))

    return load


@pytest.fixture(scope="module")
def truth_workspace(room_clip, tmp_path_factory):
    """A finished workspace whose 'our' depth and scene flow are the clip's exact ones."""
    import json

    import numpy as np

    from dynadepth.io.atomic import save_npy, save_npz
    from dynadepth.io.images import write_image
    from dynadepth.prepare.cameras import Cameras
    from dynadepth.prepare.flow import save_pair

    clip, ws = room_clip, tmp_path_factory.mktemp("ws")
    names = [f"frame_{i + 1:04d}" for i in range(clip.frames)]
    for i, name in enumerate(names):
        write_image(ws / "frames" / f"{name}.png", clip.rgb[i])
        save_npz(ws / "depth" / f"{name}.npz", depth=clip.depth[i].astype(np.float32))
        save_npy(ws / "prior" / f"{name}.npy", clip.prior[i].astype(np.float32))
        write_image(ws / "masks" / f"{name}.png", clip.dynamic_mask[i].astype(np.uint8) * 255)
        if i + 1 < clip.frames:
            save_npz(ws / "scene_flow" / f"{name}.npz", scene_flow=clip.scene_flow(i, i + 1).astype(np.float32))
            (fw, vf), (bw, vb) = clip.flow(i, i + 1), clip.flow(i + 1, i)
            save_pair(ws / "flow", i, i + 1, fw, bw, np.float32, vf, vb)
    Cameras(clip.K, clip.world_from_cam, names, clip.depth.shape[2], clip.depth.shape[1]).save(ws / "cameras.json")
    (ws / "loss_curves.json").write_text(json.dumps(
        [{"step": s, "phase": "warmup" if s < 5 else "joint", "flow_2d": 2.0 / s, "disparity": 0.5 / s,
          "prior": 0.01 / s, "static": 0.0, "total": 2.5 / s} for s in range(1, 11)]))
    return ws


MODELS_ENV = "DYNADEPTH_MODELS"


def _models_folder():
    from pathlib import Path

    if os.environ.get(MODELS_ENV):
        return Path(os.environ[MODELS_ENV])
    return Path(__file__).resolve().parents[2] / "shared" / "models"  # shared/ beside the checkout


@pytest.fixture(scope="session")
def real_model():
    """real_model("fastdepth_7.onnx") -> the path of a real pretrained network's file (from
    $DYNADEPTH_MODELS, else shared/models beside the checkout). Missing: the test is skipped with what is
    missing (under CI=true a skip fails the run: see pytest_terminal_summary)."""

    def find(name: str):
        path = _models_folder() / name
        if not path.is_file():
            message = (f"real network file {path} not found (set {MODELS_ENV} to the folder holding {name}; "
                       "see docs/usage.md, 'Real networks for tests and benchmarks')")
            pytest.skip(message)
        return path

    return find


@pytest.fixture(autouse=True)
def _needs(request):
    """@pytest.mark.needs("transformers", ...): skipped, naming the extra to install, when a module of an
    optional extra (dynadepth.extras) or a test-only package is missing."""
    marker = request.node.get_closest_marker("needs")
    if marker is None:
        return
    import importlib.util

    from dynadepth.extras import EXTRAS, install_hint

    for module in marker.args:
        if importlib.util.find_spec(module) is None:
            extra = next((e for e, entries in EXTRAS.items() if any(m == module for m, _, _ in entries)), "dev")
            pytest.skip(f"needs {module}: {install_hint(extra)}")


ALLOWED_SKIPS = ("cuda",)
"""Markers of the tests that may skip under CI=true: CI machines have no GPU."""




def _ci() -> bool:
    return os.environ.get("CI", "").lower() == "true"


_SKIPPED = pytest.StashKey[list]()


def pytest_collection_modifyitems(config, items):
    """The tests marked slow first (in their own order), so that the workers of ``pytest -n N`` (handed one
    test at a time: ``--maxschedchunk 1``) do not end with one of them alone."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


_CONFIG: list = []


def pytest_configure(config):
    _CONFIG[:] = [config]
    # One seed for the run: drawn here, before pytest-xdist starts its workers, which inherit it
    if not hasattr(config, "workerinput") and "DYNADEPTH_TEST_SEED" not in os.environ:
        os.environ["DYNADEPTH_TEST_SEED"] = str(_fresh_seed())


def pytest_runtest_logreport(report):
    """Skips collected here, not from the terminal reporter (which ``-p no:terminal`` takes away)."""
    if report.skipped:
        _CONFIG[0].stash.setdefault(_SKIPPED, []).append(report)


def pytest_sessionfinish(session, exitstatus):
    """Under CI=true every part (extras, real networks, the browser) must be there: a skipped test other
    than a GPU test fails the run, naming what was missing."""
    if not _ci() or hasattr(session.config, "workerinput"):  # pytest-xdist: its controller checks the workers' reports
        return
    # the report's keywords hold its markers: the reports of pytest-xdist's workers come without their items
    skipped = [r for r in session.config.stash.get(_SKIPPED, []) if not any(m in r.keywords for m in ALLOWED_SKIPS)]
    if skipped:
        reporter = session.config.pluginmanager.get_plugin("terminalreporter")
        for r in skipped:
            reason = r.longrepr[2] if isinstance(r.longrepr, tuple) else str(r.longrepr)
            line = f"CI=true: skipped without a GPU reason: {r.nodeid}: {reason}"
            if reporter is not None:
                reporter.write_line(line, red=True)
            else:
                sys.stderr.write(line + "\n")
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
