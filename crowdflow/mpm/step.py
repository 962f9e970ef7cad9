"""One CrowdMPM step as a composition of small pure functions (docs/METHOD.md steps 1-9).

    particle forces -> P2G (eq. 2, 11) -> grid forces and update (eq. 3) -> boundary (eq. 4)
    -> G2P (eq. 5-7) -> walls, exits, entries

The stencil of x^n is computed once and serves P2G, the goal lookup and G2P (eq. 5-6 use w^n).
All forces ride on the P2G scatter: node i receives
w_ip [m_p v_p + dt f_p + (m_p C_p + dt A_p)(x_i - x_p)], where f_p sums the per-particle forces and
A_p the affine ones (the stress G_p, eq. 8, less its traction along contacts, eq. 11).
No tensor autograd needs is written in place. The repulsion's neighbour list (a Verlet list) rides
along in `ParticleState.neighbours` and is rebuilt when stale; it changes no result.

Performance notes (CPU): transfers work one velocity component at a time on contiguous [N, 9]
tensors, and pair terms one component at a time on [E] tensors; torch's kernels on [N, 9, 2] or
[E, 6] layouts with reductions over small middle axes were 2-3x slower.

Grid-force callbacks (the learned model's NN_alpha and CVAE residual) are called as
`grid_force(velocity [ny, nx, 2], mass [ny, nx]) -> force [ny, nx, 2]` with the P2G velocity
(momentum / mass, 0 in empty cells) and add dt * force to the momentum before eq. 3's division.
"""

from __future__ import annotations

from typing import Callable, Sequence

import torch

from crowdflow.mpm.boundary import grid_boundary, leaving, wall_projection
from crowdflow.mpm.forces import Contribution, ForceContext, force_context, terms_in_order
from crowdflow.mpm.params import MaterialParams
from crowdflow.mpm.scene import Scene
from crowdflow.mpm.state import GridState, ParticleState
from crowdflow.mpm.transfer import Stencil, g2p_affine, velocity_from_momentum

GridForce = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]

J_MIN, J_MAX = 0.1, 10.0  # safe range of the volume ratio
MAX_MOVE = 0.5  # largest move per step, in cells (a limiter; CFL substepping keeps moves far below)
WALL_MARGIN = 0.1  # people's centres kept this many cells inside the walkable area


def particle_forces(ctx: ForceContext, names: Sequence[str]) -> Contribution:
    """Sum of the listed terms' contributions (unlisted terms are never called), with the
    neighbour list a pair term returned."""
    force = affine = neighbours = None
    for term in terms_in_order(names):
        c = term.contribution(ctx)
        if c.force is not None:
            force = c.force if force is None else force + c.force
        if c.affine is not None:
            affine = c.affine if affine is None else affine + c.affine
        if c.neighbours is not None:
            neighbours = c.neighbours
    return Contribution(force=force, affine=affine, neighbours=neighbours)


