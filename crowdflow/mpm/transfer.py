"""Particle <-> grid transfers with quadratic B-splines: the one place P2G and G2P are written.

Used by the `grid` stage (every pixel a particle) and by the CrowdMPM engine (every person a
particle). Each particle touches only the 3 x 3 nodes around it, so a transfer costs
O(particles + cells): scatter with `index_add`, gather with indexing; never a particles x cells
tensor.

Quadratic B-spline in node units (taichi mpm88): with fx the particle position in node units
and base = floor(fx - 0.5), frac = fx - base in [0.5, 1.5),
    w0 = 0.5 (1.5 - frac)^2,  w1 = 0.75 - (frac - 1)^2,  w2 = 0.5 (frac - 0.5)^2.
The weights sum to 1 and reproduce linear functions exactly (sum w (x_i - x_p) = 0).
Nodes outside the grid are clamped to the edge node, so mass and momentum are conserved.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from crowdflow.io.grid import GridSpec


def bspline_1d(fx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Quadratic B-spline weights of positions in node units.

    Args:
        fx: [N] positions in node units (node i at fx = i).

    Returns:
        base: [N] long, index of the first of the three nodes.
        w: [N, 3] weights (sum to 1).
        offset: [N, 3] node position minus particle position, in node units.
    """
    base = torch.floor(fx - 0.5)
    frac = fx - base
    w = torch.stack(
        (0.5 * (1.5 - frac) ** 2, 0.75 - (frac - 1.0) ** 2, 0.5 * (frac - 0.5) ** 2), dim=-1
    )
    k = torch.arange(3, dtype=fx.dtype, device=fx.device)
    offset = k - frac.unsqueeze(-1)
    return base.long(), w, offset


SMALL_N = 2048  # below this many particles, the transfers are batched matrix products (fewer kernel launches)

# with g = position / dx - 1 in node units and r = g - floor(g) in [0, 1), the three weights are
# w_k = a_k (r - knot_k)^2 + b_k (= 0.5 (1.5 - frac)^2, 0.75 - (frac - 1)^2, 0.5 (frac - 0.5)^2 with
# frac = r + 0.5) and node k lies at (k - 0.5 - r) dx from the particle
_KNOTS = (1.0, 0.5, 0.0)
_A, _B = (0.5, -1.0, 0.5), (0.0, 0.75, 0.0)
_NODES = (-0.5, 0.5, 1.5)


@dataclass(frozen=True)
class Stencil:
    """The 3 x 3 nodes of each particle and their weights.

    Node (j, i) of the 3 x 3 (row j along y, column i along x) is entry 3 j + i of the last axis.

    Attributes:
        index: [N, 9] long, flat node index j * nx + i (clamped into the grid).
        weight: [N, 9] B-spline weight w_ip = wy_j wx_i.
        ox, oy: [N, 3] x_i - x_p along x (per column i) and y (per row j), in space units.
        n_cells: number of grid nodes.
        basis: [N, 3, 9] rows w, w ox, w oy (the APIC moments) for small N (`SMALL_N`), else None:
            P2G and G2P are then one batched matrix product each.
        ofx, ofy: [N, 9] contiguous x_i - x_p per node for large N (else None): torch's CPU kernels on
            [N, 3, 1] x [N, 1, 3] broadcasts are 2x slower than on two contiguous [N, 9] tensors.
    """

    index: torch.Tensor
    weight: torch.Tensor
    ox: torch.Tensor
    oy: torch.Tensor
    n_cells: int
    basis: torch.Tensor | None = None
    ofx: torch.Tensor | None = None
    ofy: torch.Tensor | None = None

    @property
    def offset(self) -> torch.Tensor:
        """[N, 9, 2] x_i - x_p in space units (x, y), materialised on demand."""
        n = self.ox.shape[0]
        return torch.stack((self.ox.unsqueeze(-2).expand(n, 3, 3), self.oy.unsqueeze(-1).expand(n, 3, 3)),
                           dim=-1).reshape(n, 9, 2)


