"""Errflow of fields on the ground plane (a homography): predicted ground velocity -> pixel flow.

For each flow pixel p, X = H(p) on the ground, V(X) the G2P of the predicted grid velocity, and the
predicted flow H^-1(X + V dt) - p (px per frame) is scored against the true flow (eq. 17).
The scene is a synthetic oblique view (crowdflow.synth.oblique): a known ground motion mapped
into the tilted camera's pixels, gridded back on the ground in metres.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from crowdflow.errors import BadInput
from crowdflow.evaluate import metrics as M
from crowdflow.evaluate.run import FlowTruth, evaluate_predictors
from crowdflow.flow.gridding import GridParams, grid_flow
from crowdflow.io import names as N
from crowdflow.io.calibration import Calibration
from crowdflow.io.fields import grid_of, make_fields, open_fields
from crowdflow.io.flowfile import open_flow, write_flow
from crowdflow.io.grid import GridSpec
from crowdflow.synth.oblique import oblique_calibration, tilt_homography

W, H, PPM, FPS = 200, 160, 20.0, 25.0  # oblique frame (px), top-down px per m, frames per s
ROI = (0.5, 0.5, 9.5, 7.5)  # m


def ground_velocity(xy: np.ndarray, t: float) -> np.ndarray:
    """A smooth ground motion that varies in space and time: [..., 2] m -> [..., 2] m s-1."""
    x, y = xy[..., 0], xy[..., 1]
    return np.stack((0.6 + 0.3 * np.sin(0.8 * y - 2.0 * t), 0.3 * np.cos(0.5 * x - 1.5 * t)), -1)


def oblique_scene(tmp_path, n=40):
    """flow.h5 of the tilted camera (true pixel flow of the ground motion) and its fields.nc on the ground."""
    tilt = tilt_homography(W, H)
    cal = oblique_calibration(tilt, PPM)
    centres = np.stack(np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5), -1)
    ground = cal.to_ground(centres)
    t = np.arange(n) / FPS
    flow = np.stack([cal.to_image(ground + ground_velocity(ground, ti) / FPS) - centres for ti in t])
    write_flow(tmp_path / "f.h5", flow.astype(np.float32), time=t, fps=FPS)
    grid_flow(tmp_path / "f.h5", tmp_path / "m.nc", GridParams(dx=0.5, mask="none", roi=ROI), calibration=cal,
              show_progress=False)
    return tilt, cal, tmp_path / "f.h5", tmp_path / "m.nc"


def test_uniform_ground_velocity_maps_to_the_expected_pixel_flow():
    tilt = tilt_homography(W, H)
    cal = oblique_calibration(tilt, PPM)
    grid = GridSpec.covering(x0=ROI[0], y0=ROI[1], width=ROI[2] - ROI[0], height=ROI[3] - ROI[1], dx=0.5)
    ds = make_fields(grid=grid, time=[0.0], fps=FPS, space_units="m", u=np.zeros((1, grid.ny, grid.nx)),
                     v=np.zeros((1, grid.ny, grid.nx)), attrs={N.ATTR_IMAGE_TO_GROUND: cal.to_attr()})
    got_cal = M.homography_of(ds)
    assert got_cal is not None
    gp = M.ground_pixels(ds, grid, got_cal, height=H, width=W)
    vel = np.array([0.75, -0.5])  # m s-1 on the ground
    pred = np.broadcast_to(vel, (1, 1, grid.ny, grid.nx, 2))
    dt = np.array([1.0 / FPS])
    got = M.predicted_ground_flow(gp, pred, dt)[0, 0]  # [P, 2]
    # analytically: oblique p -> top-down px q = T^-1 p, moved by PPM V dt there, back through T
    q = cv2.perspectiveTransform(gp.centres[None], np.linalg.inv(tilt))[0]
    want = cv2.perspectiveTransform((q + PPM * vel * dt[0])[None], tilt)[0] - gp.centres
    np.testing.assert_allclose(got, want, atol=1e-6)
    # the tilt makes the pixel flow vary over the frame: the far side (top) moves less
    y_px = gp.centres[:, 1]
    top, bottom = y_px < np.quantile(y_px, 0.2), y_px > np.quantile(y_px, 0.8)
    assert np.abs(want[top, 0]).mean() < 0.9 * np.abs(want[bottom, 0]).mean()
    # the pixels counted are those whose ground point is in the grid's interior
    x, y = gp.ground[:, 0], gp.ground[:, 1]
    assert (x >= grid.x0 + 3 * grid.dx).all() and (y < grid.y0 + (grid.ny - 3) * grid.dx).all()
    # scored against that very flow, the error is 0; against no motion, half the mean |flow|^2
    truth = want[None].astype(np.float32)
    (s, c), _ = M.ground_flow_sums(gp=gp, predicted=pred, truth=truth, dt=dt)
    assert c[0] == len(gp.flat) and s[0, 0] / c[0] < 1e-10
    (s0, c0), _ = M.ground_flow_sums(gp=gp, predicted=np.zeros_like(pred), truth=truth, dt=dt)
    np.testing.assert_allclose(s0[0, 0] / c0[0], 0.5 * (want ** 2).sum(-1).mean(), rtol=1e-5)


@pytest.mark.parametrize("y_up", [False, True])
def test_a_plain_scale_takes_the_lattice_and_both_ways_agree(y_up):
    # fields of a top-down camera at 10 px/m: the separable lattice (no per-pixel work) is used,
    # and the ground-pixel path on the same scale gives the same pixels and the same sums; y down as
    # the image (a points fit may give it), or y up from the bottom-left corner (`grid --px-per-m`)
    rng = np.random.default_rng(1)
    grid = GridSpec(x0=0.0, y0=0.0, dx=1.0, nx=9, ny=8)
    cal = (Calibration.from_scale(10.0, height_px=80) if y_up else Calibration(np.diag([0.1, 0.1, 1.0]), kind="scale"))
    ds = make_fields(grid=grid, time=[0.0], fps=10.0, space_units="m", u=np.zeros((1, 8, 9)),
                     v=np.zeros((1, 8, 9)), attrs={N.ATTR_IMAGE_TO_GROUND: cal.to_attr(), N.ATTR_PX_PER_M: 10.0})
    assert M.homography_of(ds) is None
    lat = M.pixel_lattice(ds, grid, height=80, width=90)
    gp = M.ground_pixels(ds, grid, cal, height=80, width=90)
    np.testing.assert_array_equal(gp.interior, lat.interior)
    pred = rng.normal(size=(2, 3, 8, 9, 2))
    truth = rng.normal(size=(3, 80, 90, 2)).astype(np.float32)
    dt = np.array([0.1, 0.1, 0.2])
    (want, wc), _ = M.compute_flow_sums(lattice=lat, predicted=pred, truth_flow=truth, dt=dt)
    (got, gc), _ = M.ground_flow_sums(gp=gp, predicted=pred, truth=truth.reshape(3, -1, 2)[:, gp.flat], dt=dt)
    np.testing.assert_array_equal(gc, wc)
    np.testing.assert_allclose(got, want, rtol=1e-5)
    stats = M.flow_stats(lat, truth, lat.interior)  # eval's grid-side statistics: the same sums
    sums, counts = M.flow_sums_from_stats(lattice=lat, predicted=pred, stats=stats, dt=dt)
    np.testing.assert_array_equal(counts, wc)
    np.testing.assert_allclose(sums, want, rtol=1e-4)


def test_metric_fields_with_neither_scale_nor_homography_are_refused_in_one_line():
    grid = GridSpec(x0=0, y0=0, dx=1, nx=8, ny=8)
    ds = make_fields(grid=grid, time=[0.0], fps=1.0, space_units="m", u=np.zeros((1, 8, 8)), v=np.zeros((1, 8, 8)))
    assert M.homography_of(ds) is None
    with pytest.raises(BadInput, match="neither 'px_per_m' nor 'image_to_ground'"):
        M.pixel_lattice(ds, grid, height=8, width=8)


class Oracle:
    """Predicts the true fields themselves (the best a grid predictor can do)."""

    name, n_params, n_input_frames, stochastic = "oracle", 0, 1, False

    def __init__(self, fields):
        self.truth = fields

    def fit(self, train, val):
        pass

    def predict(self, fields, start, times, *, trials=1, seed=0):
        idx = start + np.rint(np.asarray(times) * FPS).astype(int)
        uv = np.stack((self.truth[N.VAR_U].values[idx], self.truth[N.VAR_V].values[idx]), -1)
        return np.broadcast_to(uv, (trials, *uv.shape)).copy()


class Still(Oracle):
    """Persistence of a zero field: nobody moves."""

    name = "still"

    def predict(self, fields, start, times, *, trials=1, seed=0):
        return np.zeros_like(super().predict(fields, start, times, trials=trials, seed=seed))


def test_errflow_on_the_ground_rewards_the_true_field_over_a_still_one(tmp_path):
    _, cal, flow_path, fields_path = oblique_scene(tmp_path)
    fields = open_fields(fields_path)
    assert fields.attrs[N.ATTR_SPACE_UNITS] == "m" and N.ATTR_PX_PER_M not in fields.attrs
    with open_flow(flow_path) as flow:
        truth = FlowTruth.open(flow, fields, cut=3)
        assert isinstance(truth.lattice, M.GroundPixels)
        rows = evaluate_predictors([Oracle(fields), Still(fields)], fields=fields, starts=np.arange(5, 30, 4),
                                   steps=5, trials=1, flow=truth)
    err = {r.name: r.errors["errflow"].curve()[0, -1] for r in rows}
    assert np.isfinite(err["oracle"]) and err["still"] > 0
    assert err["oracle"] < 0.02 * err["still"], err
    # the zero field's Errflow is half the mean |true flow|^2 over the pixels counted
    with open_flow(flow_path) as flow:
        f = np.stack([flow.read(i) for i in range(6, 35)]).reshape(29, -1, 2)[:, truth.lattice.flat]
    assert err["still"] == pytest.approx(0.5 * (f.astype(np.float64) ** 2).sum(-1).mean(), rel=0.05)


def test_eval_cli_reports_errflow_for_fields_on_the_ground(tmp_path):
    from crowdflow.cli.main import app

    _, _, flow_path, fields_path = oblique_scene(tmp_path, n=60)
    res = CliRunner().invoke(app, ["eval", "--fields", str(fields_path), "--flow", str(flow_path), "--baselines",
                                   "persistence", "--horizon", "0.2", "--json", str(tmp_path / "m.json"),
                                   "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    assert "Errflow" in res.output
    rep = json.loads((tmp_path / "m.json").read_text())
    row = rep["rows"][0]
    assert np.isfinite(row["errflow"]["mean"]) and row["errflow"]["mean"] > 0
