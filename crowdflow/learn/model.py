"""CrowdMPM as a learnable model: a variant's networks wired into the engine's step.

`CrowdMPM` holds the learned parts of one variant and the data scales they need (particle
radius r_p, a typical speed); `rollout` advances people from one observed frame through
the engine's loop (`crowdflow.mpm.rollout`: CFL substeps over every active term, the finiteness
check, people entering between frames), and returns the grid velocity at every asked time (P2G of the people's velocities: the field the
observation is compared with). Per step: eps_p = eps0 (1 + 0.8 tanh NN_eps) and
k_p = k0 (1 + 0.8 tanh NN_k) (docs/METHOD.md step 1), the grid callbacks alpha (m v) (step 7) and the
CVAE residual m * velocity_scale * x^ (eq. 14).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field

import torch
from torch import nn

from crowdflow.learn.variants import EPS_GLOBAL, GOAL_LEARNED, Variant
from crowdflow.mpm.neighbours import apart, neighbour_pairs, tile_span
from crowdflow.mpm.params import REPULSION, STRESS, MaterialParams
from crowdflow.mpm.scene import Scene
from crowdflow.mpm.state import PER_PARTICLE, ParticleState
from crowdflow.mpm import rollout as engine
from crowdflow.mpm.forces import Contribution
from crowdflow.mpm.step import p2g_with_forces
from crowdflow.mpm.transfer import g2p, p2g, stencil, velocity_from_momentum
from crowdflow.nn.alpha import AlphaNet, alignment_force
from crowdflow.nn.cvae import ResidualCVAE, residual_force
from crowdflow.nn.contconv import pair_stencil
from crowdflow.nn.eps_k import ParticleParameterNet, forward_both, same_architecture

# Goal attraction f = w m (v_d e - v) / tau (sec. 3.5): a relaxation rate w / tau towards the desired velocity.
# Chosen on the demo's VALIDATION frames (2 s Errvel (px/s)^2, one checkpoint, desired speed = the training
# fields' mean speed per cell): w 0.03 13.3, 0.1 12.0, 0.2 10.9, 0.3 10.3 (persistence 10.1); with one speed
# for everyone (the crowd's RMS speed) and w 0.03 the test Errvel was 36.
GOAL_WEIGHT = 0.3
GOAL_TAU = 0.02  # s
# The relaxation rate w / tau and a factor on the desired speed are learned (log-parameters, starting at the values
# above and 1): the social force model's (v0 e - v) / tau with tau and v0 fitted to the scene, on their own
# Adam rate (the networks' rate moves a log-scalar by ~1e-3 per step).
GOAL_PARAMETERS = ("log_goal_rate", "log_goal_speed")
GOAL_LR = 0.02


@dataclass(frozen=True, kw_only=True)
class DataScales:
    """Scales of the data a model is trained on (kept in the checkpoint).

    Attributes:
        radius: particle radius r_p (space units).
        velocity_scale: typical speed of the crowd (space units s-1): inputs are divided by it.
        space_units: `px` or `m`.
        frame_dt: the training fields' frame interval (s): the CVAE's residual is a velocity
            change per frame interval in units of velocity_scale.
    """

    radius: float
    velocity_scale: float
    space_units: str = "px"
    frame_dt: float = 1.0


class CrowdMPM(nn.Module):
    """The learned parts of a variant.

    Attributes:
        variant: the configuration.
        scales: the data scales.
        log_eps: scalar log(eps / eps0) (the `fluid` variant's one parameter), else None.
        eps_net, k_net, alpha_net, cvae: the variant's networks (None where absent).
    """

    def __init__(self, variant: Variant, scales: DataScales) -> None:
        super().__init__()
        self.variant = variant
        self.scales = scales
        m = variant.material
        self.eps0 = m.eps_scale * scales.radius**2  # eq. 9's eps0, space units^2 s-2 (density 1)
        self.k0 = m.k_scale * scales.radius**3  # eq. 10's k0, force units (density 1)
        self.log_eps = nn.Parameter(torch.zeros(())) if variant.eps == EPS_GLOBAL else None
        self.eps_net = ParticleParameterNet(variant.eps_net) if variant.eps != EPS_GLOBAL else None
        self.k_net = ParticleParameterNet(variant.k_net) if variant.repulsion else None
        self.alpha_net = AlphaNet(variant.alpha_net) if variant.alignment else None
        self.cvae = ResidualCVAE(variant.cvae) if variant.residual else None
        goal = {"log_goal_rate": torch.tensor(math.log(GOAL_WEIGHT / GOAL_TAU)),  # log(1/tau), tau in s
                "log_goal_speed": torch.zeros(())}  # log of the factor on the desired speed field
        for name, value in goal.items():
            if variant.goal == GOAL_LEARNED:
                setattr(self, name, nn.Parameter(value))
            else:
                self.register_buffer(name, value, persistent=False)
        self.desired_speed: tuple | None = None  # (grid, [ny * nx] speed) of the goal force, see set_desired_speed
        self.start_speed: tuple | None = None  # (grid, [B * ny * nx, 1], B) of the rollouts now running, see `speeds`

    def set_desired_speed(self, grid, speed) -> None:
        """The goal force's desired speed v_d as a field (space units s-1, [ny, nx] on `grid`).

        A dense queue stands almost still while the door lets people walk at full speed: one v_d for
        everyone either drives the queue or holds the door back. The training fields' mean speed per cell
        gives each person the speed people had where they stand (interpolated each step, eq. 5's weights).
        """
        self.desired_speed = (grid, torch.as_tensor(speed, dtype=torch.float32).reshape(-1, 1))

    def desired_speed_at(self, x: torch.Tensor, tile: torch.Tensor | None = None) -> torch.Tensor | float:
        """[N] v_d at the people's positions: the running rollouts' own field (`speeds`), else the
        training field, else the velocity scale."""
        if self.start_speed is not None:
            grid, speed, copies = self.start_speed
            st = stencil(x.detach(), grid, tile if copies > 1 else None, copies)
            return g2p(st, speed.to(device=x.device, dtype=x.dtype))[:, 0]
        if self.desired_speed is None:
            return self.scales.velocity_scale
        grid, speed = self.desired_speed
        return g2p(stencil(x.detach(), grid), speed.to(device=x.device, dtype=x.dtype))[:, 0]

    @contextmanager
    def speeds(self, grid, observed: torch.Tensor | None):
        """Within the block, rollouts take their desired speed from `observed` ([B, ny, nx], one field
        per copy of a tiled scene, NaN where unseen: the training field's, else the velocity scale).
        None leaves the desired speed as it is."""
        if observed is None:
            yield
            return
        fallback = torch.full((grid.ny * grid.nx,), float(self.scales.velocity_scale))
        if self.desired_speed is not None and self.desired_speed[1].numel() == grid.ny * grid.nx:
            fallback = self.desired_speed[1].reshape(-1).float()
        field = observed.reshape(observed.shape[0], -1).float()
        field = torch.where(torch.isnan(field), fallback.expand_as(field), field)
        before = self.start_speed
        self.start_speed = (grid, field.reshape(-1, 1), int(observed.shape[0]))
        try:
            yield
        finally:
            self.start_speed = before

    @contextmanager
    def speeds_of_copies(self, copies: list[int]):
        """Within the block, only the fields of these copies (renumbered 0..), for a rollout of a
        subset of a tiled scene's copies (`crowdflow.learn.batch.select_tiles`)."""
        if self.start_speed is None or len(copies) == self.start_speed[2]:
            yield
            return
        grid, speed, n = self.start_speed
        before = self.start_speed
        self.start_speed = (grid, speed.reshape(n, -1)[copies].reshape(-1, 1), len(copies))
        try:
            yield
        finally:
            self.start_speed = before

    @property
    def material_hold_s(self) -> float:
        """How long the learned eps and k are held over CFL substeps (s): one training frame interval.

        The networks are most of a step's cost. Evaluated once per frame interval instead of every
        substep (about 2 per frame on the demo), a 4-epoch demo `full` model validated at Errvel
        15.28 either way and its test Errvel at 0.5 / 1 / 2 s stayed 5.84 / 7.67 / 9.08 (9.09 with
        every substep), for fewer network calls.
        """
        return float(self.scales.frame_dt)

    @property
    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def deterministic_parameters(self) -> list[nn.Parameter]:
        mods = [self.eps_net, self.k_net, self.alpha_net]
        out = [self.log_eps] if self.log_eps is not None else []
        return out + [p for m in mods if m is not None for p in m.parameters()] + self.goal_parameters()

    def goal_parameters(self) -> list[nn.Parameter]:
        """The goal relaxation's learned log-rate and log speed factor (used where the scene has the goal force)."""
        return [getattr(self, name) for name in GOAL_PARAMETERS] if self.variant.goal == GOAL_LEARNED else []

    @property
    def goal_rate(self) -> torch.Tensor:
        """1 / tau of the goal relaxation (s-1)."""
        return torch.exp(self.log_goal_rate)

    def residual_parameters(self) -> list[nn.Parameter]:
        return list(self.cvae.parameters()) if self.cvae is not None else []

    def material(self, state: ParticleState) -> MaterialParams:
        """Per-particle eps and k for this step (docs/METHOD.md step 1)."""
        m = self.variant.material
        r = self.scales.radius
        dtype, dev = state.x.dtype, state.x.device
        nets = [n for n in (self.eps_net, self.k_net) if n is not None]
        stencils: dict = {}
        if nets:
            alive = torch.nonzero(state.alive).squeeze(1)
            reach = max(n.config.radius_factor for n in nets) * r
            xa = state.x[alive]
            i, j = neighbour_pairs(apart(xa, None if state.tile is None else state.tile[alive], tile_span(xa, reach)),
                                   reach)
            pairs = (alive[i], alive[j])
        vs = self.scales.velocity_scale

        def stencil(net: ParticleParameterNet):
            key = (net.config.radius_factor, net.config.kernel)  # one geometry per ball and filter size
            if key not in stencils:
                ii, jj = pairs
                radius = net.config.radius_factor * r
                if net.config.radius_factor < reach / r:
                    d2 = ((state.x[ii] - state.x[jj]) ** 2).sum(-1).detach()
                    inside = d2 < radius * radius
                    ii, jj = ii[inside], jj[inside]
                stencils[key] = pair_stencil(state.x, (ii, jj), radius, kernel=net.config.kernel)
            return stencils[key]

        def factor(net: ParticleParameterNet) -> torch.Tensor:
            return net(positions=state.x, velocity=state.v, particle_radius=r, velocity_scale=vs, stencil=stencil(net))

        both = self.log_eps is None and self.eps_net is not None and self.k_net is not None
        if both and same_architecture(self.eps_net, self.k_net):  # NN_eps and NN_k as one network
            f_eps, f_k = forward_both(self.eps_net, self.k_net, velocity=state.v, velocity_scale=vs,
                                      stencil=stencil(self.eps_net))
            eps, k = self.eps0 * f_eps, self.k0 * f_k
        else:
            eps = self.eps0 * (torch.exp(self.log_eps.to(dtype)) if self.log_eps is not None else factor(self.eps_net))
            k = self.k0 * factor(self.k_net) if self.k_net is not None else torch.zeros((), dtype=dtype, device=dev)
        return MaterialParams(eps=eps, k=k, r_a=torch.tensor(m.r_a_factor * r, dtype=dtype, device=dev),
                              r_b=torch.tensor(m.r_b_factor * r, dtype=dtype, device=dev), gamma=m.gamma,
                              desired_speed=self.desired_speed_at(state.x, state.tile) * torch.exp(
                                  self.log_goal_speed.to(dtype)),
                              goal_weight=self.goal_rate.to(dtype), goal_tau=1.0,
                              terms=(STRESS, REPULSION) if self.k_net is not None else (STRESS,))

    def grid_forces(self, *, residual: bool, generator: torch.Generator | None) -> list:
        """The grid callbacks of this variant (alignment; the CVAE's prior sample when residual).

        A CVAE whose output layer is still zero (a checkpoint kept before the residual stage trained it) adds
        exactly nothing: without gradients it is left out, so a rollout skips its decoders (on the held-out
        Juelich eval, 33.7 s of the model's 67.8 s). With gradients it stays in: training reaches its last layer
        through it."""
        vs = self.scales.velocity_scale
        out = []
        if self.alpha_net is not None:
            net = self.alpha_net
            out.append(lambda v, m: alignment_force(net(v, m, velocity_scale=vs), v, m))
        if residual and self.cvae is not None and (torch.is_grad_enabled() or not self.cvae.inert):
            cvae = self.cvae

            def residual_cb(v, m):  # [ny, nx, 2] or a batch [B, ny, nx, 2] of a tiled scene
                one = v.dim() == 3
                x = cvae.sample(v.unsqueeze(0) if one else v, m.unsqueeze(0) if one else m, velocity_scale=vs,
                                generator=generator)
                return residual_force(x[0] if one else x, m, vs / self.scales.frame_dt)
            out.append(residual_cb)
        return out


def observe(state: ParticleState, grid, tiles: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """The field of the people as the engine's next step sees it: APIC P2G (eq. 2) of their momentum.

    Node i gets sum_p w_ip m_p (v_p + C_p (x_i - x_p)) / sum_p w_ip m_p: the grid velocity a step starts
    from before its forces (the engine's own scatter, `mpm.step.p2g_with_forces`, without forces). The
    affine term makes the observation exact for an affine velocity field whatever the people's spacing;
    P2G of v alone smooths a gathered field a second time.

    Returns:
        velocity [ny, nx, 2] (0 where no one is) and mass [ny, nx]; on a scene tiled `tiles` > 1
        times (people on copy state.tile), [B, ny, nx, 2] and [B, ny, nx].
    """
    mass = torch.where(state.alive, state.mass, torch.zeros_like(state.mass))
    st = stencil(state.x, grid, state.tile, tiles)
    node_mass, momentum = p2g_with_forces(st, state, mass, Contribution(), 0.0)
    v = velocity_from_momentum(momentum, node_mass)
    shape = (grid.ny, grid.nx) if tiles == 1 else (tiles, grid.ny, grid.nx)
    return v.reshape(*shape, 2), node_mass.reshape(shape)


def observe_persons(state: ParticleState, grid, tiles: int = 1) -> torch.Tensor:
    """[ny, nx] (or [B, ny, nx] on a tiled scene) sum_p w_ip m_p n_p over the people in the scene: the crowd area
    of the persons they stand for (n_p = state.persons), the mass a density forecast reads; `observe`'s mass
    where every particle is one person. The step never reads it."""
    return _persons_mass(state.x, state.alive, state.mass * state.persons, grid, state.tile, tiles)


def _persons_mass(x: torch.Tensor, alive: torch.Tensor, weight: torch.Tensor, grid, tile=None, tiles: int = 1):
    w = torch.where(alive, weight, torch.zeros_like(weight))
    x = torch.where(alive.unsqueeze(-1), x, torch.zeros_like(x))  # people not in the scene may be NaN-padded
    shape = (grid.ny, grid.nx) if tiles == 1 else (tiles, grid.ny, grid.nx)
    return p2g(stencil(x, grid, tile, tiles), w.unsqueeze(-1)).reshape(shape)


def persons_along(out: Rollout, grid) -> torch.Tensor:
    """[T, ny, nx] `observe_persons` at each output time of a one-scene `rollout` (from its recorded positions)."""
    weight = out.state.mass * out.state.persons
    return torch.stack([_persons_mass(x, alive, weight, grid) for x, alive in zip(out.positions, out.alive)])


@dataclass
class Rollout:
    """Attributes:
        velocity: [T, ny, nx, 2] predicted grid velocity at the asked times.
        mass: [T, ny, nx] the people's grid mass then.
        positions: [T, N, 2] people's positions then (detached); alive: [T, N] bool.
        state: the final particle state.
        substeps: [T] engine steps taken to reach each time.
    """

    velocity: torch.Tensor
    mass: torch.Tensor
    positions: torch.Tensor
    alive: torch.Tensor
    state: ParticleState
    substeps: list[int] = field(default_factory=list)


def rollout(model: CrowdMPM, state: ParticleState, scene: Scene, times: torch.Tensor | list[float], *,
            residual: bool = True, generator: torch.Generator | None = None,
            entries: Callable[[int, torch.Tensor], ParticleState | None] | None = None) -> Rollout:
    """Roll the people forward to each of `times` (absolute, s, increasing, > state.t).

    Args:
        model: the learned parts.
        state: people at the start (state.t).
        scene: the static scene (grid, walls, exits).
        times: [T] times to report the field at (continuous: any values).
        residual: use the CVAE residual (where the variant has one).
        generator: random source of the CVAE's latent samples.
        entries: people who enter the view: called after reaching times[k] with k and the people's
            grid mass then ([ny, nx]); the people it returns join from that time on.
    """
    forces = model.grid_forces(residual=residual, generator=generator)

    def between(k: int, s: ParticleState, mass: torch.Tensor) -> ParticleState:
        new = entries(k, mass) if entries is not None else None
        return join(s, new.to(device=s.x.device)) if new is not None and new.n else s

    out = engine.rollout(state, scene, model.material, times=times, grid_force=forces or None,
                         cfl=model.variant.train.max_substep_cfl, hold_s=model.material_hold_s,
                         observe=lambda s, _: observe(s, scene.grid, scene.tiles),
                         between=between if entries is not None else None)
    pos, alive = out.positions, out.alive
    if len({p.shape[0] for p in pos}) > 1:  # people joined: pad the earlier frames' tensors
        n_all = pos[-1].shape[0]
        pos = [torch.cat((p, p.new_full((n_all - p.shape[0], 2), float("nan")))) for p in pos]
        alive = [torch.cat((a, a.new_zeros(n_all - a.shape[0]))) for a in alive]
    return Rollout(velocity=out.velocity, mass=out.mass, positions=torch.stack(pos), alive=torch.stack(alive),
                   state=out.state, substeps=out.substeps)


def join(state: ParticleState, new: ParticleState) -> ParticleState:
    """People `new` join `state` now (their tensors appended; they are alive from now on)."""
    if new.n == 0:
        return state
    new = new.replace(entry_time=torch.full_like(new.entry_time, state.t), t=state.t,
                      alive=torch.ones_like(new.alive))
    cat = {name: torch.cat((getattr(state, name), getattr(new, name))) for name in PER_PARTICLE}
    if state.tile is not None or new.tile is not None:
        def tile_of(s: ParticleState):
            return s.tile if s.tile is not None else s.x.new_zeros(s.n, dtype=torch.long)
        cat["tile"] = torch.cat((tile_of(state), tile_of(new)))
    return state.replace(**cat)
