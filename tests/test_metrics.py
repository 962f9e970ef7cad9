"""Errvel / Errflow against hand-computed values (docs/METHOD.md "Evaluation", paper eq. 16-17)."""

from __future__ import annotations

import numpy as np
import pytest

from crowdflow.errors import BadInput
from crowdflow.io.fields import make_fields
from crowdflow.evaluate import metrics as M
from crowdflow.io.grid import GridSpec


def test_interior_cuts_three_cells_each_side():
    m = M.interior_mask(10, 8)
    assert m.sum() == (10 - 6) * (8 - 6)
    assert not m[:3].any() and not m[-3:].any() and not m[:, :3].any() and not m[:, -3:].any()


def test_grid_without_interior_is_bad_input():
    with pytest.raises(BadInput, match="no interior"):
        M.interior_mask(6, 20)


def test_errvel_is_mean_of_squared_components_over_interior():
    # 8 x 8 grid, interior 2 x 2 nodes; error (du, dv) = (3, 4) on one interior node, frame 1;
    # anywhere outside the interior the error is huge but must not count.
    truth = np.zeros((2, 8, 8, 2))
    pred = np.zeros((1, 2, 8, 8, 2))
    pred[0, 0, 3, 3] = (3.0, 4.0)
    pred[0, :, 0, :] = 100.0
    frame = M.compute_frame_errors(predicted=pred, truth=truth, region=M.interior_mask(8, 8))
    # mean of squared components on that node: (9 + 16) / 2 = 12.5; over 4 nodes: 3.125
    np.testing.assert_allclose(frame[0], [3.125, 0.0])
    vel, _ = M.compute_errvel(predicted=pred, truth=truth)
    np.testing.assert_allclose(vel[0], [3.125, 3.125 / 2])  # horizon 2: mean of frames 1..2


def test_occupied_errvel_pools_nodes_over_frames():
    truth = np.zeros((2, 8, 8, 2))
    pred = np.zeros((1, 2, 8, 8, 2))
    pred[0, 0, 3, 3] = (2.0, 0.0)  # squared components mean 2 on frame 1
    pred[0, 1, 4, 4] = (0.0, 2.0)  # and on frame 2, a different node
    occupied = np.zeros((2, 8, 8), dtype=bool)
    occupied[0, 3, 3] = True
    occupied[1, 4, 4] = occupied[1, 4, 3] = occupied[1, 3, 4] = True
    _, occ = M.compute_errvel(predicted=pred, truth=truth, occupied=occupied)
    # horizon 1: 2 / 1 node; horizon 2: (2 + 2) / (1 + 3) node-frames
    np.testing.assert_allclose(occ[0], [2.0, 1.0])


def test_nan_truth_is_left_out_not_zero():
    truth = np.zeros((1, 8, 8, 2))
    truth[0, 3, 3] = np.nan
    pred = np.ones((1, 1, 8, 8, 2))
    frame = M.compute_frame_errors(predicted=pred, truth=truth, region=M.interior_mask(8, 8))
    np.testing.assert_allclose(frame, [[1.0]])


def test_error_sums_mean_and_best_over_trials():
    acc = M.ErrorSums.empty(trials=2, horizon=2)
    acc.add(np.array([[1.0, 3.0], [2.0, 2.0]]), np.array([1, 1]))
    acc.add(np.array([[1.0, 3.0], [0.0, 0.0]]), np.array([1, 1]))
    curve = acc.curve()
    np.testing.assert_allclose(curve, [[1.0, 2.0], [1.0, 1.0]])
    assert M.summarise_trials(curve[:, -1]) == {"mean": 1.5, "best": 1.0}


def test_occupied_uses_occupancy_before_mass():
    grid = GridSpec(x0=0, y0=0, dx=1, nx=2, ny=2)
    occ = np.array([[[0.0, 0.5], [0.0, 0.0]]])
    ds = make_fields(grid=grid, time=[0.0], fps=1.0, u=np.zeros((1, 2, 2)), v=np.zeros((1, 2, 2)),
                     mass=np.ones((1, 2, 2)), occupancy=occ)
    np.testing.assert_array_equal(M.occupied_mask(ds, slice(None)), occ > 0)
    ds = ds.drop_vars("occupancy")
    assert M.occupied_mask(ds, slice(None)).all()


def test_errflow_of_uniform_field_in_px_per_frame():
    # 10 x 10 cells of 4 px over a 40 x 40 image; the truth moves 1 px/frame right everywhere;
    # predicting 20 px/s at dt = 0.1 s gives 2 px/frame: squared components mean (1 + 0) / 2.
    grid = GridSpec(x0=0, y0=0, dx=4, nx=10, ny=10)
    ds = make_fields(grid=grid, time=[0.0], fps=10.0, u=np.zeros((1, 10, 10)), v=np.zeros((1, 10, 10)))
    lat = M.pixel_lattice(ds, grid, height=40, width=40)
    pred = np.zeros((1, 1, 10, 10, 2))
    pred[..., 0] = 20.0
    truth = np.zeros((1, 40, 40, 2))
    truth[..., 0] = 1.0
    (s, c), (s_crowd, c_crowd) = M.compute_flow_sums(lattice=lat, predicted=pred, truth_flow=truth,
                                                   dt=np.array([0.1]))
    assert c[0] == 16 * 16  # pixels of the interior 4 x 4 cells
    np.testing.assert_allclose(s / c, [[0.5]], rtol=1e-5)
    assert c_crowd[0] == 0


