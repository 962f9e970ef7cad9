"""The largest stable step (CFL) and how many substeps a frame needs.

Bounds (the smallest wins), each a fraction `cfl` of the classic limit:
- advection: a person moves less than cfl cells per step, dt <= cfl dx / max |v|;
- stress waves: dt <= cfl dx / c with c = sqrt(eps / rho), rho = m / V0 (eq. 9's material);
- repulsion: dt <= cfl sqrt(m d_c / (2 k)), the period of the resistance's stiffness at d = 1/2;
- goal attraction: the explicit relaxation's rate times the step, dt w / tau <= GOAL_STEP.
eps and k may be per particle (the learned NN_eps / NN_k): the bound takes their largest value.
A frame that needs more than `max_substeps` steps is a NumericalError naming the figure, never a cap.
"""

from __future__ import annotations

import math

import torch

from crowdflow.errors import NumericalError
from crowdflow.mpm.params import GOAL, REPULSION, STRESS, MaterialParams
from crowdflow.mpm.scene import Scene
from crowdflow.mpm.state import ParticleState

CFL = 0.3
GOAL_STEP = 0.6  # most of the way to v_d the explicit relaxation may go in one step (rate * dt)
MAX_SUBSTEPS = 100_000


def _max(value) -> float:
    """The largest value of a scalar or tensor (a Python float stays exact: no float32 round trip)."""
    return float(value) if isinstance(value, (int, float)) else float(torch.as_tensor(value).detach().max())


def _min(value) -> float:
    return float(value) if isinstance(value, (int, float)) else float(torch.as_tensor(value).detach().min())


def stable_dt(state: ParticleState, scene: Scene, params: MaterialParams, *, cfl: float = CFL) -> float:
    """Largest stable dt (s) for the alive particles now (inf when nothing limits it)."""
    alive = ~state.left & (state.entry_time <= state.t)
    if not bool(alive.any()):
        return math.inf
    dx = scene.grid.dx
    bounds = []
    vmax = float(state.v.detach()[alive].norm(dim=-1).max())
    if vmax > 0:
        bounds.append(cfl * dx / vmax)
    rho_min = float((state.mass / state.vol0).detach()[alive].min())
    if STRESS in params.terms and _max(params.eps) > 0:
        bounds.append(cfl * dx / math.sqrt(_max(params.eps) / rho_min))
    if REPULSION in params.terms and _max(params.k) > 0:
        dc = 2.0 * _min(torch.as_tensor(params.r_b) - torch.as_tensor(params.r_a))
        m_min = float(state.mass.detach()[alive].min())
        bounds.append(cfl * math.sqrt(m_min * dc / (2.0 * _max(params.k))))
    if GOAL in scene.body_forces and _max(params.goal_weight) > 0:
        bounds.append(GOAL_STEP * params.goal_tau / _max(params.goal_weight))
    if any(not math.isfinite(b) for b in bounds):
        raise NumericalError(f"the CFL bound is not finite at t={state.t:g} s (max speed {vmax:g})",
                             "check the initial velocities and parameters for NaN / inf")
    return min(bounds) if bounds else math.inf


def substeps(duration: float, dt_max: float, *, max_substeps: int = MAX_SUBSTEPS) -> int:
    """How many equal steps cover `duration` with each at most dt_max (NumericalError above max_substeps)."""
    if duration <= 0:
        return 0
    if not dt_max > 0:
        raise NumericalError(f"the stable step for a frame of {duration:g} s is {dt_max:g} s",
                             "check for outlier velocities and for forces or parameters far out of range")
    n = 1 if not math.isfinite(dt_max) else max(1, math.ceil(duration / dt_max - 1e-9))
    if n > max_substeps:
        raise NumericalError(f"a frame of {duration:g} s needs {n} substeps (CFL dt {dt_max:.3g} s), "
                             f"more than the limit of {max_substeps}",
                             "check for outlier velocities or lower eps / k")
    return n


def _per_tile(values: torch.Tensor, tile: torch.Tensor, tiles: int, keep: torch.Tensor, reduce: str,
              empty: float) -> torch.Tensor:
    """[tiles] amax / amin of values [N] (or a scalar: the same for every tile) over the kept particles."""
    if isinstance(values, (int, float)):  # a Python number stays exact, as in `stable_dt`
        return torch.full((tiles,), float(values), dtype=torch.float64)
    values = torch.as_tensor(values).detach()
    if values.dim() == 0:
        return values.to(torch.float64).expand(tiles).clone()
    out = torch.full((tiles,), empty, dtype=torch.float64, device=values.device)
    return out.scatter_reduce(0, tile[keep], values[keep].to(torch.float64), reduce=reduce)


def stable_dt_tiles(state: ParticleState, scene: Scene, params: MaterialParams, *, cfl: float = CFL) -> list[float]:
    """`stable_dt` of each copy of a tiled scene on its own ([tiles] s; one value on an untiled scene).

    Each copy's bound is the one `stable_dt` gives the state of that copy's people alone (their
    largest speed, eps, k and goal weight, their smallest density and mass): what a run of that
    copy alone would step with. The bound of the whole tiled state is at most their minimum.
    """
    b = scene.tiles
    if b == 1 or state.tile is None:
        return [stable_dt(state, scene, params, cfl=cfl)]
    tile, every = state.tile, torch.ones_like(state.alive)
    alive = ~state.left & (state.entry_time <= state.t)
    dx = scene.grid.dx
    inf = math.inf
    bound = torch.full((b,), inf, dtype=torch.float64)
    vmax = _per_tile(state.v.detach().norm(dim=-1), tile, b, alive, "amax", 0.0)
    bound = torch.where(vmax > 0, torch.minimum(bound, cfl * dx / vmax), bound)
    rho_min = _per_tile(state.mass / state.vol0, tile, b, alive, "amin", inf)
    if STRESS in params.terms:
        eps = _per_tile(params.eps, tile, b, every, "amax", -inf)
        bound = torch.where(eps > 0, torch.minimum(bound, cfl * dx / torch.sqrt(eps / rho_min)), bound)
    if REPULSION in params.terms:
        k = _per_tile(params.k, tile, b, every, "amax", -inf)
        gap = torch.as_tensor(params.r_b) - torch.as_tensor(params.r_a)
        dc = 2.0 * _per_tile(gap, tile, b, every, "amin", inf)
        m_min = _per_tile(state.mass, tile, b, alive, "amin", inf)
        bound = torch.where(k > 0, torch.minimum(bound, cfl * torch.sqrt(m_min * dc / (2.0 * k))), bound)
    if GOAL in scene.body_forces:
        w = _per_tile(params.goal_weight, tile, b, every, "amax", -inf)
        bound = torch.where(w > 0, torch.minimum(bound, GOAL_STEP * params.goal_tau / w), bound)
    anyone = _per_tile(alive.to(torch.float64), tile, b, every, "amax", 0.0) > 0
    bound = torch.where(anyone, bound, torch.full_like(bound, inf))
    if bool(torch.isnan(bound).any()):
        raise NumericalError(f"the CFL bound is not finite at t={state.t:g} s",
                             "check the initial velocities and parameters for NaN / inf")
    return bound.tolist()
