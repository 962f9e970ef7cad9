"""Many clips in one engine call: the batched loss and its gradient are the per-clip sum."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
import torch

from crowdflow.io.fields import make_fields
from crowdflow.learn.batch import Item, batch_errors, groups, stack
from crowdflow.learn.data import clips_of, series_from_fields, velocity_scale
from crowdflow.learn.model import CrowdMPM, DataScales, rollout
from crowdflow.learn.train import TrainOptions, batch_loss, clip_loss, start_people
from crowdflow.learn.variants import load_variant
from crowdflow.io.grid import GridSpec
from crowdflow.mpm.scene import Scene
from crowdflow.mpm.state import ParticleState

GRID = GridSpec(x0=0.0, y0=0.0, dx=1.0, nx=12, ny=10)


def swirling_blob(n: int = 24):
    """A disc of crowd drifting right and turning: every term has something to act on."""
    yy, xx = np.meshgrid(GRID.y_centres(), GRID.x_centres(), indexing="ij")
    u = np.zeros((n, GRID.ny, GRID.nx))
    v, m = np.zeros_like(u), np.zeros_like(u)
    for t in range(n):
        blob = ((xx - 4 - 0.05 * t) ** 2 + (yy - 5) ** 2) < 10
        m[t] = 2.0 * blob
        u[t] = blob * (0.8 - 0.01 * t + 0.1 * (yy - 5))
        v[t] = blob * 0.1 * (xx - 4)
    return make_fields(grid=GRID, time=np.arange(n) / 10, fps=10, space_units="m", u=u, v=v, mass=m)


def walled_scene():
    return Scene.build(GRID, walkable=shapely.box(0.5, 0.5, 11.5, 9.5), exits=[shapely.box(11.0, 3, 11.5, 7)])


@pytest.mark.parametrize("name", ["crowd", "crowd-active"])
def test_batched_loss_and_gradient_are_the_per_clip_sum(name):
    torch.manual_seed(0)
    s = series_from_fields(swirling_blob(), label="train")
    model = CrowdMPM(load_variant(name), DataScales(radius=0.3, velocity_scale=velocity_scale([s]), space_units="m",
                                                   frame_dt=0.1))
    with torch.no_grad():  # untrained networks are near-neutral: give them weights that change the flow
        for p in model.parameters():
            p.add_(0.2 * torch.randn_like(p))
    scene = walled_scene()
    opts = TrainOptions(radius=0.3, entries=False)
    clips = [c for c in clips_of([s], 4) if len(c.frames) == 4][::5][:4]
    assert len(clips) == 4
    seeds = [11, 12, 13, 14]

    model.zero_grad()
    per_clip = torch.zeros(())
    for c, sd in zip(clips, seeds):
        loss, n = clip_loss(model, s, scene, c, opts=opts, seed=sd, residual=False)
        assert n > 0
        per_clip = per_clip + loss
    per_clip.backward()
    g_ref = [None if p.grad is None else p.grad.clone() for p in model.parameters()]  # None: unused here (goal)

    model.zero_grad()
    batched, count = batch_loss(model, [s], [scene], clips, opts=opts, seeds=seeds, residual=False)
    assert count == 4
    batched.backward()
    assert float(batched.detach()) == pytest.approx(float(per_clip.detach()), rel=1e-4)
    for g, r in zip((p.grad for p in model.parameters()), g_ref):
        assert (g is None) == (r is None)
        if r is not None:
            # float32 sums in another order: an element near 0 of a 16k-weight layer differed by 3e-9 (max 3e-3)
            assert torch.allclose(g, r, rtol=1e-3, atol=1e-5 * float(r.abs().max()) + 1e-9)
    assert any(r is not None and float(r.abs().max()) > 0 for r in g_ref)  # the gradient is not trivially zero


def test_tiled_run_keeps_each_copy_to_itself():
    """Two copies of a scene: copy 1's people alone in a run give the same field as beside copy 0's
    (no pair, stencil node or network input crosses copies), and people leave at their own copy's edge."""
    model = CrowdMPM(load_variant("crowd"), DataScales(radius=0.3, velocity_scale=1.0, space_units="m"))
    scene = walled_scene()
    a = ParticleState.create(torch.tensor([[1.0, 5.0], [1.4, 5.1], [10.9, 5.0]]),
                             torch.tensor([[-0.5, 0.0], [0.2, 0.0], [3.0, 0.0]]), radius=0.3)
    b = ParticleState.create(torch.tensor([[1.2, 5.0], [10.8, 5.2]]), torch.tensor([[0.0, 0.0], [2.0, 0.0]]),
                             radius=0.3)
    times = [0.1, 0.2, 0.3]
    with torch.no_grad():
        alone = rollout(model, b, scene, times, residual=False)
        both = rollout(model, stack([a, b]), scene.tiled(2), times, residual=False)
    assert both.velocity.shape == (3, 2, GRID.ny, GRID.nx, 2)
    assert torch.allclose(both.velocity[:, 1], alone.velocity, atol=1e-5)
    assert torch.equal(both.alive[-1][3:], alone.alive[-1])
    assert not bool(alone.alive[-1][1])  # the one at the exit left


