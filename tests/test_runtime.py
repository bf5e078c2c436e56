"""Precision and threads chosen per machine: measured decisions, the per-machine cache, and that the
precision does not change the answer (bf16 against fp32 on one training step and on a short run)."""

import logging
import time

import pytest
import torch

from dynadepth import runtime
from dynadepth.config import make_config
from dynadepth.metrics.errors import evaluate_sequence
from dynadepth.optimize.trainer import Trainer
from dynadepth.runtime import choose_precision, parse_precision


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv(runtime.CACHE_ENV, str(tmp_path / "cache"))
    monkeypatch.setattr(runtime, "machine_busy", lambda: 0.0)  # whatever else runs beside the tests
    before = torch.get_num_threads()
    yield tmp_path / "cache" / "precision.json"
    runtime.set_threads(None)
    torch.set_num_threads(before)


class Timed:
    """A workload that takes ``fp32_ms`` (or ``bf16_ms``) per full batch, linear in the fraction; with
    ``slow_threads`` every thread count but 1 costs that factor more. Counts its calls."""

    def __init__(self, fp32_ms: float, bf16_ms: float, slow_threads: float = 1.0, cold: float = 1.0,
                 spike: float = 1.0) -> None:
        self.fp32_ms, self.bf16_ms, self.slow_threads, self.calls = fp32_ms, bf16_ms, slow_threads, 0
        self.cold = cold  # the first full-size call costs this factor more (kernels and buffers built)
        self.spike = spike  # and the second this factor (a slow moment of a shared machine)
        self.full_calls = 0

    def __call__(self, bf16: bool, fraction: float) -> None:
        self.calls += 1
        factor = self.slow_threads if torch.get_num_threads() > 1 else 1.0
        if fraction == 1.0:
            self.full_calls += 1
            factor *= self.cold if self.full_calls == 1 else self.spike if self.full_calls == 2 else 1.0
        time.sleep((self.bf16_ms if bf16 else self.fp32_ms) * fraction * factor / 1000)


def test_precision_settings_are_parsed_and_checked():
    assert [parse_precision(v, "bf16") for v in (True, False, "1", "no", "AUTO")] == ["true", "false", "true",
                                                                                      "false", "auto"]
    assert make_config("fast").runtime.bf16 == "auto" and make_config("smoke").runtime.bf16 == "false"
    assert make_config("fast", ["bf16=true", "bf16_depth=0"]).runtime.bf16_depth == "false"
    with pytest.raises(ValueError, match="bf16='fast': use auto"):
        make_config("fast", ["bf16=fast"])


def test_auto_picks_the_faster_precision_per_network_and_caches_it(cache, monkeypatch):
    runtime.set_threads(1)  # the precision alone
    slow_bf16, fast_bf16 = Timed(fp32_ms=20, bf16_ms=360), Timed(fp32_ms=40, bf16_ms=12)
    choice = choose_precision({"mlp": "auto", "depth": "auto"}, {"mlp": slow_bf16, "depth": fast_bf16},
                              torch.device("cpu"), "shape A")
    assert (choice.mlp_bf16, choice.depth_bf16, choice.source) == (False, True, "measured")
    assert "mlp_bf16_est" in choice.timings_ms  # the 18x loss was seen on a 16th of the batch, not timed in full
    assert choice.timings_ms["depth_bf16"] < choice.timings_ms["depth_fp32"]
    assert cache.is_file()
    calls = slow_bf16.calls + fast_bf16.calls
    again = choose_precision({"mlp": "auto", "depth": "auto"}, {"mlp": slow_bf16, "depth": fast_bf16},
                             torch.device("cpu"), "shape A")
    assert (again.mlp_bf16, again.depth_bf16, again.source) == (False, True, "cached")
    assert slow_bf16.calls + fast_bf16.calls == calls  # nothing measured the second time
    other = choose_precision({"mlp": "auto", "depth": "auto"}, {"mlp": slow_bf16, "depth": fast_bf16},
                             torch.device("cpu"), "shape B")
    assert other.source == "measured"  # another batch shape is measured on its own


def test_a_choice_measured_on_a_busy_machine_is_not_cached(cache, monkeypatch):
    """Timings taken beside other work (where fewer threads can look faster) decide this run only."""
    monkeypatch.setattr(runtime, "machine_busy", lambda: 3.2)
    work = {"mlp": Timed(fp32_ms=20, bf16_ms=360)}
    assert choose_precision({"mlp": "auto"}, work, torch.device("cpu"), "shape A").source == "measured"
    assert not cache.is_file()
    assert choose_precision({"mlp": "auto"}, work, torch.device("cpu"), "shape A").source == "measured"
    monkeypatch.setattr(runtime, "machine_busy", lambda: 0.0)
    choose_precision({"mlp": "auto"}, work, torch.device("cpu"), "shape A")
    assert cache.is_file()


