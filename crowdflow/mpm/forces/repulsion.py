"""Exponential resistance between people with compression dominance (eq. 10-11).

For neighbours p' within the comfort zone, d = (|x_p - x_p'| - 2 r_a) / d_c with
d_c = 2 (r_b - r_a), and p is pushed away by -k_p log(d) e_p'p (eq. 10). To act on compression
only, the traction of the stress along each contact direction, f_t = <G_p (x_i - x_p), e> e, is
subtracted (eq. 11). With G_p = g_p I the sum over neighbours is g_p P_p (x_i - x_p), with
P_p = sum e e^T, an affine contribution -g_p P_p. P_p is scaled so that its largest eigenvalue
is at most 1: with two or more neighbours along one direction the literal sum would remove the
traction more than once and reverse the stress; saturated, a person surrounded on all sides has
the stress replaced by the resistance, not inverted.

Bounded as people touch: d is floored at `log_floor` (ref. code: the distance at 2 r_a + 1e-5),
so full contact and overlap give the largest force, never inf; two people at the same spot are
pushed apart along a fixed, antisymmetric direction instead of 0 / 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from crowdflow.mpm.forces.base import Contribution, ForceContext
from crowdflow.mpm.forces.stress import stress_scale
from crowdflow.mpm.memo import once_per
from crowdflow.mpm.neighbours import apart, cached_pairs

_GOLDEN = 2.399963229728653  # golden angle, spreads fallback directions
SMALL = 4096  # below this many pairs, one stacked scatter beats five 1D ones


def per_pair(value, index: torch.Tensor) -> torch.Tensor:
    """A scalar stays a scalar; an [N] tensor is gathered at index."""
    value = torch.as_tensor(value)
    return value if value.ndim == 0 else value.index_select(0, index)


@dataclass(frozen=True)
class PairConstants:
    """What the repulsion derives from a parameter set (once per set, `crowdflow.mpm.memo`).

    Attributes:
        reach: 2 max r_b, the neighbour search radius; tiny: 1e-4 min r_a, the distance below which
            two people are at one spot; shared: r_a, r_b and k are one value for everyone;
        r_a, r_b: the radii as numbers where each is one value without gradient, else None.
    """

    reach: float
    tiny: float
    shared: bool
    r_a: float | None
    r_b: float | None


def pair_constants(params) -> PairConstants:
    def make():
        r_a = torch.as_tensor(params.r_a)
        return PairConstants(reach=2.0 * float(torch.as_tensor(params.r_b).max()),
                             tiny=1e-4 * max(float(r_a.min()), 1e-12),
                             shared=all(torch.as_tensor(v).ndim == 0 for v in (params.r_a, params.r_b, params.k)),
                             r_a=_plain(params.r_a), r_b=_plain(params.r_b))
    return once_per(params, "pair_constants", make)


def neighbour_list(ctx: ForceContext):
    """(i, j, list): unordered pairs (each once) of alive particles, including all closer than
    2 max r_b (a Verlet list: some may be a little farther; users mask by distance), and the list
    they came from (`crowdflow.mpm.neighbours`, kept or rebuilt), made once per step."""
    def make():
        reach = pair_constants(ctx.params).reach
        g = ctx.scene.grid
        x = apart(ctx.state.x, ctx.state.tile, g.nx * g.dx + 4.0 * reach + g.dx)  # copies of a tiled scene apart
        return cached_pairs(x, ctx.alive, reach, ctx.state.neighbours)
    return ctx.shared("pairs_once", make)


def alive_pairs_once(ctx: ForceContext) -> tuple[torch.Tensor, torch.Tensor]:
    """The pairs of `neighbour_list`, each once."""
    i, j, _ = neighbour_list(ctx)
    return i, j


def alive_pairs(ctx: ForceContext) -> tuple[torch.Tensor, torch.Tensor]:
    """The same pairs in both orders (i, j) and (j, i), for per-particle sums over neighbours."""
    i, j = alive_pairs_once(ctx)
    return torch.cat((i, j)), torch.cat((j, i))


def pair_geometry(x: torch.Tensor, i: torch.Tensor, j: torch.Tensor, tiny: float):
    """Unit directions e_ji = (x_i - x_j) / |x_i - x_j| and distances, safe at zero distance.

    Returns:
        e: [E, 2]; dist: [E].
    """
    r = x.index_select(0, i) - x.index_select(0, j)
    d2 = (r * r).sum(-1)
    close = d2 < tiny * tiny
    dist = torch.sqrt(torch.where(close, torch.full_like(d2, tiny * tiny), d2))
    e = r / dist.unsqueeze(-1)
    if bool(close.any()):  # rare: people at one spot get a fixed direction, opposite for (j, i)
        table = _directions(x)
        sign = torch.where(i > j, 1.0, -1.0).to(x.dtype).unsqueeze(-1)
        fallback = sign * table.index_select(0, (i + j) % table.shape[0])
        e = torch.where(close.unsqueeze(-1), fallback, e)
    return e, dist


def pair_axes(x: torch.Tensor, i: torch.Tensor, j: torch.Tensor, tiny: float):
    """`pair_geometry` one component at a time: (e_x [E], e_y [E], dist [E]), contiguous."""
    x0, x1 = x[:, 0], x[:, 1]
    rx = x0.index_select(0, i) - x0.index_select(0, j)
    ry = x1.index_select(0, i) - x1.index_select(0, j)
    d2 = rx * rx + ry * ry
    close = d2 < tiny * tiny
    dist = torch.sqrt(torch.where(close, torch.full_like(d2, tiny * tiny), d2))
    ex, ey = rx / dist, ry / dist
    if bool(close.any()):  # rare: people at one spot get a fixed direction, opposite for (j, i)
        table = _directions(x)
        sign = torch.where(i > j, 1.0, -1.0).to(x.dtype)
        pick = table.index_select(0, (i + j) % table.shape[0])
        ex = torch.where(close, sign * pick[:, 0], ex)
        ey = torch.where(close, sign * pick[:, 1], ey)
    return ex, ey, dist


def _directions(x: torch.Tensor, n: int = 16) -> torch.Tensor:
    """[n, 2] unit vectors at golden-angle steps (spread directions for coincident people)."""
    ang = _GOLDEN * torch.arange(n, dtype=torch.float64)
    return torch.stack((torch.cos(ang), torch.sin(ang)), -1).to(dtype=x.dtype, device=x.device)


def saturate(M: torch.Tensor) -> torch.Tensor:
    """[N, 2, 2] symmetric PSD M scaled by 1 / max(1, largest eigenvalue)."""
    a, b, d = M[:, 0, 0], M[:, 0, 1], M[:, 1, 1]
    diff = a - d
    lam = 0.5 * (a + d + torch.sqrt(torch.addcmul(diff * diff, b, b, value=4.0) + 4e-12))
    return M / lam.clamp_min(1.0)[:, None, None]


def _plain(value) -> float | None:
    """value as a Python float when it is one number that needs no gradient, else None."""
    if isinstance(value, (int, float)):
        return float(value)
    if value.ndim == 0 and not value.requires_grad:
        return float(value)
    return None


def resistance(params, index: torch.Tensor, dist: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 10 seen from the particles `index`: (push = -k log d >= 0, bounded; contact d < 1).

    d is clamped into [log_floor, 1], so the push is 0 (and has no gradient) out of contact."""
    pc = pair_constants(params)
    r_a, r_b = pc.r_a, pc.r_b
    if r_a is not None and r_b is not None:  # one radius pair for everyone: two scalar ops
        d = (dist - 2.0 * r_a) * (0.5 / (r_b - r_a))
    else:
        r_a, r_b = per_pair(params.r_a, index), per_pair(params.r_b, index)
        d = (dist - 2.0 * r_a) / (2.0 * (r_b - r_a))
    contact = d < 1.0
    k = params.k if torch.as_tensor(params.k).ndim == 0 else per_pair(params.k, index)
    push = torch.log(d.clamp(params.log_floor, 1.0)) * -k
    return push, contact


