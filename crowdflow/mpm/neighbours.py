"""All pairs of particles closer than a radius, through a cell list: O(N + E) time and memory.

Particles are binned into square bins of side `radius` and sorted by bin; each particle scans its
own bin and the four bins "after" it (half of the 3 x 3 neighbourhood), so every unordered pair
is met once, then both orders are returned. Bins are a dense table when the crowd covers its
bounding box reasonably (bincount + cumsum), or only the occupied bins (sorted keys and
`searchsorted`) when it is sparse over a huge area, so memory stays O(N) either way. Never an
N x N tensor, never a Python loop over particles. Used by the repulsion (eq. 10) and by the
continuous convolutions of NN_eps / NN_k.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

# own bin, then the bins after it in (row, column) order: (0, +1), (+1, -1), (+1, 0), (+1, +1)
_HALF = [(0, 0), (0, 1), (1, -1), (1, 0), (1, 1)]


def _bins(x: torch.Tensor, radius: float):
    """Bin keys [N] (row-major, one empty bin of padding around), row width, number of bins."""
    lo = x.amin(0)  # (min(dim=) with indices enters a parallel region: it stalls on a loaded machine)
    b = ((x - lo) / radius).floor().long()
    width = int(b[:, 0].max()) + 3  # a free column each side: dx = +-1 never wraps a row
    rows = int(b[:, 1].max()) + 3
    return (b[:, 1] + 1) * width + (b[:, 0] + 1), width, width * rows


def _bin_lookup(skey: torch.Tensor, nkey: torch.Tensor, n_bins: int):
    """For neighbour bin keys nkey [N, 5]: (count, first sorted index) of each bin."""
    n = skey.numel()
    if n_bins <= 8 * n + 4096:  # dense table
        counts = torch.bincount(skey, minlength=n_bins)
        starts = torch.cumsum(counts, 0) - counts
        flat = nkey.reshape(-1)
        return counts.index_select(0, flat), starts.index_select(0, flat)
    ukey, counts = torch.unique_consecutive(skey, return_counts=True)  # sparse: occupied bins only
    starts = torch.cumsum(counts, 0) - counts
    flat = nkey.reshape(-1)
    slot = torch.searchsorted(ukey, flat).clamp_max(ukey.numel() - 1)
    found = ukey.index_select(0, slot) == flat
    return torch.where(found, counts.index_select(0, slot), 0), starts.index_select(0, slot)


def block_of_each(block_start: torch.Tensor, total: int) -> torch.Tensor:
    """[total] index of the block each slot belongs to, blocks laid end to end from block_start.

    The same as repeat_interleave(arange(B), counts), as a scatter of block starts and a cumsum:
    empty blocks share their start with the next one and are skipped by the double count.
    (torch's repeat_interleave always enters a parallel region, which stalls on a loaded machine.)
    """
    marks = torch.zeros(total + 1, dtype=torch.long, device=block_start.device)
    marks = marks.index_add(0, block_start, torch.ones_like(block_start))
    return torch.cumsum(marks[:total], 0) - 1


def apart(positions: torch.Tensor, tile: torch.Tensor | None, span: float) -> torch.Tensor:
    """Positions for a neighbour search over the copies of a tiled scene: copy b moved by b * span
    along x, so that no pair joins two copies when span exceeds the copies' width plus the search
    radius ([N, 2]; the positions themselves where tile is None)."""
    if tile is None:
        return positions
    shift = (tile.to(positions.dtype) * span).unsqueeze(-1) * positions.new_tensor([1.0, 0.0])
    return positions.detach() + shift


def tile_span(positions: torch.Tensor, radius: float) -> float:
    """A span for `apart` from the positions themselves: their extent along x plus twice the radius."""
    if positions.shape[0] == 0:
        return 1.0
    x = positions.detach()[:, 0]
    return float(x.max() - x.min()) + 2.0 * float(radius) + 1.0


def neighbour_pairs(positions: torch.Tensor, radius: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Every ordered pair (i, j), i != j, with |x_i - x_j| < radius.

    Args:
        positions: [N, 2] positions (any float dtype, any device); not differentiated through.
        radius: search radius (same units), > 0.

    Returns:
        i, j: [E] long tensors holding both orders of every pair (order otherwise unspecified).
    """
    i, j = neighbour_pairs_once(positions, radius)
    return torch.cat((i, j)), torch.cat((j, i))


def neighbour_pairs_once(positions: torch.Tensor, radius: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Every unordered pair closer than radius, once, as (i, j) in either orientation: [E / 2] each.

    Symmetric interactions compute each pair once and scatter to both ends (half the work).
    """
    x = positions.detach()
    n = x.shape[0]
    dev = x.device
    if n < 2:
        empty = torch.empty(0, dtype=torch.long, device=dev)
        return empty, empty
    radius = float(radius)
    key, width, n_bins = _bins(x, radius)
    skey, order = torch.sort(key)
    offs = torch.tensor([dy * width + dx for dy, dx in _HALF], device=dev)
    nkey = skey.unsqueeze(1) + offs  # [N, 5]
    cnt, first = _bin_lookup(skey, nkey, n_bins)
    total = int(cnt.sum())
    block_start = torch.cumsum(cnt, 0) - cnt
    src = block_of_each(block_start, total)  # the (particle, bin) block of each candidate
    c = first.index_select(0, src) + torch.arange(total, device=dev) - block_start.index_select(0, src)
    per_particle = cnt.reshape(n, len(_HALF)).sum(1)
    a = block_of_each(torch.cumsum(per_particle, 0) - per_particle, total)  # sorted index of the scanner
    xs = x.index_select(0, order)
    x0, x1 = xs[:, 0].contiguous(), xs[:, 1].contiguous()  # one component at a time: 1D gathers
    dx = x0.index_select(0, a) - x0.index_select(0, c)
    dy = x1.index_select(0, a) - x1.index_select(0, c)
    keep = torch.nonzero((c > a) & (dx * dx + dy * dy < radius * radius)).squeeze(1)  # later bins: larger keys
    return order.index_select(0, a.index_select(0, keep)), order.index_select(0, c.index_select(0, keep))


@dataclass(frozen=True)
class PairCache:
    """A Verlet list: every unordered pair (once) within reach * (1 + skin) of the positions it
    was built at.

    While no listed particle has moved more than reach * skin / 2 since, every pair now within
    `reach` is in the list (two people close in by at most reach * skin together), so the list
    can be reused; callers mask pairs by their actual distance. Not differentiated through.

    Attributes:
        i, j: [E] pairs, each once (particle indices of the full state).
        x_ref: [N, 2] positions at build (detached); alive: [N] bool mask at build.
        reach: the radius asked for; skin: extra fraction listed.
    """

    i: torch.Tensor
    j: torch.Tensor
    x_ref: torch.Tensor
    alive: torch.Tensor
    reach: float
    skin: float
    both: torch.Tensor | None = None  # [2 E] cat(i, j): the scatter index of per-pair sums to both ends

    def valid_for(self, x: torch.Tensor, alive: torch.Tensor, reach: float) -> bool:
        if reach != self.reach or alive.shape != self.alive.shape or not torch.equal(alive, self.alive):
            return False
        if not x.shape[0]:
            return True
        # particles not alive do not move (the step keeps their state), so no mask is needed
        d = x.detach() - self.x_ref
        return bool((d * d).sum(-1).amax() < (0.5 * self.skin * reach) ** 2)


def cached_pairs(x: torch.Tensor, alive: torch.Tensor, reach: float, cache: PairCache | None, *,
                 skin: float = 0.2) -> tuple[torch.Tensor, torch.Tensor, PairCache]:
    """Unordered pairs (each once) of alive particles, including every pair closer than reach
    (maybe a few farther), from the cache while it is valid, else from a fresh cell list."""
    if cache is not None and cache.valid_for(x, alive, reach):
        return cache.i, cache.j, cache
    idx = torch.nonzero(alive).squeeze(1)
    i, j = neighbour_pairs_once(x.detach().index_select(0, idx), reach * (1.0 + skin))
    i, j = idx.index_select(0, i), idx.index_select(0, j)
    return i, j, PairCache(i=i, j=j, x_ref=x.detach(), alive=alive, reach=reach, skin=skin, both=torch.cat((i, j)))
