"""extract and grid: known motion, the flow.h5 and fields.nc layouts, real video, round trips."""

from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np
import pytest
import xarray as xr

from crowdflow.cache import Store
from crowdflow.flow.extract import ExtractParams, compute_flow
from crowdflow.flow.gridding import GridParams, fields_to_flow, grid_flow
from crowdflow.stages import extract as extract_stage
from crowdflow.stages import grid as grid_stage
from crowdflow.stages import run
from crowdflow.io import names as N
from crowdflow.io.fields import grid_of, open_fields
from crowdflow.io.flowfile import open_flow, write_flow


@pytest.mark.parametrize("params,n_pairs", [
    (dict(method="dis", preset="medium", finest_scale=0, stride=1), 11),
    (dict(), 10),  # the defaults: Farneback, stride 2
])
def test_known_translation_is_recovered_with_subpixel_error(tmp_path, translation_video, params, n_pairs):
    video, (sx, sy) = translation_video
    out = tmp_path / "flow.h5"
    compute_flow(video, out, ExtractParams(mask="none", **params), show_progress=False)
    with open_flow(out) as f:
        flow = np.stack([f.read(i) for i in range(f.n)])
        assert f.n == n_pairs and np.allclose(f.dt, 1 / 25)
    inner = flow[:, 16:-16, 16:-16]
    epe = np.sqrt((inner[..., 0] - sx) ** 2 + (inner[..., 1] - sy) ** 2).mean()
    assert epe < 0.1, f"end-point error {epe:.3f} px on a known {sx}, {sy} px/frame translation"


def test_stride_divides_by_k_so_flow_stays_per_frame(tmp_path, translation_video):
    video, (sx, sy) = translation_video
    out = tmp_path / "flow.h5"
    compute_flow(video, out, ExtractParams(method="dis", stride=3, finest_scale=0, mask="none"),
                 show_progress=False)
    with open_flow(out) as f:
        assert f.n == 12 - 3
        med = np.median(f.read(0)[16:-16, 16:-16], axis=(0, 1))
    assert abs(med[0] - sx) < 0.1 and abs(med[1] - sy) < 0.1


def test_flow_h5_layout_is_as_designed(tmp_path, translation_video):
    video, _ = translation_video
    out = tmp_path / "flow.h5"
    compute_flow(video, out, ExtractParams(every=2, stride=1), source_sha="abc", show_progress=False)
    with h5py.File(out) as h:
        ds = h[N.H5_FLOW]
        assert ds.dtype == np.float16 and ds.shape[1:] == (96, 128, 2) and ds.chunks == (1, 96, 128, 2)
        assert h.attrs["codec"] == "blosc-lz4" and "32001" in ds._filters  # Blosc through hdf5plugin
        assert h[N.H5_TIME].shape == (ds.shape[0],) and h[N.H5_TIME].attrs["units"] == "s"
        for a in ("fps", "units", "method", "params", "source_sha", "source_name", "crowdflow_version"):
            assert a in h.attrs, a
        assert h.attrs["source_sha"] == "abc" and h.attrs["units"] == "px frame-1"
        assert list(h[N.H5_FRAME][()]) == [0, 2, 4, 6, 8, 10]
        assert h[N.H5_MASK].shape == (6, 96, 128)


