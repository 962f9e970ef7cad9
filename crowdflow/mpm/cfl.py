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
    n = 1 if not math.isfinite(dt_max) else max(1, math.ceil(duration / dt_max - 1e-9))
    if n > max_substeps:
        raise NumericalError(f"a frame of {duration:g} s needs {n} substeps (CFL dt {dt_max:.3g} s), "
                             f"more than the limit of {max_substeps}",
                             "check for outlier velocities or lower eps / k")
    return n