def test_clips_with_other_frame_times_go_into_other_calls():
    s = series_from_fields(swirling_blob(12), label="x")
    clips = clips_of([s], 4)
    state = ParticleState.create(torch.zeros((0, 2)), radius=0.3)
    items = [Item(s, c, state) for c in clips]
    g = groups(items)
    assert sorted(k for part in g for k in part) == list(range(len(items)))
    full = [k for k, c in enumerate(clips) if len(c.frames) == 4]
    assert full in g  # every full-length clip in one call; the short tail ones apart
    assert len(g) == 1 + len(clips) - len(full)
    assert batch_errors(CrowdMPM(load_variant("fluid"), DataScales(radius=0.3, velocity_scale=1.0)), items,
                        [walled_scene()] * len(items), residual=False) == [None] * len(items)


def test_validation_items_start_where_single_clips_start():
    s = series_from_fields(swirling_blob(), label="v")
    model = CrowdMPM(load_variant("fluid"), DataScales(radius=0.3, velocity_scale=1.0, space_units="m"))
    c = clips_of([s], 4)[3]
    st = start_people(model, s, walled_scene(), c.start, opts=TrainOptions(radius=0.3), seed=5)
    stacked = stack([st, st])
    assert stacked.t == 0.0 and stacked.n == 2 * st.n
    assert torch.equal(stacked.tile, torch.repeat_interleave(torch.tensor([0, 1]), st.n))


def test_early_stop_moves_stages_on_and_says_why():
    from crowdflow.errors import BadInput
    from crowdflow.learn.train import EarlyStop
    stop = EarlyStop(["deterministic", "residual", "joint"], 2, None)
    seen = []
    for val in [1.0, 0.9, 0.95, 0.8996, 0.5, 0.6, 0.7, 0.4, 0.41, 0.42]:  # 0.8996: not 0.1 % better
        st = stop.stage("deterministic")
        seen.append((st, stop.update(st, val, 1.0, last_epoch=False)))
        if stop.done:
            break
    stages = [s for s, _ in seen]
    assert stages == ["deterministic"] * 4 + ["residual"] * 3 + ["joint"] * 3
    assert "on to residual" in seen[3][1] and "on to joint" in seen[6][1]
    assert seen[-1][1].startswith("stopped: no better validation loss in 2 epochs") and stop.done
    budget = EarlyStop(["deterministic"], None, 10.0)
    assert budget.update("deterministic", 1.0, 4.0, last_epoch=False) == ""
    assert "time budget" in budget.update("deterministic", 0.5, 4.0, last_epoch=False)
    assert "last epoch" in EarlyStop(["deterministic"], None, None).update("deterministic", 1.0, 1.0, last_epoch=True)
    with pytest.raises(BadInput, match="patience"):
        EarlyStop(["deterministic"], 0, None)


def test_the_people_get_their_share_of_the_time_budget_and_the_output_map_the_rest():
    from types import SimpleNamespace

    from crowdflow.errors import BadInput
    from crowdflow.learn.closure import ClosureConfig
    from dataclasses import replace

    from crowdflow.learn.train import LINEAR_SHARE, PEOPLE_SHARE, people_budget

    def series(n):
        return [SimpleNamespace(fields=SimpleNamespace(sizes={"y": n, "x": n}))]

    closure = TrainOptions(time_budget_s=900.0, correction_horizon_s=4.0, closure=ClosureConfig())
    assert people_budget(closure, series(30), series(30)) == PEOPLE_SHARE * 900.0  # 576 interior cells: a closure
    assert people_budget(closure, series(14), series(14)) == LINEAR_SHARE * 900.0  # the demo's grid: the linear map
    assert people_budget(replace(closure, correction_horizon_s=None), series(30), series(30)) == 900.0
    assert people_budget(replace(closure, time_budget_s=None), series(30), series(30)) is None
    with pytest.raises(BadInput, match="time-budget"):
        people_budget(replace(closure, time_budget_s=-1.0), series(30), series(30))
