"""NN_eps and NN_k: per-particle material parameters from the motion of each person and its neighbours.

docs/METHOD.md step 1 and eq. 12: k_p = NN_k(x_p, v_p, N_p), eps_p = NN_eps(x_p, v_p, N_p), with the
output scaling eps_p = eps0 (1 + 0.8 tanh(out)) so a parameter stays within 20 %..180 % of its
base value. Both networks share one architecture (supp. fig. 8): at each layer a continuous
convolution over the neighbours (the relative motion of the neighbourhood) plus a dense
per-particle branch (the person's own motion), ReLU, residual connections where the sizes
agree. The paper's channels are 32-64-128-256-1; smaller ones are the default here (the
output is one scalar per person and the inputs are four numbers).

Inputs are made dimensionless: velocities divided by `velocity_scale` (a typical speed of the
data, space units s-1), positions by the ball radius.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from crowdflow.nn.contconv import ContConv, PairStencil, gather_cells, pair_stencil


@dataclass(frozen=True, kw_only=True)
class ParticleNetConfig:
    """Architecture of NN_eps / NN_k.

    Attributes:
        channels: hidden sizes per layer (paper: (32, 64, 128, 256)).
        kernel: continuous-convolution filter cells per axis (paper: 4).
        radius_factor: neighbourhood ball radius in particle radii (paper: 10; 6 here: a dense
            crowd has ~3x fewer pairs, the continuous convolution is ~3x cheaper).
        output_range: the 0.8 of eps0 (1 + 0.8 tanh(.)).
    """

    channels: tuple[int, ...] = (16, 32, 32)
    kernel: int = 4
    radius_factor: float = 6.0
    output_range: float = 0.8


def particle_features(velocity: torch.Tensor, velocity_scale: float) -> torch.Tensor:
    """[N, 3] per-particle input: (u, v) / scale and the speed / scale."""
    vn = velocity / velocity_scale
    return torch.cat((vn, vn.norm(dim=-1, keepdim=True)), dim=-1)


class ParticleParameterNet(nn.Module):
    """A learned per-particle scale factor in (1 - range, 1 + range), e.g. for eps or k.

    Args:
        config: the architecture.
    """

    def __init__(self, config: ParticleNetConfig = ParticleNetConfig()) -> None:
        super().__init__()
        self.config = config
        convs, denses = [], []
        prev = 4  # (u, v, |v|) / velocity_scale and log(1 + neighbour window sum)
        for width in config.channels:
            convs.append(ContConv(prev, width, kernel=config.kernel))
            denses.append(nn.Linear(prev, width))
            prev = width
        self.convs = nn.ModuleList(convs)
        self.denses = nn.ModuleList(denses)
        self.head = nn.Linear(prev, 1)
        nn.init.zeros_(self.head.weight)  # start at the base value: factor 1
        nn.init.zeros_(self.head.bias)

    def forward(self, *, positions: torch.Tensor, velocity: torch.Tensor,
                pairs: tuple[torch.Tensor, torch.Tensor] | None = None, particle_radius: float,
                velocity_scale: float, stencil: PairStencil | None = None) -> torch.Tensor:
        """Per-particle factor 1 + range * tanh(NN(x, v, N)).

        Args:
            positions: [N, 2] (space units).
            velocity: [N, 2] (space units s-1).
            pairs: (i, j) ordered neighbour pairs within radius_factor * particle_radius.
            particle_radius: r_p (space units).
            velocity_scale: typical speed (space units s-1) to make inputs dimensionless.
            stencil: the pairs' geometry over the ball radius_factor * r_p, if already computed
                (`pair_stencil`, shared with the other network); else built from `pairs`.

        Returns:
            [N] factor in (1 - range, 1 + range).
        """
        if stencil is None:
            stencil = pair_stencil(positions, pairs, self.config.radius_factor * particle_radius,
                                   kernel=self.config.kernel)
        norm = 1.0 + stencil.density  # average over the neighbourhood: the same scale sparse or packed
        h = net_inputs(velocity, velocity_scale, stencil)
        for layer, (conv, dense) in enumerate(zip(self.convs, self.denses)):
            # First layer: the neighbours' motion relative to the person (local deformation rate).
            out = torch.relu(conv(h, normaliser=norm, relative=layer == 0, stencil=stencil) + dense(h))
            h = out + h if out.shape == h.shape else out  # residual where the sizes agree
        return 1.0 + self.config.output_range * torch.tanh(self.head(h).squeeze(-1))


def net_inputs(velocity: torch.Tensor, velocity_scale: float, stencil: PairStencil) -> torch.Tensor:
    """[N, 4] the networks' input: (u, v, |v|) / scale and log(1 + the neighbourhood's window sum)."""
    return torch.cat((particle_features(velocity, velocity_scale), torch.log1p(stencil.density).unsqueeze(-1)),
                     dim=-1)


def same_architecture(a: ParticleParameterNet, b: ParticleParameterNet) -> bool:
    """Whether `forward_both` can run a and b as one network (the same config, hence one stencil)."""
    return a.config == b.config


def forward_both(a: ParticleParameterNet, b: ParticleParameterNet, *, velocity: torch.Tensor,
                 velocity_scale: float, stencil: PairStencil) -> tuple[torch.Tensor, torch.Tensor]:
    """`a(...)` and `b(...)` of two networks of one architecture over one stencil, as one network of both widths.

    NN_eps and NN_k see the same input over the same neighbourhood, so each layer gathers the neighbours'
    features of both at once (one sparse or batched matmul over 2 C channels) and applies both weight sets
    in one batched matmul [2, N, K*K*C] @ [2, K*K*C, C_out]: half the kernel launches, which are most of the
    networks' cost at small N (the learned step at N = 75). The same sums as two calls, to float rounding.

    Returns:
        ([N], [N]) the two factors.
    """
    norm = (1.0 + stencil.density).unsqueeze(-1)
    h0 = net_inputs(velocity, velocity_scale, stencil)
    n, kk = h0.shape[0], a.config.kernel * a.config.kernel
    h = None  # [2, N, C] once the two networks' features differ (after the first layer)
    for ca, da, cb, db in zip(a.convs, a.denses, b.convs, b.denses):
        if h is None:  # one input for both: one gather, the two weight sets side by side
            g = gather_cells(h0, stencil, relative=True).reshape(n, -1)  # the first layer: relative motion
            conv = (g @ torch.cat((ca.weight, cb.weight), 1)).reshape(n, 2, -1).transpose(0, 1)
            dense = (h0 @ torch.cat((da.weight, db.weight)).T).reshape(n, 2, -1).transpose(0, 1)
        else:
            c = h.shape[-1]
            both = h.transpose(0, 1).reshape(n, 2 * c)  # [N, 2C]: a's channels, then b's
            g = gather_cells(both, stencil)  # [N, K*K, 2C]
            g = g.reshape(n, kk, 2, c).permute(2, 0, 1, 3).reshape(2, n, kk * c)
            conv = torch.bmm(g, torch.stack((ca.weight, cb.weight)))
            dense = torch.bmm(h, torch.stack((da.weight, db.weight)).transpose(1, 2))
        out = conv / norm + torch.stack((_bias(ca, conv), _bias(cb, conv))).unsqueeze(1) + dense
        out = torch.relu(out + torch.stack((da.bias, db.bias)).unsqueeze(1))
        prev = h0.expand(2, *h0.shape) if h is None else h
        h = out + prev if out.shape == prev.shape else out  # residual where the sizes agree
    head = torch.bmm(h, torch.stack((a.head.weight, b.head.weight)).transpose(1, 2)).squeeze(-1)
    head = head + torch.stack((a.head.bias, b.head.bias))
    fa, fb = 1.0 + a.config.output_range * torch.tanh(head[0]), 1.0 + b.config.output_range * torch.tanh(head[1])
    return fa, fb


def _bias(conv: ContConv, like: torch.Tensor) -> torch.Tensor:
    return conv.bias if conv.bias is not None else like.new_zeros(conv.out_channels)
