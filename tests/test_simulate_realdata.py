"""Simulate the real Juelich bottleneck from the experiment's own starting positions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import shapely

from crowdflow.sim.run import Material, crowd_from_trajectories, simulate_scene
from crowdflow.sim.scene_file import load_scene

JUELICH = Path(__file__).parents[1].parent / "shared" / "data" / "juelich" / "040_c_56_h-.txt"
pytestmark = pytest.mark.realdata


@pytest.fixture(autouse=True)
def _one_thread(one_torch_thread):
    """One torch thread (fastest for a few hundred people), restored afterwards."""


def test_juelich_from_real_starts_conserves_people_and_leaves_through_the_entrance():
    if not JUELICH.is_file():
        pytest.skip(f"real data absent: {JUELICH} (see ../shared/data/README.md)")
    from crowdflow.io.trajectories import read_trajectories

    traj = read_trajectories(JUELICH)
    cfg = load_scene("juelich-bottleneck").replace(fps=5.0)
    crowd = crowd_from_trajectories(traj, cfg)
    assert crowd.state.n == traj.n_people == 75
    mat = Material.from_values(cfg.material)
    rec, _ = simulate_scene(cfg, mat.params(cfg.radius), duration=20.0, fps=cfg.fps, crowd=crowd)
    alive = np.asarray(rec.alive)
    left_by = np.array([np.sum(rec.left_time <= t + 1e-6) for t in rec.time])
    entered = np.array([(crowd.state.entry_time.numpy() <= t + 1e-6).sum() for t in rec.time])
    np.testing.assert_array_equal(alive.sum(1) + left_by, entered)
    assert (rec.exit_of[np.isfinite(rec.left_time)] == 0).all()
    walk = cfg.geometry.walkable_area().buffer(0.02 * cfg.dx)
    for x, a in zip(rec.x, rec.alive):
        assert shapely.contains_xy(walk, x[a, 0], x[a, 1]).all()  # nobody through the barriers
    # the scene's material is calibrated on this run: as many out in the first 20 s as in the experiment
    f0 = traj.frame.min()
    passed = (traj.y < -1.1) & ((traj.frame - f0) / traj.fps <= 20.0)
    real_out = np.unique(traj.id[passed]).size  # 23
    assert abs(int(left_by[-1]) - real_out) <= 6
    assert 0.5 < np.nanmin(rec.left_time) < 5.0  # the first one is out after 2.1 s in the experiment
