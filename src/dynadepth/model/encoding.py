"""Positional encoding of the paper (Sec. 4): xi(x) = [sin(pi x), cos(pi x), ..., sin(N pi x), cos(N pi x)].

Note the frequencies are pi, 2 pi, ..., N pi (linear), as the paper writes it, not NeRF's powers of two.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


def positional_encoding(x: Tensor, frequencies: int = 16) -> Tensor:
    """Encode each input channel with ``frequencies`` sine/cosine pairs.

    Args:
        x: (..., C) inputs of order 1 (normalised world points and time).
        frequencies: N.

    Returns:
        (..., C * 2 * N), per channel [sin(pi x), cos(pi x), sin(2 pi x), cos(2 pi x), ...].
    """
    k = torch.arange(1, frequencies + 1, dtype=x.dtype, device=x.device) * math.pi  # (N,)
    angles = x.unsqueeze(-1) * k  # (..., C, N)
    pairs = torch.stack([torch.sin(angles), torch.cos(angles)], dim=-1)  # (..., C, N, 2)
    return pairs.flatten(-3)
