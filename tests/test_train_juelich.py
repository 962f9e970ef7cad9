"""On the real Juelich bottleneck, a trained CrowdMPM beats holding the last observed field.

True fields: P2G (crowdflow.mpm.transfer) of the people's velocities (central differences of the
PeTrack trajectories) on 0.5 m cells, every second frame (12.5 fps); frames split 60/20/20 % in
time. Errvel = mean over predicted frames and interior nodes (3 boundary cells cut) of
|v_pred - v_obs|^2, over 2 s rollouts (the paper's horizon for dense crowds, 1.6-2.4 s) from
start frames spread over the validation split.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from crowdflow.io.fields import make_fields
from crowdflow.learn.data import series_from_fields
from crowdflow.learn.model import rollout
from crowdflow.learn.sampling import sample_from_frame
from crowdflow.learn.splits import split_frames
from crowdflow.learn.train import TrainOptions, scene_for, train
from crowdflow.learn.variants import load_variant
from crowdflow.io.grid import GridSpec
from crowdflow.mpm.transfer import stencil, velocity_from_momentum

DATA = Path(__file__).parents[1].parent / "shared" / "data" / "juelich" / "040_c_56_h-.txt"
GRID = GridSpec(x0=-3.5, y0=-2.0, dx=0.5, nx=14, ny=20)
RADIUS = 0.18  # m: one person per (2 r)^2 = 0.13 m^2, the 7-8 persons/m^2 of the crowd's core
pytestmark = [pytest.mark.realdata, pytest.mark.skipif(not DATA.is_file(), reason=f"{DATA} absent")]


def truth_fields(step: int = 2):
    """The people field of the experiment: P2G of one unit of mass per person and their velocities."""
    from crowdflow.io.trajectories import read_juelich_text
    tr = read_juelich_text(DATA)
    frames = np.arange(tr.frame_range[0], tr.frame_range[1] + 1, step)
    keep = (tr.frame % step) == 0
    f = torch.as_tensor((tr.frame[keep] - frames[0]) // step)
    x = torch.as_tensor(np.stack((tr.x, tr.y), -1)[keep])
    v = torch.as_tensor(np.stack((tr.vx, tr.vy), -1)[keep])
    st = stencil(x, GRID)
    vals = torch.cat((torch.ones(len(x), 1, dtype=x.dtype), v), -1)
    index = (st.index + f[:, None] * GRID.n_cells).reshape(-1)
    sums = torch.zeros(len(frames) * GRID.n_cells, 3, dtype=x.dtype).index_add(
        0, index, (st.weight[..., None] * vals[:, None, :]).reshape(-1, 3))
    vel = velocity_from_momentum(sums[:, 1:], sums[:, 0]).reshape(len(frames), GRID.ny, GRID.nx, 2).numpy()
    mass = sums[:, 0].reshape(len(frames), GRID.ny, GRID.nx).numpy()
    return make_fields(grid=GRID, time=frames / tr.fps, frame=frames, fps=tr.fps / step, space_units="m",
                       u=vel[..., 0], v=vel[..., 1], mass=mass)


def errvel(pred: torch.Tensor, obs: torch.Tensor) -> float:
    return float(((pred - obs) ** 2).sum(-1)[:, 3:-3, 3:-3].mean())


def test_trained_model_beats_persistence_on_the_validation_split():
    ds = truth_fields()
    a, b, _ = split_frames(ds.sizes["time"], (0.6, 0.2, 0.2))
    tr, va = series_from_fields(ds.isel(time=a), label="train"), series_from_fields(ds.isel(time=b), label="val")
    variant = load_variant("fluid")
    variant = replace(variant, train=replace(variant.train, lr=0.05))
    ck = train(variant, [tr], [va], opts=TrainOptions(epochs=3, radius=RADIUS, clip_s=1.0, clips_per_epoch=4))
    model = ck.model()
    scene = scene_for(va)
    horizon = 25  # frames: 2 s
    e_model, e_hold = [], []
    with torch.no_grad():
        for s in range(0, va.n - horizon, 10):
            obs = va.velocity[s + 1:s + 1 + horizon]
            people = sample_from_frame(va.fields, s, radius=RADIUS, ref_mass=va.ref_mass)
            out = rollout(model, people, scene, va.time[s + 1:s + 1 + horizon])
            e_model.append(errvel(out.velocity, obs))
            e_hold.append(errvel(va.velocity[s].expand_as(obs), obs))
    model_err, hold_err = float(np.mean(e_model)), float(np.mean(e_hold))
    print(f"Juelich val Errvel (2 s): model {model_err:.5f}, persistence {hold_err:.5f} (m/s)^2")
    assert model_err < hold_err
