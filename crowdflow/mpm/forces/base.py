"""What a force term sees and returns: the shared context of one step and a contribution.

A term adds to the momentum scattered by P2G (eq. 2, 11) either a force per particle f_p
(spread as w_ip dt f_p) or an affine part A_p (spread as w_ip dt A_p (x_i - x_p)), the form
of the stress term G_p (eq. 8). Both ride on the step's single scatter.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

import torch

from crowdflow.mpm.transfer import Stencil, g2p, stencil

if TYPE_CHECKING:
    from crowdflow.mpm.params import MaterialParams
    from crowdflow.mpm.scene import Scene
    from crowdflow.mpm.state import ParticleState


@dataclass(frozen=True)
class Contribution:
    """A term's share of the grid force.

    Attributes:
        force: [N, 2] force on each particle (mass * space units s-2), or None.
        affine: [N, 2, 2] A_p with node force w_ip A_p (x_i - x_p), or None.
        neighbours: the Verlet list a pair term built or kept (`crowdflow.mpm.neighbours`), or None;
            the step hands it to the next state.
    """

    force: torch.Tensor | None = None
    affine: torch.Tensor | None = None
    neighbours: object | None = None  # the neighbour list the term built (handed on to the next state)


@dataclass
class ForceContext:
    """Everything the terms of one step share, computed once.

    Attributes:
        state, scene, params: the step's inputs; dt: the step, s.
        st: the particles' stencil at x^n.
        alive: [N] bool; mass: [N] mass of the alive (0 for the others).
        static_p: [N, 2] the scene's goal direction interpolated at each particle (None when the
            scene has no goal force).
        cache: values shared between the terms of this step (neighbour pairs, stress scale),
            filled on first use and dropped with the context.
        all_alive: True when every particle is alive (lets terms skip their masking).
    """

    state: ParticleState
    scene: Scene
    params: MaterialParams
    dt: float
    st: Stencil
    alive: torch.Tensor
    mass: torch.Tensor
    static_p: torch.Tensor | None
    cache: dict = field(default_factory=dict)
    all_alive: bool = False

    def shared(self, key: str, make: Callable[[], object]):
        """The value under key, made on first use (e.g. the stress scale both stress and repulsion use)."""
        if key not in self.cache:
            self.cache[key] = make()
        return self.cache[key]


def force_context(state: ParticleState, scene: Scene, params: MaterialParams, dt: float) -> ForceContext:
    """The context of one step at x^n (the one way to make one): the stencil, who is alive, their
    mass (0 for the others) and the goal direction at each particle where the scene has the goal force."""
    from crowdflow.mpm.params import GOAL
    from crowdflow.mpm.state import alive_now

    alive = alive_now(state)
    everyone = bool(alive.all())  # the common case: no masking needed
    mass = state.mass if everyone else torch.where(alive, state.mass, torch.zeros_like(state.mass))
    st = stencil(state.x, scene.grid, state.tile, scene.tiles)
    static_p = g2p(st, scene.goal_dir) if GOAL in scene.body_forces else None  # eq. 5's weights
    return ForceContext(state=state, scene=scene, params=params, dt=dt, st=st, alive=alive, mass=mass,
                        static_p=static_p, all_alive=everyone)
