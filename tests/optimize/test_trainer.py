"""The trainer: a tiny end-to-end run, resume bit-for-bit, and sampled windows against dense pairs."""


import json

import numpy as np
import pytest
import torch

from dynadepth.config import make_config
from dynadepth.geometry import backward_warp, pixel_grid, project, unproject
from dynadepth.optimize.checkpoints import DamagedCheckpoint, read_checkpoint, write_checkpoint
from dynadepth.optimize.train_config import requested_config
from dynadepth.optimize.trainer import Trainer
from dynadepth.prepare.workspace import file_digest


@pytest.fixture(autouse=True)
def _one_thread_count():
    """Trainers compared bit for bit run on the same thread count: measured per trainer (on a busy
    machine the choice is not cached), two trainers could choose differently and sum in another order."""
    from dynadepth.runtime import set_threads

    set_threads(torch.get_num_threads())


@pytest.fixture(scope="module")
def inputs(room_folder, clip_inputs):
    return clip_inputs(room_folder, (1, 2, 4))


def _config(**fields):
    return make_config("smoke", **({"gaps": (1, 2, 4), "window": 5, "pairs_per_epoch": 30} | fields))


def _dense_flow_loss(trainer) -> float:
    """L_2D over every pixel of overlapping windows covering the clip (no sampling noise)."""
    sampled = trainer.config
    trainer.config = sampled.replace(pixels=0)
    try:
        starts = range(0, trainer.inputs.frames - sampled.schedule.window + 1, 2)
        with torch.no_grad():
            return float(np.mean([float(trainer.window_losses(s, train_depth=False, beta=0.0)["flow_2d"])
                                  for s in starts]))
    finally:
        trainer.config = sampled


def test_smoke_run_reduces_the_flow_loss(inputs, seed):
    trainer = Trainer(inputs, _config(joint_epochs=3, lr_depth=3e-4, lr_scale=3e-3))
    before = _dense_flow_loss(trainer)
    trainer.train()
    history = trainer.history
    assert len(history) == trainer.total_steps
    # judged densely: single steps' sampled losses vary with the window by more than a short run gains
    after = _dense_flow_loss(trainer)
    print(f"dense L_2D {before:.3f} -> {after:.3f} px")
    assert after < 0.9 * before, f"seed {seed}: dense L_2D {before:.3f} -> {after:.3f} px"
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
    _assert_resumes_to(straight, tmp_path / "last.pt", step=4)