def _knots(like: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """(knots, a, b, node offsets) as [3] tensors of like's dtype and device, and arange(3) (long)."""
    key = (like.dtype, like.device)
    out = _KNOT_CACHE.get(key)
    if out is None:
        out = tuple(torch.tensor(v, dtype=like.dtype, device=like.device) for v in (_KNOTS, _A, _B, _NODES))
        out = out + (torch.arange(3, device=like.device),)
        _KNOT_CACHE[key] = out
    return out


_KNOT_CACHE: dict = {}
_ORIGINS: dict = {}


def _origin(grid: GridSpec, like: torch.Tensor) -> torch.Tensor:
    """[2] the grid's origin plus one cell (x0 + dx, y0 + dx) as a tensor like `like` (made once per grid)."""
    key = (grid.x0, grid.y0, grid.dx, like.dtype, like.device)
    out = _ORIGINS.get(key)
    if out is None:
        if len(_ORIGINS) > 256:  # many grids (tests): keep the table small
            _ORIGINS.clear()
        out = _ORIGINS[key] = torch.tensor([grid.x0 + grid.dx, grid.y0 + grid.dx], dtype=like.dtype, device=like.device)
    return out


def stencil(positions: torch.Tensor, grid: GridSpec, tile: torch.Tensor | None = None, tiles: int = 1) -> Stencil:
    """The quadratic B-spline stencil of particles on a grid (or on `tiles` copies of it).

    Args:
        positions: [N, 2] particle positions (x, y) in space units.
        grid: the grid.
        tile: [N] long, the copy each particle lives on (None: all on copy 0); its nodes are
            clamped into its own copy, then offset by tile * grid.n_cells.
        tiles: number of copies (the stencil's n_cells is tiles * grid.n_cells).
    """
    # both axes at once ([N, 2] -> [N, 2, 3]), each B-spline piece as a (frac - knot)^2 + b: few launches
    knots, a, b, nodes, k3 = _knots(positions)
    n = positions.shape[0]
    g = (positions - _origin(grid, positions)) / grid.dx
    base = torch.floor(g)
    r = (g - base).unsqueeze(-1)  # [N, 2, 1] in [0, 1)
    t = r - knots
    w = torch.addcmul(b, a, t * t)  # [N, 2, 3]
    o = (nodes - r) * grid.dx  # [N, 2, 3] node minus particle, space units
    idx = base.long().unsqueeze(-1) + k3  # [N, 2, 3]
    ix = idx[:, 0].clamp(0, grid.nx - 1)
    iy = idx[:, 1].clamp(0, grid.ny - 1)
    index = (iy.unsqueeze(-1) * grid.nx + ix.unsqueeze(-2)).reshape(n, 9)  # [N, 3(y), 3(x)]
    if tile is not None:
        index = index + (tile * grid.n_cells).unsqueeze(-1)
    wx, wy = w[:, 0], w[:, 1]
    ox, oy = o[:, 0], o[:, 1]
    basis = ofx = ofy = None
    if n < SMALL_N:  # rows (w, w ox, w oy) = (wy, wy, wy oy)_j (wx, wx ox, wx)_i
        wo = w * o
        ry = torch.stack((wy, wy, wo[:, 1]), 1)  # [N, 3, 3(j)]
        rx = torch.stack((wx, wo[:, 0], wx), 1)  # [N, 3, 3(i)]
        basis = (ry.unsqueeze(-1) * rx.unsqueeze(-2)).reshape(n, 3, 9)
        weight = basis[:, 0]
    else:
        weight = (wy.unsqueeze(-1) * wx.unsqueeze(-2)).reshape(n, 9)
        ofx = ox.unsqueeze(-2).expand(n, 3, 3).reshape(n, 9)
        ofy = oy.unsqueeze(-1).expand(n, 3, 3).reshape(n, 9)
    return Stencil(index=index, weight=weight, ox=ox, oy=oy, n_cells=grid.n_cells * tiles, basis=basis,
                   ofx=ofx, ofy=ofy)


def p2g(st: Stencil, values: torch.Tensor) -> torch.Tensor:
    """Scatter per-particle values to the grid: out_i = sum_p w_ip values_p.

    Args:
        st: the particles' stencil.
        values: [N, C] per-particle values (already multiplied by mass where needed).

    Returns:
        [n_cells, C] grid sums.
    """
    contrib = st.weight.unsqueeze(-1) * values.unsqueeze(1)  # [N, 9, C]
    out = values.new_zeros((st.n_cells, values.shape[-1]))
    return out.index_add(0, st.index.reshape(-1), contrib.reshape(-1, values.shape[-1]))


def g2p(st: Stencil, grid_values: torch.Tensor) -> torch.Tensor:
    """Gather grid values to particles: out_p = sum_i w_ip grid_i.

    Args:
        grid_values: [n_cells, C].

    Returns:
        [N, C].
    """
    n = st.index.shape[0]
    idx = st.index.reshape(-1)
    if st.basis is not None:  # small N: one gather and one batched product
        g = grid_values.index_select(0, idx).reshape(n, 9, grid_values.shape[1])
        return torch.bmm(st.basis[:, :1], g).squeeze(1)
    cols = [(st.weight * grid_values[:, c].index_select(0, idx).reshape(n, 9)).sum(-1)
            for c in range(grid_values.shape[1])]  # per component: [N, 9] is the fast layout on CPU
    return torch.stack(cols, -1)


def g2p_affine(st: Stencil, grid_velocity: torch.Tensor, dx: float) -> tuple[torch.Tensor, torch.Tensor]:
    """APIC gather (eq. 5-6): v_p = sum w v_i and C_p = 4 / dx^2 sum w v_i (x_i - x_p)^T.

    Args:
        grid_velocity: [n_cells, 2].
        dx: grid spacing (space units).

    Returns:
        v: [N, 2]; C: [N, 2, 2] with C[p, a, b] = d v_a / d x_b.
    """
    n = st.index.shape[0]
    idx = st.index.reshape(-1)
    s = 4.0 / dx**2
    if st.basis is not None:  # small N: [N, 3, 9] @ [N, 9, 2] gives sum w v, sum w ox v, sum w oy v
        moments = torch.bmm(st.basis, grid_velocity.index_select(0, idx).reshape(n, 9, 2))
        return moments[:, 0], s * moments[:, 1:].transpose(1, 2)
    # large N: one component at a time on contiguous [N, 9] tensors (much faster on CPU than [N, 9, 2]
    # with reductions over the middle axis, or [N, 3, 3] with reductions over either)
    v, rows = [], []
    for a in range(2):
        wv = st.weight * grid_velocity[:, a].index_select(0, idx).reshape(n, 9)
        v.append(wv.sum(-1))
        rows.append(torch.stack(((wv * st.ofx).sum(-1), (wv * st.ofy).sum(-1)), -1))
    return torch.stack(v, -1), s * torch.stack(rows, -2)


def velocity_from_momentum(momentum: torch.Tensor, mass: torch.Tensor, min_mass: float = 1e-12) -> torch.Tensor:
    """v = (m v) / m where m > min_mass, else 0 (empty cells never divide by zero).

    Args:
        momentum: [..., C]; mass: [...].
    """
    inv = (mass > min_mass) / mass.clamp_min(min_mass)  # 1 / m, or 0: finite values and gradients everywhere
    return momentum * inv.unsqueeze(-1)


# --- regular lattices (every pixel of an image a particle) ---------------------------------


def lattice_weights(n_points: int, first: float, step: float, x0: float, dx: float, n_nodes: int) -> np.ndarray:
    """Dense 1D B-spline weight matrix of points on a regular lattice: [n_nodes, n_points].

    Point k is at first + k * step. The same weights as `stencil`, factored per axis: for a
    lattice, P2G in 2D is Wy @ values @ Wx^T, which costs O(H W (ny + nx)) without any scatter.
    The matrix is per axis (pixels of one row x nodes of one row), never particles x cells.
    """
    pos = torch.as_tensor(first + step * np.arange(n_points), dtype=torch.float64)
    base, w, _ = bspline_1d((pos - x0) / dx - 0.5)
    idx = (base.unsqueeze(-1) + torch.arange(3)).clamp(0, n_nodes - 1)
    out = torch.zeros((n_nodes, n_points), dtype=torch.float64)
    cols = torch.arange(n_points).unsqueeze(-1).expand(-1, 3)
    out.index_put_((idx.reshape(-1), cols.reshape(-1)), w.reshape(-1), accumulate=True)
    return out.numpy()


@dataclass(frozen=True)
class LatticeTransfer:
    """P2G / G2P between an image lattice (pixel centres) and a grid, separable per axis.

    Attributes:
        wy: [ny, H] weights along y; wx: [nx, W] weights along x.
    """

    wy: np.ndarray
    wx: np.ndarray

    @classmethod
    def for_image(cls, grid: GridSpec, *, height: int, width: int, x_first: float = 0.5, y_first: float = 0.5,
                  step: float = 1.0, y_step: float | None = None) -> LatticeTransfer:
        """Pixel (r, c) at (x_first + c step, y_first + r y_step), y_step = step by default (negative: rows
        going up the grid's y): centres of pixels by default."""
        wy = lattice_weights(height, y_first, step if y_step is None else y_step, grid.y0, grid.dx,
                             grid.ny).astype(np.float32)
        wx = lattice_weights(width, x_first, step, grid.x0, grid.dx, grid.nx).astype(np.float32)
        return cls(wy=wy, wx=wx)

    def p2g(self, values: np.ndarray) -> np.ndarray:
        """[..., H, W] per-pixel values -> [..., ny, nx] grid sums (sum_p w_ip values_p)."""
        return _sandwich(self.wy, values, self.wx)

    def g2p(self, grid_values: np.ndarray) -> np.ndarray:
        """[..., ny, nx] grid values -> [..., H, W] interpolated per pixel (sum_i w_ip v_i)."""
        return _sandwich(self.wy.T, grid_values, self.wx.T)


def _sandwich(left: np.ndarray, x: np.ndarray, right: np.ndarray) -> np.ndarray:
    """left @ x @ right.T over the last two axes of x, as two plain 2D GEMMs.

    numpy's broadcasting matmul over a batch axis is ~40x slower than one reshaped GEMM here.
    """
    lead = x.shape[:-2]
    n, k = x.shape[-2:]
    b = int(np.prod(lead)) if lead else 1
    y = x.reshape(b * n, k) @ right.T  # [b n, p]
    p = y.shape[-1]
    y = y.reshape(b, n, p).transpose(1, 0, 2).reshape(n, b * p)
    z = left @ y  # [m, b p]
    return z.reshape(left.shape[0], b, p).transpose(1, 0, 2).reshape(*lead, left.shape[0], p)
