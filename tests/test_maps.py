"""Maps people look at: the summary figure and its series, thinned per-frame maps, titles of the edited scene."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
import xarray as xr
from typer.testing import CliRunner

from crowdflow.analysis.overview import peak_map, peak_series, read_series_csv
from crowdflow.cli.main import app
from crowdflow.errors import BadInput
from crowdflow.io import names as N
from crowdflow.io.fields import make_fields, write_fields
from crowdflow.io.grid import GridSpec
from crowdflow.sim.scene_file import load_scene
from crowdflow.sim.whatif import WhatIf, apply_what_if

runner = CliRunner()
GRID = GridSpec(x0=0.0, y0=0.0, dx=0.5, nx=10, ny=8)


def _density_fields(path, n: int = 12):
    """Fields in metres whose density rises in one corner: a peak that moves and grows, NaN-free."""
    rng = np.random.default_rng(3)
    rho = rng.uniform(0.5, 3.0, (n, GRID.ny, GRID.nx))
    rho[:, :3, :3] += np.linspace(0.0, 6.0, n)[:, None, None]  # above 5 persons m-2 in the later frames
    u = rng.normal(0.0, 0.3, rho.shape)
    ds = make_fields(grid=GRID, time=np.arange(n) * 0.2, fps=5.0, space_units="m", u=u, v=np.zeros_like(u),
                     mass=np.ones_like(u), density=rho)
    write_fields(ds, path)
    return path


def test_summary_series_is_the_peak_per_frame_and_the_share_above(tmp_path):
    fields = _density_fields(tmp_path / "f.nc")
    out = tmp_path / "o"
    res = runner.invoke(app, ["analyze", "density", str(fields), "-o", str(out), "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    assert cv2.imread(str(out / "summary.png")) is not None and not list(out.glob("density_*.png"))
    ana = xr.open_dataset(out / "analysis.nc")
    rho = ana[N.VAR_DENSITY].values
    thr = float(ana[N.VAR_DENSITY].attrs[N.ATTR_THRESHOLD])
    ana.close()
    cols = read_series_csv(out / "summary.csv")
    np.testing.assert_allclose(cols["time_s"], np.arange(12) * 0.2)
    np.testing.assert_allclose(cols["density_max_m2"], np.nanmax(rho, axis=(1, 2)), rtol=1e-6)
    share = (rho > thr).mean(axis=(1, 2))
    assert share[0] == 0 and share[-1] > 0  # the series can tell the dangerous frames apart
    np.testing.assert_allclose(cols[f"share_above_{thr:g}"], share, rtol=1e-6)


def test_peak_series_of_a_signed_field_with_nan():
    vals = np.full((3, 2, 2), np.nan)
    vals[0] = [[1.0, -4.0], [2.0, np.nan]]
    vals[2] = [[-1.0, 3.0], [np.nan, np.nan]]
    s = peak_series(vals, time=np.arange(3.0), frame=np.arange(3), signed=True, threshold=1.5)
    np.testing.assert_array_equal(s.peak, [2.0, np.nan, 3.0])
    np.testing.assert_array_equal(s.low, [-4.0, np.nan, -1.0])
    # of the cells with a value (a tilted camera's unseen cells are none of the area): 1 of 3, none, 1 of 2
    np.testing.assert_allclose(s.share_above, [1 / 3, np.nan, 0.5])
    np.testing.assert_array_equal(peak_map(vals, signed=True), [[1.0, -4.0], [2.0, np.nan]])
    np.testing.assert_array_equal(peak_map(vals, signed=False), [[1.0, 3.0], [2.0, np.nan]])


@pytest.mark.parametrize("every", [5, 4])
def test_every_n_renders_ceil_t_over_n_maps_and_the_summary_uses_all(tmp_path, every):
    n = 12
    fields = _density_fields(tmp_path / "f.nc", n=n)
    out = tmp_path / "o"
    res = runner.invoke(app, ["analyze", "speed", str(fields), "-o", str(out), "--png", "--video", "--every",
                              str(every), "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    pngs = sorted(p.name for p in out.glob("speed_*.png"))
    assert pngs == [f"speed_{k:05d}.png" for k in range(0, n, every)] and len(pngs) == math.ceil(n / every)
    cap = cv2.VideoCapture(str(out / "analysis.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == math.ceil(n / every)
    cap.release()
    assert len(read_series_csv(out / "summary.csv")["time_s"]) == n


@pytest.mark.parametrize("every", ["0", "-2"])
def test_every_below_one_is_one_line(tmp_path, every):
    fields = _density_fields(tmp_path / "f.nc", n=2)
    res = runner.invoke(app, ["analyze", "speed", str(fields), "--png", "--every", every,
                              "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code != 0 and "--every" in res.output and "Traceback" not in res.output


def test_edited_exit_width_is_in_the_scene_description():
    cfg = load_scene("evacuation")
    assert "1.2 m exit" in cfg.description
    edited = apply_what_if(cfg, WhatIf(exit_width=2.0))
    assert "2 m exit" in edited.description and "1.2 m exit" not in edited.description
    assert "what-if" in edited.description
    assert apply_what_if(cfg, WhatIf()).description == cfg.description
    pillar = apply_what_if(cfg, WhatIf(obstacles=(("POINT (9.2 4)", 0.4),)))
    assert "1.2 m exit" in pillar.description and "obstacle r 0.4 m" in pillar.description


def test_simulate_with_an_edited_exit_titles_its_maps_with_it(tmp_path):
    out = tmp_path / "sim"
    res = runner.invoke(app, ["simulate", "--scene", "evacuation", "--exit-width", "2m", "--people", "12",
                              "--duration", "1s", "--no-video", "-o", str(out), "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    summary = json.loads((out / "summary.json").read_text())
    assert "2 m exit" in summary["description"] and summary["exit_widths"]["exit"] == pytest.approx(2.0)
    with xr.open_dataset(out / "fields.nc") as f:
        assert "2 m exit" in f.attrs[N.ATTR_TITLE] and "1.2 m exit" not in f.attrs[N.ATTR_TITLE]
    from crowdflow.sim.outputs import SceneRenderer, scene_title
    cfg = apply_what_if(load_scene("evacuation"), WhatIf(exit_width=2.0))
    r = SceneRenderer(cfg, cfg.geometry.walkable_area(), vmax=1.0)
    assert r.ax.get_title() == scene_title(cfg) and "2 m exit" in r.ax.get_title()
    # analyze of those fields carries the title into analysis.nc and its map titles
    ana_out = tmp_path / "ana"
    res = runner.invoke(app, ["analyze", "density", str(out / "fields.nc"), "-o", str(ana_out),
                              "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    with xr.open_dataset(ana_out / "analysis.nc") as a:
        assert "2 m exit" in a.attrs[N.ATTR_TITLE]
    from crowdflow.analysis.outputs import scene_line
    from crowdflow.analysis.render import frame_title
    with xr.open_dataset(ana_out / "analysis.nc") as a:
        assert "2 m exit" in frame_title("density", 0.0, 0, scene=scene_line(a))


def test_bad_every_in_params_is_bad_input():
    from crowdflow.stages import analyze
    with pytest.raises(BadInput):
        analyze.Params(every=0)