@pytest.mark.parametrize("method", ["farneback", "dis"])
def test_pairs_computed_on_a_pool_are_written_in_order(tmp_path, monkeypatch, method):
    """Flows computed several at a time, across segments, are the same file as one at a time: an accelerating
    texture makes every pair's flow differ, so a pair written out of order (or on a shared DIS object) shows."""
    import cv2
    from tests.conftest import textured
    from crowdflow.flow import extract

    video = tmp_path / "accelerating.avi"
    base = textured(136, 168)
    wr = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (128, 96))
    for k in range(30):
        m = np.float32([[1, 0, -20 + 0.02 * k * k], [0, 1, -20 - 0.01 * k * k]])
        wr.write(cv2.cvtColor(cv2.warpAffine(base, m, (128, 96), flags=cv2.INTER_CUBIC,
                                             borderMode=cv2.BORDER_REFLECT), cv2.COLOR_GRAY2BGR))
    wr.release()
    p = ExtractParams(method=method, stride=1, segment=0.3)  # 8 frames a segment: 4 segments
    files = {}
    for workers in (1, 3):
        monkeypatch.setattr(extract, "flow_workers", lambda w=workers: w)
        out = tmp_path / f"flow{workers}.h5"
        summary = compute_flow(video, out, p, show_progress=False)
        with h5py.File(out) as h:
            files[workers] = {k: h[k][()] for k in (N.H5_FLOW, N.H5_MASK, N.H5_FRAME, N.H5_TIME)}
    assert summary["segments"] == 4 and len(files[1][N.H5_FRAME]) == 29
    speeds = np.median(files[1][N.H5_FLOW][:, 20:-20, 20:-20, 0].astype(np.float64), axis=(1, 2))
    truth = 0.02 * (2 * np.arange(29) + 1)  # px per frame between frames k and k + 1
    assert np.abs(speeds - truth).max() < 0.1, "each pair has its own flow: the texture accelerates"
    for k, a in files[1].items():
        assert np.array_equal(a, files[3][k]), k


def test_start_and_duration_select_a_window(tmp_path, translation_video):
    video, _ = translation_video
    out = tmp_path / "flow.h5"
    compute_flow(video, out, ExtractParams(start=0.1, duration=0.2, stride=1, mask="none"), show_progress=False)
    with open_flow(out) as f:
        assert f.time[0] == pytest.approx(0.12) and f.n == 4  # frames 3..7 -> 4 pairs


def _uniform_flow(tmp_path, u=0.5, v=-0.25, n=3, h=60, w=80):
    flow = np.zeros((n, h, w, 2), np.float32)
    flow[..., 0], flow[..., 1] = u, v
    path = tmp_path / "uniform.h5"
    write_flow(path, flow, time=np.arange(n) / 10, fps=10)
    return path


def test_grid_of_uniform_flow_is_uniform_in_px_per_second(tmp_path):
    path = _uniform_flow(tmp_path)
    out = tmp_path / "fields.nc"
    grid_flow(path, out, GridParams(dx=8, mask="none"), show_progress=False)
    ds = xr.open_dataset(out)  # a plain xarray open works
    assert ds.u.dims == ("time", "y", "x") and ds.u.attrs["units"] == "s-1"  # px s-1: UDUNITS has no pixel
    assert "pixels per second" in ds.u.attrs["long_name"] and ds.attrs["space_units"] == "px"
    assert np.allclose(ds.u, 5.0, atol=1e-3) and np.allclose(ds.v, -2.5, atol=1e-3)
    assert ds.attrs["Conventions"] == "CF-1.12" and ds.attrs["dx"] == 8
    assert ds.sizes == {"time": 3, "y": 8, "x": 10} and ds.x.attrs["units"] == "1" and "pixels" in ds.x.attrs["long_name"]
    assert float(ds.mass.sum()) == pytest.approx(3 * 60 * 80, rel=1e-5)  # P2G conserves mass
    ds.close()


def test_mask_keeps_the_floor_from_diluting_the_crowd(tmp_path):
    n, h, w = 2, 64, 64
    flow = np.zeros((n, h, w, 2), np.float32)
    mask = np.zeros((n, h, w), np.uint8)
    flow[:, :, :32, 0] = 1.0  # the left half moves (crowd), the right half is floor
    mask[:, :, :32] = 1
    path = tmp_path / "half.h5"
    write_flow(path, flow, time=np.arange(n) / 25, fps=25, mask=mask)
    grid_flow(path, tmp_path / "none.nc", GridParams(dx=32, mask="none"), show_progress=False)
    grid_flow(path, tmp_path / "bg.nc", GridParams(dx=32, mask="background"), show_progress=False)
    none, bg = open_fields(tmp_path / "none.nc"), open_fields(tmp_path / "bg.nc")
    assert float(bg.u[0, 0, 0]) == pytest.approx(25.0, rel=1e-3)  # 1 px/frame at 25 fps
    assert float(none.u[0, 0, 0]) < 25.0 * 0.9  # diluted by still floor pixels
    assert float(bg.occupancy[0, 0, 0]) > 0.75 and float(bg.occupancy[0, 0, 1]) < 0.25  # B-spline weighted
    assert float(bg.u[0, 0, 1]) == pytest.approx(25.0, rel=1e-3)  # floor cells still see only crowd pixels