def p2g_with_forces(st: Stencil, state: ParticleState, mass: torch.Tensor, forces: Contribution,
                    dt: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 2 with the impulses of eq. 11: grid mass [n_cells] and momentum [n_cells, 2].

    Node i of particle p gets w_ip [m v + dt f + (m C + dt A)(x_i - x_p)], built one component at
    a time on [N, 9] tensors (contiguous, the fast layout for torch's CPU kernels).
    """
    momentum = mass.unsqueeze(-1) * state.v
    affine = mass[:, None, None] * state.C
    if forces.force is not None:
        momentum = momentum + dt * forces.force
    if forces.affine is not None:
        affine = affine + dt * forces.affine
    n = momentum.shape[0]
    idx = st.index.reshape(-1)
    if st.basis is not None:  # small N: node values [N, 9, 3] (mass, momentum) = basis^T @ Q, one scatter
        q = torch.cat((torch.cat((mass.unsqueeze(-1), momentum), -1).unsqueeze(1),
                       torch.nn.functional.pad(affine.transpose(1, 2), (1, 0))), 1)  # [N, 3, 3]
        nodes = torch.bmm(st.basis.transpose(1, 2), q)
        sums = mass.new_zeros((st.n_cells, 3)).index_add(0, idx, nodes.reshape(n * 9, 3))
        return sums[:, 0], sums[:, 1:]
    # large N, one component at a time on contiguous [N, 9]: node i gets w_i (p + A (x_i - x_p))
    w = st.weight
    grid_mass = mass.new_zeros(st.n_cells).index_add(0, idx, (w * mass.unsqueeze(-1)).reshape(-1))
    comps = []
    for a in range(2):
        node = torch.addcmul(torch.addcmul(momentum[:, a:a + 1], affine[:, a, 0:1], st.ofx), affine[:, a, 1:2], st.ofy)
        comps.append(mass.new_zeros(st.n_cells).index_add(0, idx, (w * node).reshape(-1)))
    return grid_mass, torch.stack(comps, -1)


def grid_update(mass: torch.Tensor, momentum: torch.Tensor, scene: Scene, params: MaterialParams, dt: float,
                grid_force: GridForce | Sequence[GridForce] | None) -> GridState:
    """Grid forces, eq. 3 (v = (m v) / m, 0 where empty) and eq. 4 on flat [n_cells] grids.

    The grid state's arrays are [ny, nx] (one scene) or [B, ny, nx] (a scene tiled B times), and
    the callbacks see that shape too (a batch of B grids for the networks)."""
    shape = scene.grid_shape
    if grid_force is not None:
        callbacks = [grid_force] if callable(grid_force) else list(grid_force)
        v0 = velocity_from_momentum(momentum, mass).reshape(*shape, 2)
        m2 = mass.reshape(shape)
        for cb in callbacks:
            momentum = momentum + dt * cb(v0, m2).reshape(-1, 2)
    velocity = grid_boundary(velocity_from_momentum(momentum, mass), scene, params.gamma)
    return GridState(mass=mass.reshape(shape), momentum=momentum.reshape(*shape, 2),
                     velocity=velocity.reshape(*shape, 2))


def g2p_move(st: Stencil, state: ParticleState, grid: GridState, scene: Scene, dt: float):
    """Eq. 5-7: new v, C, J, x; then the move limiter and the wall projection.

    Returns:
        x, v, C, J: [N, 2], [N, 2], [N, 2, 2], [N].
    """
    dx = scene.grid.dx
    v, C = g2p_affine(st, grid.velocity.reshape(-1, 2), dx)
    trace = C[:, 0, 0] + C[:, 1, 1]
    J = (state.J * (1.0 + dt * trace).clamp_min(J_MIN)).clamp(J_MIN, J_MAX)  # eq. 7, det of (I + dt C) F
    # the move dt v, scaled down where it exceeds half a cell (the identity otherwise)
    shrink = (v.norm(dim=-1, keepdim=True) * (dt / (MAX_MOVE * dx))).clamp_min(1.0)
    x = torch.addcmul(state.x, v, shrink.reciprocal(), value=dt)
    if scene.has_walls:
        x, v = keep_inside(x, v, st, scene)
    return x, v, C, J


def keep_inside(x: torch.Tensor, v: torch.Tensor, st: Stencil, scene: Scene) -> tuple[torch.Tensor, torch.Tensor]:
    """The wall projection for the particles whose nearest node is near a wall (the others cannot
    reach one this step); a second pass settles corners, where one normal is not enough."""
    near = scene.near_wall.index_select(0, st.index[:, 4])  # the stencil's centre is the nearest node
    idx = torch.nonzero(near).squeeze(1)
    if idx.numel() == 0:
        return x, v
    whole = idx.numel() == x.shape[0]
    xs, vs = (x, v) if whole else (x.index_select(0, idx), v.index_select(0, idx))
    margin = WALL_MARGIN * scene.grid.dx
    xs, vs, moved = wall_projection(xs, vs, scene, margin)
    if moved:  # only a projected particle can still be in a wall (at a corner)
        xs, vs, _ = wall_projection(xs, vs, scene, margin)
    if whole:
        return xs, vs
    return x.index_copy(0, idx, xs), v.index_copy(0, idx, vs)


def step_full(state: ParticleState, scene: Scene, params: MaterialParams, dt: float, *,
              grid_force: GridForce | Sequence[GridForce] | None = None) -> tuple[ParticleState, GridState]:
    """One step of dt seconds; returns the new particle state and the grid it went through.

    Args:
        state: particles at time t.
        scene: the static scene (terms in scene.body_forces are applied).
        params: material parameters (terms in params.terms are applied).
        dt: step (s); keep it under `crowdflow.mpm.cfl.stable_dt` (`crowdflow.mpm.rollout.advance` does).
        grid_force: optional grid-force callback(s), see the module docstring.
    """
    ctx = force_context(state, scene, params, dt)
    alive, everyone = ctx.alive, ctx.all_alive
    forces = particle_forces(ctx, params.terms + scene.body_forces)
    grid_mass, grid_momentum = p2g_with_forces(ctx.st, state, ctx.mass, forces, dt)
    grid = grid_update(grid_mass, grid_momentum, scene, params, dt, grid_force)
    x, v, C, J = g2p_move(ctx.st, state, grid, scene, dt)
    left = state.left | (alive & leaving(x, scene))
    if not everyone:  # people not in the scene keep their state
        keep = alive.unsqueeze(-1)
        x, v = torch.where(keep, x, state.x), torch.where(keep, v, state.v)
        C, J = torch.where(keep.unsqueeze(-1), C, state.C), torch.where(alive, J, state.J)
    t = state.t + dt
    neighbours = forces.neighbours if forces.neighbours is not None else state.neighbours
    new = state.replace(x=x, v=v, C=C, J=J, left=left, t=t, alive=~left & (state.entry_time <= t),
                        neighbours=neighbours)
    return new, grid
