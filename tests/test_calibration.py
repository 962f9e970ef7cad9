"""Ground-plane calibration: the homography round trip, bad point sets, and gridding in metres.

The oblique test warps a top-down render of the demo scene by a known homography (the far side
shrunk to 60 % as a tilted camera sees it), extracts and grids it with the calibration, and scores
the recovered people field in metres against the truth with the top-down case's bound (0.15
relative squared error; measured 0.074 oblique, 0.077 top-down, 0.18 without a mask).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import xarray as xr
from typer.testing import CliRunner

from crowdflow.errors import BadInput
from crowdflow.flow.gridding import GridParams, grid_flow
from crowdflow.io import names as N
from crowdflow.io.calibration import Calibration, read_calibration, read_points
from crowdflow.io.fields import open_fields
from crowdflow.io.flowfile import write_flow
from crowdflow.synth.oblique import oblique_calibration, tilt_homography, warp_video

BOUND = 0.15  # the top-down case's bound (tests/test_synth_accuracy.py)


def test_points_to_matrix_to_points_round_trip():
    cal = oblique_calibration(tilt_homography(280, 280), 40.0)
    img = np.array([[30.0, 80.0], [250.0, 75.0], [270.0, 270.0], [10.0, 260.0], [140.0, 150.0], [200.0, 120.0]])
    ground = cal.to_ground(img)
    fit = Calibration.from_points(img, ground)
    assert fit.n_points == 6 and fit.rms_m < 1e-4
    np.testing.assert_allclose(fit.matrix, cal.matrix, rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(fit.to_image(fit.to_ground(img)), img, atol=1e-6)
    other = np.array([[5.0, 200.0], [111.0, 222.0]])
    np.testing.assert_allclose(fit.to_ground(other), cal.to_ground(other), atol=1e-5)


@pytest.mark.parametrize("pts", [
    [[0, 0], [1, 0], [0, 1]],  # fewer than 4
    [[0, 0], [1, 1], [2, 2], [3, 3]],  # collinear
    [[0, 0], [1, 0], [2, 0], [0, 1]],  # three of four on a line
    [[5, 5], [5, 5], [5, 5], [5, 5], [5, 5]],  # repeated
])
def test_a_degenerate_point_set_is_one_line(pts):
    pts = np.asarray(pts, dtype=float)
    with pytest.raises(BadInput) as exc:
        Calibration.from_points(pts * 100, pts)
    assert "\n" not in str(exc.value) and "4" in str(exc.value)


def test_a_mistyped_pair_is_named_and_clicks_a_few_px_off_are_not(tmp_path):
    cal = oblique_calibration(tilt_homography(768, 576), 40.0)
    img = np.array([[40, 60], [380, 40], [730, 70], [720, 300], [700, 540], [390, 520], [60, 530], [50, 290]], float)
    clicked = img + np.random.default_rng(3).normal(0, 2.0, img.shape)  # a user's clicks, 2 px off
    gnd = np.round(cal.to_ground(img), 2)  # the survey's centimetres
    f = tmp_path / "points.csv"
    rows = [",".join(f"{c:g}" for c in (*a, *b)) for a, b in zip(clicked, gnd)]
    f.write_text("u_px,v_px,x_m,y_m\n" + "\n".join(rows) + "\n")
    good = read_calibration(f, height_px=576, width_px=768)
    assert good.rms_m < 0.1
    slip = gnd.copy()
    slip[5, 0] += 3.0  # one x typed 3 m off: least squares bent the whole view to it without a word
    rows[5] = ",".join(f"{c:g}" for c in (*clicked[5], *slip[5]))
    f.write_text("u_px,v_px,x_m,y_m\n" + "\n".join(rows) + "\n")
    with pytest.raises(BadInput, match=r"pair 6 \(.* m\) lies \d+ px from where the other 7 pairs put it") as exc:
        read_calibration(f, height_px=576, width_px=768)
    assert "delete that line" in exc.value.hint


def test_a_sound_calibration_with_noisy_clicks_is_not_blamed_on_one_pair():
    """RANSAC alone refused these six 1080p pairs, all within 3.4 px of the least-squares fit ("pair 4 lies 124 px
    from where the other pairs put it"): its exact 4-pair models left one sound pair out and extrapolated it."""
    pairs = np.array([[847, 143, -2.3, 29.39], [1346.9, 405.9, 4.85, 17.27], [1137.1, 61.3, 4.26, 37.2],
                      [263.5, 899, -5.3, 8.54], [1427.6, 235.2, 7.74, 23.92], [1143.8, 435.2, 2.27, 16.45]])
    assert Calibration.from_points(pairs[:, :2], pairs[:, 2:]).n_points == 6


def test_points_csv_and_calibration_json(tmp_path):
    f = tmp_path / "points.csv"
    f.write_text("u_px,v_px,x_m,y_m\n# corners of the hall\n0,0,0,0\n400,0,10,0\n400,300,10,7.5\n0,300,0,7.5\n")
    img, gnd = read_points(f)
    assert img.shape == (4, 2) and gnd[2].tolist() == [10.0, 7.5]
    cal = read_calibration(f, height_px=300)
    np.testing.assert_allclose(cal.to_ground(np.array([[200.0, 150.0]])), [[5.0, 3.75]], atol=1e-9)
    j = tmp_path / "cal.json"
    j.write_text(json.dumps({"image_to_ground": cal.to_attr()}))
    np.testing.assert_allclose(read_calibration(j, height_px=300).matrix, cal.matrix)
    bad = tmp_path / "bad.csv"
    bad.write_text("u,v,x,y\n1,2,3,4\n")
    with pytest.raises(BadInput, match="header"):
        read_calibration(bad, height_px=300)
    bad.write_text("u_px,v_px,x_m,y_m\n1,2,three,4\n")
    with pytest.raises(BadInput, match="line 2"):
        read_calibration(bad, height_px=300)


def test_a_scale_grids_the_same_field_as_pixels_in_metres(tmp_path):
    """Uniform flow on a top-down camera: px fields / px_per_m are the metric fields, cell by cell, on the
    ground's y up (a floor plan's, from the frame's bottom-left corner): rows in the other order, v of the
    other sign."""
    rng = np.random.default_rng(0)
    flow = np.zeros((3, 60, 80, 2), np.float32)
    flow[..., 0], flow[..., 1] = 0.8, -0.4
    mask = (rng.random((3, 60, 80)) > 0.5).astype(np.uint8)
    write_flow(tmp_path / "f.h5", flow, time=np.arange(3) / 25, fps=25.0, mask=mask)
    grid_flow(tmp_path / "f.h5", tmp_path / "px.nc", GridParams(dx=10.0), show_progress=False)
    grid_flow(tmp_path / "f.h5", tmp_path / "m.nc", GridParams(dx=0.5, px_per_m=20.0, roi=(0, 0, 4, 3)),
              show_progress=False)
    px, m = open_fields(tmp_path / "px.nc"), open_fields(tmp_path / "m.nc")
    assert m.attrs[N.ATTR_SPACE_UNITS] == "m" and m[N.VAR_U].attrs["units"] == "m s-1"
    assert m[N.DIM_X].attrs["units"] == "m" and m.sizes == px.sizes
    assert len(m.attrs[N.ATTR_IMAGE_TO_GROUND]) == 9 and float(m.attrs[N.ATTR_PX_PER_M]) == 20.0
    up = slice(None, None, -1)  # row 0 of the metric grid is the bottom of the frame
    np.testing.assert_allclose(m[N.VAR_U].values, px[N.VAR_U].values[:, up] / 20.0, atol=1e-5)
    np.testing.assert_allclose(m[N.VAR_U].values, 0.8 * 25 / 20.0, rtol=5e-3)  # float16 flow on disk
    np.testing.assert_allclose(m[N.VAR_V].values, 0.4 * 25 / 20.0, rtol=5e-3)  # down the image is -y
    np.testing.assert_allclose(m[N.VAR_OCCUPANCY].values, px[N.VAR_OCCUPANCY].values[:, up], atol=1e-4)
    np.testing.assert_allclose(m[N.VAR_MASS].values, px[N.VAR_MASS].values[:, up] / 400.0, rtol=1e-4)
    assert "(up)" in m[N.DIM_Y].attrs["long_name"] and "(down)" in px[N.DIM_Y].attrs["long_name"]


def test_oblique_velocity_is_the_ground_displacement_over_dt(tmp_path):
    """A uniform ground motion seen obliquely: the image flow varies over the frame, the metric field does not."""
    tilt = tilt_homography(200, 160)
    cal = oblique_calibration(tilt, 20.0)
    ground = cal.to_ground(np.stack(np.meshgrid(np.arange(200) + 0.5, np.arange(160) + 0.5), -1))
    step = np.array([0.03, 0.02])  # m per frame
    end = cal.to_image(ground + step)
    flow = np.repeat((end - cal.to_image(ground))[None], 2, 0).astype(np.float32)
    write_flow(tmp_path / "f.h5", flow, time=np.arange(2) / 25, fps=25.0)
    j = tmp_path / "cal.json"
    j.write_text(json.dumps({"image_to_ground": cal.to_attr()}))
    grid_flow(tmp_path / "f.h5", tmp_path / "m.nc", GridParams(dx=0.5, mask="none", roi=(0.5, 0.5, 9.5, 7.5)),
              calibration=read_calibration(j, height_px=160), show_progress=False)
    m = open_fields(tmp_path / "m.nc")
    full = m[N.VAR_MASS].values > 0.5 * 0.25  # cells the camera sees whole
    assert full.mean() > 0.8
    np.testing.assert_allclose(m[N.VAR_U].values[full], 0.03 * 25, rtol=5e-3)  # float16 flow on disk
    np.testing.assert_allclose(m[N.VAR_V].values[full], 0.02 * 25, rtol=5e-3)


def test_a_roi_on_the_ground_holds_what_the_whole_footprints_grid_holds_in_its_cells(tmp_path):
    """The pixels beyond a --roi in metres were dropped, so its edge cells left out what the same cells of the
    whole footprint's grid hold within their B-spline's reach (and those cells' velocity and mass differed)."""
    cal = oblique_calibration(tilt_homography(200, 160), 20.0)
    rng = np.random.default_rng(1)
    write_flow(tmp_path / "f.h5", rng.normal(0.0, 0.5, (2, 160, 200, 2)).astype(np.float32), time=np.arange(2) / 25,
               fps=25.0)
    grid_flow(tmp_path / "f.h5", tmp_path / "whole.nc", GridParams(dx=0.5, mask="none"), calibration=cal,
              show_progress=False)
    whole = open_fields(tmp_path / "whole.nc")
    x, y = whole[N.DIM_X].values, whole[N.DIM_Y].values
    roi = (float(x[3] - 0.25), float(y[2] - 0.25), float(x[-4] + 0.25), float(y[-3] + 0.25))  # on whole cells
    grid_flow(tmp_path / "f.h5", tmp_path / "roi.nc", GridParams(dx=0.5, mask="none", roi=roi), calibration=cal,
              show_progress=False)
    part = open_fields(tmp_path / "roi.nc")
    same = whole.sel({N.DIM_X: part[N.DIM_X], N.DIM_Y: part[N.DIM_Y]})
    assert part.sizes[N.DIM_X] == whole.sizes[N.DIM_X] - 6
    for name in (N.VAR_U, N.VAR_V, N.VAR_MASS):
        np.testing.assert_allclose(part[name].values, same[name].values, rtol=1e-5, atol=1e-6, err_msg=name)


def test_an_analysis_leaves_what_a_tilted_camera_never_sees_blank(tmp_path):
    """The default ground grid is the footprint's bounding box: the cells beside its slanted sides hold no pixel,
    and read as a crowd standing still (speed 0, density 0) on the maps and in the share above a threshold."""
    import shapely

    from crowdflow.cli.main import app

    tilt = tilt_homography(200, 160)
    cal = oblique_calibration(tilt, 20.0)
    write_flow(tmp_path / "f.h5", np.full((3, 160, 200, 2), 0.5, np.float32), time=np.arange(3) / 25, fps=25.0)
    grid_flow(tmp_path / "f.h5", tmp_path / "m.nc", GridParams(dx=0.5, mask="none"), calibration=cal,
              show_progress=False)
    m = open_fields(tmp_path / "m.nc")
    r = CliRunner().invoke(app, ["analyze", "speed", str(tmp_path / "m.nc"), "-o", str(tmp_path / "a"), "--png",
                                 "--cache-dir", str(tmp_path / "c")])
    assert r.exit_code == 0, r.output
    speed = xr.open_dataset(tmp_path / "a" / "analysis.nc")[N.VAR_SPEED].values
    gx, gy = np.meshgrid(m[N.DIM_X].values, m[N.DIM_Y].values)
    view = shapely.Polygon(cal.to_ground(np.array([[0, 0], [200, 0], [200, 160], [0, 160]], float)))
    far = ~shapely.contains_xy(view.buffer(1.1), gx, gy)  # beyond any pixel's reach: 1.5 cells each way
    near = shapely.contains_xy(view.buffer(-0.5), gx, gy)  # seen whole
    assert far.mean() > 0.1 and (m[N.VAR_MASS].values[:, far] == 0).all()  # no observation at all there
    assert np.isnan(speed[:, far]).all()  # blank, not a crowd standing still
    assert np.isfinite(speed[:, near]).all() and (speed[:, near] > 0).all()


def test_eval_scores_only_what_a_tilted_camera_sees(tmp_path):
    """The cells beside the footprint's slanted sides hold zeros, not a crowd's velocity: a forecast of the
    crowd's own motion there was scored against 0 (persistence, which keeps those zeros, scored nothing there)."""
    from crowdflow.evaluate.metrics import ErrorSums, interior_mask
    from crowdflow.evaluate.report import METRICS, RowResult
    from crowdflow.evaluate.run import score_batch
    from crowdflow.flow.view import out_of_view

    cal = oblique_calibration(tilt_homography(200, 160), 20.0)
    write_flow(tmp_path / "f.h5", np.full((6, 160, 200, 2), 0.5, np.float32), time=np.arange(6) / 25, fps=25.0)
    grid_flow(tmp_path / "f.h5", tmp_path / "m.nc", GridParams(dx=0.5, mask="none"), calibration=cal,
              show_progress=False)
    fields = open_fields(tmp_path / "m.nc")
    unseen = out_of_view(fields)
    assert unseen is not None and (unseen & interior_mask(*unseen.shape, cut=1)).any()
    truth = np.stack([fields[N.VAR_U].values, fields[N.VAR_V].values], -1)  # [T, ny, nx, 2]
    pred = np.repeat(truth[1:3][None, None], 1, axis=1)  # [S=1, k=1, T=2, ny, nx, 2]: the truth itself...
    pred[..., unseen, :] = 1.0  # ...but moving where nothing is seen
    row = RowResult(name="p", n_params=0, n_input_frames=1, stochastic=False,
                    errors={m: ErrorSums.empty(1, 2) for m in METRICS[:2]})
    score_batch([row], [pred], fields=fields, batch=np.array([0]), steps=2, cut=1, flow=None, trials=1)
    assert float(np.nansum(row.errors["errvel"].sums)) == pytest.approx(0.0, abs=1e-9)


def test_training_leaves_what_a_tilted_camera_never_sees_out_of_its_loss(tmp_path):
    """The loss asked the people walking on into the unseen cells to stop at the view's edge (their zeros)."""
    import torch

    from crowdflow.flow.view import out_of_view
    from crowdflow.learn.data import series_from_fields
    from crowdflow.learn.train import interior_mean

    cal = oblique_calibration(tilt_homography(200, 160), 20.0)
    write_flow(tmp_path / "f.h5", np.full((3, 160, 200, 2), 0.5, np.float32), time=np.arange(3) / 25, fps=25.0)
    grid_flow(tmp_path / "f.h5", tmp_path / "m.nc", GridParams(dx=0.5, mask="none"), calibration=cal,
              show_progress=False)
    s = series_from_fields(open_fields(tmp_path / "m.nc"))
    unseen = torch.from_numpy(out_of_view(s.fields))
    assert s.seen is not None and torch.equal(s.seen, ~unseen)
    d2 = torch.where(unseen, 5.0, 1.0)[None].repeat(2, 1, 1)  # an error of 1 where seen, 5 where nothing is
    assert float(interior_mean(d2, s.seen)) == pytest.approx(1.0)
    assert float(interior_mean(d2, None)) > 1.0  # the mean the loss took before


def test_the_output_maps_fitting_starts_know_what_a_tilted_camera_sees(tmp_path, one_torch_thread):
    """The rollouts the output map and the closure are fitted on carry the cells the camera sees
    (crowdflow.learn.correction.FitData.seen): the fits leave the others out."""
    from crowdflow.flow.view import out_of_view
    from crowdflow.io.fields import grid_of
    from crowdflow.learn.checkpoint import load_checkpoint
    from crowdflow.learn.closure import observation_windows
    from crowdflow.learn.predict import fit_data
    from tests.test_predict_starts import _checkpoint

    cal = oblique_calibration(tilt_homography(200, 160), 20.0)
    write_flow(tmp_path / "f.h5", np.full((16, 160, 200, 2), 0.5, np.float32), time=np.arange(16) / 25, fps=25.0)
    grid_flow(tmp_path / "f.h5", tmp_path / "m.nc", GridParams(dx=0.5, mask="none"), calibration=cal,
              show_progress=False)
    fields = open_fields(tmp_path / "m.nc").load()
    _checkpoint(tmp_path / "model.pt", grid_of(fields), "fluid")
    data, lags = fit_data(load_checkpoint(tmp_path / "model.pt"), [fields], horizon_s=0.12, max_starts=3)
    unseen = out_of_view(fields)
    assert data is not None and unseen is not None and len(lags) == 3
    assert data.seen.shape == (len(data.velocity),) + unseen.shape
    assert (data.seen == ~unseen).all()
    windows = observation_windows([fields], history=10, steps=3, scale=1.0, shape=unseen.shape, frame_dt=0.04)
    assert len(windows) == 4 and (windows.seen_of(np.arange(4)) == ~unseen).all()  # the closure's windows too


def test_grid_cli_on_the_ground(tmp_path, monkeypatch):
    from crowdflow.cli.main import app

    monkeypatch.chdir(tmp_path)
    flow = np.full((2, 60, 80, 2), 0.5, np.float32)
    write_flow(tmp_path / "f.h5", flow, time=np.arange(2) / 25, fps=25.0)
    pts = tmp_path / "points.csv"
    pts.write_text("u_px,v_px,x_m,y_m\n0,0,0,0\n80,0,4,0\n80,60,4,3\n0,60,0,3\n")
    scene = tmp_path / "scene.wkt"
    scene.write_text("walkable: POLYGON ((0 0, 4 0, 4 3, 0 3, 0 0))\n")
    runner = CliRunner()
    r = runner.invoke(app, ["grid", "f.h5", "--mask", "none", "--calibration", str(pts), "--scene", str(scene),
                            "-o", "fields.nc"])
    assert r.exit_code == 0, r.output
    assert "homography from 4 points" in r.output
    ds = xr.open_dataset(tmp_path / "fields.nc")
    assert ds.attrs[N.ATTR_SPACE_UNITS] == "m" and N.ATTR_GEOMETRY_WKT in ds.attrs and ds.attrs[N.ATTR_DX] == 0.5
    ds.close()
    r = runner.invoke(app, ["grid", "f.h5", "--mask", "none", "--calibration", str(pts), "--dx", "20"])
    assert r.exit_code != 0 and "metres" in r.output and "Traceback" not in r.output
    pts.write_text("u_px,v_px,x_m,y_m\n0,0,0,0\n80,0,4,0\n40,0,2,0\n")
    r = runner.invoke(app, ["grid", "f.h5", "--calibration", str(pts)])
    assert r.exit_code != 0 and "needs 4" in r.output and "Traceback" not in r.output


def test_oblique_view_of_a_render_recovers_the_people_field_in_metres(tmp_path):
    import cv2

    from crowdflow.flow.extract import ExtractParams, compute_flow
    from crowdflow.synth.accuracy import field_error, render_scene

    scene = render_scene("demo", camera="clean", folder=tmp_path / "demo", dxs_m=(0.5,), start=8.0, duration=2.0)
    truth = scene.truths[20.0]
    cap = cv2.VideoCapture(str(scene.folder / "video.mp4"))
    w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    cap.release()
    tilt = tilt_homography(w, h)
    warp_video(scene.folder / "video.mp4", tmp_path / "oblique.mp4", tilt)
    compute_flow(tmp_path / "oblique.mp4", tmp_path / "oblique.h5", ExtractParams(method="farneback", stride=2),
                 show_progress=False)
    roi = (0.0, 0.0, w / scene.px_per_m, h / scene.px_per_m)  # the truth's grid, in metres
    grid_flow(tmp_path / "oblique.h5", tmp_path / "m.nc", GridParams(dx=0.5, roi=roi),
              calibration=oblique_calibration(tilt, scene.px_per_m), show_progress=False)
    fields = open_fields(tmp_path / "m.nc")
    assert fields[N.VAR_U].attrs["units"] == "m s-1"
    truth_m = truth.copy()
    for k in (N.VAR_U_PEOPLE, N.VAR_V_PEOPLE):
        truth_m[k] = truth[k] / scene.px_per_m
    err = field_error(fields, truth_m, stride=2)
    assert err.rel < BOUND, err


def test_a_horizon_in_the_frame_and_a_scene_without_calibration_are_one_line(tmp_path):
    from crowdflow.stages import grid as stage
    from crowdflow.stages.grid import _calibration

    flow = np.zeros((1, 40, 40, 2), np.float32)
    write_flow(tmp_path / "f.h5", flow, time=np.zeros(1), fps=25.0)
    tilt = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0.05, -1.0]])  # w changes sign at y = 20 px
    with pytest.raises(BadInput, match="horizon") as exc:
        grid_flow(tmp_path / "f.h5", tmp_path / "m.nc", GridParams(dx=0.5, mask="none"),
                  calibration=Calibration(tilt), show_progress=False)
    assert "\n" not in str(exc.value)
    scene = tmp_path / "s.wkt"
    scene.write_text("walkable: POLYGON ((0 0, 4 0, 4 3, 0 3, 0 0))\n")
    with pytest.raises(BadInput, match="needs a calibration"):
        _calibration({"scene": scene}, stage.Params(dx=0.5), height_px=120)
    with pytest.raises(BadInput, match="one of them"):
        _calibration({"calibration": scene}, stage.Params(dx=0.5, px_per_m=40.0), height_px=120)