def test_grid_then_g2p_round_trips_a_smooth_field(tmp_path):
    n, h, w = 1, 96, 128
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    flow = np.zeros((n, h, w, 2), np.float32)
    flow[0, ..., 0] = 0.2 + 0.004 * xx  # affine
    flow[0, ..., 1] = -0.1 + 0.003 * yy
    path = tmp_path / "affine.h5"
    write_flow(path, flow, time=[0.0], fps=10)
    out = tmp_path / "fields.nc"
    grid_flow(path, out, GridParams(dx=8, mask="none"), show_progress=False)
    ds = open_fields(out)
    back = fields_to_flow(ds.u.values[0], ds.v.values[0], grid_of(ds), height=h, width=w, dt=0.1)
    err = np.abs(back - flow[0])[16:-16, 16:-16]
    assert err.max() < 5e-3  # affine fields survive P2G + G2P in the interior (float16 quantum 1/128 px)


def test_roi_grids_only_the_region(tmp_path):
    path = _uniform_flow(tmp_path)
    out = tmp_path / "roi.nc"
    grid_flow(path, out, GridParams(dx=10, mask="none", roi=(20, 10, 60, 50)), show_progress=False)
    ds = open_fields(out)
    assert ds.sizes["x"] == 4 and ds.sizes["y"] == 4 and float(ds.x[0]) == 25.0 and float(ds.y[0]) == 15.0


@pytest.mark.parametrize("roi", [(20, 10, 60, 50), (0, 10, 60, 64), (30, 0, 96, 40)],
                         ids=["inside", "on-the-left-and-bottom", "on-the-top-and-right"])
@pytest.mark.parametrize("mask", ["none", "png"])
def test_a_roi_grid_holds_what_the_whole_frames_grid_holds_in_its_cells(tmp_path, roi, mask):
    """The edge cells of a --roi inside the frame left out the pixels beyond it within their B-spline's reach,
    which the same cells of the whole frame's grid hold (u off by 0.7 of 3.6 px/s on a rendered scene)."""
    import cv2

    rng = np.random.default_rng(0)
    h, w = 64, 96
    flow = rng.normal(0.0, 0.5, (3, h, w, 2)).astype(np.float32)
    path = tmp_path / "f.h5"
    write_flow(path, flow, time=np.arange(3) / 10, fps=10)
    png = tmp_path / "mask.png"
    cv2.imwrite(str(png), np.where(rng.random((h, w)) < 0.6, 255, 0).astype(np.uint8))
    kw = dict(show_progress=False, png_mask=png if mask == "png" else None)
    grid_flow(path, tmp_path / "whole.nc", GridParams(dx=10, mask=mask), **kw)
    grid_flow(path, tmp_path / "roi.nc", GridParams(dx=10, mask=mask, roi=roi), **kw)
    whole, part = open_fields(tmp_path / "whole.nc"), open_fields(tmp_path / "roi.nc")
    same = whole.sel(x=part.x, y=part.y)
    for name in ("u", "v", "mass", "occupancy") if mask == "png" else ("u", "v", "mass"):
        np.testing.assert_allclose(part[name].values, same[name].values, rtol=1e-5, atol=1e-5, err_msg=name)


