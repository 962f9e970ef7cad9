"""Analysis on the real Juelich bottleneck: density and crowd pressure from the head trajectories."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from crowdflow.analysis.density import compute_density_from_particles
from crowdflow.analysis.quantities import AnalysisOptions, analyze_fields
from crowdflow.analysis.summary import compute_peaks
from crowdflow.io import names as N
from crowdflow.io.fields import make_fields
from crowdflow.io.grid import GridSpec
from crowdflow.mpm.transfer import p2g, stencil, velocity_from_momentum

DATA = Path(__file__).parents[1].parent / "shared" / "data"
JUELICH = DATA / "juelich" / "040_c_56_h-.txt"

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def juelich_fields():
    if not JUELICH.is_file():
        pytest.skip(f"real data absent: {JUELICH} (see ../shared/data/README.md)")
    from crowdflow.io.trajectories import read_trajectories

    traj = read_trajectories(JUELICH)
    grid = GridSpec.covering(x0=-3.5, y0=-2.0, width=7.0, height=10.0, dx=0.4)
    frames = np.arange(traj.frame_range[0], traj.frame_range[1] + 1, 25)
    u, v, rho, mass = [], [], [], []
    for f in frames:
        rows = traj.at_frame(int(f))
        pos = torch.as_tensor(np.column_stack((traj.x[rows], traj.y[rows])))
        vel = torch.as_tensor(np.column_stack((traj.vx[rows], traj.vy[rows])))
        st = stencil(pos, grid)
        m = p2g(st, torch.ones((len(rows), 1), dtype=torch.float64))[:, 0]
        vg = velocity_from_momentum(p2g(st, vel), m).reshape(grid.ny, grid.nx, 2).numpy()
        u.append(vg[..., 0]), v.append(vg[..., 1]), mass.append(m.reshape(grid.shape).numpy())
        rho.append(compute_density_from_particles(positions=pos, grid=grid))
    ds = make_fields(grid=grid, time=frames / traj.fps, frame=frames, fps=traj.fps / 25, space_units="m",
                     u=np.stack(u), v=np.stack(v), mass=np.stack(mass), density=np.stack(rho))
    return ds, traj


def test_density_peaks_in_front_of_the_entrance_above_the_danger_level(juelich_fields):
    ds, traj = juelich_fields
    out = analyze_fields(ds, "density", AnalysisOptions())
    rho = out[N.VAR_DENSITY]
    # every person present is counted: the integral of density is the head count
    counts = np.array([traj.at_frame(int(f)).size for f in ds[N.COORD_FRAME].values])
    np.testing.assert_allclose(rho.sum(("y", "x")).values * 0.4**2, counts, rtol=1e-5)
    peak = compute_peaks(out, thresholds={N.VAR_DENSITY: 5.0})[0]
    assert peak.value > 5.0  # the data's README: 10-11 persons m-2 locally in front of the entrance
    assert abs(peak.x) < 1.0 and -1.0 < peak.y < 2.0
    assert peak.over_threshold > 0 and peak.first_over is not None


def test_crowd_pressure_is_finite_and_highest_near_the_bottleneck(juelich_fields):
    ds, _ = juelich_fields
    out = analyze_fields(ds, "pressure", AnalysisOptions(pressure_radius_m=0.7))
    p = out[N.VAR_PRESSURE].values
    assert np.isfinite(p).all() and p.max() > 0
    t, j, i = np.unravel_index(np.argmax(p), p.shape)
    assert abs(float(out.x[i])) < 2.5 and float(out.y[j]) < 4.0


VTEST = DATA / "video" / "vtest.avi"


def test_real_video_extract_grid_analyze_over_the_video(tmp_path):
    """The README chain on real footage: extract -> grid -> `analyze divergence` with no file, over the video."""
    if not VTEST.is_file():
        pytest.skip(f"real data absent: {VTEST} (see ../shared/data/README.md)")
    import cv2
    import xarray as xr
    from typer.testing import CliRunner

    from crowdflow.cli.main import app

    runner = CliRunner()
    cache = ["--cache-dir", str(tmp_path / "c")]
    assert runner.invoke(app, ["extract", str(VTEST), "--duration", "1.5", *cache]).exit_code == 0
    assert runner.invoke(app, ["grid", "--dx", "16", *cache]).exit_code == 0
    res = runner.invoke(app, ["analyze", "divergence", "--over", str(VTEST), "-o", str(tmp_path / "o"), *cache])
    assert res.exit_code == 0, res.output
    assert "analyze  <- grid" in res.output and "divergence max" in res.output
    ds = xr.open_dataset(tmp_path / "o" / "analysis.nc")
    div = ds[N.VAR_DIVERGENCE].values
    ds.close()
    assert np.isfinite(div).any() and np.isnan(div).any()  # crowd cells analysed, empty floor blank
    cap = cv2.VideoCapture(str(tmp_path / "o" / "analysis.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == div.shape[0]
    cap.release()
