"""A missing optional part fails with the pip line of its extra, before any stage runs."""

from __future__ import annotations

import sys

import pytest

from dynadepth.cli import main
from dynadepth.extras import EXTRAS, MissingExtra, available, require


@pytest.mark.parametrize(("module", "extra"), [(m, e) for e, entries in EXTRAS.items() for m, _, _ in entries])
def test_a_missing_module_names_its_extra(monkeypatch, module, extra):
    monkeypatch.setitem(sys.modules, module, None)  # what `import module` sees when it is not installed
    with pytest.raises(MissingExtra, match=rf"pip install 'dynadepth\[{extra}\]'"):
        require(module, "this feature")


def test_an_installed_module_is_returned_and_unknown_names_are_refused():
    assert require("yaml").safe_load("a: 1") == {"a": 1}
    assert available("yaml")
    with pytest.raises(KeyError):
        require("numpy")  # a core dependency, not an extra's


def test_the_cli_says_which_extra_a_prior_needs_before_any_stage(room_folder, tmp_path, capsys, monkeypatch):
    model = tmp_path / "model.onnx"
    model.write_bytes(b"not read: onnxruntime is missing")
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    ws = tmp_path / "ws"
    assert main(["run", str(room_folder), "-o", str(ws), "--prior", f"onnx:{model}"]) == 2
    assert "pip install 'dynadepth[onnx]'" in capsys.readouterr().err
    assert not (ws / "frames").exists()
    monkeypatch.setitem(sys.modules, "transformers", None)
    assert main(["run", str(room_folder), "-o", str(ws), "--prior", "hf:depth-anything/x"]) == 2
    assert "pip install 'dynadepth[hf]'" in capsys.readouterr().err
    assert not (ws / "frames").exists()