def test_a_uniform_field_of_a_roi_grid_maps_back_to_uniform_flow():
    """predict --flow maps a --roi grid's velocities back to the whole frame's pixels: with the cut weights of the
    deposit, a uniform 1 px/s read 0.72 and 0.45 at pixels inside the region, 0 beyond (review, helper-75)."""
    from crowdflow.io.grid import GridSpec

    grid = GridSpec(x0=20.0, y0=10.0, dx=10.0, nx=6, ny=4)  # --roi 20,10,80,50 of a 96 x 64 frame
    flow = fields_to_flow(np.ones((4, 6)), np.zeros((4, 6)), grid, height=64, width=96, dt=0.1)
    np.testing.assert_allclose(flow[..., 0], 0.1, rtol=1e-5)  # each pixel's G2P weights sum to 1
    np.testing.assert_allclose(flow[..., 1], 0.0, atol=1e-7)


def test_nan_frames_fail_unless_allowed_as_missing(tmp_path):
    flow = np.ones((3, 32, 32, 2), np.float32)
    flow[1] = np.nan
    path = tmp_path / "nan.h5"
    write_flow(path, flow, time=np.arange(3) / 10, fps=10)
    from crowdflow.errors import BadInput

    with pytest.raises(BadInput, match="NaN flow"):
        grid_flow(path, tmp_path / "x.nc", GridParams(dx=8, mask="none"), show_progress=False)
    grid_flow(path, tmp_path / "y.nc", GridParams(dx=8, mask="none", allow_missing=True), show_progress=False)
    ds = open_fields(tmp_path / "y.nc")
    assert np.isnan(ds.u[1]).all() and np.isfinite(ds.u[[0, 2]]).all()


def test_extract_then_grid_through_the_cache(tmp_path, translation_video):
    video, _ = translation_video
    store = Store(tmp_path / "cache")
    e = run(extract_stage.SPEC, {"video": video}, ExtractParams(), store=store)
    g = run(grid_stage.SPEC, {"flow": e.entry}, GridParams(dx=16), store=store)
    assert not g.cached and run(grid_stage.SPEC, {"flow": e.entry}, GridParams(dx=16), store=store).cached
    assert not run(grid_stage.SPEC, {"flow": e.entry}, GridParams(dx=32), store=store).cached
    assert g.entry.manifest["inputs"]["flow"]["key"] == e.entry.key


def test_the_mass_is_video_pixels_whatever_the_extract_scale(tmp_path, translation_video):
    """A flow at --scale 0.5 has a quarter of the pixels: its cells' mass was a quarter of the full-size one's,
    though both grid the same video in video px."""
    video, _ = translation_video
    store = Store(tmp_path / "cache")
    totals, us = [], []
    for scale in (1.0, 0.5):
        e = run(extract_stage.SPEC, {"video": video}, ExtractParams(scale=scale, mask="none"), store=store)
        g = run(grid_stage.SPEC, {"flow": e.entry}, GridParams(dx=16, mask="none"), store=store)
        ds = open_fields(g.primary)
        inner = ds[N.VAR_MASS].values[:, 1:-1, 1:-1]  # full cells: the frame's edge cells differ with the lattice
        totals.append(float(inner.mean()))
        us.append(float(ds[N.VAR_U].values[:, 1:-1, 1:-1].mean()))
    assert totals[1] == pytest.approx(totals[0], rel=0.02) and totals[0] == pytest.approx(16 * 16, rel=0.02)
    assert us[1] == pytest.approx(us[0], rel=0.1)  # the same px/s


@pytest.mark.parametrize("method, kept", [("farneback", True), ("truth", False)])
def test_the_fields_name_the_video_they_come_from(tmp_path, method, kept):
    """analyze --over compares it with the video given; synth's true flow names its trajectories, not a video."""
    write_flow(tmp_path / "f.h5", np.zeros((2, 32, 32, 2), np.float32), time=np.arange(2) / 10, fps=10.0,
               method=method, source_sha="ab12" * 8)
    grid_flow(tmp_path / "f.h5", tmp_path / "f.nc", GridParams(dx=8, mask="none"), show_progress=False)
    assert (open_fields(tmp_path / "f.nc").attrs.get(N.ATTR_SOURCE_SHA) == "ab12" * 8) == kept