def _assert_resumes_to(straight, checkpoint, step):
    """A trainer loaded from ``checkpoint`` is at ``step`` and trains on to ``straight``'s result, bit for bit."""
    resumed = Trainer(straight.inputs, straight.config)
    resumed.load(checkpoint)
    assert resumed.step == step
    resumed.train()
    for a, b in zip(straight.depth_model.state_dict().values(), resumed.depth_model.state_dict().values(),
                    strict=True):
        assert torch.equal(a, b)
    for a, b in zip(straight.mlp.state_dict().values(), resumed.mlp.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    assert [h["total"] for h in straight.history] == [h["total"] for h in resumed.history]


@pytest.mark.parametrize("how", ["ctrl-c", "sigterm", "sigterm, SIGINT ignored", "request"])
def test_an_interrupt_stops_at_a_step_with_a_checkpoint_and_loses_nothing(inputs, tmp_path, how):
    import signal

    from dynadepth.optimize import stopping

    config = _config()
    straight = Trainer(inputs, config)
    straight.train()

    def interrupt(trainer):  # runs after step 3, mid-loop, as a user's Ctrl-C or a scheduler's SIGTERM would
        if how == "ctrl-c":
            signal.raise_signal(signal.SIGINT)
        elif how.startswith("sigterm"):  # never sent while its default (kill the process) stands
            assert signal.getsignal(signal.SIGTERM) not in (signal.SIG_DFL, None)
            if how.endswith("ignored"):  # the inherited SIG_IGN of `nohup ... &` is kept: Ctrl-C is not ours
                assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            signal.raise_signal(signal.SIGTERM)
        else:
            stopping.request_stop()

    # as started from a terminal, or (nohup, `&` in a script) with SIGINT ignored by inheritance
    sigint = signal.SIG_IGN if how.endswith("ignored") else signal.default_int_handler
    before = signal.signal(signal.SIGINT, sigint)
    stopped = Trainer(inputs, config)
    try:
        with pytest.raises(KeyboardInterrupt, match="stopped at step 3 of"):
            stopped.train(checkpoint=tmp_path / "last.pt", callback=interrupt, every=3)
        assert signal.getsignal(signal.SIGINT) is sigint  # the handlers as they were before are back
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    finally:
        stopping._STOP.clear()
        signal.signal(signal.SIGINT, before)
    _assert_resumes_to(straight, tmp_path / "last.pt", step=3)


def test_signal_handlers_installed_by_others_are_left_alone(inputs, tmp_path):
    """As in a Ray worker (its own SIGTERM handler exits) with SIGINT ignored: neither is replaced, so the
    worker's SIGTERM still ends it (not a stop at the next step)."""
    import signal

    def theirs(signum, frame):
        raise SystemExit("their handler")

    before_int = signal.signal(signal.SIGINT, signal.SIG_IGN)
    before_term = signal.signal(signal.SIGTERM, theirs)
    try:
        seen = []
        trainer = Trainer(inputs, _config())
        trainer.train(callback=lambda t: seen.append((signal.getsignal(signal.SIGINT),
                                                      signal.getsignal(signal.SIGTERM))), every=2)
        assert seen and all(s == (signal.SIG_IGN, theirs) for s in seen)
        with pytest.raises(SystemExit, match="their handler"):
            Trainer(inputs, _config()).train(callback=lambda t: signal.raise_signal(signal.SIGTERM), every=2)
        assert signal.getsignal(signal.SIGTERM) is theirs
    finally:
        signal.signal(signal.SIGINT, before_int)
        signal.signal(signal.SIGTERM, before_term)


def test_checkpoint_of_another_config_is_refused(inputs, tmp_path):
    trainer = Trainer(inputs, _config())
    trainer.save(tmp_path / "last.pt")
    with pytest.raises(ValueError, match="another config"):
        Trainer(inputs, _config(alpha=0.5)).load(tmp_path / "last.pt")


def test_a_checkpoint_from_before_a_new_field_loads_with_that_fields_default(inputs, tmp_path):
    trainer = Trainer(inputs, _config())
    state = trainer.state()
    for added in ("anchor", "anchor_form"):  # as a checkpoint written before these fields existed
        del state["config"][added]
    torch.save(state, tmp_path / "old.pt")
    Trainer(inputs, _config()).load(tmp_path / "old.pt")  # the defaults are what that run used
    with pytest.raises(ValueError, match="anchor differ"):
        Trainer(inputs, _config(anchor=0.5)).load(tmp_path / "old.pt")


def test_the_mlp_has_the_width_set_and_its_checkpoints_keep_it(inputs, tmp_path):
    narrow = Trainer(inputs, _config(mlp_width=16))
    hidden = [layer for layer in narrow.mlp.net if isinstance(layer, torch.nn.Linear)][:-1]
    assert len(hidden) == 4 and all(layer.out_features == 16 for layer in hidden)
    narrow.train(checkpoint=tmp_path / "narrow.pt", stop_after=2)
    with pytest.raises(ValueError, match="mlp_width differ"):
        Trainer(inputs, _config()).load(tmp_path / "narrow.pt")
    straight = Trainer(inputs, _config(mlp_width=16))
    straight.train()
    _assert_resumes_to(straight, tmp_path / "narrow.pt", step=2)
    state = Trainer(inputs, _config()).state()
    del state["config"]["mlp_width"]  # as a checkpoint made before the width could be set: 256 wide
    torch.save(state, tmp_path / "old.pt")
    Trainer(inputs, _config()).load(tmp_path / "old.pt")
    with pytest.raises(ValueError, match="mlp_width differ"):
        Trainer(inputs, _config(mlp_width=128)).load(tmp_path / "old.pt")


def _plain_reference(trainer, start):
    """The paper's losses written plainly: every pair of the window on its own, every pixel, summed."""
    data, cfg = trainer.inputs, trainer.config
    frames = range(start, min(start + cfg.schedule.window, data.frames))
    depth = {f: trainer.depth_model(torch.tensor([f]), data.images[f:f + 1], data.prior[f:f + 1])[0, 0]
             for f in frames}
    grid = pixel_grid(*data.size)
    sums = {"flow_2d": 0.0, "disparity": 0.0, "prior": 0.0}
    counts = {"flow_2d": 0, "disparity": 0, "prior": 0}
    for i in frames:
        for k in cfg.schedule.gaps:
            j = i + k
            if j not in depth:
                continue
            points = unproject(depth[i], data.K[i], data.world_from_cam[i])  # (H, W, 3)
            flow3d = trainer.mlp.unroll(points, i, j)
            uv, z = project(points + flow3d, data.K[j], data.world_from_cam[j])
            target = grid + data.flows[(i, j)]
            depth_j, inside = backward_warp(depth[j][None, None], target[None])
            # a point carried onto or behind camera j's plane has no finite loss: not scored (as in the trainer)
            valid = data.valid[(i, j)] & inside[0] & (z > trainer.near)
            sums["flow_2d"] += float((uv - target).abs().sum(-1)[valid].sum())
            r = trainer.normalizer.radius
            if cfg.losses.disparity_form == "log":  # scale-free form, in units of the disparity at the median depth
                unit = r / float(data.prior[:, 0, ::4, ::4].median())
                sums["disparity"] += float((unit * (z.log() - depth_j[0, 0].log()).abs())[valid].sum())
            else:
                sums["disparity"] += float((r / z - r / depth_j[0, 0]).abs()[valid].sum())
            counts["flow_2d"] += int(valid.sum())
            counts["disparity"] += int(valid.sum())
            if k == 1:
                second = trainer.mlp(points + flow3d, float(i + 1))
                sums["prior"] += float(((flow3d - second).abs().sum(-1) / r).sum())
                counts["prior"] += flow3d.shape[0] * flow3d.shape[1]
    return {t: sums[t] / counts[t] for t in sums}


@pytest.mark.parametrize("form", ["disparity", "log"])
def test_windowed_sampled_loss_agrees_with_the_plain_per_pair_dense_loss(inputs, form):
    reference_trainer = Trainer(inputs, _config(pixels=0, disparity_form=form))
    with torch.no_grad():
        reference = _plain_reference(reference_trainer, 2)
        dense = reference_trainer.window_losses(2, train_depth=False, beta=1.0)
    for term, value in reference.items():  # batched dense window == plain loops, exactly
        assert float(dense[term]) == pytest.approx(value, rel=1e-4), term
    sampled = Trainer(inputs, _config(pixels=400, disparity_form=form))  # same seed: same networks
    with torch.no_grad():
        draws = [sampled.window_losses(2, train_depth=False, beta=1.0) for _ in range(40)]
    for term, value in reference.items():  # random pixel subsets: unbiased
        values = np.array([float(d[term]) for d in draws])
        stderr = values.std() / np.sqrt(len(values))
        assert abs(values.mean() - value) < 4 * stderr + 1e-4 * value, term


def test_unknown_preset_and_bad_override():
    with pytest.raises(ValueError, match="presets: paper, fast, smoke"):
        make_config("turbo")
    with pytest.raises(ValueError, match="not a valid int"):
        make_config("fast", ["pixels=many"])
    assert make_config("fast", ["gaps=1,2", "bf16=false"]).schedule.gaps == (1, 2)
    with pytest.raises(ValueError, match="disparity_form='inverse': use disparity"):
        make_config("fast", ["disparity_form=inverse"])
    with pytest.raises(ValueError, match="detail_kernel=4: use an odd size"):
        make_config("fast", ["detail_kernel=4"])


def test_one_pair_per_step_scores_single_pairs(inputs):
    trainer = Trainer(inputs, _config(one_pair_per_step=True, pairs_per_epoch=6))
    assert trainer.config.steps_per_epoch == 6
    start, pair = trainer._draw()
    assert pair in inputs.flows and start == pair[0]
    trainer.train()
    assert len(trainer.history) == trainer.total_steps


def _frame_coverage(trainer, draws=4000):
    """How often each frame lies in a drawn window, as a fraction of the draws."""
    counts = np.zeros(trainer.inputs.frames)
    for _ in range(draws):
        start, _pair = trainer._draw()
        counts[start:start + trainer.config.schedule.window] += 1
    return counts / draws


def test_even_windows_visit_the_clip_ends_as_often_as_its_middle(inputs):
    n, window = inputs.frames, 5
    uniform = _frame_coverage(Trainer(inputs, _config(window=window, even_windows=False)))
    even = _frame_coverage(Trainer(inputs, _config(window=window, even_windows=True)))
    # uniform starts over [0, n - window]: the first frame lies in 1 of the n - window + 1 windows
    middle = n // 2
    assert uniform[0] == pytest.approx(1 / (n - window + 1), abs=0.02)
    assert uniform[0] < 0.35 * uniform[middle]
    # even: starts over [1 - window, n - 1] moved inside; every frame is covered window / (n + window - 1)
    # of the time, the frames next to the ends a little more (the moved windows also cover them)
    expected = window / (n + window - 1)
    assert even[0] == pytest.approx(expected, rel=0.15) and even[-1] == pytest.approx(expected, rel=0.15)
    assert even[middle] == pytest.approx(expected, rel=0.15)
    assert even.min() > 0.8 * even.max() / 2  # no frame starved
    # every window is still a full window of consecutive frames
    trainer = Trainer(inputs, _config(window=window, even_windows=True))
    starts = {trainer._draw()[0] for _ in range(500)}
    assert starts == set(range(n - window + 1))


def test_points_carried_onto_a_camera_plane_are_not_scored(room_folder, clip_inputs):
    inputs = clip_inputs(room_folder, (1, 2, 4)).in_memory()  # its own copy: the test edits it
    trainer = Trainer(inputs, _config(pixels=0))
    with torch.no_grad():
        usual = float(trainer.window_losses(0, train_depth=False, beta=0.0)["disparity"])
    # frame 0 sees a wall at depth 2 (its prior, so its depth at step 0), and camera 1 stands on that wall:
    # every point of frame 0 lies on camera 1's plane, where r / z and f / z have no finite value
    inputs.prior[0] = 2.0
    pose = inputs.world_from_cam[0].clone()
    pose[:3, 3] += 2.0 * pose[:3, 2]
    inputs.world_from_cam[1] = pose
    with torch.no_grad():
        guarded = trainer.window_losses(0, train_depth=False, beta=0.0)
        trainer.near = -np.inf
        unguarded = trainer.window_losses(0, train_depth=False, beta=0.0)
    assert all(torch.isfinite(v) for v in guarded.values())
    assert float(guarded["disparity"]) < 20 * usual
    assert float(unguarded["disparity"]) > 100 * usual  # what such a pair did to a step before the guard


def test_finetune_depth_model_trains_the_networks_own_weights(inputs):
    from dynadepth.model import FinetuneDepth, SmallDepthNet, fit_to_prior

    torch.manual_seed(0)
    network = SmallDepthNet(width=8)
    with torch.no_grad():
        before = (network(inputs.images[:]).log() - inputs.prior[:].log()).abs().mean().item()
    after = fit_to_prior(network, inputs.images, inputs.prior, steps=60, lr=3e-3)
    assert after < 0.5 * before  # the stand-in learned to reproduce the prior
    model = FinetuneDepth(network)
    weights = [p.detach().clone() for p in network.parameters()]
    trainer = Trainer(inputs, _config(lr_depth=1e-4), depth_model=model)
    trainer.train()
    assert any(not torch.equal(w, p) for w, p in zip(weights, network.parameters(), strict=True))


def test_callback_runs_every_n_steps(inputs):
    trainer = Trainer(inputs, _config(pairs_per_epoch=20))
    seen = []
    trainer.train(callback=lambda t: seen.append(t.step), every=3)
    assert seen == list(range(3, trainer.total_steps + 1, 3))


def test_the_sfm_prior_gets_the_fast_presets_gentler_depth_rates_unless_overridden():
    fast = make_config("fast")
    sfm = requested_config("fast", prior="sfm")
    assert sfm.depth.lr_depth == pytest.approx(fast.depth.lr_depth / 20)
    assert sfm.depth.lr_scale == pytest.approx(fast.depth.lr_scale / 20)
    assert sfm.losses.static_mask
    assert not fast.losses.static_mask
    assert requested_config("fast", prior="hf:some/model").depth.lr_depth == fast.depth.lr_depth
    assert requested_config("paper", prior="sfm").depth.lr_depth == make_config("paper").depth.lr_depth  # the paper's
    overridden = requested_config("fast", ["lr_depth=1e-4", "static_mask=false"], prior="sfm")
    assert overridden.depth.lr_depth == 1e-4 and not overridden.losses.static_mask
    assert overridden.depth.lr_scale == sfm.depth.lr_scale


def test_the_unrolling_stops_each_anchor_at_its_longest_pair(inputs):
    from dynadepth.optimize.objective import unroll_lengths

    window = list(range(3, 12))  # 9 frames, the fast preset's gaps
    local = {f: n for n, f in enumerate(window)}
    lengths = unroll_lengths(window[:-1], local, (1, 2, 4, 6, 8))
    assert lengths == [8, 6, 6, 4, 4, 2, 2, 2]  # frame 3 reaches 11; frame 10 only 11, but L_prior needs 2 steps
    trainer = Trainer(inputs, _config(bf16=False))
    trainer.mlp.double()
    points = torch.randn(len(lengths), 20, 3, dtype=torch.float64, requires_grad=True)
    anchor_t = torch.tensor(window[:-1], dtype=torch.float64)[:, None]
    pruned = trainer.motion.unrolled(points, anchor_t, lengths)
    full = trainer.motion.unrolled(points, anchor_t, [8] * len(lengths))
    assert [s.shape[0] for s in pruned] == [8, 8, 5, 5, 3, 3, 1, 1]  # 34 anchor-steps, not 64
    for step, (mine, whole) in enumerate(zip(pruned, full, strict=True)):
        torch.testing.assert_close(mine, whole[:len(mine)], rtol=0, atol=0, msg=f"step {step + 1}")
    # The same losses, so the same gradients: what is not carried was never scored.
    weight = trainer.mlp.net[0].weight
    mine = torch.autograd.grad(sum(s.square().sum() for s in pruned), [points, weight])
    whole = torch.autograd.grad(sum(s[:len(m)].square().sum() for s, m in zip(full, pruned, strict=True)),
                                [points, weight])
    for a, b in zip(mine, whole, strict=True):
        torch.testing.assert_close(a, b)
    with pytest.raises(ValueError, match="must not increase"):
        trainer.motion.unrolled(points, anchor_t, [2, 4, 2, 2, 2, 2, 2, 2])


def test_a_checkpoint_continues_under_other_run_settings(inputs, tmp_path, caplog):
    import logging

    config = _config()
    straight = Trainer(inputs, config)
    straight.train()
    interrupted = Trainer(inputs, config)
    interrupted.train(checkpoint=tmp_path / "last.pt", stop_after=4)
    # saved more often, on "another" device name for the CPU: where and how, not what, so it continues
    elsewhere = Trainer(inputs, config.replace(checkpoint_minutes=0.5, device="cpu:0"))
    with caplog.at_level(logging.INFO, logger="dynadepth.optimize.trainer"):
        elsewhere.load(tmp_path / "last.pt")
    assert "checkpoint_minutes 3.0 -> 0.5" in caplog.text and "device auto -> cpu:0" in caplog.text
    assert elsewhere.step == 4
    elsewhere.train()
    for a, b in zip(straight.depth_model.state_dict().values(), elsewhere.depth_model.state_dict().values(),
                    strict=True):
        assert torch.equal(a, b)
    with pytest.raises(ValueError, match=r"another config \(alpha differ\)"):
        Trainer(inputs, _config(alpha=0.5)).load(tmp_path / "last.pt")


def test_anchor_holds_moving_regions_at_the_priors_depth_relative_to_their_surroundings(inputs):
    """L_anchor is 0 when the depth is the prior times one factor per frame (whatever the factor), grows
    with a moving region's own change of depth, and its gradient pulls that region back; static pixels
    and the per-frame factor are not pulled."""
    trainer = Trainer(inputs, _config(anchor=1.0, anchor_form="l2"))
    idx = torch.arange(4)
    prior = inputs.prior[idx]
    moving = inputs.dynamic_mask[idx][:, None]
    assert moving.any()

    def term(depth):
        total, count = trainer._anchor_term(idx, depth)
        return total / count

    factors = torch.tensor([0.5, 1.0, 2.0, 3.0]).view(-1, 1, 1, 1)
    assert float(term(prior * factors)) == pytest.approx(0.0, abs=1e-10)
    pushed = lambda d: prior * factors * torch.exp(d * moving)  # noqa: E731  moving regions d farther in log
    assert float(term(pushed(0.5))) == pytest.approx(0.25, rel=1e-4)
    offset = torch.tensor(0.5, requires_grad=True)
    depth = prior * factors * torch.exp(offset * moving)
    depth.retain_grad()
    term(depth).backward()
    assert float(offset.grad) > 0  # descending the gradient brings the region back toward the prior
    assert torch.all(depth.grad[~moving.expand_as(depth)] == 0)
    total = trainer.window_losses(0, True, 0.0)
    assert float(total["anchor"].detach()) == pytest.approx(0.0, abs=1e-8)  # step 0: the model reproduces the prior
    trainer.config = trainer.config.replace(anchor_form="l1")  # a constant pull beyond 2%
    assert float(term(pushed(0.5))) == pytest.approx(np.hypot(0.5, 0.02) - 0.02, rel=1e-4)
    assert float(term(pushed(-1.0))) == pytest.approx(np.hypot(1.0, 0.02) - 0.02, rel=1e-4)


def test_the_observability_gate_anchors_only_unobservable_objects_and_takes_l_prior_off_them(inputs):
    """observability_gate: L_anchor charges a moving pixel by 1 - its observability, and with anchor+prior
    L_prior charges a pixel by its observability."""
    trainer = Trainer(inputs, _config(anchor=1.0, anchor_form="l2", observability_gate="anchor+prior"))
    assert trainer.observable is not None and trainer.observable.shape == inputs.dynamic_mask.shape
    idx = torch.arange(4)
    prior, moving = inputs.prior[idx], inputs.dynamic_mask[idx]
    depth = prior * torch.exp(0.5 * moving[:, None])  # every moving pixel 0.5 farther in log depth
    gate = torch.zeros_like(trainer.observable)
    gate[..., : gate.shape[-1] // 2] = 1.0  # the left half observable
    trainer.observable = gate
    total, count = trainer._anchor_term(idx, depth)
    free = moving & (gate[idx] == 0)
    assert 0 < int(free.sum()) < int(moving.sum())
    assert float(total / count) == pytest.approx(0.25 * float(free.sum() / moving.sum()), rel=1e-4)

    def prior_term(observable) -> float:
        trainer.observable = observable
        trainer.generator.manual_seed(0)
        return float(trainer.window_losses(0, True, 1.0)["prior"].detach())

    ones = torch.ones_like(gate)
    assert prior_term(ones) > 0
    assert prior_term(torch.zeros_like(gate)) == 0.0
    assert 0 < prior_term(gate) < prior_term(ones)


class _Code:
    """Something a pickle would construct by running code."""


def test_a_damaged_or_foreign_checkpoint_is_refused_and_one_cut_off_mid_replace_still_reads(inputs, tmp_path):
    path = tmp_path / "last.pt"
    trainer = Trainer(inputs, _config())
    trainer.train(checkpoint=path, stop_after=2)
    data = bytearray(path.read_bytes())
    good = bytes(data)
    data[len(data) // 2] ^= 0x10  # one flipped bit inside a tensor's bytes: torch alone reads it without a word
    path.write_bytes(bytes(data))
    with pytest.raises(DamagedCheckpoint, match="not those written"):
        Trainer(inputs, _config()).load(path)
    path.write_bytes(good[: len(good) // 3])  # truncated
    with pytest.raises(DamagedCheckpoint):
        Trainer(inputs, _config()).load(path)
    write_checkpoint(path, {"step": 1, "thing": _Code()})  # its digest listed, but it runs code when unpickled
    with pytest.raises(DamagedCheckpoint, match="unreadable"):
        read_checkpoint(path)
    # a stop while the checkpoint was being replaced: the digest file lists the old one and the new one
    path.write_bytes(good)
    (tmp_path / "last.pt.sum").write_text(json.dumps({"blake2b": [file_digest(path), "0" * 16]}))
    resumed = Trainer(inputs, _config())
    resumed.load(path)
    assert resumed.step == 2


def test_a_resume_continues_with_the_checkpoints_threads_whatever_this_start_chose(inputs, tmp_path, monkeypatch):
    from dynadepth.runtime import set_threads

    config = _config(bf16="false", bf16_depth="false")
    set_threads(1)
    straight = Trainer(inputs, config)
    straight.train()
    interrupted = Trainer(inputs, config)
    interrupted.train(checkpoint=tmp_path / "last.pt", stop_after=4)
    assert interrupted.precision.threads == 1
    set_threads(2)  # this start's own choice differs (a busy machine measured another)
    resumed = Trainer(inputs, config)
    assert resumed.precision.threads == 2
    resumed.load(tmp_path / "last.pt")
    assert resumed.precision.threads == 1 and torch.get_num_threads() == 1 and resumed.precision.source == "checkpoint"
    resumed.train()
    for a, b in zip(straight.mlp.state_dict().values(), resumed.mlp.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def test_a_sky_does_not_set_the_scenes_radius(room_folder, clip_inputs):
    """The top eighth of every frame pushed 300x away (a sky dome over the room): the scene-flow MLP's
    centre and radius stay within 10% of the room's (they were set by the sky before: 40x the radius)."""
    import dataclasses

    from dynadepth.optimize.objective import scene_normalizer

    room = clip_inputs(room_folder, (1, 2)).in_memory()
    prior = room.prior.clone()
    prior[:, :, : prior.shape[2] // 8] *= 300.0
    with_sky = dataclasses.replace(room, prior=prior)
    plain, sky = scene_normalizer(room), scene_normalizer(with_sky)
    assert sky.radius == pytest.approx(plain.radius, rel=0.1), (plain.radius, sky.radius)
    shift = float(torch.tensor(sky.centre).sub(torch.tensor(plain.centre)).norm())
    assert shift < 0.1 * plain.radius, (shift, plain.radius)