def test_a_top_down_scale_places_the_ground_where_datasets_add_places_a_scene():
    """One convention for a scene in metres on a top-down video: x right and y up from the frame's bottom-left
    corner, by `grid --px-per-m` (Calibration.from_scale) as by `datasets add --px-per-m` (WorldToPixel)."""
    from crowdflow.io.geometry import WorldToPixel

    cal = Calibration.from_scale(40.0, height_px=280)
    px = np.array([[0.0, 280.0], [280.0, 0.0], [100.0, 60.0]])  # bottom-left, top-right, a point
    np.testing.assert_allclose(cal.to_ground(px), [[0.0, 0.0], [7.0, 7.0], [2.5, 5.5]], atol=1e-12)
    back = WorldToPixel.top_down(40.0, (0.0, 280 / 40.0)).apply_xy(cal.to_ground(px))
    np.testing.assert_allclose(back, px, atol=1e-9)
    assert cal.mirrors(280, 280)  # the image's y down is the ground's y up: maps draw it as a plan
    moved = Calibration.from_scale(40.0, height_px=280, origin_px=(140.0, 140.0))
    np.testing.assert_allclose(moved.to_ground(np.array([[140.0, 100.0]])), [[0.0, 1.0]], atol=1e-12)


def test_grid_px_per_m_with_a_scene_keeps_the_half_of_the_frame_the_scene_names(tmp_path):
    """A crowd in the image's top half only; the scene's walkable area is the top half of the ground
    (y 2..4 m of a 4 m frame, y up): the grid holds the crowd, not the empty bottom half."""
    flow = np.full((3, 160, 160, 2), 0.5, np.float32)
    mask = np.zeros((3, 160, 160), np.uint8)
    mask[:, :80] = 1  # rows 0-79: the top of the image
    write_flow(tmp_path / "f.h5", flow, time=np.arange(3) / 25, fps=25.0, mask=mask)
    scene = "walkable: POLYGON ((0 2, 4 2, 4 4, 0 4, 0 2))\n"
    grid_flow(tmp_path / "f.h5", tmp_path / "m.nc", GridParams(dx=0.5, px_per_m=40.0), scene_wkt=scene,
              show_progress=False)
    m = open_fields(tmp_path / "m.nc")
    assert float(m[N.DIM_Y].min()) > 2.0 and m.sizes[N.DIM_Y] == 4
    assert float(m[N.VAR_OCCUPANCY].mean()) > 0.9


