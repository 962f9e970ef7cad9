"""Continuous convolution over particle neighbourhoods, in plain torch.

A filter is a K x K grid of weight matrices over the relative position of a neighbour,
d = (x_j - x_i) / radius in the unit ball (Ummenhofer et al. 2020, the CConv of CrowdMPM's
NN_eps and NN_k, supp. 1.3). Each ordered neighbour pair (i, j) within the radius adds

    out_i += window(|d|) * sum_c b_c(d) W[c] f_j,      window(r) = (1 - r^2)^3,

where b_c are the bilinear weights of d among the K x K filter cells (the filter spans the
square [-1, 1]^2 around i). The pairs come from a cell list
(`crowdflow.mpm.neighbours.neighbour_pairs`), never from a particles x particles tensor.

Cost: the pairs' geometry is computed once per step (`pair_stencil`) and shared by every
layer and by NN_eps and NN_k, as a neighbour table: each particle's neighbours j in M slots
(M the largest neighbour count) and the dense basis B [N, K*K, M] of window * bilinear weight of
each neighbour in each filter cell. A layer gathers the neighbours' features [N, M, C_in], sums
them into the filter cells with one batched matmul B @ F -> [N, K*K, C_in], then one matmul
[N, K*K*C_in] @ [K*K*C_in, C_out]: O(N M (K*K + C_in)) per layer, with no [pairs, 4, C_in]
intermediate (on CPU about half the time of scattering the pairs' corners per layer).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import torch
from torch import nn


SPARSE_MIN = 500  # particles: from here a forward without gradients convolves through a CSR matrix (below, building
#   it costs more than the batched matmul it saves: the learned step at N = 75 took 4.0 ms against 2.7-2.8)


def window(r2: torch.Tensor) -> torch.Tensor:
    """Smooth radial window (1 - r^2)^3 of squared normalised distances, 0 outside the ball."""
    return torch.clamp(1.0 - r2, min=0.0) ** 3


def bilinear_cells(d: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinear interpolation of relative positions among a K x K filter grid over [-1, 1]^2.

    Args:
        d: [E, 2] normalised relative positions (x, y), |d| <= 1.
        k: filter cells per axis.

    Returns:
        cell: [E, 4] long, flat filter cell index (row y * k + column x).
        weight: [E, 4] bilinear weights (sum to 1).
    """
    # Cell centres at -1 + (c + 0.5) * 2 / k; position in cell units u in [-0.5, k - 0.5].
    u = ((d + 1.0) * (k / 2.0) - 0.5).clamp(0.0, k - 1.0)
    lo = torch.floor(u).clamp(max=k - 2 if k > 1 else 0)
    t = u - lo
    lo = lo.long()
    hi = (lo + 1).clamp(max=k - 1)
    x0, y0 = lo[:, 0], lo[:, 1]
    x1, y1 = hi[:, 0], hi[:, 1]
    tx, ty = t[:, 0], t[:, 1]
    cell = torch.stack((y0 * k + x0, y0 * k + x1, y1 * k + x0, y1 * k + x1), dim=-1)
    weight = torch.stack(((1 - ty) * (1 - tx), (1 - ty) * tx, ty * (1 - tx), ty * tx), dim=-1)
    return cell, weight


@dataclass(frozen=True)
class PairStencil:
    """The geometry of one neighbourhood, shared by every layer (and every network) that convolves over it.

    Attributes:
        i, j: [E] receiving and sending particle of each ordered pair.
        slots: [E * 4] flat (receiver, filter cell) index i * K^2 + c of each bilinear corner.
        coef: [E, 4, 1] window(|d|) * bilinear weight of each corner.
        density: [N] sum of the window over each particle's neighbours (a smooth neighbour count).
        n: number of particles; kernel: filter cells per axis.
        table: [N, M] long, the neighbours j of each particle in slots (N in empty slots).
        basis: [N, K*K, M] window * bilinear weight of each slot's neighbour in each filter cell.
        sparse: without gradients, the same weights as a CSR matrix [N*K*K, N] (row i*K*K + c, column j; no
            table or basis then), and cell_sum [N, K*K, 1] its row sums (for `relative`).
    """

    i: torch.Tensor
    j: torch.Tensor
    slots: torch.Tensor
    coef: torch.Tensor
    density: torch.Tensor
    n: int
    kernel: int
    table: torch.Tensor | None = None
    basis: torch.Tensor | None = None
    sparse: torch.Tensor | None = None
    cell_sum: torch.Tensor | None = None