def test_real_video_clip(tmp_path, vtest):
    out = tmp_path / "flow.h5"
    info = compute_flow(vtest, out, ExtractParams(method="dis", preset="fast", stride=1, duration=1.0),
                        show_progress=False)
    assert info["pairs"] == 9 and info["timestamps"] == "container"
    with open_flow(out) as f:
        assert (f.height, f.width) == (576, 768) and f.has_mask
        fl = f.read(5)
        assert np.isfinite(fl).all()
        speed = np.hypot(fl[..., 0], fl[..., 1])
        moving = f.read_mask(5)
        assert speed[moving].mean() > 2 * speed[~moving].mean()  # people move, the plaza does not
    grid_flow(out, tmp_path / "fields.nc", GridParams(dx=32), show_progress=False)
    ds = open_fields(tmp_path / "fields.nc")
    assert ds.sizes == {"time": 9, "y": 18, "x": 24} and np.isfinite(ds.u).all()


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/statm").is_file(), reason="reads the resident size from /proc (Linux)")
def test_grid_memory_estimate_covers_what_the_run_takes(tmp_path):
    """The estimate grid refuses by is at least the peak memory the run then takes: it counted four arrays where the
    run holds five variables, the netCDF write's copy and a batch's work, and a run it let through was killed.

    Slow-marked: run alone or with this file it measures the growth (0.83 of the estimate); after the first ~800
    tests of the default suite its subprocesses' peaks stopped growing with the grid, for a reason not yet found
    (not an inherited environment variable)."""
    import re
    import subprocess
    import sys

    rng = np.random.default_rng(0)
    n, h, w = 48, 160, 160
    mask = np.full((n, h, w), 1 | 2, np.uint8)  # crowd and body everywhere: all five variables
    write_flow(tmp_path / "f.h5", rng.normal(0, 0.5, (n, h, w, 2)).astype(np.float32), time=np.arange(n) / 25.0,
               fps=25.0, mask=mask, codec="none")
    script = ("import os, resource, sys\nfrom pathlib import Path\n"
              "from crowdflow.flow.gridding import GridParams, grid_flow\n"
              "rest = int(open('/proc/self/statm').read().split()[1]) * os.sysconf('SC_PAGE_SIZE') // 1024\n"
              "grid_flow(Path(sys.argv[1]), Path(sys.argv[2]), GridParams(dx=float(sys.argv[3])), show_progress=False)\n"
              "print('extra', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rest, file=sys.stderr)")

    def grid(dx: str, **env) -> subprocess.CompletedProcess:
        if env:  # the estimate, from the refusal the CLI prints
            return subprocess.run([sys.executable, "-c", "from crowdflow.cli.main import main; main()", "grid",
                                   str(tmp_path / "f.h5"), "--dx", dx, "--cache-dir", str(tmp_path / "c")],
                                  capture_output=True, text=True, env={**os.environ, **env})
        return subprocess.run([sys.executable, "-c", script, str(tmp_path / "f.h5"), str(tmp_path / f"{dx}.nc"), dx],
                              capture_output=True, text=True)

    def estimate_kib(dx: str) -> float:
        refused = grid(dx, CROWDFLOW_MAX_MEMORY="1")
        assert refused.returncode == 2, refused.stderr
        size, unit = re.search(r"would need about ([\d.]+) (MiB|GiB)", refused.stderr).groups()
        return float(size) * 1024 * (1024 if unit == "GiB" else 1)

    def extra_kib(dx: str) -> int:
        run = grid(dx)
        assert run.returncode == 0, run.stderr
        return int(re.search(r"extra (-?\d+)", run.stderr).group(1))

    # 409,600 cells against 25,600: the difference leaves out what does not grow with the grid (imports on first use)
    grown, estimated = extra_kib("0.25") - extra_kib("1"), estimate_kib("0.25") - estimate_kib("1")
    assert 0.4 * estimated < grown <= estimated, (grown, estimated)