def test_a_calibration_json_is_read_strictly(tmp_path):
    """A typo, two ways at once, a true or a string for a number, an origin of the wrong shape: one line each."""
    j = tmp_path / "cal.json"
    cases = [({"px_per_m": 40, "orgin_px": [1, 2]}, "unknown key 'orgin_px'"),
             ({"px_per_m": 40, "image_to_ground": [1, 0, 0, 0, 1, 0, 0, 0, 1]}, "both image_to_ground and px_per_m"),
             ({"image_to_ground": [True, 0, 0, 0, 1, 0, 0, 0, 1]}, "image_to_ground = [true"),
             ({"px_per_m": "40"}, 'px_per_m = "40" is not a positive number'),
             ({"px_per_m": 40, "origin_px": [0]}, "origin_px = [0] is not 2 finite numbers [x_px, y_px]"),
             ({"px_per_m": 40, "origin_px": 5}, "origin_px = 5 is not 2 finite numbers"),
             ({"image_to_ground": [1, 0, 0, 0, 1, 0, 0, 0, 1], "origin_px": [1, 2]}, "origin_px goes with px_per_m"),
             ([1, 2, 3], "not a JSON object")]
    for data, says in cases:
        j.write_text(json.dumps(data))
        with pytest.raises(BadInput, match=None) as exc:
            read_calibration(j, height_px=100)
        assert says in str(exc.value) and "\n" not in str(exc.value), (data, str(exc.value))
    j.write_text('{"px_per_m": 40, "origin_px": [NaN, 2]}')
    with pytest.raises(BadInput, match="origin_px = "):
        read_calibration(j, height_px=100)
    j.write_text(json.dumps({"px_per_m": 40}))
    np.testing.assert_allclose(read_calibration(j, height_px=100).to_ground(np.array([[40.0, 100.0]])), [[1.0, 0.0]])