def neighbour_table(i: torch.Tensor, j: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Slots of the pairs by receiver: (slot [E] of each pair in its receiver's row, table [N, M]
    of senders with N in empty slots, M the largest neighbour count)."""
    e = i.shape[0]
    count = torch.bincount(i, minlength=n)
    m = int(count.max()) if n and e else 0
    order = torch.argsort(i, stable=True)
    first = torch.cumsum(count, 0) - count
    slot = torch.empty_like(i)
    slot[order] = torch.arange(e, device=i.device) - first.index_select(0, i.index_select(0, order))
    table = torch.full((n, m), n, dtype=torch.long, device=i.device)
    table[i, slot] = j
    return slot, table, m


def pair_stencil(positions: torch.Tensor, pairs: tuple[torch.Tensor, torch.Tensor], radius: float, *,
                 kernel: int = 4) -> PairStencil:
    """Relative positions of the pairs in the ball of `radius`, their window and filter cells, once."""
    i, j = pairs
    d = (positions[j] - positions[i]) / radius  # [E, 2]
    win = window((d * d).sum(-1))  # [E]
    cell, bw = bilinear_cells(d, kernel)  # [E, 4]
    n = positions.shape[0]
    kk = kernel * kernel
    density = positions.new_zeros(n).index_add(0, i, win)
    coef = bw * win.unsqueeze(-1)  # [E, 4]
    slots = (i.unsqueeze(-1) * kk + cell).reshape(-1)
    if not torch.is_grad_enabled() and positions.device.type == "cpu" and n >= SPARSE_MIN and kernel >= 2:
        return _sparse_stencil(i, j, slots, coef, density, n, kernel)
    slot, table, m = neighbour_table(i, j, n)
    where = ((i * kk).unsqueeze(-1) + cell) * m + slot.unsqueeze(-1)  # [E, 4] into [N, K*K, M]
    basis = coef.new_zeros(n * kk * m).index_add(0, where.reshape(-1), coef.reshape(-1)).reshape(n, kk, m)
    return PairStencil(i=i, j=j, slots=slots, coef=coef.unsqueeze(-1), density=density, n=n, kernel=kernel,
                       table=table, basis=basis)


def _sparse_stencil(i, j, slots, coef, density, n: int, kernel: int) -> PairStencil:
    """The stencil of a forward without gradients (rollouts for eval, predict and the output map's fit): the
    weights as one CSR matrix, sorted by (receiver, filter cell). On CPU, one torch thread, 6,000 particles of 23
    neighbours: a layer's gather 1.5-3.5 ms against the neighbour table's 4.5-11 ms, built in 8 ms (the table
    and dense basis it replaces cost more); the same sums to float rounding (`tests/test_nn.py`)."""
    rows = n * kernel * kernel
    senders = j.unsqueeze(-1).expand(-1, 4).reshape(-1)  # (repeat_interleave stalls on a loaded machine)
    # CSR wants each row's columns sorted and distinct: sorted by (row, column); distinct as they are, since a pair
    # is listed once and its 4 corners are 4 cells (`bilinear_cells` with kernel >= 2, which `pair_stencil` asks)
    key, order = torch.sort(slots * n + senders)
    summed = coef.reshape(-1).index_select(0, order)
    slot_rows = torch.div(key, n, rounding_mode="floor")
    crow = torch.zeros(rows + 1, dtype=torch.long, device=slots.device)
    crow[1:] = torch.cumsum(torch.bincount(slot_rows, minlength=rows), 0)
    cols = key - slot_rows * n
    vals = coef.reshape(-1)
    with warnings.catch_warnings():  # "sparse CSR support is in beta": its matmul is all this uses
        warnings.simplefilter("ignore", UserWarning)
        sparse = torch.sparse_csr_tensor(crow, cols, summed, (rows, n), check_invariants=False)
    cell_sum = vals.new_zeros(rows).index_add(0, slots, vals).reshape(n, kernel * kernel, 1)
    return PairStencil(i=i, j=j, slots=slots, coef=coef.unsqueeze(-1), density=density, n=n, kernel=kernel,
                       sparse=sparse, cell_sum=cell_sum)


class _GatherRows(torch.autograd.Function):
    """source[table] ([R, C], [N, M] long -> [N, M, C]) by index_select, its gradient by the accumulating
    index_put advanced indexing uses: on CPU, one torch thread, 3,000 particles of 24 neighbours and 32 channels,
    forward and backward 2.3-2.4 ms against 3.4 ms for `source[table]` (forward alone 0.33 against 1.45 ms), the
    same gradient to the bit (`tests/test_nn.py`)."""

    @staticmethod
    def forward(ctx, source: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(table)
        ctx.rows = source.shape[0]
        return source.index_select(0, table.reshape(-1)).reshape(*table.shape, source.shape[1])

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        (table,) = ctx.saved_tensors
        out = grad.new_zeros((ctx.rows, grad.shape[-1]))
        return out.index_put_((table,), grad, accumulate=True), None


def gather_rows(source: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    """[R, C] rows at a [N, M] table of row indices: [N, M, C] (`source[table]`, faster; see `_GatherRows`)."""
    return _GatherRows.apply(source, table)


def gather_cells(features: torch.Tensor, stencil: PairStencil, *, relative: bool = False) -> torch.Tensor:
    """[N, C] features f_j -> [N, K*K, C] sum over each particle's neighbours of their bilinear weight in each
    filter cell times f_j (or f_j - f_i where `relative`): the part of a layer before its weights, of any C."""
    kk, c = stencil.kernel * stencil.kernel, features.shape[1]
    if stencil.sparse is not None:  # no gradients: one sparse matmul per layer
        gathered = (stencil.sparse @ features).reshape(stencil.n, kk, c)
        if relative:
            gathered = gathered - stencil.cell_sum * features.unsqueeze(1)
    elif stencil.basis is not None:  # the neighbour table: one batched matmul per layer
        padded = torch.cat((features, features.new_zeros((1, c))))
        near = gather_rows(padded, stencil.table)  # [N, M, C]
        gathered = torch.bmm(stencil.basis, near)  # [N, K*K, C]
        if relative:  # sum_j b (f_j - f_i) = B F - (sum_j b) f_i
            gathered = gathered - stencil.basis.sum(-1, keepdim=True) * features.unsqueeze(1)
    else:  # over the pairs' corners (a stencil without table or basis: the reference the tests hold the others to)
        i, j = stencil.i, stencil.j
        fj = features[j] - features[i] if relative else features[j]
        contrib = stencil.coef * fj.unsqueeze(1)  # [E, 4, C]
        gathered = features.new_zeros((stencil.n * kk, c)).index_add(0, stencil.slots, contrib.reshape(-1, c))
    return gathered.reshape(stencil.n, kk, c)


class ContConv(nn.Module):
    """One continuous convolution layer.

    Args:
        in_channels, out_channels: feature sizes.
        kernel: filter cells per axis (4 in the paper).
        bias: add a learned bias per output channel.
    """

    def __init__(self, in_channels: int, out_channels: int, *, kernel: int = 4, bias: bool = True) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel = kernel
        self.weight = nn.Parameter(torch.empty(kernel * kernel * in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        nn.init.normal_(self.weight, std=1.0 / math.sqrt(kernel * kernel * in_channels))

    def forward(self, features: torch.Tensor, positions: torch.Tensor | None = None,
                pairs: tuple[torch.Tensor, torch.Tensor] | None = None, radius: float | None = None,
                normaliser: torch.Tensor | None = None, relative: bool = False, *,
                stencil: PairStencil | None = None) -> torch.Tensor:
        """Convolve neighbour features.

        Args:
            features: [N, C_in] per-particle features f_j.
            positions: [N, 2] particle positions (space units) (or pass `stencil`).
            pairs: (i [E], j [E]) ordered neighbour pairs within `radius` (i receives from j).
            radius: the ball radius (space units).
            normaliser: optional [N] divisor per receiving particle (e.g. its window sum + 1).
            relative: convolve f_j - f_i (the neighbours' features relative to the receiver).
            stencil: the pairs' geometry computed once by `pair_stencil` (then positions, pairs
                and radius are not needed).

        Returns:
            [N, C_out].
        """
        if stencil is None:
            stencil = pair_stencil(positions, pairs, radius, kernel=self.kernel)
        gathered = gather_cells(features, stencil, relative=relative)
        out = gathered.reshape(stencil.n, self.kernel * self.kernel * self.in_channels) @ self.weight
        if normaliser is not None:
            out = out / normaliser.unsqueeze(-1)
        if self.bias is not None:
            out = out + self.bias
        return out

