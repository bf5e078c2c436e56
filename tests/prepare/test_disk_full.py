"""A workspace whose disk fills: a clear error, nothing finished damaged, and after space is freed the same
command finishes with the uninterrupted run's result."""

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from dynadepth.cli import main
from dynadepth.prepare.workspace import folder_bytes


def _mount(folder: Path, megabytes: float) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    size = f"size={int(megabytes * 1024)}k"
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", size, "tmpfs", str(folder)], capture_output=True, text=True)
    if done.returncode != 0:
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail(f"mounting a small tmpfs failed under CI ({done.stderr.strip()})")
        pytest.skip(f"a small disk cannot be mounted here (needs root): {done.stderr.strip()}")


def _resize(folder: Path, megabytes: float) -> None:
    subprocess.run(["mount", "-o", f"remount,size={int(megabytes * 1024)}k", str(folder)], check=True)


def _results(ws: Path) -> dict:
    out = {f"depth/{p.name}": np.load(p)["depth"] for p in sorted((ws / "depth").glob("*.npz"))}
    out |= {f"scene_flow/{p.name}": np.load(p)["scene_flow"] for p in sorted((ws / "scene_flow").glob("*.npz"))}
    out["cameras.json"] = json.loads((ws / "cameras.json").read_text())
    return out


@pytest.mark.parametrize("fills_during", ["flow", "optimize"])
def test_a_full_disk_stops_with_a_clear_error_and_the_rerun_after_freeing_space_is_identical(
        room_folder, tmp_path, capsys, caplog, fills_during):
    def args(ws):
        return ["run", str(room_folder), "-o", str(ws), "--preset", "smoke", "--flow", "dis", "--cameras", "gt",
                "--threads", "1"]

    reference = tmp_path / "reference"
    assert main(args(reference)) == 0
    before_optimize = sum(folder_bytes(reference / name) for name in ("frames", "flow", "prior", "masks"))
    frames = folder_bytes(reference / "frames")
    # a disk that fills half-way through the flow, or half-way through the training's outputs
    size = (frames + folder_bytes(reference / "flow") / 2 if fills_during == "flow"
            else (before_optimize + folder_bytes(reference)) / 2)
    ws = tmp_path / "small"
    _mount(ws, size / 2**20)
    try:
        capsys.readouterr()
        assert main(args(ws)) == 2
        err = capsys.readouterr().err
        assert f"{ws}: the disk is full" in err and f"the {fills_during} stage wrote" in err and "free at least" in err
        record = json.loads((ws / "stages.json").read_text())
        assert record["frames"]["finished"] and not record[fills_during]["finished"]
        for path in (ws / "flow").glob("*.npz"):  # what was written is whole
            with np.load(path) as data:
                assert data["flow"].shape[:2] == data["valid"].shape
        _resize(ws, 4 * folder_bytes(reference) / 2**20)
        caplog.clear()
        assert main(args(ws)) == 0
        assert "changed or went missing" not in caplog.text  # nothing finished was damaged
        a, b = _results(reference), _results(ws)
        assert a.keys() == b.keys()
        for key in a:
            if key == "cameras.json":
                assert a[key] == b[key]
            else:
                np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    finally:
        subprocess.run(["umount", "-l", str(ws)], check=False)