def test_a_region_of_whole_cells_within_rounding_gets_no_extra_row():
    from crowdflow.io.grid import GridSpec

    assert GridSpec.covering(x0=-8.9e-16, y0=0.0, width=7.000000000000001, height=7.0, dx=0.5).shape == (14, 14)
    assert GridSpec.covering(x0=0.0, y0=0.0, width=7.1, height=7.0, dx=0.5).shape == (14, 15)


def test_a_region_mostly_outside_the_cameras_view_is_refused(tmp_path):
    """A scene 13 m wide around a 4 m frame, or one 100 m away: its unseen cells would read as empty floor."""
    write_flow(tmp_path / "f.h5", np.zeros((2, 160, 160, 2), np.float32), time=np.arange(2) / 25, fps=25.0)
    for scene in ("walkable: POLYGON ((-4.5 -4.5, 8.5 -4.5, 8.5 8.5, -4.5 8.5, -4.5 -4.5))\n",
                  "walkable: POLYGON ((100 100, 104 100, 104 104, 100 104, 100 100))\n"):
        with pytest.raises(BadInput, match="outside the camera's view") as exc:
            grid_flow(tmp_path / "f.h5", tmp_path / "m.nc", GridParams(dx=0.5, px_per_m=40.0, mask="none"),
                      scene_wkt=scene, show_progress=False)
        assert "\n" not in str(exc.value) and not (tmp_path / "m.nc").exists()
    grid_flow(tmp_path / "f.h5", tmp_path / "m.nc", GridParams(dx=0.5, px_per_m=40.0, mask="none", roi=(0, 0, 5, 4)),
              show_progress=False)  # 80 % in view: gridded


