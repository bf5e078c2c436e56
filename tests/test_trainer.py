"""The trainer: a tiny end-to-end run, resume bit-for-bit, and sampled windows against dense pairs."""

import numpy as np
import pytest
import torch

from dynadepth.config import make_config
from dynadepth.optimize.inputs import load_sintel_folder
from dynadepth.optimize.trainer import Trainer


@pytest.fixture(scope="module")
def inputs(room_folder):
    return load_sintel_folder(room_folder, gaps=(1, 2, 4))


def _config(**fields):
    return make_config("smoke", **({"gaps": (1, 2, 4), "window": 5, "pairs_per_epoch": 30} | fields))


def test_smoke_run_reduces_the_flow_loss(inputs):
    trainer = Trainer(inputs, _config(joint_epochs=3, lr_depth=3e-4, lr_scale=3e-3))
    trainer.train()
    history = trainer.history
    assert len(history) == trainer.config.total_steps
    first = np.mean([h["flow_2d"] for h in history[:3]])
    last = np.mean([h["flow_2d"] for h in history[-3:]])
    assert last < first
    depth = trainer.predict_depth()
    assert depth.shape == (inputs.frames, *inputs.size) and np.all(depth > 0)
    flow3d = trainer.predict_scene_flow(depth)
    assert flow3d.shape == (inputs.frames - 1, *inputs.size, 3) and np.isfinite(flow3d).all()


def test_resume_after_a_kill_continues_to_the_same_result(inputs, tmp_path):
    config = _config()
    straight = Trainer(inputs, config)
    straight.train()

    interrupted = Trainer(inputs, config)
    interrupted.train(checkpoint=tmp_path / "last.pt", stop_after=4)  # "killed" after 4 steps
    resumed = Trainer(inputs, config)
    resumed.load(tmp_path / "last.pt")
    assert resumed.step == 4
    resumed.train()
    for a, b in zip(straight.depth_model.state_dict().values(), resumed.depth_model.state_dict().values(),
                    strict=True):
        assert torch.equal(a, b)
    for a, b in zip(straight.mlp.state_dict().values(), resumed.mlp.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    assert [h["total"] for h in straight.history] == [h["total"] for h in resumed.history]


def test_checkpoint_of_another_config_is_refused(inputs, tmp_path):
    trainer = Trainer(inputs, _config())
    trainer.save(tmp_path / "last.pt")
    with pytest.raises(ValueError, match="another config"):
        Trainer(inputs, _config(alpha=0.5)).load(tmp_path / "last.pt")


def test_sampled_window_loss_agrees_in_expectation_with_dense(inputs):
    """The mean over random pixel subsets converges to the dense loss of the same window."""
    dense = Trainer(inputs, _config(pixels=0))
    with torch.no_grad():
        exact = dense.window_losses(2, train_depth=False, beta=1.0)
    sampled = Trainer(inputs, _config(pixels=400))
    with torch.no_grad():
        draws = [sampled.window_losses(2, train_depth=False, beta=1.0) for _ in range(40)]
    for term in ("flow_2d", "disparity", "prior"):
        values = np.array([float(d[term]) for d in draws])
        stderr = values.std() / np.sqrt(len(values))
        assert abs(values.mean() - float(exact[term])) < 4 * stderr + 1e-6, term


def test_unknown_preset_and_bad_override():
    with pytest.raises(ValueError, match="presets: paper, fast, smoke"):
        make_config("turbo")
    with pytest.raises(ValueError, match="not a valid int"):
        make_config("fast", ["pixels=many"])
    assert make_config("fast", ["gaps=1,2", "bf16=false"]).gaps == (1, 2)
