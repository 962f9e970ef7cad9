"""The engine's error beside its cost: each step setting against a converged reference run.

The reference scene (`crowdflow.mpm.testing.bench_case`: a walled room, stress, repulsion, goal)
is rolled `HORIZON_S` seconds in frames of `FRAME_S`, each frame in k equal steps (k = 1 is the
largest step, one per frame; the reference takes `REFERENCE_SUBSTEPS`). A setting's error is the
RMS difference of the people's velocities from the reference's at every frame, relative to the
reference's RMS speed (dimensionless), with the RMS position difference (m) beside it; its cost
is the wall time per simulated second and its ratio to the one-step-per-frame setting of the same
run. The Pareto front of (cost, error) says which step to use. Reported, never asserted.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import torch

FRAME_S = 0.04  # s, one video frame at 25 fps
HORIZON_S = 1.0
SUBSTEPS = (1, 2, 4, 8, 16)
REFERENCE_SUBSTEPS = 256


@dataclass
class StepError:
    """One step setting: substeps per frame, dt (s), error and cost."""

    n: int
    per_cell: float
    substeps: int
    dt: float
    velocity_error: float
    position_error_m: float
    ms_per_simulated_s: float
    cost_ratio: float


def _roll(state, scene, params, substeps: int, frames: int):
    """Velocities and positions [frames, N, 2] at the frame ends, and the wall seconds taken."""
    from crowdflow.mpm.step import step_full

    dt = FRAME_S / substeps
    vs, xs = [], []
    s = state
    t0 = time.perf_counter()
    with torch.no_grad():
        for _ in range(frames):
            for _ in range(substeps):
                s, _ = step_full(s, scene, params, dt)
            vs.append(s.v.clone())
            xs.append(s.x.clone())
    return torch.stack(vs), torch.stack(xs), time.perf_counter() - t0


def step_errors(n: int = 1_000, per_cell: float = 2.0, *, substeps=SUBSTEPS, horizon_s: float = HORIZON_S,
                reference: int = REFERENCE_SUBSTEPS, threads: int = 1) -> list[StepError]:
    """Each setting of `substeps` per frame against the reference of `reference` substeps (one run)."""
    from crowdflow.mpm.testing import bench_case

    torch.set_num_threads(threads)
    state, scene, params = bench_case(n, per_cell=per_cell)
    frames = max(1, round(horizon_s / FRAME_S))
    v_ref, x_ref, _ = _roll(state, scene, params, reference, frames)
    alive = (~state.left).to(v_ref.dtype)[None, :, None]
    speed = float(((v_ref * alive) ** 2).sum() / (alive.sum() * frames)) ** 0.5
    out, base = [], None
    for k in substeps:
        v, x, sec = _roll(state, scene, params, k, frames)
        ms = 1e3 * sec / (frames * FRAME_S)
        base = ms if base is None else base
        dv = float((((v - v_ref) * alive) ** 2).sum() / (alive.sum() * frames)) ** 0.5
        dx = float((((x - x_ref) * alive) ** 2).sum() / (alive.sum() * frames)) ** 0.5
        out.append(StepError(n=n, per_cell=per_cell, substeps=k, dt=FRAME_S / k,
                             velocity_error=dv / speed if speed > 0 else math.nan, position_error_m=dx,
                             ms_per_simulated_s=round(ms, 3), cost_ratio=round(ms / base, 3)))
    return out


def error_rows(*, quick: bool, report=None) -> list[dict]:
    """`crowdflow bench` rows of the step settings (group engine, one scene per N)."""
    say = report or (lambda line: None)
    sizes = (75,) if quick else (75, 1_000, 10_000)
    rows = []
    for n in sizes:
        got = step_errors(n, substeps=(1, 2, 4) if quick else SUBSTEPS, reference=32 if quick else REFERENCE_SUBSTEPS,
                          horizon_s=0.4 if quick else HORIZON_S)
        for e in got:
            say(f"{'bench':<9}engine N={n:,} dt {1e3 * e.dt:.1f} ms: velocity error {e.velocity_error:.3g}, "
                f"{e.ms_per_simulated_s:.1f} ms per simulated s")
            rows.append({"group": "engine", "scene": f"room N={n:,} vs dt {1e3 * FRAME_S / (32 if quick else REFERENCE_SUBSTEPS):.2g} ms",
                         "name": f"dt {1e3 * e.dt:.3g} ms", "config": asdict(e),
                         "cost": e.ms_per_simulated_s, "cost_unit": "ms per simulated s",
                         "error": e.velocity_error, "error_unit": "RMS velocity error / RMS speed",
                         "position_error_m": e.position_error_m, "cost_ratio": e.cost_ratio})
    return rows