def test_a_choice_measured_while_the_hypervisor_takes_the_cpu_is_not_cached(cache, monkeypatch):
    work = {"mlp": Timed(fp32_ms=20, bf16_ms=360)}
    monkeypatch.setattr(runtime, "steal_share", lambda since, now=None: 0.3)
    assert choose_precision({"mlp": "auto"}, work, torch.device("cpu"), "shape S").source == "measured"
    assert not cache.is_file()
    monkeypatch.setattr(runtime, "steal_share", lambda since, now=None: 0.02)
    choose_precision({"mlp": "auto"}, work, torch.device("cpu"), "shape S")
    assert cache.is_file()


def test_busy_means_load_beyond_the_runs_own_cores(monkeypatch):
    monkeypatch.setattr(runtime, "available_cores", lambda: 2)
    monkeypatch.setattr(runtime.os, "getloadavg", lambda: (2.4, 0.0, 0.0))
    assert runtime.machine_busy() == 0.0
    monkeypatch.setattr(runtime.os, "getloadavg", lambda: (3.1, 0.0, 0.0))
    assert runtime.machine_busy() == pytest.approx(3.1)


def test_steal_is_the_share_of_the_machines_cpu_time_between_two_readings(tmp_path):
    stat = tmp_path / "stat"
    # user nice system idle iowait irq softirq steal guest guest_nice (guest is inside user: not added)
    stat.write_text("cpu  100 0 50 800 10 0 0 40 7 0\ncpu0 50 0 25 400 5 0 0 20 0 0\n")
    before = runtime.cpu_times(stat)
    assert before == (40, 1000)
    stat.write_text("cpu  160 0 80 1000 10 0 0 90 9 0\n")
    after = runtime.cpu_times(stat)
    assert after == (90, 1340)
    assert runtime.steal_share(before, after) == pytest.approx(50 / 340)
    assert runtime.steal_share(None, after) is None and runtime.steal_share(after, before) is None
    assert runtime.cpu_times(tmp_path / "missing") is None


def test_forced_settings_measure_nothing_where_the_cpu_has_bf16(cache, monkeypatch):
    runtime.set_threads(1)
    monkeypatch.setattr(runtime, "cpu_has_bf16", lambda: True)
    work = Timed(fp32_ms=5, bf16_ms=5)
    choice = choose_precision({"mlp": "true", "depth": "false"}, {"mlp": work, "depth": work},
                              torch.device("cpu"), "shape")
    assert (choice.mlp_bf16, choice.depth_bf16, choice.source, work.calls) == (True, False, "forced", 0)


def test_bf16_forced_without_bf16_instructions_warns_with_the_slowdown(cache, monkeypatch, caplog):
    runtime.set_threads(1)
    monkeypatch.setattr(runtime, "cpu_has_bf16", lambda: False)
    with caplog.at_level(logging.WARNING, logger="dynadepth.runtime"):
        choice = choose_precision({"mlp": "true"}, {"mlp": Timed(fp32_ms=20, bf16_ms=360)}, torch.device("cpu"), "s")
    assert choice.mlp_bf16  # forced is forced
    warning = " ".join(r.getMessage() for r in caplog.records if r.levelno == logging.WARNING)
    assert "without bf16 instructions" in warning
    ratio = float(warning.split("measured ")[1].split("x slower")[0])
    assert 9 < ratio < 36, warning  # 18x by construction, extrapolated from a 16th of the batch


def test_threads_are_measured_unless_given(cache, monkeypatch):
    monkeypatch.setattr(runtime, "available_cores", lambda: 2)
    runtime.set_threads(None)
    torch.set_num_threads(2)
    one_thread_faster = Timed(fp32_ms=20, bf16_ms=400, slow_threads=2.0)
    choice = choose_precision({"mlp": "auto"}, {"mlp": one_thread_faster}, torch.device("cpu"), "threads")
    assert choice.threads == 1 and torch.get_num_threads() == 1
    assert choice.timings_ms["threads_2"] > 1.5 * choice.timings_ms["threads_1"]
    runtime.set_threads(2)  # --threads 2: respected, not measured
    choice = choose_precision({"mlp": "auto"}, {"mlp": one_thread_faster}, torch.device("cpu"), "threads")
    assert choice.threads == 2 and "threads_1" not in choice.timings_ms
    assert runtime.colmap_threads() == 2
    runtime.set_threads(None)
    assert runtime.colmap_threads() == 1  # COLMAP's runs repeat exactly on one thread


