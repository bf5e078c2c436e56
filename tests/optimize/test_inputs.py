"""Lazy inputs: bounded caches, the same values and losses as the clip held in memory."""

import pytest
import torch

from dynadepth.config import make_config
from dynadepth.optimize.inputs import FrameStore, PairStore
from dynadepth.optimize.trainer import Trainer


@pytest.fixture(autouse=True)
def _one_thread_count():
    """Trainers compared bit for bit run on the same thread count: measured per trainer (on a busy
    machine the choice is not cached), two trainers could choose differently and sum in another order."""
    from dynadepth.runtime import set_threads

    set_threads(torch.get_num_threads())


@pytest.fixture(scope="module")
def inputs(room_folder, clip_inputs):
    return clip_inputs(room_folder, (1, 2, 4))


def test_the_workspace_loader_is_lazy_and_reads_what_memory_holds(inputs):
    assert inputs.lazy and isinstance(inputs.images, FrameStore)
    memory = inputs.in_memory()
    assert not memory.lazy and isinstance(memory.images, torch.Tensor)
    assert memory.images.shape == inputs.images.shape == (inputs.frames, 3, *inputs.size)
    assert torch.equal(memory.prior[3:5], inputs.prior[torch.tensor([3, 4])])
    assert torch.equal(memory.images[:, 1, ::4, ::3], inputs.images[:, 1, ::4, ::3])
    assert sorted(memory.flows) == sorted(inputs.flows) and len(inputs.valid) == len(memory.valid)
    pair = sorted(inputs.flows)[-1]
    assert torch.equal(memory.flows[pair], inputs.flows[pair]) and torch.equal(memory.valid[pair], inputs.valid[pair])
    assert (0, 3) not in inputs.flows  # gap 3 is not a training gap
    with pytest.raises(KeyError):
        inputs.flows[(0, 3)]


def test_lazy_and_in_memory_inputs_give_bit_equal_losses_and_training(inputs):
    """The store is a cache of the workspace's files: a lazy clip trains exactly as the clip in memory,
    with a cache far smaller than the clip (frames and pairs read again and again)."""
    config = make_config("smoke", gaps=(1, 2, 4), window=5, pairs_per_epoch=30, joint_epochs=1)
    small = inputs.in_memory()
    frame, pair = small.images[0], small.flows[(0, 1)]
    frame_mb = frame.numel() * 4 / 2**20
    pair_mb = (pair.numel() * 4 + small.valid[(0, 1)].numel()) / 2**20
    lazy = type(inputs)(
        **{**inputs.__dict__,
           "images": FrameStore(lambda i: small.images[i].clone(), inputs.frames, (3, *inputs.size), 3 * frame_mb),
           "prior": FrameStore(lambda i: small.prior[i].clone(), inputs.frames, (1, *inputs.size), 3 * frame_mb)})
    lazy.pair_store = PairStore(sorted(small.flows), lambda a, b: (small.flows[(a, b)], small.valid[(a, b)]),
                                4.5 * pair_mb)
    lazy.flows, lazy.valid = lazy.pair_store.flows, lazy.pair_store.valid
    runs = []
    for clip in (small, lazy):
        trainer = Trainer(clip, config)
        with torch.no_grad():
            losses = [trainer.window_losses(s, train_depth=True, beta=1.0) for s in (0, 3, 7)]
        trainer.train()
        runs.append((losses, trainer.history, torch.cat([p.flatten() for p in trainer.depth_model.parameters()])))
    (losses_a, history_a, weights_a), (losses_b, history_b, weights_b) = runs
    for a, b in zip(losses_a, losses_b, strict=True):
        assert all(torch.equal(a[t], b[t]) for t in a)
    assert history_a == history_b and torch.equal(weights_a, weights_b)
    store = lazy.pair_store._cache
    assert store.used <= store.budget and len(store.items) <= 4  # held to its budget: 4 of the clip's pairs
    assert len(lazy.images._cache.items) <= 3


def test_a_cache_keeps_the_most_recently_used_within_its_budget():
    reads = []

    def load(i):
        reads.append(i)
        return torch.full((1, 4, 4), float(i))  # 64 bytes a frame

    store = FrameStore(load, 10, (1, 4, 4), budget_mb=3 * 64 / 2**20)
    assert torch.equal(store[[0, 1, 2]][:, 0, 0, 0], torch.tensor([0.0, 1.0, 2.0]))
    store[0]  # 0 becomes the most recent: 1 is dropped when 3 comes
    store[3]
    store[0], store[2]
    assert reads == [0, 1, 2, 3]
    store[1]
    assert reads == [0, 1, 2, 3, 1]
    assert store[-1][0, 0, 0] == 9.0 and len(store[5:2]) == 0