def test_a_videos_world_to_px_file_is_a_calibration_in_its_world_metres(tmp_path):
    """`grid --calibration video.world_to_px.json` (what synth and `datasets add` write) grids in that world."""
    from crowdflow.io.geometry import WorldToPixel, write_transform

    t = WorldToPixel.top_down(40.0, (-3.5, 8.0))  # the rendered bottleneck's
    write_transform(tmp_path / "video.mp4", t)
    cal = read_calibration(tmp_path / "video.world_to_px.json", height_px=400)
    world = np.array([[-3.5, 8.0], [0.0, 0.0], [1.25, -1.5]])
    np.testing.assert_allclose(cal.to_ground(t.apply_xy(world)), world, atol=1e-12)


def test_a_scale_for_a_flow_that_carries_its_camera_grids_in_the_cameras_metres(tmp_path):
    """`grid --px-per-m 40` on a rendered bottleneck's flow put the ground's origin at the frame's corner, off the
    scene's metres (where its walls and PedPy's areas lie) by (-3.5, -2) m; another scale than the camera's is refused."""
    import h5py

    from crowdflow.cli.main import app
    from crowdflow.io.geometry import WorldToPixel

    t = WorldToPixel.top_down(40.0, (-3.5, 8.0))  # the rendered bottleneck's: a 280 x 400 px frame
    write_flow(tmp_path / "f.h5", np.full((2, 400, 280, 2), 0.5, np.float32), time=np.arange(2) / 25, fps=25.0)
    with h5py.File(tmp_path / "f.h5", "a") as f:
        f.attrs[N.H5_ATTR_WORLD_TO_PX] = t.to_attr()
    runner = CliRunner()
    base = ["grid", str(tmp_path / "f.h5"), "--mask", "none", "--dx", "0.5", "--cache-dir", str(tmp_path / "c")]
    r = runner.invoke(app, [*base, "--px-per-m", "40", "-o", str(tmp_path / "m.nc")])
    assert r.exit_code == 0, r.output
    ds = xr.open_dataset(tmp_path / "m.nc")
    assert ds.x.values[0] == pytest.approx(-3.25) and ds.y.values.min() == pytest.approx(-1.75)
    assert ds.attrs[N.ATTR_PX_PER_M] == pytest.approx(40.0) and "camera" in ds.attrs[N.ATTR_CALIBRATION]
    ds.close()
    r = runner.invoke(app, [*base, "--px-per-m", "50"])
    assert r.exit_code == 2 and "contradicts the camera" in r.output and "--px-per-m 40" in r.output, r.output