def test_metric_fields_need_a_pixel_scale_for_errflow():
    grid = GridSpec(x0=0, y0=0, dx=1, nx=8, ny=8)
    ds = make_fields(grid=grid, time=[0.0], fps=1.0, space_units="m", u=np.zeros((1, 8, 8)),
                     v=np.zeros((1, 8, 8)))
    with pytest.raises(BadInput, match="px_per_m"):
        M.pixel_lattice(ds, grid, height=8, width=8)
    ds.attrs["px_per_m"] = 10.0
    lat = M.pixel_lattice(ds, grid, height=80, width=80)
    assert lat.interior.sum() == 20 * 20


def test_report_horizons_are_half_one_two_four_seconds_and_the_longest():
    from crowdflow.evaluate.report import report_horizons

    assert report_horizons([k / 25 for k in range(1, 101)]) == [0.5, 1.0, 2.0, 4.0]
    assert report_horizons([k / 25 for k in range(1, 56)]) == [0.5, 1.0, 2.0, 2.2]
    assert report_horizons([0.1, 0.2, 0.3]) == [0.3]


def test_errflow_from_flow_stats_equals_per_pixel_g2p():
    # a random grid field, random true flow with NaN pixels and a random crowd mask, on an image
    # whose lattice is offset from the grid (edge clamping included): the grid-side Gram form
    # gives the per-pixel sums of `compute_flow_sums`.
    rng = np.random.default_rng(3)
    grid = GridSpec(x0=-3.0, y0=2.0, dx=5.0, nx=9, ny=7)
    ds = make_fields(grid=grid, time=[0.0], fps=10.0, u=np.zeros((1, 7, 9)), v=np.zeros((1, 7, 9)))
    lat = M.pixel_lattice(ds, grid, height=37, width=41, cut=1)
    pred = rng.normal(size=(3, 4, 7, 9, 2)) * 10
    truth = rng.normal(size=(4, 37, 41, 2))
    truth[rng.random((4, 37, 41)) < 0.1] = np.nan
    crowd = rng.random((4, 37, 41)) < 0.4
    dt = np.array([0.1, 0.1, 0.2, 0.1])
    (s, c), (sc, cc) = M.compute_flow_sums(lattice=lat, predicted=pred, truth_flow=truth, dt=dt, crowd=crowd)
    for region, (want_s, want_c) in ((lat.interior, (s, c)), (lat.interior & crowd, (sc, cc))):
        stats = M.flow_stats(lat, truth, region)
        got_s, got_c = M.flow_sums_from_stats(lattice=lat, predicted=pred, stats=stats, dt=dt)
        np.testing.assert_array_equal(got_c, want_c)
        np.testing.assert_allclose(got_s, want_s, rtol=1e-4)


@pytest.mark.parametrize("holes", [0.1, 0.0], ids=["nan-pixels", "finite"])
def test_errflow_of_both_regions_from_one_pass_equals_per_pixel_g2p(holes):
    # `flow_stats_over` shares the per-pixel work of the interior and the crowd, crops both to the
    # pixels they hold and, where the flow is finite everywhere, broadcasts the interior's one Gram
    rng = np.random.default_rng(5)
    grid = GridSpec(x0=-3.0, y0=2.0, dx=5.0, nx=9, ny=7)
    ds = make_fields(grid=grid, time=[0.0], fps=10.0, u=np.zeros((1, 7, 9)), v=np.zeros((1, 7, 9)))
    lat = M.pixel_lattice(ds, grid, height=37, width=41, cut=2)
    pred = rng.normal(size=(2, 3, 7, 9, 2)) * 10
    truth = rng.normal(size=(3, 37, 41, 2)).astype(np.float32)
    truth[rng.random((3, 37, 41)) < holes] = np.nan
    crowd = rng.random((3, 37, 41)) < 0.4
    dt = np.array([0.1, 0.2, 0.1])
    want = M.compute_flow_sums(lattice=lat, predicted=pred, truth_flow=truth, dt=dt, crowd=crowd)
    got = M.flow_stats_over(lat, truth, [lat.interior, lat.interior & crowd])
    for stats, (want_s, want_c) in zip(got, want):
        got_s, got_c = M.flow_sums_from_stats(lattice=lat, predicted=pred, stats=stats, dt=dt)
        np.testing.assert_array_equal(got_c, want_c)
        np.testing.assert_allclose(got_s, want_s, rtol=1e-4)
