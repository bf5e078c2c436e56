"""dynadepth doctor reports what is installed, cached and given, and what to install for the rest."""

from __future__ import annotations

import json
import sys

import pytest
import torch

from dynadepth import doctor
from dynadepth.cli import main
from dynadepth.runtime import CACHE_ENV, choose_precision, cpu_has_bf16, set_threads


@pytest.fixture
def caches(tmp_path, monkeypatch):
    """Empty Hugging Face and torch hub caches of the test's own."""
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hf"))
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    return tmp_path


def test_weights_in_the_caches_and_files_given_are_found(caches):
    info = doctor.collect(caches, [], probe=False)
    assert not info["priors"]["hf:MODEL"]["ready"] and not info["flows"]["raft"]["ready"]
    assert info["priors"]["sfm"]["ready"] and info["flows"]["dis"]["ready"]

    snapshot = caches / "hf" / "models--depth-anything--Depth-Anything-V2-Small-hf" / "snapshots" / "abc"
    snapshot.mkdir(parents=True)
    (snapshot / "config.json").write_text("{}")
    (caches / "hf" / "models--bert-base-uncased" / "snapshots" / "x").mkdir(parents=True)  # not a depth model
    from torchvision.models.optical_flow import Raft_Large_Weights

    raft = caches / "torch" / "hub" / "checkpoints" / Raft_Large_Weights.DEFAULT.url.rsplit("/", 1)[-1]
    raft.parent.mkdir(parents=True)
    raft.write_bytes(b"0" * 1024)
    onnx_file, missing = caches / "depth.onnx", caches / "nowhere.pkl"
    onnx_file.write_bytes(b"0" * 2048)

    info = doctor.collect(caches, [onnx_file, missing], probe=False)
    from dynadepth.model.pretrained import hf_depth_models

    assert hf_depth_models() == ["depth-anything/Depth-Anything-V2-Small-hf"]
    assert info["priors"]["hf:MODEL"]["ready"] == doctor.available("transformers")
    assert info["flows"]["raft"] == {"ready": True, "note": str(raft)}
    assert not info["flows"]["raft-small"]["ready"]
    given = {w["path"]: w for w in info["weights_given"]}
    assert given[str(onnx_file)]["found"] and given[str(onnx_file)]["use"] == f"`prior=onnx:{onnx_file}`"
    assert not given[str(missing)]["found"]
    assert not info["flows"]["gmflow:FILE"]["ready"]  # the GMFlow file given does not exist
    text = doctor.format_report(info)
    assert f"{missing}: NOT FOUND" in text and "depth-anything/Depth-Anything-V2-Small-hf" in text


def test_a_missing_extra_is_named_with_its_pip_line(caches, monkeypatch):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    monkeypatch.setattr(doctor.importlib.util, "find_spec",
                        lambda name, *a: None if name == "onnxruntime" else object())
    info = doctor.collect(caches, [], probe=False)
    assert info["missing_extras"] == {"onnx": ["onnxruntime"]}
    assert info["priors"]["onnx:FILE"] == {"ready": False, "note": "pip install 'dynadepth[onnx]'"}
    assert "pip install 'dynadepth[onnx]'  (onnxruntime)" in doctor.format_report(info)


def test_the_precision_probe_agrees_with_the_cpu_instructions():
    """Without bf16 instructions oneDNN emulates bf16 12-25x slower than fp32; with them (AVX512-BF16, AMX) a
    bf16 matmul is at most about as slow. The best of five probes (another process may share the cores)."""
    probes = [doctor.precision_probe() for _ in range(5)]
    ratio = min(p["bf16_ms"] / p["fp32_ms"] for p in probes)
    if cpu_has_bf16() is False:
        assert ratio > 2 and all(p["auto_expected"] == "fp32" for p in probes if p["bf16_ms"] > 2 * p["fp32_ms"]), \
            probes
    elif cpu_has_bf16():
        assert ratio < 2, probes


def test_the_precision_choices_runs_cached_today_are_listed(tmp_path, monkeypatch):
    monkeypatch.setenv(CACHE_ENV, str(tmp_path))

    def work(bf16: bool, fraction: float) -> None:
        torch.ones(8, 8, requires_grad=True).sum().backward()

    assert doctor.cached_precision() == []
    set_threads(None)
    choose_precision({"mlp": "auto"}, {"mlp": work}, torch.device("cpu"), "mlp 1x8 width 8")
    monkeypatch.setattr("dynadepth.runtime.machine_busy", lambda: 0.0)
    monkeypatch.setattr("dynadepth.runtime.steal_share", lambda before: 0.0)
    choose_precision({"mlp": "auto"}, {"mlp": work}, torch.device("cpu"), "mlp 1x8 width 8")
    listed = doctor.cached_precision()
    assert len(listed) == 1 and listed[0]["for"].endswith("mlp 1x8 width 8 | mlp=auto"), listed


def test_the_cli_prints_json_and_warns_of_low_disk(caches, capsys, monkeypatch):
    assert main(["doctor", "--json", "--no-probe", "-o", str(caches / "new" / "ws")]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["disk"]["folder"] == str(caches / "new" / "ws") and info["disk"]["free_gib"] > 0
    assert info["devices"]["cores"] >= 1 and info["versions"]["torch"]
    monkeypatch.setattr(doctor, "MIN_FREE_GIB", 1e9)
    assert main(["doctor", "--no-probe", "-o", str(caches)]) == 0
    assert "GiB free  LOW" in capsys.readouterr().out


@pytest.mark.needs("onnx")
def test_doctor_says_whether_an_onnx_network_can_be_fine_tuned(tmp_path, real_model, capsys):
    from dynadepth import doctor

    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"0" * 2048)
    fastdepth = real_model("fastdepth_7.onnx")
    info = doctor.collect(tmp_path, [fastdepth, junk], probe=False)
    given = {w["path"]: w for w in info["weights_given"]}
    import numpy as np
    import onnx

    model = onnx.load(str(fastdepth))  # counted from the graph itself: its nodes; conv weights and biases,
    sizes = {t.name: int(np.prod(t.dims)) for t in model.graph.initializer}  # batch norms' scales and offsets
    trained = {n.input[i] for n in model.graph.node for i in ((1, 2) if n.op_type in ("Conv", "BatchNormalization")
                                                                 else ()) if i < len(n.input)}
    expected = f"yes ({len(model.graph.node)} nodes, {sum(sizes[name] for name in trained):,} weights)"
    assert given[str(fastdepth)]["finetune"] == expected
    assert given[str(junk)]["finetune"].startswith("no: ") and "junk.onnx" in given[str(junk)]["finetune"]
    assert f"`depth_model=finetune`: {expected}" in doctor.format_report(info)
    from dynadepth.cli import main

    assert main(["doctor", "--no-probe", "-o", str(tmp_path), "--weights", str(fastdepth)]) == 0
    printed = capsys.readouterr().out  # the CLI shows the flags
    assert f"use as --prior onnx:{fastdepth}" in printed and f"--depth-model finetune: {expected}" in printed

