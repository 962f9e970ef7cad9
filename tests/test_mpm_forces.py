"""Each force term on its own, and the registry that selects them."""

import math

import pytest
import shapely
import torch

from crowdflow.errors import BadInput
from crowdflow.mpm import forces
from crowdflow.mpm.forces import check_terms, force_context, registry
from crowdflow.mpm.forces.repulsion import saturate
from crowdflow.io.grid import GridSpec
from crowdflow.mpm.scene import Scene
from crowdflow.mpm.state import ParticleState
from crowdflow.mpm.step import step_full
from crowdflow.mpm.testing import crowd_params

GRID = GridSpec(x0=0.0, y0=0.0, dx=1.0, nx=10, ny=10)
OPEN = Scene.build(GRID)


def context(state, scene=OPEN, params=None):
    return force_context(state, scene, params or crowd_params(), 0.01)


def test_unknown_term_lists_the_valid_ones():
    with pytest.raises(BadInput) as err:
        check_terms(["stress", "alignment"])
    assert err.value.line() == "unknown force term 'alignment'; valid terms: stress, repulsion, goal, centripetal"
    s = ParticleState.create(torch.tensor([[5.0, 5.0]]), radius=0.2)
    with pytest.raises(BadInput, match="valid terms"):
        step_full(s, OPEN, crowd_params(terms=("stres",)), 0.01)


def test_a_term_not_listed_is_never_computed(monkeypatch):
    def boom(ctx):
        raise AssertionError("repulsion computed although not listed")
    monkeypatch.setitem(registry(), "repulsion", forces.Term("repulsion", "material", boom, ""))
    s = ParticleState.create(torch.tensor([[5.0, 5.0], [5.1, 5.0]]), radius=0.2)
    step_full(s, OPEN, crowd_params(terms=("stress",)), 0.01)
    with pytest.raises(AssertionError, match="not listed"):
        step_full(s, OPEN, crowd_params(terms=("stress", "repulsion")), 0.01)


def test_stress_pushes_a_compressed_crowd_apart_and_pulls_a_stretched_one():
    s = ParticleState.create(torch.tensor([[5.0, 5.0]]), radius=0.2)
    c = registry()["stress"].contribution(context(s.replace(J=torch.tensor([0.8]))))
    assert c.affine[0, 0, 0] > 0 and c.affine[0, 0, 1] == 0  # G = g I, g > 0 when J < 1: outward
    c = registry()["stress"].contribution(context(s.replace(J=torch.tensor([1.2]))))
    assert c.affine[0, 0, 0] < 0


def test_repulsion_pushes_apart_along_the_line_and_is_bounded_at_contact():
    p = crowd_params(terms=("repulsion",))
    for gap in (0.5, 2 * 0.15 + 1e-6, 0.0001):  # in the comfort zone, touching, overlapping
        s = ParticleState.create(torch.tensor([[5.0, 5.0], [5.0 + gap, 5.0]]), radius=0.2)
        f = registry()["repulsion"].contribution(context(s, params=p)).force
        assert f[0, 0] <= 0 and f[1, 0] >= 0 and torch.allclose(f[0], -f[1])
        assert f.abs().max() <= p.k * -math.log(p.log_floor) + 1e-6
    s = ParticleState.create(torch.tensor([[5.0, 5.0], [5.0 + 0.61, 5.0]]), radius=0.2)  # beyond 2 r_b
    assert torch.count_nonzero(registry()["repulsion"].contribution(context(s, params=p)).force) == 0


def test_traction_is_removed_along_the_contact_direction_only():
    s = ParticleState.create(torch.tensor([[5.0, 5.0], [5.4, 5.0]]), radius=0.2).replace(J=torch.tensor([0.9, 0.9]))
    ctx = context(s, params=crowd_params(terms=("stress", "repulsion")))
    g = registry()["stress"].contribution(ctx).affine
    a = registry()["repulsion"].contribution(ctx).affine
    total = g + a
    assert torch.allclose(total[:, 0, 0], torch.zeros(2), atol=1e-7)  # along x: resistance replaces stress
    assert torch.allclose(total[:, 1, 1], g[:, 1, 1])  # across: the stress is untouched


def test_saturated_projection_never_exceeds_one_direction_once():
    e = torch.tensor([[1.0, 0.0]])
    M = (e.T @ e).expand(3, 2, 2) * torch.tensor([1.0, 2.0, 3.0])[:, None, None]  # 1, 2, 3 neighbours on x
    P = saturate(M)
    assert torch.allclose(P, (e.T @ e).expand(3, 2, 2), atol=1e-5)
    ring = saturate(torch.eye(2).expand(1, 2, 2) * 3.0)  # surrounded: the whole stress replaced
    assert torch.allclose(ring, torch.eye(2).expand(1, 2, 2), atol=1e-5)


def test_goal_attraction_relaxes_towards_the_desired_velocity_at_the_goal():
    scene = Scene.build(GRID, goals=[shapely.box(9.0, 0.0, 10.0, 10.0)], body_forces=("goal",))
    s = ParticleState.create(torch.tensor([[3.0, 5.0]]), torch.tensor([[0.0, 1.0]]), radius=0.2)
    p = crowd_params(desired_speed=1.3)
    f = registry()["goal"].contribution(context(s, scene, p)).force
    expected = p.goal_weight * s.mass[0] * (torch.tensor([1.3, 0.0]) - s.v[0]) / p.goal_tau
    assert torch.allclose(f[0], expected, atol=1e-5)


def test_centripetal_force_points_at_the_centre_with_m_v2_over_r():
    scene = Scene.build(GRID, centre=(5.0, 5.0), body_forces=("centripetal",))
    s = ParticleState.create(torch.tensor([[7.0, 5.0]]), torch.tensor([[0.0, 1.5]]), radius=0.2)
    f = registry()["centripetal"].contribution(context(s, scene)).force
    assert torch.allclose(f[0], torch.tensor([-(s.mass[0] * 1.5**2 / 2.0).item(), 0.0]), atol=1e-6)


def test_scene_without_goals_cannot_use_the_goal_force():
    with pytest.raises(BadInput, match="no goals"):
        Scene.build(GRID, body_forces=("goal",))
    with pytest.raises(BadInput, match="WKT"):
        Scene.build(GRID, walkable="POLYGON ((0 0, 1")