_SIGNS: dict = {}


def _signs(like: torch.Tensor, width: int) -> torch.Tensor:
    """[2, 1, width]: +1 for the (i, j) rows; for (j, i) -1 on the force (first two) columns."""
    key = (like.dtype, like.device, width)
    if key not in _SIGNS:
        sign = torch.ones((2, 1, width), dtype=like.dtype, device=like.device)
        sign[1, 0, :2] = -1.0
        _SIGNS[key] = sign
    return _SIGNS[key]


def _small_sums(x: torch.Tensor, i: torch.Tensor, j: torch.Tensor, both: torch.Tensor, p, tiny: float,
                with_stress: bool, shared: bool) -> torch.Tensor:
    """Few pairs ([E, 2] layout, one gather and one scatter: kernel launches dominate): [N, 2 or 6]
    per particle sum of the push p_e e (first two) and, with the stress, contact e e^T (xx, xy, yx, yy)."""
    E = i.shape[0]
    xs = x.index_select(0, both)
    r = xs[:E] - xs[E:]
    d2 = (r * r).sum(-1)
    dist = d2.clamp_min(tiny * tiny).sqrt()
    e = r / dist.unsqueeze(-1)
    if bool((d2 < tiny * tiny).any()):  # rare: people at one spot get a fixed, antisymmetric direction
        ex, ey, _ = pair_axes(x, i, j, tiny)
        e = torch.stack((ex, ey), -1)
    push_i, contact_i = resistance(p, i, dist)
    if shared:  # the same push and contact seen from both ends: rows (j, i) are rows (i, j) with -force
        rows = push_i.unsqueeze(-1) * e
        if with_stress:
            ee = (e.unsqueeze(-1) * e.unsqueeze(-2)).reshape(E, 4) * contact_i.unsqueeze(-1)
            rows = torch.cat((rows, ee), -1)
        vals = (rows.unsqueeze(0) * _signs(x, rows.shape[1])).reshape(2 * E, rows.shape[1])
    else:
        push_j, contact_j = resistance(p, j, dist)
        force = torch.cat((push_i, -push_j)).unsqueeze(-1) * e.repeat(2, 1)
        vals = force
        if with_stress:
            ee = (e.unsqueeze(-1) * e.unsqueeze(-2)).reshape(E, 4).repeat(2, 1)
            vals = torch.cat((force, ee * torch.cat((contact_i, contact_j)).unsqueeze(-1)), -1)
    return x.new_zeros((x.shape[0], vals.shape[1])).index_add(0, both, vals)


