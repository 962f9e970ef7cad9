"""train, predict and simulate step time with the engine's one loop (`crowdflow.mpm.rollout.advance`),
so the invariant, hard-case and fuzz tests of that loop protect what they run; the loop's CFL bound
covers the learned terms and the goal relaxation, and a substep limit is an error naming the figure."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
import torch

import crowdflow.mpm.rollout as engine
from crowdflow.errors import NumericalError
from crowdflow.mpm.cfl import GOAL_STEP, stable_dt
from crowdflow.io.grid import GridSpec
from crowdflow.mpm.params import MaterialParams
from crowdflow.mpm.scene import Scene
from crowdflow.mpm.state import ParticleState


@pytest.fixture(autouse=True)
def _one_thread(one_torch_thread):
    """One torch thread, restored afterwards."""


@pytest.fixture
def spy(monkeypatch):
    """Every call of the engine's advance, with the substeps it took."""
    calls: list[int] = []
    real = engine.advance

    def advance(*args, **kw):
        out = real(*args, **kw)
        calls.append(out.substeps)
        return out
    monkeypatch.setattr(engine, "advance", advance)
    return calls


def test_train_steps_through_the_engine_loop(spy):
    from crowdflow.learn.data import series_from_fields
    from crowdflow.learn.train import TrainOptions, train
    from crowdflow.learn.variants import load_variant
    from tests.test_train import drifting_blob
    ds = drifting_blob(20)
    train(load_variant("fluid"), [series_from_fields(ds.isel(time=slice(0, 14)))],
          [series_from_fields(ds.isel(time=slice(14, 20)))],
          opts=TrainOptions(radius=0.3, epochs=1, clip_s=0.2, clips_per_epoch=1))
    assert len(spy) >= 2 and min(spy) >= 1  # the training clip's frames and the validation's


def test_predict_steps_through_the_engine_loop_and_reports_its_substeps(spy):
    from crowdflow.learn.model import CrowdMPM, DataScales, rollout
    from crowdflow.learn.sampling import sample_from_frame
    from crowdflow.learn.variants import load_variant
    from tests.test_train import GRID, drifting_blob
    ds = drifting_blob(10)
    model = CrowdMPM(load_variant("crowd"), DataScales(radius=0.3, velocity_scale=1.0, frame_dt=0.1))
    state = sample_from_frame(ds, 0, radius=0.3, seed=0)
    with torch.no_grad():
        out = rollout(model, state, Scene.build(GRID), [0.1, 0.2, 1.0], residual=False)
    assert spy == out.substeps and len(spy) == 3
    assert out.substeps[2] > out.substeps[0]  # a longer interval takes more CFL steps
    assert out.velocity.shape == (3, GRID.ny, GRID.nx, 2)


def test_simulate_steps_through_the_engine_loop(spy):
    from crowdflow.sim.run import Material, make_crowd, simulate_scene
    from crowdflow.sim.scene_file import load_scene
    cfg = load_scene("bottleneck")
    crowd = make_crowd(cfg, duration=0.3, rng=np.random.default_rng(0))
    rec, _ = simulate_scene(cfg, Material.from_values(cfg.material).params(cfg.radius), duration=0.3,
                            fps=cfg.fps, crowd=crowd)
    assert len(spy) == round(0.3 * cfg.fps) and rec.steps == sum(spy) and rec.seconds > 0


def _crowd(n: int = 40, speed: float = 0.5) -> tuple[ParticleState, Scene]:
    g = torch.Generator().manual_seed(0)
    x = 2.0 + torch.rand(n, 2, generator=g) * 6.0
    v = torch.zeros(n, 2)
    v[:, 0] = speed
    return ParticleState.create(x, v, radius=0.2), Scene.build(GridSpec(x0=0.0, y0=0.0, dx=0.5, nx=20, ny=20))


def test_cfl_bound_follows_the_learned_per_particle_stiffness():
    s, scene = _crowd()
    soft = MaterialParams(eps=torch.full((s.n,), 1.0), k=torch.zeros(()), r_a=0.15, r_b=0.25, terms=("stress",))
    eps = torch.full((s.n,), 1.0)
    eps[3] = 400.0  # one stiff particle, as NN_eps may give
    stiff = soft.replace(eps=eps)
    assert stable_dt(s, scene, stiff) == pytest.approx(stable_dt(s, scene, soft) / 20.0, rel=1e-6)
    calls = []
    out = engine.advance(s, scene, lambda st: calls.append(1) or stiff, 0.5)
    assert out.substeps == math.ceil(0.5 / stable_dt(s, scene, stiff) - 1e-9) and len(calls) == out.substeps


def test_goal_relaxation_bounds_the_step():
    s, scene = _crowd(speed=0.0)
    scene = Scene.build(scene.grid, goals=[shapely.box(9.0, 4.0, 10.0, 6.0)], body_forces=("goal",))
    p = MaterialParams(eps=0.0, k=0.0, r_a=0.15, r_b=0.25, goal_weight=0.3, goal_tau=0.02, terms=())
    dt = stable_dt(s, scene, p)
    assert dt * p.goal_weight / p.goal_tau == pytest.approx(GOAL_STEP)
    assert engine.advance(s, scene, p, 0.4).substeps == math.ceil(0.4 / dt - 1e-9)


def test_hitting_the_substep_limit_is_an_error_naming_the_figure():
    s, scene = _crowd(speed=5.0)
    p = MaterialParams(eps=0.0, k=0.0, r_a=0.15, r_b=0.25, terms=())
    need = math.ceil(1.0 / stable_dt(s, scene, p) - 1e-9)
    assert need > 10
    with pytest.raises(NumericalError, match=f"needs {need} substeps.*limit of 10"):
        engine.advance(s, scene, p, 1.0, max_substeps=10)
    with pytest.raises(NumericalError, match="limit of 10"):
        engine.rollout(s, scene, p, frame_dt=1.0, n_frames=2, max_substeps=10)
    assert engine.advance(s, scene, p, 1.0, max_substeps=need).substeps == need  # at the limit: no error


def test_a_held_material_is_evaluated_once_per_hold_and_otherwise_every_substep():
    """`hold_s` (a learned material held over a frame interval's CFL substeps) calls the material
    again only once that long has passed; without it, every substep calls it."""
    s, scene = _crowd(speed=5.0)
    p = MaterialParams(eps=0.0, k=0.0, r_a=0.15, r_b=0.25, terms=())
    calls: list[float] = []

    def material(state):
        calls.append(state.t)
        return p
    n = engine.advance(s, scene, material, 1.0).substeps
    assert n > 4 and len(calls) == n
    calls.clear()
    assert engine.advance(s, scene, material, 1.0, hold_s=1.0).substeps == n
    assert len(calls) == 1  # the interval's first material, held to its end
    calls.clear()
    dt = 1.0 / n
    engine.advance(s, scene, material, 1.0, hold_s=2 * dt)
    assert len(calls) == math.ceil(n / 2)  # every second substep
    calls.clear()
    engine.rollout(s, scene, material, frame_dt=0.5, n_frames=2, hold_s=0.5)
    assert len(calls) == 2  # one per frame interval
