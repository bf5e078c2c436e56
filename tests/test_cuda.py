"""The CUDA path against the CPU: one window's losses and gradients, and a short run (skipped without a GPU;
benchmarks/gpu_check.sh runs them on one)."""

import os

import pytest
import torch

from dynadepth.config import make_config
from dynadepth.metrics.errors import evaluate_sequence
from dynadepth.optimize.trainer import Trainer

DEVICE = os.environ.get("DYNADEPTH_TEST_DEVICE", "cuda")
"""What the CPU is compared with: CUDA, or (DYNADEPTH_TEST_DEVICE=cpu, gpu_check.sh's CPU mode) the CPU itself,
so that the tests and the script run end to end on a machine without a GPU."""

pytestmark = [pytest.mark.cuda, pytest.mark.skipif(DEVICE.startswith("cuda") and not torch.cuda.is_available(),
                                                   reason="needs a CUDA GPU")]


@pytest.fixture(scope="module")
def inputs(room_folder, clip_inputs):
    return clip_inputs(room_folder, (1, 2, 4))


def _config(device: str, **fields):
    return make_config("smoke", **({"gaps": (1, 2, 4), "window": 5, "pairs_per_epoch": 30, "device": device,
                                    "lr_depth": 3e-4, "lr_scale": 3e-3} | fields))


@pytest.fixture
def strict_fp32():
    """TF32 off for the comparison (dynadepth turns it on for CUDA runs): fp32 against fp32."""
    before = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    yield
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = before


def test_one_windows_losses_and_gradients_agree_on_cpu_and_cuda(inputs, strict_fp32):
    results = {}
    for device in ("cpu", DEVICE):
        trainer = Trainer(inputs, _config(device))
        torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False  # after the choice
        values = trainer.window_losses(2, train_depth=True, beta=trainer.config.losses.beta)
        values["total"].backward()
        grads = torch.cat([p.grad.flatten().cpu() for m in (trainer.mlp, trainer.depth_model)
                           for p in m.parameters() if p.grad is not None])
        results[device] = ({k: float(v) for k, v in values.items()}, grads)
    (cpu_losses, cpu_grads), (gpu_losses, gpu_grads) = results["cpu"], results[DEVICE]
    for term, value in cpu_losses.items():
        assert gpu_losses[term] == pytest.approx(value, rel=1e-3, abs=1e-6), term
    cosine = torch.nn.functional.cosine_similarity(cpu_grads, gpu_grads, dim=0)
    assert cosine >= 0.9999, f"gradient cosine CPU vs CUDA {cosine:.6f}"


def test_a_short_run_agrees_on_cpu_and_cuda(inputs):
    l1 = {}
    for device in ("cpu", DEVICE):
        trainer = Trainer(inputs, _config(device, joint_epochs=3, bf16="auto", bf16_depth="auto"))
        trainer.train()
        l1[device] = evaluate_sequence(trainer.predict_depth(), inputs.gt_depth,
                                       inputs.dynamic_mask.numpy())["full"]["l1_rel"]
    assert abs(l1[DEVICE] - l1["cpu"]) <= 0.05 * l1["cpu"], l1


def test_gmflow_gives_the_same_flow_on_cuda(room_clip, real_model, strict_fp32):
    """GMFlow (real weights) on the GPU: the same flow as on the CPU, both directions, batched."""
    import numpy as np

    from dynadepth.io.images import to_uint8
    from dynadepth.model.gmflow import GMFlowEstimator

    frames = [to_uint8(room_clip.rgb[i]) for i in range(4)]
    out = {}
    for device in ("cpu", DEVICE):
        estimator = GMFlowEstimator(real_model("gmflow-with-refine.pkl"), device=device, min_side=128)
        out[device] = estimator.both(frames[:3], frames[1:])
    for (fc, bc), (fg, bg) in zip(out["cpu"], out[DEVICE], strict=True):
        np.testing.assert_allclose(fg, fc, atol=0.05)
        np.testing.assert_allclose(bg, bc, atol=0.05)
