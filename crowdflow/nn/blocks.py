"""Small convolutional building blocks shared by the grid CNNs (the SimVP-style baseline, the closure network)."""

from __future__ import annotations

from torch import nn


def conv_block(c_in: int, c_out: int) -> nn.Sequential:
    """[B, c_in, ny, nx] -> [B, c_out, ny, nx]: a 3 x 3 convolution (same size), GroupNorm (4 groups at most), SiLU."""
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1), nn.GroupNorm(min(4, c_out), c_out), nn.SiLU())
