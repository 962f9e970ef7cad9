"""NN_alpha: the alignment coefficient of the active force, a small CNN on the grid velocity.

docs/METHOD.md step 7 and supp. 1.4 (Toner-Tu's alpha v term, eq. 13): alpha = NN_alpha(v), six
3 x 3 convolutions (stride 1, padding 1), Tanh between layers; the paper's channels are
32-64-128-64-32-1. The force on the grid is alpha_i (m v)_i (momentum per second), so alpha is
a rate (s-1): the output is alpha_max * tanh(out), which starts at 0 (no alignment) and stays
bounded so a rollout cannot blow up through it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass(frozen=True, kw_only=True)
class AlphaNetConfig:
    """Attributes:
        channels: hidden sizes of the first five layers (paper: (32, 64, 128, 64, 32)).
        alpha_max: bound on |alpha| (s-1).
    """

    channels: tuple[int, ...] = (16, 32, 32, 16)
    alpha_max: float = 2.0


class AlphaNet(nn.Module):
    """alpha [ny, nx] (s-1) from the grid velocity."""

    def __init__(self, config: AlphaNetConfig = AlphaNetConfig()) -> None:
        super().__init__()
        self.config = config
        layers: list[nn.Module] = []
        prev = 3  # (u, v) / velocity_scale and the occupied-cell indicator
        for width in config.channels:
            layers += [nn.Conv2d(prev, width, 3, padding=1), nn.Tanh()]
            prev = width
        last = nn.Conv2d(prev, 1, 3, padding=1)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        self.body = nn.Sequential(*layers, last)

    def forward(self, grid_velocity: torch.Tensor, grid_mass: torch.Tensor, *, velocity_scale: float) -> torch.Tensor:
        """Args:
            grid_velocity: [ny, nx, 2] (space units s-1), or a batch [B, ny, nx, 2].
            grid_mass: [ny, nx] (or [B, ny, nx]).
            velocity_scale: typical speed, to make the input dimensionless.

        Returns:
            [ny, nx] alpha (s-1) (or [B, ny, nx]).
        """
        one = grid_velocity.dim() == 3
        occupied = (grid_mass > 1e-6).to(grid_velocity.dtype).unsqueeze(-1)
        x = torch.cat((grid_velocity / velocity_scale, occupied), dim=-1)
        x = (x.unsqueeze(0) if one else x).permute(0, 3, 1, 2)
        out = self.config.alpha_max * torch.tanh(self.body(x)[:, 0])
        return out[0] if one else out


def alignment_force(alpha: torch.Tensor, grid_velocity: torch.Tensor, grid_mass: torch.Tensor) -> torch.Tensor:
    """Toner-Tu alignment alpha (m v) on the grid (eq. 13): [ny, nx, 2] momentum per second."""
    return alpha.unsqueeze(-1) * grid_mass.unsqueeze(-1) * grid_velocity