def contribution(ctx: ForceContext) -> Contribution:
    s, p = ctx.state, ctx.params
    i, j, neighbours = neighbour_list(ctx)  # each pair once: geometry once, scattered to both ends
    n = s.n
    pc = pair_constants(p)
    tiny = pc.tiny
    with_stress = "stress" in p.terms
    if i.numel() < SMALL:  # few pairs: one gather, one stacked scatter (kernel launches dominate)
        sums = _small_sums(s.x, i, j, neighbours.both, p, tiny, with_stress, pc.shared)
        force = sums[:, :2]
        if not with_stress:
            return Contribution(force=force, neighbours=neighbours)
        M = sums[:, 2:].reshape(n, 2, 2)
    else:
        ex, ey, dist = pair_axes(s.x, i, j, tiny)  # e points from j to i
        push_i, contact_i = resistance(p, i, dist)
        shared = pc.shared
        push_j, contact_j = (push_i, contact_i) if shared else resistance(p, j, dist)

        def scatter(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
            # one channel at a time: 1D index_add is much faster on CPU than [E, C] with a small C
            return s.x.new_zeros(n).index_add(0, i, a).index_add(0, j, b)

        fx, fy = push_i * ex, push_i * ey
        if shared:
            force = torch.stack((scatter(fx, -fx), scatter(fy, -fy)), -1)
        else:
            force = torch.stack((scatter(fx, -push_j * ex), scatter(fy, -push_j * ey)), -1)
        if not with_stress:
            return Contribution(force=force, neighbours=neighbours)
        ci = contact_i.to(ex.dtype)
        cj = ci if shared else contact_j.to(ex.dtype)
        xx, xy, yy = ex * ex, ex * ey, ey * ey  # e e^T, the same seen from both ends
        mxx, mxy, myy = scatter(ci * xx, cj * xx), scatter(ci * xy, cj * xy), scatter(ci * yy, cj * yy)
        M = torch.stack((mxx, mxy, mxy, myy), -1).reshape(n, 2, 2)
    affine = saturate(M) * -stress_scale(ctx)[:, None, None]  # - f_t of eq. 11
    return Contribution(force=force, affine=affine, neighbours=neighbours)
