"""Real data: the baselines on the Juelich bottleneck's true fields (issue 6's reference figures).

True fields: P2G of the people's velocities (central differences over +-1 frame) on a 0.5 m
grid over the walkable area, every frame of the 66 s run, split 60 / 20 / 20 % in time; the
horizon is 2 s (50 frames) from each of the 281 start frames of the test split.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from crowdflow.io.fields import make_fields
from crowdflow.evaluate.run import EvalOptions, run_evaluation
from crowdflow.io.grid import GridSpec

DATA = Path(__file__).parents[1].parent / "shared" / "data" / "juelich" / "040_c_56_h-.txt"
pytestmark = pytest.mark.realdata


def juelich_true_fields(dx: float = 0.5):
    if not DATA.is_file():
        pytest.skip(f"real data not found at {DATA} (../shared/data is not part of the repository)")
    from crowdflow.io.trajectories import read_juelich_text
    from crowdflow.synth.truth import people_fields

    tr = read_juelich_text(DATA, frame_step=1)
    grid = GridSpec.covering(x0=-3.5, y0=-2.0, width=7.0, height=10.0, dx=dx)  # the walkable area
    first, last = tr.frame_range
    u, v, m = (np.zeros((last - first + 1, grid.ny, grid.nx), np.float32) for _ in range(3))
    order = np.argsort(tr.frame, kind="stable")
    bounds = np.searchsorted(tr.frame[order], np.arange(first, last + 2))
    for k in range(last - first + 1):
        rows = order[bounds[k]:bounds[k + 1]]
        u[k], v[k], m[k] = people_fields(np.stack((tr.x[rows], tr.y[rows]), -1),
                                         np.stack((tr.vx[rows], tr.vy[rows]), -1), grid)
    return make_fields(grid=grid, time=np.arange(len(u)) / tr.fps, fps=tr.fps, space_units="m", u=u, v=v,
                       mass=m, source=DATA.name)


@pytest.fixture(scope="module")
def fields():
    return juelich_true_fields()


def test_bottleneck_baselines_reproduce_the_issue_figures(fields):
    # The issue quotes, at 2 s over occupied cells, mean-field 0.057 and persistence 0.094 (m/s)^2.
    # Those are |v - v^|^2 (twice the mean of squared components) with no boundary cut: the
    # 7 x 10 m area is only 14 x 20 cells, and cutting 3 each side drops most of the corridor.
    rep = run_evaluation(fields=fields, options=EvalOptions(horizon_s=2.0, trials=1, cut=0,
                                                            baselines=("persistence", "mean-field")))
    assert rep["n_starts"] == 281 and rep["horizon_frames"] == 50
    occ = {r["name"]: 2 * r["errvel_occupied"]["mean"] for r in rep["rows"]}
    assert occ["mean-field"] == pytest.approx(0.057, rel=0.1)
    assert occ["persistence"] == pytest.approx(0.094, rel=0.1)


def test_bottleneck_paper_metric_ranks_mean_field_first_on_the_crowd(fields):
    rep = run_evaluation(fields=fields, options=EvalOptions(horizon_s=2.0, trials=1,
                                                            baselines=("persistence", "constant-acceleration",
                                                                       "mean-field")))
    by = {r["name"]: r for r in rep["rows"]}
    assert by["mean-field"]["errvel_occupied"]["mean"] < by["persistence"]["errvel_occupied"]["mean"]
    # extrapolating a frame-to-frame acceleration over 2 s is far worse than holding the field
    assert by["constant-acceleration"]["errvel"]["mean"] > 10 * by["persistence"]["errvel"]["mean"]
    curve = by["persistence"]["curves"]["errvel"]["mean"]
    assert curve[-1] > curve[0]  # persistence degrades with the horizon
