"""Stop a run at the first non-finite value, naming the step, the term and the particles affected.

The fast path is one reduction per step (`is_finite`); only when it fails is the step replayed
term by term (`diagnose`) to say which term went non-finite first.
"""

from __future__ import annotations

import torch

from crowdflow.errors import NumericalError
from crowdflow.mpm.forces import force_context, terms_in_order
from crowdflow.mpm.params import MaterialParams
from crowdflow.mpm.scene import Scene
from crowdflow.mpm.state import ParticleState


def is_finite(state: ParticleState) -> bool:
    """Whether every position, velocity, C and J is finite (one reduction)."""
    total = state.x.detach().sum() + state.v.detach().sum() + state.C.detach().sum() + state.J.detach().sum()
    return bool(torch.isfinite(total))


def bad_rows(t: torch.Tensor) -> torch.Tensor:
    """[N] bool, rows with any non-finite entry."""
    t = t.detach()
    return ~torch.isfinite(t.flatten(1)).all(-1) if t.ndim > 1 else ~torch.isfinite(t)


def check_inputs(state: ParticleState, params: MaterialParams, step_index: int) -> NumericalError | None:
    """The error for a non-finite input of the alive particles (state or eps / k), or None."""
    alive = ~state.left & (state.entry_time <= state.t)
    inputs = {"position": state.x, "velocity": state.v, "C": state.C, "J": state.J}
    for name in ("eps", "k"):
        val = torch.as_tensor(getattr(params, name))
        inputs[name] = val.expand(state.n) if val.ndim == 0 else val
    for name, val in inputs.items():
        bad = bad_rows(val) & alive
        if bool(bad.any()):
            return NumericalError(f"step {step_index} (t={state.t:.4g} s): input {name} is non-finite for "
                                  f"{int(bad.sum())} particles", "check the initial state and parameters")
    return None


def diagnose(state: ParticleState, scene: Scene, params: MaterialParams, dt: float, step_index: int,
             after: ParticleState) -> NumericalError:
    """The error for a step that produced non-finite values: replay it, name the first bad part."""
    where = f"step {step_index} (t={state.t:.4g} s)"
    bad_input = check_inputs(state, params, step_index)
    if bad_input is not None:
        return bad_input
    ctx = force_context(state, scene, params, dt)
    for term in terms_in_order(params.terms + scene.body_forces):
        c = term.contribution(ctx)
        bad = torch.zeros_like(ctx.alive)
        for part in (c.force, c.affine):
            if part is not None:
                bad = bad | bad_rows(part)
        if bool(bad.any()):
            return NumericalError(f"{where}: term '{term.name}' is non-finite for {int(bad.sum())} particles",
                                  "lower dt (cfl) or check eps, k and the radii")
    bad = bad_rows(after.x) | bad_rows(after.v) | bad_rows(after.C) | bad_rows(after.J)
    return NumericalError(f"{where}: term 'grid update' (grid forces, eq. 3-7) is non-finite for "
                          f"{int(bad.sum())} particles", "check the grid-force callbacks and lower dt (cfl)")
