"""Learning-rate schedule: a pure function of the step."""

from __future__ import annotations

import math


def lr_factor(step: int, warmup_steps: int, total_steps: int, final_fraction: float = 1.0) -> float:
    """Multiplier of the base learning rates at ``step``.

    1 during the warm-up; over the joint phase a cosine from 1 down to ``final_fraction`` (1 = constant,
    the paper's schedule). Lowering the rate at the end removes the noise floor that sampled pixels and
    pairs leave in Adam's steps.

    >>> lr_factor(0, 10, 110, 0.1), lr_factor(110, 10, 110, 0.1)
    (1.0, 0.1)
    """
    if step < warmup_steps or total_steps <= warmup_steps:
        return 1.0
    progress = min((step - warmup_steps) / (total_steps - warmup_steps), 1.0)
    return final_fraction + (1.0 - final_fraction) * 0.5 * (1.0 + math.cos(math.pi * progress))
