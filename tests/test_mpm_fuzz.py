"""Hypothesis fuzzing over random small scenes: finite, inside the walls, mass kept but for exits."""

import shapely
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as hs

from crowdflow.io.grid import GridSpec
from crowdflow.mpm.rollout import rollout
from crowdflow.mpm.scene import Scene
from crowdflow.mpm.state import ParticleState
from crowdflow.mpm.step import step_full
from crowdflow.mpm.testing import crowd_params


@hs.composite
def scenes(draw):
    nx, ny = draw(hs.integers(4, 10)), draw(hs.integers(4, 10))
    dx = draw(hs.sampled_from([0.5, 1.0, 2.0]))
    grid = GridSpec(x0=0.0, y0=0.0, dx=dx, nx=nx, ny=ny)
    walk = shapely.box(dx, dx, (nx - 1) * dx, (ny - 1) * dx)
    obstacles = []
    if draw(hs.booleans()) and nx >= 7 and ny >= 7:  # a pillar one cell or more thick
        cx, cy = draw(hs.integers(3, nx - 4)), draw(hs.integers(3, ny - 4))
        obstacles.append(shapely.box(cx * dx, cy * dx, (cx + 1.5) * dx, (cy + 1.5) * dx))
    exits = [shapely.box((nx - 2) * dx, dx, (nx - 1) * dx, (ny - 1) * dx)] if draw(hs.booleans()) else []
    body = ("goal",) if draw(hs.booleans()) else ()
    scene = Scene.build(grid, walkable=walk, obstacles=obstacles, exits=exits,
                        goals=[shapely.box((nx - 2) * dx, dx, (nx - 1) * dx, (ny - 1) * dx)], body_forces=body)
    n = draw(hs.integers(0, 40))
    seed = draw(hs.integers(0, 10_000))
    g = torch.Generator().manual_seed(seed)
    # people anywhere in the walkable area (rejection sampling on the shapely polygon)
    cand = torch.rand(8 * n + 8, 2, generator=g) * torch.tensor([nx * dx, ny * dx])
    inside = torch.as_tensor(shapely.contains_xy(scene.walkable, cand[:, 0].numpy(), cand[:, 1].numpy()))
    x = cand[inside][:n]
    speed = draw(hs.sampled_from([0.0, 1.0, 10.0, 100.0]))
    v = torch.randn(x.shape[0], 2, generator=g) * speed
    together = draw(hs.booleans())  # some at one spot
    if together and x.shape[0] >= 3:
        x[1:3] = x[0]
    return scene, ParticleState.create(x, v, radius=0.2 * dx)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=scenes(), terms=hs.sampled_from([(), ("stress",), ("repulsion",), ("stress", "repulsion")]),
       frame_dt=hs.sampled_from([0.02, 0.2]))
def test_random_scenes_stay_finite_inside_and_keep_their_mass(case, terms, frame_dt):
    scene, s = case
    dx = scene.grid.dx
    params = crowd_params(terms=terms, r_a=0.15 * dx, r_b=0.3 * dx)
    out = rollout(s, scene, params, frame_dt=frame_dt, n_frames=4)
    f = out.state
    for t in (f.x, f.v, f.C, f.J, out.velocity):
        assert torch.isfinite(t).all()
    assert shapely.contains_xy(scene.walkable, f.x[:, 0].numpy(), f.x[:, 1].numpy()).all()
    _, grid = step_full(f, scene, params, 1e-3)  # the grid holds exactly the people still in
    assert torch.allclose(grid.mass.sum(), f.mass[f.alive].sum(), rtol=1e-4, atol=1e-6)
    per_frame = out.mass.sum((1, 2))
    assert (per_frame[1:] <= per_frame[:-1] * (1 + 1e-5) + 1e-6).all()  # only exits take mass away
    if not scene.exits:
        assert not f.left.any()


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=scenes(), variant=hs.sampled_from(["fluid", "crowd", "full"]), frame_dt=hs.sampled_from([0.02, 0.2]),
       seed=hs.integers(0, 100))
def test_random_scenes_under_a_learned_model_stay_finite_inside_and_keep_their_mass(case, variant, frame_dt, seed):
    """The loop train and predict run (`crowdflow.learn.model.rollout`), with untrained networks."""
    from crowdflow.learn.model import CrowdMPM, DataScales
    from crowdflow.learn.model import rollout as model_rollout
    from crowdflow.learn.variants import load_variant
    scene, s = case
    if s.n == 0:
        return
    torch.manual_seed(seed)
    model = CrowdMPM(load_variant(variant), DataScales(radius=0.2 * scene.grid.dx, velocity_scale=1.0,
                                                       frame_dt=frame_dt))
    with torch.no_grad():
        out = model_rollout(model, s, scene, [s.t + k * frame_dt for k in (1, 2, 3)],
                            generator=torch.Generator().manual_seed(seed))
    f = out.state
    for t in (f.x, f.v, f.C, f.J, out.velocity):
        assert torch.isfinite(t).all()
    assert shapely.contains_xy(scene.walkable, f.x[:, 0].numpy(), f.x[:, 1].numpy()).all()
    assert len(out.substeps) == 3 and min(out.substeps) >= 1
    per_frame = out.mass.sum((1, 2))
    assert (per_frame[1:] <= per_frame[:-1] * (1 + 1e-5) + 1e-6).all()  # only exits take mass away