def test_a_misplaced_point_that_puts_the_horizon_in_view_is_said_to_be_likely(tmp_path):
    f = tmp_path / "points.csv"
    f.write_text("u_px,v_px,x_m,y_m\n0,0,0,7\n280,0,7,7\n280,280,7,0\n0,280,0,0\n140,140,50,-30\n")
    write_flow(tmp_path / "f.h5", np.zeros((2, 280, 280, 2), np.float32), time=np.arange(2) / 25, fps=25.0)
    with pytest.raises(BadInput, match="horizon") as exc:
        grid_flow(tmp_path / "f.h5", tmp_path / "m.nc", GridParams(dx=0.5, mask="none"),
                  calibration=read_calibration(f, height_px=280), show_progress=False)
    assert "5 points fit with an rms error of" in str(exc.value) and "check the points" in str(exc.value)


def test_points_measured_on_a_frame_of_another_size_are_refused(tmp_path, monkeypatch):
    """Image points at 1000-1280 px for a 280 x 280 px video: measured on another image, said so before gridding."""
    f = tmp_path / "points.csv"
    f.write_text("u_px,v_px,x_m,y_m\n1000,1000,0,7\n1280,1000,7,7\n1280,1280,7,0\n1000,1280,0,0\n")
    with pytest.raises(BadInput, match=r"4 of 4 image points lie outside the 280 x 280 px frame") as exc:
        read_calibration(f, height_px=280, width_px=280)
    assert "scale them" in str(exc.value)
    f.write_text("u_px,v_px,x_m,y_m\n0,0,0,7\n280,0,7,7\n290,280,7,0\n0,280,0,0\n")  # 10 px past the edge: in
    read_calibration(f, height_px=280, width_px=280)
    write_flow(tmp_path / "f.h5", np.zeros((2, 280, 280, 2), np.float32), time=np.arange(2) / 25, fps=25.0)
    f.write_text("u_px,v_px,x_m,y_m\n1000,1000,0,7\n1280,1000,7,7\n1280,1280,7,0\n1000,1280,0,0\n")
    from crowdflow.cli.main import app

    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(app, ["grid", str(tmp_path / "f.h5"), "--mask", "none", "--calibration", str(f),
                                   "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 2 and "lie outside the 280 x 280 px frame" in res.output, res.output


def test_metres_in_the_pixel_columns_are_named_as_such(tmp_path):
    """x_m, y_m in the u_px, v_px columns: points within 7 px of a corner of the 280 px frame. It was called a grid
    of 119 GiB ('choose a larger --dx'), and a larger --dx then gridded 11 km with exit 0 (speeds of 249 m/s)."""
    f = tmp_path / "points.csv"
    f.write_text("u_px,v_px,x_m,y_m\n0,7,56,56\n7,7,224,56\n7,0,280,280\n0,0,0,280\n")
    with pytest.raises(BadInput, match=r"the image points span only 7 x 7 px of the 280 x 280 px frame") as exc:
        read_calibration(f, height_px=280, width_px=280)
    assert "put the pixels first (u_px,v_px,x_m,y_m)" in str(exc.value)
    f.write_text("u_px,v_px,x_m,y_m\n100,100,0,0\n130,100,1,0\n130,130,1,1\n100,130,0,1\n")  # 30 px: a patch, but
    read_calibration(f, height_px=280, width_px=280)  # more than a tenth of the frame each way
    f.write_text("u_px,v_px,x_m,y_m\n0,0,0,3\n150,0,4,3\n150,100,4,0\n0,100,0,0\n")  # a corner of 1080p, in metres
    read_calibration(f, height_px=1080, width_px=1920)


def test_a_points_file_is_read_as_a_spreadsheet_writes_it_and_its_faults_named_where_they_are(tmp_path):
    """A UTF-8 byte-order mark (a spreadsheet's "CSV UTF-8") is read; a binary file is one line, not a
    UnicodeDecodeError; a bad row is named by its line in the file, comments and blank lines counted; one point
    far outside the frame is named, not called collinear."""
    corners = "0,280,0,0\n280,280,7,0\n280,0,7,7\n0,0,0,7\n"
    f = tmp_path / "points.csv"
    f.write_bytes(b"\xef\xbb\xbfu_px,v_px,x_m,y_m\n" + corners.encode())
    img, gnd = read_points(f)
    assert img.shape == (4, 2) and gnd[1].tolist() == [7.0, 0.0]
    f.write_bytes(b"u_px,v_px,x_m,y_m\n# K\xe4mera 1\n" + corners.encode())  # an older spreadsheet's cp1252
    assert read_points(f)[0].shape == (4, 2)
    f.write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)))  # a video given as the calibration
    with pytest.raises(BadInput, match="is a binary file, not a points CSV"):
        read_calibration(f, height_px=280)
    f.write_text("# my points\n\nu_px,v_px,x_m,y_m\n# first\n0,280,0,0\n\n280,280,7,0\n280,0,7,7\n0,0,0,abc\n")
    with pytest.raises(BadInput, match=r"line 9 \(0,0,0,abc\) is not four numbers"):
        read_points(f)
    f.write_text("u_px,v_px,x_m,y_m\n" + corners + "1e9,1e9,0,0\n")
    with pytest.raises(BadInput, match=r"the image point \(1e\+09, 1e\+09\) px lies far outside the 280 x 280 px"):
        read_calibration(f, height_px=280, width_px=280)


