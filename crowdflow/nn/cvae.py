"""The stochastic residual of the active force: a conditional VAE on the grid (eq. 14, supp. 1.4).

x is the residual the deterministic model leaves per cell (dimensionless: a velocity change per
frame interval in units of velocity_scale); the condition y is the Toner-Tu terms
(|v|^2 v, grad(div v), laplacian v, (v . grad) v) of the grid velocity, embedded by a small
CNN. The encoder q(z | x, y) gives a latent map (z channels per cell, so any grid size works);
the decoder is a softmax-weighted sum of several decoders D_k(z, y) with weights w_k(y) per
cell (the paper's D0, D1, ... with omega_0, omega_1, ...). Trained with reconstruction + KL
(weight 0.1); at prediction z ~ N(0, I) and the force on the grid is m_i * (velocity_scale / frame interval) * x^.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

from crowdflow.nn.operators import toner_tu_condition


@dataclass(frozen=True, kw_only=True)
class CVAEConfig:
    """Attributes:
        embed: channels of the condition embedding.
        hidden: channels inside the encoder and each decoder.
        latent: latent channels per cell.
        decoders: number of decoders mixed by softmax weights (paper: 4).
        kl_weight: weight of the KL term (paper: 0.1).
    """

    embed: int = 16
    hidden: int = 32
    latent: int = 4
    decoders: int = 4
    kl_weight: float = 0.1


def _conv_block(c_in: int, hidden: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, hidden, 3, padding=1), nn.Tanh(), nn.Conv2d(hidden, hidden, 3, padding=1),
                         nn.Tanh(), nn.Conv2d(hidden, c_out, 3, padding=1))


@dataclass
class CVAEOutput:
    """Attributes:
        recon: [B, ny, nx, 2] decoded residual.
        mu, logvar: [B, latent, ny, nx] posterior parameters (None when sampled from the prior).
    """

    recon: torch.Tensor
    mu: torch.Tensor | None
    logvar: torch.Tensor | None

    def kl(self, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Mean KL(q || N(0, I)) per cell (over occupied cells where mask [B, ny, nx] is given)."""
        if self.mu is None:
            return self.recon.new_zeros(())
        kl = 0.5 * (self.mu**2 + self.logvar.exp() - 1.0 - self.logvar).sum(1)  # [B, ny, nx]
        if mask is None:
            return kl.mean()
        return (kl * mask).sum() / mask.sum().clamp(min=1.0)


