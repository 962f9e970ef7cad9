"""The changing state of a CrowdMPM run: particles (people) and the grid, as dataclasses of tensors.

Space units are the scene's (px or m), time in s, mass in the scene's mass unit (density 1 by
default, so a person's mass is the area of their disc). Nothing here computes a step: the step is
`crowdflow.mpm.step`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import torch

from crowdflow.errors import BadInput


PER_PARTICLE = ("x", "v", "C", "J", "mass", "vol0", "radius", "alive", "left", "entry_time", "persons")
"""The [N, ...] tensors of a ParticleState: what joining, stacking or cutting states concatenates or indexes."""


@dataclass(frozen=True, kw_only=True)
class ParticleState:
    """One particle per person (a lattice point of the crowd that stands for `persons` of them).

    Attributes:
        x: [N, 2] position (x, y), space units.
        v: [N, 2] velocity, space units s-1.
        C: [N, 2, 2] APIC affine velocity, C[p, a, b] = d v_a / d x_b, s-1 (eq. 6).
        J: [N] volume ratio det F (eq. 7), 1 at rest.
        mass: [N] mass m_p.
        vol0: [N] initial volume (area) V0_p, space units^2.
        radius: [N] body radius, space units (mass and volume follow it).
        alive: [N] bool, in the scene now (entered and not yet left).
        left: [N] bool, has left through an exit or the domain edge (for good).
        entry_time: [N] s, time the person joins the scene (not alive before it).
        t: scene time, s.
        neighbours: a Verlet list of the repulsion's pairs carried between steps (a cache: None
            is always correct, it is rebuilt when stale or when N or the alive set changed).
        tile: [N] long, which tile of a tiled scene (`Scene.tiled`) each particle lives on, or None
            (one scene). Positions stay in the scene's own coordinates; the transfers offset each
            particle's nodes by tile * n_cells, so B independent runs share one step.
        persons: [N] how many persons each particle stands for (1 by default): read out by the density
            forecast (`crowdflow.learn.model.observe_persons`), never by a step. People sampled on a
            lattice where a frame's occupancy shows a sparser crowd stand for less than one person each.
    """

    x: torch.Tensor
    v: torch.Tensor
    C: torch.Tensor
    J: torch.Tensor
    mass: torch.Tensor
    vol0: torch.Tensor
    radius: torch.Tensor
    alive: torch.Tensor
    left: torch.Tensor
    entry_time: torch.Tensor
    t: float = 0.0
    neighbours: object | None = None
    tile: torch.Tensor | None = None
    persons: torch.Tensor | None = None

    def __post_init__(self) -> None:
        if self.persons is None:  # frozen: set once, here
            object.__setattr__(self, "persons", torch.ones_like(self.J))

    @classmethod
    def create(cls, x, v=None, *, radius, density: float = 1.0, entry_time=None, t: float = 0.0,
               dtype: torch.dtype | None = None, device=None) -> ParticleState:
        """People at rest shape (C = 0, J = 1) with mass = density * pi r^2.

        Args:
            x: [N, 2] positions; v: [N, 2] velocities (default 0).
            radius: body radius, scalar or [N] (space units), > 0.
            density: mass per area (1 in the paper).
            entry_time: [N] s when each person joins (default: all present at t).
            dtype: float32 by default (float64 for gradient checks).
        """
        dtype = dtype or (x.dtype if isinstance(x, torch.Tensor) and x.is_floating_point() else torch.float32)
        x = torch.as_tensor(x, dtype=dtype, device=device).reshape(-1, 2)
        n = x.shape[0]
        v = torch.zeros_like(x) if v is None else torch.as_tensor(v, dtype=dtype, device=x.device).reshape(n, 2)
        r = torch.as_tensor(radius, dtype=dtype, device=x.device).expand(n).clone()
        if n and not bool((r > 0).all()):
            raise BadInput("particle radius must be > 0", "pass a positive radius (space units)")
        if not (density > 0 and math.isfinite(density)):
            raise BadInput(f"density={density} must be a positive number")
        et = (torch.full((n,), -math.inf, dtype=dtype, device=x.device) if entry_time is None
              else torch.as_tensor(entry_time, dtype=dtype, device=x.device).reshape(n))
        vol0 = math.pi * r**2
        return cls(x=x, v=v, C=x.new_zeros((n, 2, 2)), J=x.new_ones(n), mass=density * vol0, vol0=vol0,
                   radius=r, alive=et <= t, left=torch.zeros(n, dtype=torch.bool, device=x.device),
                   entry_time=et, t=t)

    @property
    def n(self) -> int:
        return self.x.shape[0]

    def replace(self, **changes) -> ParticleState:
        return replace(self, **changes)

    def to(self, device=None, dtype: torch.dtype | None = None) -> ParticleState:
        """Float tensors to dtype, every tensor to device."""
        out = {"neighbours": None}
        for f in fields(self):
            if f.name == "neighbours":
                continue
            val = getattr(self, f.name)
            if isinstance(val, torch.Tensor):
                val = val.to(device=device, dtype=dtype if (dtype and val.is_floating_point()) else None)
            out[f.name] = val
        return ParticleState(**out)


@dataclass(frozen=True, kw_only=True)
class GridState:
    """The grid after a step's update (eq. 2-4), arrays [ny, nx] (row = y).

    Attributes:
        mass: [ny, nx] m_i = sum_p w_ip m_p.
        momentum: [ny, nx, 2] (m v)_i after P2G and forces, before the boundary.
        velocity: [ny, nx, 2] v_i after forces and the boundary (0 in empty cells), space units s-1.
    """

    mass: torch.Tensor
    momentum: torch.Tensor
    velocity: torch.Tensor


def alive_now(state: ParticleState) -> torch.Tensor:
    """[N] bool: entered by state.t and not left."""
    return ~state.left & (state.entry_time <= state.t)