@pytest.mark.parametrize("data, says", [({"px_per_m": 1e-300}, "px_per_m = 1e-300 is out of range"),
                                        ({"px_per_m": 1e300}, "px_per_m = 1e+300 is out of range"),
                                        ({"image_to_ground": [1e300, 0, 0, 0, 1e300, 0, 0, 0, 1]},
                                         "out of range (its determinant overflows)")])
def test_an_absurd_scale_is_one_line_not_an_overflow(tmp_path, data, says, recwarn):
    j = tmp_path / "cal.json"
    j.write_text(json.dumps(data))
    with pytest.raises(BadInput) as exc:
        read_calibration(j, height_px=280)
    assert says in str(exc.value) and not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]
    with pytest.raises(BadInput, match="--px-per-m 1e-09 is out of range"):
        Calibration.from_scale(1e-9, height_px=280)


@pytest.mark.parametrize("args, says", [
    (["--px-per-m", "40", "--dx", "1e-4"], "--dx 0.0001 m cuts each pixel (0.025 m across"),  # "check the points"
    (["--px-per-m", "40", "--dx", "1e-300"], "into countless cells"),  # an OverflowError in the message
    (["--px-per-m", "40", "--dx", "6.9"], "--dx 6.9 m makes cells wider than 5 m"),  # "give a cell size in metres"
    (["--px-per-m", "40", "--roi", "0,0,100,100"], "lies over 99 % outside"),  # "100 %" of a region holding the view
    (["--roi", "-10,-10,100,100"], "reaches beyond the 280 x 280 px frame"),  # "is outside" a region overlapping it
    (["--px-per-m", "40", "--dx", "0"], "m with --calibration or --px-per-m); give e.g. --dx 16 (px) or --dx 0.5"),
], ids=["tiny-dx", "underflowing-dx", "wide-dx", "roi-holding-the-view", "roi-past-the-frame", "zero-dx-in-m"])
def test_a_grid_option_at_fault_is_the_one_named(tmp_path, args, says):
    from crowdflow.cli.main import app

    write_flow(tmp_path / "f.h5", np.zeros((2, 280, 280, 2), np.float32), time=np.arange(2) / 25, fps=25.0)
    res = CliRunner().invoke(app, ["grid", str(tmp_path / "f.h5"), "--mask", "none", *args, "--cache-dir",
                                   str(tmp_path / "c")])
    assert res.exit_code == 2 and says in " ".join(res.output.split()), res.output