class ResidualCVAE(nn.Module):
    """Conditional VAE of the residual active force on the grid."""

    def __init__(self, config: CVAEConfig = CVAEConfig()) -> None:
        super().__init__()
        self.config = config
        self.embed = nn.Sequential(nn.Conv2d(8 + 1, config.embed, 3, padding=1), nn.Tanh(),
                                   nn.Conv2d(config.embed, config.embed, 3, padding=1), nn.Tanh())
        self.encoder = _conv_block(2 + config.embed, config.hidden, 2 * config.latent)
        # The K decoders D_k as one grouped convolution stack (groups = K): the same K independent
        # networks, evaluated in three convolutions instead of 3 K.
        k, c_in, h = config.decoders, config.latent + config.embed, config.hidden
        self.decoders = nn.Sequential(nn.Conv2d(k * c_in, k * h, 3, padding=1, groups=k), nn.Tanh(),
                                      nn.Conv2d(k * h, k * h, 3, padding=1, groups=k), nn.Tanh(),
                                      nn.Conv2d(k * h, k * 2, 3, padding=1, groups=k))
        nn.init.zeros_(self.decoders[-1].weight)  # an untrained residual is no force, not random forcing
        nn.init.zeros_(self.decoders[-1].bias)
        self.mix = nn.Conv2d(config.embed, config.decoders, 3, padding=1)
        # Channels-last weights (loading a checkpoint copies into them, keeping the layout): oneDNN's grouped
        # convolutions are much faster so on CPU; one torch thread, a training batch's forward and backward
        # (16 grids of 14 x 14) 32.2 -> 21.9 ms, a prior sample on the 11 x 11 bench grid 1.01 -> 0.78 ms (0.57 ms
        # since `toner_tu_condition` writes its derivatives out).
        self.to(memory_format=torch.channels_last)

    @property
    def inert(self) -> bool:
        """True while the decoders' output layer is all zeros (as initialised): every sample is exactly 0."""
        last = self.decoders[-1]
        return not (bool(last.weight.detach().any()) or bool(last.bias.detach().any()))

    def condition(self, grid_velocity: torch.Tensor, grid_mass: torch.Tensor, velocity_scale: float) -> torch.Tensor:
        """[B, embed, ny, nx] embedded condition of [B, ny, nx, 2] velocities ([B, ny, nx] mass)."""
        v = grid_velocity / velocity_scale
        occupied = (grid_mass > 1e-6).to(v.dtype).unsqueeze(-1)
        y = torch.cat((toner_tu_condition(v, 1.0), occupied), dim=-1).permute(0, 3, 1, 2)
        return self.embed(y)

    def decode(self, z: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """Softmax-weighted sum of the decoders: [B, ny, nx, 2]."""
        zc = torch.cat((z, cond), dim=1)
        k = self.config.decoders
        b, _, ny, nx = zc.shape
        # Every decoder reads the same input, so the first grouped convolution of its K copies is one plain
        # convolution with the same weights ([K h, c_in, 3, 3] either way): no K-fold copy of the input.
        first = self.decoders[0]
        h = torch.nn.functional.conv2d(zc, first.weight, first.bias, padding=first.padding)
        outs = self.decoders[1:](h).reshape(b, k, 2, ny, nx)  # x^_k of every decoder
        w = torch.softmax(self.mix(cond), dim=1).unsqueeze(2)  # [B, K, 1, ny, nx]
        return (w * outs).sum(1).permute(0, 2, 3, 1)

    def forward(self, residual: torch.Tensor, grid_velocity: torch.Tensor, grid_mass: torch.Tensor, *,
                velocity_scale: float, generator: torch.Generator | None = None) -> CVAEOutput:
        """Encode a residual [B, ny, nx, 2] (dimensionless) and decode it (reparameterised)."""
        cond = self.condition(grid_velocity, grid_mass, velocity_scale)
        stats = self.encoder(torch.cat((residual.permute(0, 3, 1, 2), cond), dim=1))
        mu, logvar = stats.chunk(2, dim=1)
        logvar = logvar.clamp(-10.0, 10.0)
        eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)
        z = mu + eps * (0.5 * logvar).exp()
        return CVAEOutput(recon=self.decode(z, cond), mu=mu, logvar=logvar)

    def sample(self, grid_velocity: torch.Tensor, grid_mass: torch.Tensor, *, velocity_scale: float,
               generator: torch.Generator | Sequence[torch.Generator] | None = None) -> torch.Tensor:
        """A residual drawn from the prior, z ~ N(0, I): [B, ny, nx, 2] (dimensionless).

        generator: one random source for the batch, or B of them (entry b draws its z from the
        b-th: a batch of independent runs draws what each run alone would).
        """
        cond = self.condition(grid_velocity, grid_mass, velocity_scale)
        b, _, ny, nx = cond.shape
        like = dict(dtype=cond.dtype, device=cond.device)
        if isinstance(generator, Sequence):
            if len(generator) != b:
                raise ValueError(f"{len(generator)} generators for a batch of {b}")
            z = torch.cat([torch.randn((1, self.config.latent, ny, nx), generator=g, **like) for g in generator])
        else:
            z = torch.randn((b, self.config.latent, ny, nx), generator=generator, **like)
        return self.decode(z, cond)


def residual_force(residual: torch.Tensor, grid_mass: torch.Tensor, rate: float) -> torch.Tensor:
    """The residual as a grid force m_i * rate * x^ ([ny, nx, 2] momentum per second), where
    rate = velocity_scale / frame interval turns the dimensionless x^ into an acceleration."""
    return grid_mass.unsqueeze(-1) * rate * residual
