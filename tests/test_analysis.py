"""Analysis maps: analytic fields, density of a known lattice, crowd pressure, and the CLI end to end."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import xarray as xr
from typer.testing import CliRunner

from crowdflow.analysis.density import (compute_density_from_mass, compute_density_from_occupancy,
                                        compute_density_from_particles)
from crowdflow.analysis.differential import compute_curl, compute_divergence, compute_speed
from crowdflow.analysis.pressure import compute_crowd_pressure
from crowdflow.analysis.quantities import AnalysisOptions, analyze_fields
from crowdflow.analysis.summary import compute_peaks
from crowdflow.cli.main import app
from crowdflow.io import names as N
from crowdflow.io.fields import make_fields, write_fields
from crowdflow.io.grid import GridSpec

runner = CliRunner()
GRID = GridSpec(x0=-2.0, y0=-1.5, dx=0.25, nx=16, ny=12)


def _xy(grid: GridSpec) -> tuple[np.ndarray, np.ndarray]:
    return np.meshgrid(grid.x_centres(), grid.y_centres())


def _fields(u: np.ndarray, v: np.ndarray, *, grid: GridSpec = GRID, units: str = "m", **extra) -> xr.Dataset:
    n = u.shape[0]
    return make_fields(grid=grid, time=np.arange(n) * 0.1, fps=10.0, space_units=units, u=u, v=v,
                       mass=np.ones_like(u), **extra)


# --- analytic fields --------------------------------------------------------------------------

@pytest.mark.parametrize("omega", [0.5, -1.3])
def test_solid_rotation_has_curl_two_omega_and_no_divergence(omega):
    x, y = _xy(GRID)
    xc, yc = 0.3, -0.2
    u, v = -omega * (y - yc), omega * (x - xc)
    np.testing.assert_allclose(compute_curl(u=u, v=v, dx=GRID.dx), 2 * omega, atol=1e-12)
    np.testing.assert_allclose(compute_divergence(u=u, v=v, dx=GRID.dx), 0.0, atol=1e-12)


@pytest.mark.parametrize("a", [0.8, -0.25])
def test_radial_expansion_has_divergence_two_a_and_no_curl(a):
    x, y = _xy(GRID)
    u, v = a * (x - 0.1), a * (y + 0.4)
    np.testing.assert_allclose(compute_divergence(u=u, v=v, dx=GRID.dx), 2 * a, atol=1e-12)
    np.testing.assert_allclose(compute_curl(u=u, v=v, dx=GRID.dx), 0.0, atol=1e-12)


def test_derivatives_are_second_order_on_a_smooth_field():
    errs = []
    for dx in (0.2, 0.1):
        g = GridSpec(x0=0.0, y0=0.0, dx=dx, nx=round(4 / dx), ny=round(3 / dx))
        x, y = _xy(g)
        u, v = np.sin(x) * np.cos(y), np.cos(x) * y
        exact = np.cos(x) * np.cos(y) + np.cos(x)  # du/dx + dv/dy
        errs.append(np.abs(compute_divergence(u=u, v=v, dx=dx) - exact).max())
    assert errs[1] < errs[0] / 3.0  # halving dx cuts the error about 4x


def test_speed_is_the_norm_and_batched_over_time():
    u = np.array([[[3.0, 0.0, 1.0]] * 3] * 2)
    v = np.array([[[4.0, -2.0, 1.0]] * 3] * 2)
    np.testing.assert_allclose(compute_speed(u=u, v=v)[1, 2], [5.0, 2.0, math.sqrt(2)])


# --- density ----------------------------------------------------------------------------------

def test_density_of_a_known_lattice():
    g = GridSpec(x0=0.0, y0=0.0, dx=0.5, nx=12, ny=10)
    spacing = 0.25  # 16 persons m-2
    xs = np.arange(0.5, 5.5, spacing) + 0.01
    ys = np.arange(0.5, 4.5, spacing) + 0.02
    pos = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    rho = compute_density_from_particles(positions=pos, grid=g)
    np.testing.assert_allclose(rho[3:7, 3:9], 1 / spacing**2, rtol=1e-9)
    assert rho.sum() * g.dx**2 == pytest.approx(len(pos))  # every person counted once
    dead = compute_density_from_particles(positions=pos, grid=g, alive=np.arange(len(pos)) % 2 == 0)
    assert dead.sum() * g.dx**2 == pytest.approx(len(pos) / 2)


def test_density_in_pixels_uses_the_scale():
    g = GridSpec(x0=0.0, y0=0.0, dx=50.0, nx=6, ny=6)  # px, 100 px per m: a cell is 0.25 m2
    pos = np.array([[150.0, 150.0]] * 3)
    rho = compute_density_from_particles(positions=pos, grid=g, m_per_unit=0.01)
    assert rho.sum() * 0.25 == pytest.approx(3)


def test_density_from_mass_and_occupancy_calibrated_by_radius():
    r_px, px_per_m, dx = 20.0, 80.0, 40.0
    # a cell whose crowd area holds exactly 3 persons of radius 20 px
    mass = np.full((1, 2, 2), 3 * math.pi * r_px**2)
    rho = compute_density_from_mass(mass=mass, dx=dx, radius=r_px, m_per_unit=1 / px_per_m)
    np.testing.assert_allclose(rho, 3 / (dx / px_per_m) ** 2)
    occ = compute_density_from_occupancy(occupancy=np.array([1.0, 0.5]), radius_m=0.25)
    np.testing.assert_allclose(occ, [1 / (math.pi * 0.0625), 0.5 / (math.pi * 0.0625)])


# --- crowd pressure ---------------------------------------------------------------------------

def test_pressure_is_zero_for_uniform_motion_and_density_times_variance_for_noise():
    g = GridSpec(x0=0.0, y0=0.0, dx=0.25, nx=40, ny=40)
    rho = np.full(g.shape, 4.0)
    p0 = compute_crowd_pressure(u=np.full(g.shape, 1.2), v=np.full(g.shape, -0.3), density=rho, dx=g.dx, radius=1.0)
    np.testing.assert_allclose(p0, 0.0, atol=1e-10)
    jj, ii = np.indices(g.shape)
    u = np.where((ii + jj) % 2 == 0, 1.0, -1.0)  # velocity variance 1 m2 s-2 around a zero mean
    p = compute_crowd_pressure(u=u, v=np.zeros(g.shape), density=rho, dx=g.dx, radius=1.0)
    np.testing.assert_allclose(p[10:30, 10:30], 4.0, rtol=1e-3)


def test_pressure_in_pixels_is_in_s2_per_metre_scale():
    g = GridSpec(x0=0.0, y0=0.0, dx=25.0, nx=40, ny=40)  # px, 100 px per m
    jj, ii = np.indices(g.shape)
    u = np.where((ii + jj) % 2 == 0, 100.0, -100.0)  # +-1 m s-1
    p = compute_crowd_pressure(u=u, v=np.zeros(g.shape), density=np.full(g.shape, 2.0), dx=g.dx,
                               radius=100.0, m_per_unit=0.01)
    np.testing.assert_allclose(p[15:25, 15:25], 2.0, rtol=1e-3)


@pytest.mark.parametrize("y_axis, sense", [("down", "clockwise"), ("up", "counter-clockwise")])
def test_curl_map_says_which_turn_is_positive_as_drawn(y_axis, sense):
    """dv/dx - du/dy > 0 turns from x towards y: clockwise on a map drawn y down (px), counter-clockwise on a
    floor plan drawn y up; the colour bar says which."""
    from crowdflow.analysis.outputs import map_style

    x, y = _xy(GRID)
    ds = _fields(np.stack([-y]), np.stack([x]))
    ds.attrs[N.ATTR_Y_AXIS] = y_axis
    out = analyze_fields(ds, "curl", AnalysisOptions())
    assert out[N.VAR_CURL].attrs[N.ATTR_POSITIVE] == sense
    assert map_style(out[N.VAR_CURL], "m").label == f"curl (s-1; > 0 {sense})"
    assert "; >" not in map_style(analyze_fields(ds, "speed", AnalysisOptions())[N.VAR_SPEED], "m").label


def test_analysis_blanks_empty_floor_and_finds_the_peak():
    x, y = _xy(GRID)
    u = np.stack([-(y) * 0.5, -(y) * 1.0])
    v = np.stack([x * 0.5, x * 1.0])
    occ = np.ones_like(u)
    occ[:, :, :3] = 0.0
    ds = _fields(u, v, occupancy=occ)
    out = analyze_fields(ds, "curl", AnalysisOptions())
    curl = out[N.VAR_CURL].values
    assert np.isnan(curl[:, :, :3]).all() and np.allclose(curl[:, :, 3:], [[[1.0]], [[2.0]]], atol=1e-6)
    peak = compute_peaks(out)
    mx = next(p for p in peak if p.kind == "max")
    assert mx.value == pytest.approx(2.0, abs=1e-5) and mx.time == pytest.approx(0.1)


# --- through the real CLI -------------------------------------------------------------------

def _write_rotation(path: Path, n: int = 3, units: str = "m", grid: GridSpec = GRID, **extra) -> Path:
    x, y = _xy(grid)
    u = np.stack([-(y - y.mean()) * (k + 1) for k in range(n)])
    v = np.stack([(x - x.mean()) * (k + 1) for k in range(n)])
    write_fields(_fields(u, v, grid=grid, units=units, **extra), path)
    return path


def test_cli_curl_writes_analysis_png_and_mp4_and_caches(tmp_path):
    fields = _write_rotation(tmp_path / "fields.nc")
    out = tmp_path / "out"
    args = ["analyze", "curl", str(fields), "-o", str(out), "--png", "--video", "--cache-dir", str(tmp_path / "c")]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "computed" in res.output and "curl: peaks" in res.output
    placed = " ".join(res.output.split())  # every file placed is named: it said analysis.nc and the summary only
    assert all(name in placed for name in ("analysis.mp4", "curl_00000.png", "summary.png", "analysis.nc")), placed
    ds = xr.open_dataset(out / "analysis.nc")
    np.testing.assert_allclose(ds[N.VAR_CURL].values, np.broadcast_to(np.array([2.0, 4.0, 6.0])[:, None, None], (3, 12, 16)), atol=1e-5)
    assert ds[N.VAR_CURL].attrs["units"] == "s-1"
    ds.close()
    pngs = sorted(out.glob("curl_*.png"))
    assert len(pngs) == 3 and cv2.imread(str(pngs[0])) is not None
    cap = cv2.VideoCapture(str(out / "analysis.mp4"))
    assert cap.isOpened() and int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 3
    cap.release()
    again = runner.invoke(app, args)
    assert again.exit_code == 0 and "cached" in again.output


def test_cli_summary_line_points_into_the_output_folder(tmp_path):
    """`analyze ... -o OUT` said `summary: <cache entry>/summary.png`, not the copy in OUT it had just placed."""
    fields = _write_rotation(tmp_path / "fields.nc")
    args = ["analyze", "curl", str(fields), "--cache-dir", str(tmp_path / "c")]
    res = runner.invoke(app, [*args, "-o", str(tmp_path / "out")])
    assert res.exit_code == 0, res.output
    assert f"summary:{tmp_path / 'out' / 'summary.png'}(series:summary.csv)" in "".join(res.output.split()), res.output
    res = runner.invoke(app, args)  # without -o the cache's copy is the one there is
    assert f"summary:{tmp_path / 'c' / 'analyze'}" in "".join(res.output.split()), res.output


def test_cli_density_and_pressure_of_fields_with_density(tmp_path):
    jj, ii = np.indices(GRID.shape)
    rho = np.where(ii > 8, 6.0, 2.0)[None].repeat(2, 0)
    u = np.where((ii + jj) % 2 == 0, 0.5, -0.5)[None].repeat(2, 0)
    write_fields(_fields(u, np.zeros_like(u), density=rho), tmp_path / "f.nc")
    res = runner.invoke(app, ["analyze", "pressure", str(tmp_path / "f.nc"), "-o", str(tmp_path / "o"),
                              "--png", "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    ds = xr.open_dataset(tmp_path / "o" / "analysis.nc")
    assert ds[N.VAR_PRESSURE].attrs["units"] == "s-2" and ds[N.VAR_PRESSURE].attrs[N.ATTR_THRESHOLD] == 0.02
    assert float(ds[N.VAR_PRESSURE].max()) > 0.02 and "pressure" in res.output
    ds.close()


def test_cli_over_video_draws_on_the_source_frames(tmp_path):
    g = GridSpec(x0=0.0, y0=0.0, dx=16.0, nx=10, ny=8)  # px over a 160 x 128 video
    fields = _write_rotation(tmp_path / "fields.nc", n=2, units="px", grid=g)
    vw = cv2.VideoWriter(str(tmp_path / "v.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (160, 128))
    for k in range(3):
        vw.write(np.full((128, 160, 3), 60 * k, np.uint8))
    vw.release()
    res = runner.invoke(app, ["analyze", "speed", str(fields), "--over", str(tmp_path / "v.avi"),
                              "-o", str(tmp_path / "o"), "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "o" / "analysis.mp4").stat().st_size > 0


@pytest.mark.parametrize("size, frames, says", [
    ((80, 64), 3, "--over v.avi has frames of 80 x 64 px; the fields come from frames of 160 x 128 px"),
    ((160, 128), 1, "--over v.avi has 1 frame; the fields reach frame 1"),
])
def test_cli_over_a_video_the_fields_do_not_come_from_is_refused_before_drawing(tmp_path, size, frames, says):
    """A video of another size was drawn into a corner of the maps (or cropped), exit 0; a shorter one failed
    halfway through them."""
    from crowdflow.io.fields import open_fields

    g = GridSpec(x0=0.0, y0=0.0, dx=16.0, nx=10, ny=8)
    ds = open_fields(_write_rotation(tmp_path / "r.nc", n=2, units="px", grid=g))
    ds.attrs.update(frame_width=160.0, frame_height=128.0)
    write_fields(ds, tmp_path / "fields.nc")
    vw = cv2.VideoWriter(str(tmp_path / "v.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, size)
    for k in range(frames):
        vw.write(np.full((size[1], size[0], 3), 60 * k, np.uint8))
    vw.release()
    res = runner.invoke(app, ["analyze", "speed", str(tmp_path / "fields.nc"), "--over", str(tmp_path / "v.avi"),
                              "-o", str(tmp_path / "o"), "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 2 and says in res.output, res.output
    assert not (tmp_path / "o").exists() and "maps" not in res.output


def test_cli_over_another_take_of_the_same_size_and_length_is_said(tmp_path):
    """Fields name their video's content: another video of the camera, as large and as long, drew other people
    under the maps without a word."""
    from tests.conftest import write_translation_video

    cache = ["--cache-dir", str(tmp_path / "c")]
    write_translation_video(tmp_path / "take1.avi", n=6)
    write_translation_video(tmp_path / "take2.avi", n=6, shift=(-0.5, 0.4))
    for args in (["extract", str(tmp_path / "take1.avi"), "--mask", "none"],
                 ["grid", "--mask", "none", "--dx", "16", "-o", str(tmp_path / "fields.nc")]):
        assert (r := runner.invoke(app, [*args, *cache])).exit_code == 0, r.output
    over = ["analyze", "speed", str(tmp_path / "fields.nc"), "--over"]
    res = runner.invoke(app, [*over, str(tmp_path / "take2.avi"), "-o", str(tmp_path / "o"), *cache])
    assert res.exit_code == 0, res.output  # said, not refused: a re-encoded copy is another file of the same frames
    assert "--over take2.avi is not the file fields.nc was extracted from (take1.avi)" in " ".join(res.output.split())
    res = runner.invoke(app, [*over, str(tmp_path / "take1.avi"), "-o", str(tmp_path / "o1"), *cache])
    assert res.exit_code == 0 and (tmp_path / "o1" / "analysis.mp4").stat().st_size > 0, res.output
    assert "is not the file" not in res.output


@pytest.mark.parametrize("args, message", [
    (["analyze", "vorticity", "{f}"], "unknown quantity 'vorticity'; choose one of divergence, curl"),
    (["analyze", "density", "{f}"], "density needs the person radius"),
    (["analyze", "density", "{f}", "--radius", "20"], "density needs a crowd mask"),
    (["analyze", "stress", "{f}"], "stress needs a model rollout"),
    (["analyze", "curl", "{d}/missing.nc"], "file not found"),
    (["analyze", "curl", "{d}/notnc.nc"], "is a text file, not a readable netCDF file"),
    (["analyze", "curl"], "no grid artifact in the cache"),
    (["analyze", "curl", "--prediction"], "no predict artifact in the cache"),
    (["analyze", "curl", "{f}", "--prediction"], "--prediction picks the cache's latest prediction"),
    (["analyze", "curl", "{f}", "--over", "{d}/nope.mp4"], "video not found"),
    # options the quantity never reads (each keyed a cache entry of its own and changed nothing)
    (["analyze", "divergence", "{f}", "--body-area", "0.1"], "--body-area is not used for divergence"),
    (["analyze", "curl", "{f}", "--pressure-threshold", "3"], "--pressure-threshold is not used for curl"),
    (["analyze", "speed", "{f}", "--cells"], "--cells is not used for speed"),
    (["analyze", "density", "{f}", "--pressure-radius", "2"], "--pressure-radius is not used for density"),
    (["analyze", "divergence", "{f}", "--every", "7"], "--every 7 thins the drawn maps, and none are drawn"),
    # a scale that contradicts the fields' own changed every density and pressure, exit 0
    (["analyze", "pressure", "{f}", "--px-per-m", "4000"], "--px-per-m 4000 contradicts the fields' px_per_m (40"),
    (["analyze", "pressure", "{m}", "--px-per-m", "40"], "--px-per-m is for fields in pixels; metres.nc is in metres"),
])
def test_cli_bad_input_is_one_clear_line(tmp_path, args, message):
    fields = _write_rotation(tmp_path / "fields.nc", n=1, units="px")
    if "--px-per-m" in args:
        with xr.open_dataset(fields) as ds:
            scaled = ds.load()
        scaled.attrs[N.ATTR_PX_PER_M] = 40.0
        fields.unlink()
        write_fields(scaled, fields)
    _write_rotation(tmp_path / "metres.nc", n=1, units="m")
    (tmp_path / "notnc.nc").write_text("hello")
    args = [a.format(f=fields, d=tmp_path, m=tmp_path / "metres.nc") for a in args]
    args += ["--cache-dir", str(tmp_path / "c")]
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.strip().splitlines() if ln.strip()]
    assert message in " ".join(res.output.split()) and lines[-1].startswith("error:")
    assert "Traceback" not in res.output


@pytest.mark.parametrize("quantity", ["density", "pressure"])
def test_a_radius_the_bodies_make_unused_is_refused(tmp_path, quantity):
    """Fields with the bodies' silhouettes count persons by their area: --radius changed nothing but the cache key."""
    fields = _write_rotation(tmp_path / "fields.nc", n=2, units="px")
    ds = xr.open_dataset(fields).load()
    ds["body"] = (("time", "y", "x"), np.full(ds["u"].shape, 0.3, np.float32))
    ds.to_netcdf(tmp_path / "bodies.nc")
    base = ["analyze", quantity, str(tmp_path / "bodies.nc"), "--px-per-m", "40", "--cache-dir", str(tmp_path / "c")]
    res = runner.invoke(app, [*base, "--radius", "8"])
    assert res.exit_code == 2 and "--radius is not used" in res.output and "--body-area" in res.output, res.output
    assert runner.invoke(app, base).exit_code == 0


