import itertools

import pytest

from dynadepth.optimize.schedule import lr_factor


def test_constant_during_warmup_and_with_fraction_one():
    assert all(lr_factor(s, 10, 100, 0.1) == 1.0 for s in range(10))
    assert all(lr_factor(s, 10, 100, 1.0) == 1.0 for s in range(120))


def test_cosine_decay_over_the_joint_phase():
    assert lr_factor(10, 10, 110, 0.1) == pytest.approx(1.0)
    assert lr_factor(60, 10, 110, 0.1) == pytest.approx(0.55)  # half way: midpoint of 1 and 0.1
    assert lr_factor(110, 10, 110, 0.1) == pytest.approx(0.1)
    values = [lr_factor(s, 10, 110, 0.1) for s in range(10, 111)]
    assert all(a >= b for a, b in itertools.pairwise(values))