def test_a_street_camera_whose_horizon_is_near_the_centre_grids_at_a_sensible_dx(tmp_path):
    """The --dx check measured the pixel at the frame's centre: just below the horizon it covers metres of far
    ground, so a camera 3 m up refused --dx 0.25 over the near ground its --roi names (the review's finding)."""
    from crowdflow.cli.main import app

    w, h, f, height = 480, 270, 250.0, 3.0
    tilt = np.arctan(3.0 / f)  # the horizon 3 px above the centre

    def ground(u, v):
        a, b = (u - w / 2) / f, (v - h / 2) / f
        t = height / (b * np.cos(tilt) + np.sin(tilt))
        return t * a, t * (-b * np.sin(tilt) + np.cos(tilt))

    rows = [f"{u},{v},{ground(u, v)[0]:.6f},{ground(u, v)[1]:.6f}" for u, v in
            ((40, 260), (440, 260), (40, 200), (440, 200), (240, 230))]
    (tmp_path / "cal.csv").write_text("u_px,v_px,x_m,y_m\n" + "\n".join(rows) + "\n")
    write_flow(tmp_path / "f.h5", np.zeros((2, h, w, 2), np.float32), time=np.arange(2) / 25, fps=25.0)
    res = CliRunner().invoke(app, ["grid", str(tmp_path / "f.h5"), "--mask", "none", "--calibration",
                                   str(tmp_path / "cal.csv"), "--roi=-4,5,4,11", "--dx", "0.25", "--cache-dir",
                                   str(tmp_path / "c"), "-o", str(tmp_path / "g.nc")])
    assert res.exit_code == 0, res.output