def test_cli_without_a_file_takes_the_latest_grid_artifact(tmp_path):
    from crowdflow.cache.stage import Stage, run_stage
    from crowdflow.cache.store import Store

    src = _write_rotation(tmp_path / "fields.nc", n=2)

    def fake_grid(ctx):
        ctx.output("fields.nc").write_bytes(src.read_bytes())

    store = Store(tmp_path / "c")
    made = run_stage(Stage(name="grid", version=1, fn=fake_grid, outputs=("fields.nc",)), inputs={},
                     params={"dx": 0.25}, store=store, label="demo.mp4")
    res = runner.invoke(app, ["analyze", "divergence", "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    assert f"<- grid {made.entry.short} (demo.mp4)" in res.output


# --- predictions and model rollouts ---------------------------------------------------------

def _checkpoint(path: Path, grid: GridSpec) -> Path:
    """A model.pt of the `crowd` variant with untrained weights (what `crowdflow train` writes)."""
    from crowdflow.learn.checkpoint import Checkpoint, save_checkpoint
    from crowdflow.learn.model import CrowdMPM, DataScales
    from crowdflow.learn.variants import load_variant

    variant = load_variant("crowd")
    scales = DataScales(radius=0.2, velocity_scale=1.0, space_units="m", frame_dt=0.1)
    model = CrowdMPM(variant, scales)
    save_checkpoint(Checkpoint(variant=variant, scales=scales, grid=grid, dataset="test",
                               weights=model.state_dict()), path)
    return path


def test_cli_stress_of_a_model_rollout_on_observed_fields(tmp_path):
    x, y = _xy(GRID)
    u = np.stack([np.full_like(x, 0.8)] * 3)
    v = np.stack([-0.3 * y] * 3)
    occ = np.zeros_like(u)
    occ[:, 3:9, 3:12] = 1.0
    write_fields(make_fields(grid=GRID, time=np.arange(3) * 0.1, fps=10.0, space_units="m", u=u, v=v,
                             mass=occ * GRID.dx**2, occupancy=occ, mask="true"), tmp_path / "obs.nc")
    model = _checkpoint(tmp_path / "model.pt", GRID)
    res = runner.invoke(app, ["analyze", "stress", str(tmp_path / "obs.nc"), "--model", str(model),
                              "-o", str(tmp_path / "o"), "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    ds = xr.open_dataset(tmp_path / "o" / "analysis.nc")
    s = ds[N.VAR_STRESS].values
    ds.close()
    assert s.shape == (3, GRID.ny, GRID.nx) and np.isfinite(s).all()
    assert np.abs(s[:, occ[0] > 0]).sum() > 0 and np.abs(s[:, :, :2]).max() == 0  # stress only where people are
    other = GridSpec(x0=0.0, y0=0.0, dx=0.5, nx=8, ny=6)
    bad = _checkpoint(tmp_path / "other.pt", other)
    res = runner.invoke(app, ["analyze", "stress", str(tmp_path / "obs.nc"), "--model", str(bad),
                              "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 2 and "was trained on grid" in " ".join(res.output.split())


def test_cli_analyses_a_prediction_with_trials(tmp_path):
    x, y = _xy(GRID)
    T = 3
    u = np.stack([-(y) * 0.5] * T)
    v = np.stack([x * 0.5] * T)
    ds = make_fields(grid=GRID, time=1.0 + np.arange(T) * 0.1, frame=np.full(T, -1), fps=10.0, space_units="m",
                     u=u, v=v, mass=np.ones_like(u))
    ds["u_trial"] = ((N.DIM_TRIAL, N.DIM_TIME, N.DIM_Y, N.DIM_X), np.stack([u + 1, u - 1]).astype("f4"))
    write_fields(ds, tmp_path / "prediction.nc")
    res = runner.invoke(app, ["analyze", "curl", str(tmp_path / "prediction.nc"), "--png", "-o", str(tmp_path / "o"),
                              "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in (tmp_path / "o").glob("curl_*.png")) == [f"curl_{k:05d}.png" for k in range(T)]
    out = xr.open_dataset(tmp_path / "o" / "analysis.nc")
    np.testing.assert_allclose(out[N.VAR_CURL].values, 1.0, atol=1e-5)
    out.close()


def test_any_affine_field_has_exact_divergence_and_curl():
    from hypothesis import given, settings
    from hypothesis import strategies as st

    coef = st.floats(-3.0, 3.0, allow_nan=False)

    @settings(max_examples=40, deadline=None)
    @given(coef, coef, coef, coef, coef, coef, st.floats(0.05, 2.0), st.integers(3, 9), st.integers(3, 9))
    def check(a, b, c, d, e, f, dx, nx, ny):
        g = GridSpec(x0=-1.0, y0=2.0, dx=dx, nx=nx, ny=ny)
        x, y = _xy(g)
        u, v = a + b * x + c * y, d + e * x + f * y
        np.testing.assert_allclose(compute_divergence(u=u, v=v, dx=dx), b + f, atol=1e-9 * (1 + abs(b) + abs(f)) / dx)
        np.testing.assert_allclose(compute_curl(u=u, v=v, dx=dx), e - c, atol=1e-9 * (1 + abs(e) + abs(c)) / dx)
    check()


def _drawn_rows(draw) -> np.ndarray:
    """Mean image row (0 = top) of the pixels a field non-zero only at large y changes, against zeros."""
    a, b = draw(False), draw(True)
    rows = np.flatnonzero(np.abs(a.astype(int) - b.astype(int)).sum(axis=(1, 2)) > 0)
    assert len(rows) > 0
    return rows.mean() / a.shape[0]


@pytest.mark.parametrize("y_up", [False, True])
def test_a_floor_plan_with_y_up_is_drawn_with_y_up(tmp_path, y_up):
    """A camera whose ground frame (points fitted on a floor plan, y up) is mirrored against the image's:
    a field non-zero only at large y shows at the top of the map and of the summary's peak map."""
    from crowdflow.analysis.outputs import write_summary
    from crowdflow.analysis.render import MapRenderer, MapStyle, map_extent, y_is_up
    from crowdflow.analysis.overview import draw_summary, peak_series

    s, h = 20.0, 120.0  # px per m, frame height (px)
    flip = np.array([[1 / s, 0, 0], [0, -1 / s, h / s], [0, 0, 1]]) if y_up else np.diag([1 / s, 1 / s, 1.0])
    grid = GridSpec(x0=0.0, y0=0.0, dx=0.5, nx=16, ny=12)
    attrs = {N.ATTR_IMAGE_TO_GROUND: flip.ravel().tolist(), "frame_width": 160.0, "frame_height": h}
    assert y_is_up({**attrs, N.ATTR_SPACE_UNITS: "m"}) is y_up and not y_is_up({**attrs, N.ATTR_SPACE_UNITS: "px"})
    field = np.zeros((12, 16), np.float32)
    field[grid.y_centres() > 4.5] = 1.0  # y above 4.5 m: the last rows
    style = MapStyle(label="speed (m s-1)", signed=False, vmin=0.0, vmax=1.0)
    r = MapRenderer(grid=grid, style=style, space_units="m", y_up=y_is_up({**attrs, N.ATTR_SPACE_UNITS: "m"}))
    where = _drawn_rows(lambda on: r.frame(field if on else 0 * field, title="t"))
    assert (where < 0.4) if y_up else (where > 0.6)
    series = peak_series(field[None], time=np.zeros(1), frame=np.zeros(1, int), signed=False, threshold=None)

    def summary(on):
        fig = draw_summary(field if on else 0 * field, series, style=style, extent=map_extent(grid, y_up=y_up),
                           space_units="m", title="t", y_up=y_up)
        fig.canvas.draw()
        return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()

    where = _drawn_rows(summary)
    assert (where < 0.45) if y_up else (where > 0.55)
    # and through analyze: the attributes of the fields reach the maps
    ds = make_fields(grid=grid, time=[0.0, 0.1], fps=10.0, space_units="m", u=np.stack([field, field]),
                     v=np.zeros((2, 12, 16)), mass=np.ones((2, 12, 16)), attrs=attrs)
    analysis = analyze_fields(ds, "speed", AnalysisOptions())
    assert y_is_up(analysis.attrs) is y_up
    write_summary(analysis, out_dir=tmp_path, name="speed")
    assert (tmp_path / "summary.png").is_file()