@pytest.mark.parametrize("slow", [{"cold": 3.0}, {"spike": 3.0}], ids=["first-full-size-call", "one-slow-moment"])
def test_a_slow_call_does_not_decide_the_thread_count(cache, monkeypatch, slow):
    """Two threads 1.5x faster once warm. ``cold``: the first full-size call of a workload (timed at two
    threads first) costs 3x; a measurement that timed it would keep one thread (seen on a 2-core EPYC with
    bf16=false: 1 thread chosen and cached, the training steps then 1.65x slower). ``spike``: the first
    timed call (two threads, first round) hit a slow moment that made it 3x; timed once each, one thread
    would be kept; the fastest of the alternating rounds keeps two."""
    monkeypatch.setattr(runtime, "available_cores", lambda: 2)
    runtime.set_threads(None)
    torch.set_num_threads(2)
    two_faster = Timed(fp32_ms=30, bf16_ms=600, slow_threads=1 / 1.5, **slow)
    choice = choose_precision({"mlp": "false"}, {"mlp": two_faster}, torch.device("cpu"), "slow")
    assert choice.threads == 2 and torch.get_num_threads() == 2
    assert choice.timings_ms["threads_1"] > 1.2 * choice.timings_ms["threads_2"]


@pytest.fixture(scope="module")
def inputs(room_folder, clip_inputs):
    return clip_inputs(room_folder, (1, 2, 4))


def _config(precision: str, **fields):
    return make_config("smoke", **({"gaps": (1, 2, 4), "window": 5, "pairs_per_epoch": 30, "bf16": precision,
                                    "bf16_depth": precision} | fields))


def _gradient(trainer: Trainer, start: int = 2) -> torch.Tensor:
    trainer.mlp.zero_grad()
    trainer.depth_model.zero_grad()
    trainer.window_losses(start, train_depth=True, beta=trainer.config.losses.beta)["total"].backward()
    grads = [p.grad.flatten() for m in (trainer.mlp, trainer.depth_model) for p in m.parameters() if p.grad is not None]
    return torch.cat(grads)


def test_one_steps_gradients_agree_in_bf16_and_fp32(inputs):
    """A training step's gradients (three windows, three steps) in bf16 against fp32: a typical step's
    cosine is at least 0.999 (the median of the three), none below 0.995. Over 37 scene seeds one window's
    cosine was 0.9996-0.99999, once 0.9983: bf16's rounding of the depth CNN's activations, spread over
    every layer (relative gradient error 5-7% in each), where a reduction's terms nearly cancel."""
    # a trained state (not step 0, where the residual model's zero head makes many gradients trivial)
    warm = Trainer(inputs, _config("false", joint_epochs=2, lr_depth=3e-4, lr_scale=3e-3))
    warm.train()
    cosines = []
    for start in (2, 4, 6):
        grads = {}
        for precision in ("false", "true"):
            trainer = Trainer(inputs, _config(precision, lr_depth=3e-4, lr_scale=3e-3))
            trainer.mlp.load_state_dict(warm.mlp.state_dict())
            trainer.depth_model.load_state_dict(warm.depth_model.state_dict())
            trainer.generator.manual_seed(7)  # the same sampled pixels
            grads[precision] = _gradient(trainer, start)
        cosines.append(float(torch.nn.functional.cosine_similarity(grads["false"], grads["true"], dim=0)))
    assert sorted(cosines)[1] >= 0.999 and min(cosines) >= 0.995, f"gradient cosines bf16 vs fp32 {cosines}"


def test_a_short_runs_depth_is_as_good_in_bf16(inputs):
    l1 = {}
    for precision in ("false", "true"):
        trainer = Trainer(inputs, _config(precision, joint_epochs=3, lr_depth=3e-4, lr_scale=3e-3))
        trainer.train()
        metrics = evaluate_sequence(trainer.predict_depth(), inputs.gt_depth, inputs.dynamic_mask.numpy())
        l1[precision] = metrics["full"]["l1_rel"]
    prior = evaluate_sequence(inputs.prior[:, 0].numpy(), inputs.gt_depth, inputs.dynamic_mask.numpy())
    assert l1["false"] < prior["full"]["l1_rel"]  # the run did something to compare
    assert abs(l1["true"] - l1["false"]) <= 0.05 * l1["false"], l1
    print(f"L1 rel fp32 {l1['false']:.4f}, bf16 {l1['true']:.4f}, prior {prior['full']['l1_rel']:.4f}")


def test_one_device_choice_with_clear_errors():
    from dynadepth.runtime import resolve_device

    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert resolve_device("auto").type == expected and resolve_device("cpu") == torch.device("cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="'cuda:1' requested but CUDA is not available"):
            resolve_device("cuda:1")
    with pytest.raises(ValueError, match="use auto, cpu, cuda or cuda:N"):
        resolve_device("gpu0")
