"""All pairs of particles closer than a radius, through a cell list: O(N + E) time and memory.

Particles are binned into square bins of side `radius`, sorted by bin; each particle scans the
3 x 3 bins around its own. Only occupied bins exist (sorted keys and `searchsorted`), so a sparse
crowd over a huge area costs no more than a dense one. Never an N x N tensor, never a Python loop
over particles. Used by the repulsion (eq. 10) and by the continuous convolutions of NN_eps / NN_k.
"""

from __future__ import annotations

import torch

_OFFSETS = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)]


def neighbour_pairs(positions: torch.Tensor, radius: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Every ordered pair (i, j), i != j, with |x_i - x_j| < radius.

    Args:
        positions: [N, 2] positions (any float dtype, any device); not differentiated through.
        radius: search radius (same units), > 0.

    Returns:
        i, j: [E] long tensors, both orders of every pair, sorted by i's bin (not by i).
    """
    x = positions.detach()
    n = x.shape[0]
    dev = x.device
    if n < 2:
        empty = torch.empty(0, dtype=torch.long, device=dev)
        return empty, empty
    radius = float(radius)
    lo = x.min(dim=0).values
    b = ((x - lo) / radius).floor().long()  # [N, 2] bin (bx, by), >= 0
    width = int(b[:, 0].max()) + 3  # one free column each side so dx = +-1 never wraps a row
    key = (b[:, 1] + 1) * width + (b[:, 0] + 1)
    skey, order = torch.sort(key)
    ukey, counts = torch.unique_consecutive(skey, return_counts=True)
    starts = torch.cumsum(counts, 0) - counts
    offs = torch.tensor([dy * width + dx for dy, dx in _OFFSETS], device=dev)
    nkey = skey.unsqueeze(1) + offs  # [N, 9] neighbour bins of each (sorted) particle
    slot = torch.searchsorted(ukey, nkey).clamp_max(ukey.numel() - 1)
    found = ukey[slot] == nkey
    cnt = torch.where(found, counts[slot], 0).reshape(-1)  # [N * 9]
    first = starts[slot].reshape(-1)
    total = int(cnt.sum())
    src = torch.repeat_interleave(torch.arange(n * 9, device=dev), cnt, output_size=total)
    block_start = torch.cumsum(cnt, 0) - cnt
    within = torch.arange(total, device=dev) - block_start[src]
    a = src // 9  # sorted index of the scanning particle
    c = first[src] + within  # sorted index of the candidate
    i, j = order[a], order[c]
    d2 = ((x[i] - x[j]) ** 2).sum(-1)
    keep = (d2 < radius * radius) & (i != j)
    return i[keep], j[keep]
