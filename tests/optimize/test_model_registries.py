"""Depth and motion models are plugs: one registry entry each, through `dynadepth run`."""

import json

import numpy as np
import pytest
import torch
from torch import nn

from dynadepth.cli import main
from dynadepth.config import make_config
from dynadepth.model import motion
from dynadepth.optimize import depth_models
from dynadepth.optimize.trainer import Trainer


class _Drift(motion.MotionModel):
    """Every point moves by the same step each frame: no parameters, so no warm-up."""

    name = "drift"
    help = "a constant drift"
    STEP = (0.01, -0.02, 0.005)

    def scene_flow(self, points, i, j, target_points):
        return torch.tensor(self.STEP, dtype=points.dtype, device=points.device).expand_as(points) * (j - i)

    def step(self, points, t):
        return torch.tensor(self.STEP, dtype=points.dtype, device=points.device).expand_as(points).clone()


class _Halfway(motion.MotionModel):
    """Half of the analytic baseline's scene flow: a model that reads its scene flow off the input flow."""

    name = "halfway"
    help = "half the flow's scene flow"
    reads_flow = True

    def scene_flow(self, points, i, j, target_points):
        return 0.5 * (target_points - points)

    def step(self, points, t):
        return None


class _ScaledPrior(nn.Module):
    """The prior times one learned factor per frame."""

    def __init__(self, frames):
        super().__init__()
        self.log_scale = nn.Parameter(torch.zeros(frames))

    def forward(self, frame_indices, images, prior):
        return prior * torch.exp(self.log_scale[frame_indices]).view(-1, 1, 1, 1)


def _run_help(capsys) -> str:
    """`dynadepth run --help`, its whitespace folded."""
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    return " ".join(capsys.readouterr().out.split())


def test_a_motion_model_is_added_with_one_registry_entry(room_folder, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(motion.MOTION_MODELS, "drift", _Drift)
    assert "drift: a constant drift" in _run_help(capsys)
    ws = tmp_path / "ws"
    assert main(["run", str(room_folder), "-o", str(ws), "--motion", "drift", "--preset", "smoke"]) == 0
    flow = np.load(ws / "scene_flow" / "frame_0003.npz")["scene_flow"]
    np.testing.assert_allclose(flow, np.broadcast_to(_Drift.STEP, flow.shape), atol=1e-6)
    record = json.loads((ws / "stages.json").read_text())["optimize"]["settings"]["config"]
    assert record["motion"] == "drift"
    steps = len(json.loads((ws / "loss_curves.json").read_text()))
    config = make_config("smoke", motion="drift").for_clip(12)
    assert steps == config.total_steps(False) < config.total_steps(True)  # no warm-up without parameters


def test_a_depth_model_is_added_with_one_registry_entry(room_folder, tmp_path, monkeypatch, capsys):
    kind = depth_models.DepthModelKind("scaled", "the prior times a factor per frame",
                                       lambda ctx: _ScaledPrior(ctx.inputs.frames))
    monkeypatch.setitem(depth_models.DEPTH_MODELS, "scaled", kind)
    assert "scaled: the prior times a factor per frame" in _run_help(capsys)
    ws = tmp_path / "ws"
    assert main(["run", str(room_folder), "-o", str(ws), "--depth-model", "scaled", "--preset", "smoke"]) == 0
    start = ws / "prior_aligned" if (ws / "prior_aligned").is_dir() else ws / "prior"
    for name in ("frame_0001", "frame_0007"):
        depth = np.load(ws / "depth" / f"{name}.npz")["depth"].astype(np.float64)
        ratio = depth / np.load(start / f"{name}.npy")
        assert ratio.std() / ratio.mean() < 2e-3, name  # float16 files: the prior up to one factor


def test_unknown_models_stop_the_run_before_any_stage(room_folder, tmp_path, capsys):
    ws = tmp_path / "ws"
    assert main(["run", str(room_folder), "-o", str(ws), "--set", "motion=spline"]) == 2
    assert "motion 'spline': use one of mlp, analytic, static" in capsys.readouterr().err
    assert main(["run", str(room_folder), "-o", str(ws), "--set", "depth_model=unet"]) == 2
    assert "depth model 'unet': use residual or finetune" in capsys.readouterr().err
    assert not (ws / "frames").exists()


def test_a_model_reading_the_flow_gives_its_own_scene_flow(room_folder, clip_inputs, monkeypatch):
    """The trainer hands a flow-reading model the flow targets' points and uses what it returns, in
    L_prior's second step and in the dense scene flow: half the analytic model's scene flow gives half
    its L_prior and half its dense scene flow (the trainer computed the analytic formula itself before)."""
    monkeypatch.setitem(motion.MOTION_MODELS, "halfway", _Halfway)
    inputs = clip_inputs(room_folder, (1, 2))
    trainers = {name: Trainer(inputs, make_config("smoke", motion=name, gaps=(1, 2), window=5, pixels=0))
                for name in ("analytic", "halfway")}
    with torch.no_grad():
        prior = {name: float(t.window_losses(0, train_depth=False, beta=1.0)["prior"])
                 for name, t in trainers.items()}
    assert prior["analytic"] > 1e-4
    assert prior["halfway"] == pytest.approx(0.5 * prior["analytic"], rel=1e-5)
    depth = trainers["analytic"].predict_depth()
    flows = {name: np.stack(list(t.iter_scene_flow(depth))) for name, t in trainers.items()}
    assert np.abs(flows["analytic"]).max() > 1e-3
    np.testing.assert_allclose(flows["halfway"], 0.5 * flows["analytic"], rtol=1e-5, atol=1e-7)
