"""synth: people drawn where the trajectories say, the true flow and fields, the stage and its CLI."""

from __future__ import annotations


import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from crowdflow.cli.main import app
from crowdflow.io.fields import open_fields
from crowdflow.io.flowfile import open_flow
from crowdflow.io.trajectories import make_trajectories, read_trajectories, write_juelich_text
from crowdflow.io.geometry import parse_lines
from crowdflow.synth.synthesize import OUTPUTS, Renderer, SynthParams, resample, synthesize
from crowdflow.synth.truth import compute_truth_fields
from crowdflow.synth.view import View

runner = CliRunner()
GEOM = parse_lines("walkable: POLYGON ((0 0, 6 0, 6 4, 0 4, 0 0))\n"
                      "obstacle: POLYGON ((5 3, 5.5 3, 5.5 3.5, 5 3.5, 5 3))\n"
                      "exit: POLYGON ((0 0, 0.3 0, 0.3 4, 0 4, 0 0))")


def _march(n_frames: int = 12, fps: float = 25.0, v=(0.8, -0.3)):
    """Six people on a 3 x 2 lattice walking with the same velocity (m/s)."""
    gx, gy = np.meshgrid([1.5, 2.5, 3.5], [1.5, 2.5])
    ids = np.repeat(np.arange(6), n_frames)
    frames = np.tile(np.arange(n_frames), 6)
    t = frames / fps
    x = gx.ravel()[ids] + v[0] * t
    y = gy.ravel()[ids] + v[1] * t
    return make_trajectories(id=ids, frame=frames, x=x, y=y, fps=fps)


def test_people_are_drawn_where_the_trajectories_say():
    traj = _march()
    view = View.covering(GEOM.bounds(), px_per_m=40)
    px = view.trajectories(traj)
    r = Renderer(px, view, GEOM, seed=3)
    rows = np.flatnonzero(px.frame == 5)
    img, own = r.frame(rows)
    for j, row in enumerate(rows):
        yy, xx = np.nonzero(own.owner == j)
        # each body is symmetric about its position: the centroid of its pixel centres is the position
        assert abs(xx.mean() + 0.5 - px.x[row]) < 0.5 and abs(yy.mean() + 0.5 - px.y[row]) < 0.5
        area_m2 = xx.size / 40**2
        assert 0.06 < area_m2 < 0.13  # a body's size: ~0.22 x 0.13 m semi-axes
    floor = r.floor
    changed = np.abs(img - floor).max(axis=-1) > 0.02
    assert (changed[own.mask]).mean() > 0.95
    # outside the walkable area (the obstacle) is darker than the floor
    ob = view.rasterise(parse_lines("walkable: POLYGON ((5.1 3.1, 5.4 3.1, 5.4 3.4, 5.1 3.4, 5.1 3.1))").walkable)
    assert floor[ob].mean() < 0.4 < floor[~ob & ~own.mask].mean()


def test_true_flow_moves_body_pixels_with_the_person_and_keeps_the_floor_still(tmp_path):
    traj = _march(v=(0.8, -0.3))
    info = synthesize(traj, GEOM, SynthParams(px_per_m=40, dx=20), tmp_path, source_name="march", show_progress=False)
    assert info["frames"] == 12
    with open_flow(tmp_path / "flow_truth.h5") as f:
        assert f.n == 11 and f.has_mask and f.fps == 25
        flow, mask = f.read(4), f.read_mask(4)
    # 0.8 m/s right and 0.3 m/s up (world) = (+1.28, +0.48) px/frame in the image (y down)
    np.testing.assert_allclose(flow[mask], np.broadcast_to([1.28, 0.48], flow[mask].shape), atol=1 / 256)  # stored to 1/128 px
    assert np.all(flow[~mask] == 0)
    assert 6 * 100 < mask.sum() < 6 * 220  # six bodies of ~150 px each


def test_truth_fields_equal_the_common_velocity_where_occupied_and_count_the_people(tmp_path):
    traj = _march(v=(0.8, -0.3))
    synthesize(traj, GEOM, SynthParams(px_per_m=40, dx=20), tmp_path, show_progress=False)
    ds = open_fields(tmp_path / "truth.nc")
    assert ds.attrs["px_per_m"] == 40 and ds.attrs["dx"] == 20
    occupied = ds["mass_people"].values > 1e-3
    for name, want in (("u_people", 32.0), ("v_people", 12.0)):  # px/s
        np.testing.assert_allclose(ds[name].values[occupied], want, rtol=1e-4)
    has = ds["mass"].values > 1
    np.testing.assert_allclose(ds["u"].values[has], 32.0, rtol=1e-3)
    # one unit of mass per person, and density integrates to the head count
    np.testing.assert_allclose(ds["mass_people"].values.sum(axis=(1, 2)), 6.0, rtol=1e-5)
    cell_m2 = (20 / 40) ** 2
    np.testing.assert_allclose(ds["density"].values.sum(axis=(1, 2)) * cell_m2, 6.0, rtol=1e-5)
    occ = ds["occupancy"].values
    assert occ.min() >= 0 and occ.max() <= 1 + 1e-5 and occ.max() > 0.1
    with open_flow(tmp_path / "flow_truth.h5") as f:  # P2G conserves the crowd pixels' mass
        crowd_px = np.array([f.read_mask(i).sum() for i in range(f.n)])
    np.testing.assert_allclose(ds["mass"].values.sum(axis=(1, 2)), crowd_px, rtol=1e-4)


def test_truth_for_any_grid_spacing_matches_the_stage_output(tmp_path):
    traj = _march()
    synthesize(traj, GEOM, SynthParams(px_per_m=40, dx=10), tmp_path, show_progress=False)
    saved = open_fields(tmp_path / "truth.nc")
    view = View.covering(GEOM.bounds(), px_per_m=40)
    px = view.trajectories(traj)
    r = Renderer(px, view, GEOM)
    again = compute_truth_fields(px, width=view.width, height=view.height, px_per_m=40, dx_px=10, owners=r.owner)
    for name in ("u", "v", "u_people", "v_people", "density", "occupancy"):
        np.testing.assert_allclose(again[name].values, saved[name].values, atol=1e-4)
    coarse = compute_truth_fields(px, width=view.width, height=view.height, px_per_m=40, dx_px=40, owners=r.owner)
    assert coarse.sizes["x"] == view.width // 40
    np.testing.assert_allclose(coarse["mass_people"].values.sum(axis=(1, 2)), 6.0, rtol=1e-5)


def test_the_cctv_camera_is_noisier_than_the_clean_one(tmp_path):
    traj = _march()
    frames = {}
    for cam in ("clean", "cctv"):
        (tmp_path / cam).mkdir()
        synthesize(traj, GEOM, SynthParams(camera=cam), tmp_path / cam, show_progress=False)
        cap = cv2.VideoCapture(str(tmp_path / cam / "video.mp4"))
        ok, frames[cam] = cap.read()
        assert ok
        cap.release()
    # noise: the difference of the frames has a high-frequency part well above the codec's error
    diff = frames["cctv"].astype(float) - frames["clean"].astype(float)
    assert np.abs(diff).mean() > 2.0
    hf = diff - cv2.GaussianBlur(diff, (0, 0), 3)
    assert hf.std() > 2.0


def test_resampling_a_linear_walk_is_exact():
    traj = _march(n_frames=26, fps=25.0)
    up = resample(traj, 50.0)
    assert up.fps == 50 and up.frame.max() == 50
    np.testing.assert_allclose(up.vx, 0.8, atol=1e-9)
    np.testing.assert_allclose(up.x[up.id == 0], 1.5 + 0.8 * np.arange(51) / 50, atol=1e-9)


def test_synth_demo_through_the_cli_writes_all_outputs_then_hits_the_cache(tmp_path):
    out = tmp_path / "out"
    args = ["synth", "demo", "--duration", "0.4", "--px-per-m", "20", "-o", str(out), "--cache-dir", str(tmp_path / "c")]
    r1 = runner.invoke(app, args)
    assert r1.exit_code == 0, r1.output
    assert "computed" in r1.output
    assert sorted(p.name for p in out.iterdir() if p.name != ".crowdflow-placed") == sorted(OUTPUTS)
    r2 = runner.invoke(app, args)
    assert r2.exit_code == 0 and "cached" in r2.output
    t = read_trajectories(out / "trajectories_m.txt")
    assert t.n_people == 170 and t.frame_range == (0, 9)
    cap = cv2.VideoCapture(str(out / "video.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 10
    assert int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) == 140  # the 7 m wide scene at 20 px/m
    cap.release()


@pytest.mark.parametrize("args, message", [
    (["synth", "demo", "--camera", "fisheye"], "unknown camera"),
    (["synth", "nowhere.txt"], "neither a file nor a scene"),
    (["synth", "hajj"], "videos, not trajectories"),
    (["synth", "demo", "--px-per-m", "-3"], "px-per-m"),
    (["synth", "demo", "--fps", "65536"], "--fps 65536 fps is outside the sensible range"),  # it blamed OpenCV
    (["synth", ""], "SOURCE is empty"),  # "trajectory file . is a folder"
    (["synth", "demo", "--duration", "1", "--geometry", "/dev/null"], "/dev/null is a device, pipe or socket"),
    (["synth", "demo", "--duration", "1", "--start", "1e6"], "--start 1e+06 s is after the trajectories end (30 s)"),
])
def test_bad_synth_options_are_one_line_and_exit_2(tmp_path, args, message):
    r = runner.invoke(app, [*args, "--cache-dir", str(tmp_path)])
    assert r.exit_code == 2, r.output
    assert message in r.output
    assert "Traceback" not in r.output


def test_a_headerless_trajectory_file_needs_its_frame_rate(tmp_path):
    p = tmp_path / "bare.txt"
    traj = _march(n_frames=3)
    write_juelich_text(traj, p)
    p.write_text("\n".join(ln for ln in p.read_text().splitlines() if not ln.startswith("#")))
    r = runner.invoke(app, ["synth", str(p), "--cache-dir", str(tmp_path / "c")])
    assert r.exit_code == 2 and "--traj-fps" in r.output
    r = runner.invoke(app, ["synth", str(p), "--traj-fps", "25", "--unit", "m", "--cache-dir", str(tmp_path / "c")])
    assert r.exit_code == 0, r.output


def test_one_stray_position_is_named_not_blamed_on_the_pixel_scale(tmp_path):
    """A tracking error 250 m off made the view too large, and the error said to lower --px-per-m."""
    traj = _march(n_frames=40)
    x = traj.x.copy()
    x[17] = 250.0
    p = tmp_path / "stray.txt"
    write_juelich_text(make_trajectories(id=traj.id, frame=traj.frame, x=x, y=traj.y, fps=traj.fps), p)
    r = runner.invoke(app, ["synth", str(p), "--cache-dir", str(tmp_path / "c")])
    assert r.exit_code == 2 and "Traceback" not in r.output, r.output
    assert f"person {traj.id[17]} at frame {traj.frame[17]} is at (250," in r.output and "--geometry" in r.output
    assert "--px-per-m" not in r.output
    assert not any((tmp_path / "c").rglob("video.mp4"))


def test_a_geometry_away_from_the_people_is_refused(tmp_path):
    """The view covers the geometry: with its walkable area at x 20..27 m everyone of the demo (at 0..7 m) was
    rendered off the frame, a video with nobody in it and a truth.nc of zero mass, exit 0."""
    (tmp_path / "elsewhere.wkt").write_text("walkable: POLYGON ((20 0, 27 0, 27 5, 20 5, 20 0))\n")
    r = runner.invoke(app, ["synth", "demo", "--geometry", str(tmp_path / "elsewhere.wkt"), "--duration", "1s",
                            "--cache-dir", str(tmp_path / "c")])
    assert r.exit_code == 2 and "Traceback" not in r.output, r.output
    assert "% of the trajectories' positions lie on the --geometry's walkable area (x 20..27" in r.output
    assert not any((tmp_path / "c").rglob("video.mp4"))


def test_a_jupedsim_sqlite_renders_with_its_walkable_area(tmp_path):
    import sqlite3

    traj = _march(n_frames=4)
    db = tmp_path / "sim.sqlite"
    with sqlite3.connect(db) as con:
        con.execute("CREATE TABLE trajectory_data (frame INTEGER, id INTEGER, pos_x REAL, pos_y REAL, ori_x REAL, "
                    "ori_y REAL)")
        con.execute("CREATE TABLE metadata(key TEXT NOT NULL UNIQUE PRIMARY KEY, value TEXT NOT NULL)")
        con.execute("CREATE TABLE geometry(hash INTEGER NOT NULL, wkt TEXT NOT NULL)")
        con.executemany("INSERT INTO metadata VALUES(?, ?)", [("version", "2"), ("fps", "25")])
        con.execute("INSERT INTO geometry VALUES(1, 'POLYGON ((0 0, 6 0, 6 4, 0 4, 0 0))')")
        con.executemany("INSERT INTO trajectory_data VALUES(?, ?, ?, ?, 1, 0)",
                        [(int(f), int(i), float(x), float(y)) for f, i, x, y in zip(traj.frame, traj.id, traj.x, traj.y)])
    r = runner.invoke(app, ["synth", str(db), "-o", str(tmp_path / "o"), "--cache-dir", str(tmp_path / "c")])
    assert r.exit_code == 0, r.output
    ds = open_fields(tmp_path / "o" / "truth.nc")
    walkable = parse_lines(ds.attrs["geometry_wkt"]).walkable
    assert walkable.bounds == (0.0, 0.0, 6.0, 4.0) and walkable.area == 24.0
    assert (ds.sizes["x"], ds.sizes["y"]) == (12, 8)  # 6 x 4 m at 40 px/m in 20 px cells


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 40), seed=st.integers(0, 10_000), dx=st.sampled_from([7.0, 10.0, 20.0, 33.0]),
       vel=st.tuples(st.floats(-50, 50), st.floats(-50, 50)))
def test_people_field_conserves_heads_and_reproduces_a_uniform_velocity(n, seed, dx, vel):
    from crowdflow.synth.truth import people_fields, truth_grid

    rng = np.random.default_rng(seed)
    grid = truth_grid(width=200, height=120, dx_px=dx)
    pos = rng.uniform([0, 0], [200, 120], (n, 2))  # anywhere, edges included
    u, v, mass = people_fields(pos, np.broadcast_to(np.asarray(vel), (n, 2)), grid)
    np.testing.assert_allclose(mass.sum(), n, rtol=1e-5)
    has = mass > 1e-6
    np.testing.assert_allclose(u[has], vel[0], atol=1e-3 + 1e-5 * abs(vel[0]))
    np.testing.assert_allclose(v[has], vel[1], atol=1e-3 + 1e-5 * abs(vel[1]))
    empty = mass == 0
    assert np.all(u[empty] == 0) and np.all(v[empty] == 0)  # empty cells never divide by zero


def test_pixel_trajectories_cannot_be_read_as_metres(tmp_path):
    """trajectories_px.csv names its unit in every column; PedPy's text loaders refuse it, even when told to
    assume metres, and crowdflow's reader says what it holds."""
    import pandas as pd
    import pedpy

    from crowdflow.errors import BadInput
    from crowdflow.synth.synthesize import TRAJ_PX

    traj = _march(v=(0.8, -0.3))
    synthesize(traj, GEOM, SynthParams(px_per_m=40, dx=20), tmp_path, show_progress=False)
    table = pd.read_csv(tmp_path / TRAJ_PX)
    metres = read_trajectories(tmp_path / "trajectories_m.txt")
    assert list(table.columns) == ["id", "frame", "time_s", "x_px", "y_px"] and len(table) == len(metres.id)
    span = lambda a: float(np.max(a) - np.min(a))  # noqa: E731
    assert span(table["x_px"]) == pytest.approx(40 * span(metres.x), abs=0.01)  # pixels at 40 px/m
    assert span(table["y_px"]) == pytest.approx(40 * span(metres.y), abs=0.01)
    for load in (pedpy.load_trajectory_from_txt, pedpy.load_trajectory):
        with pytest.raises(Exception) as info:
            load(trajectory_file=tmp_path / TRAJ_PX, default_frame_rate=25.0,
                 default_unit=pedpy.TrajectoryUnit.METER)
        assert "could not be parsed" in str(info.value)
    with pytest.raises(BadInput, match="image pixels"):
        read_trajectories(tmp_path / TRAJ_PX, fps=25.0, unit="m")
    assert metres.n_people == traj.n_people


def test_a_sqlite_file_without_trajectories_is_its_one_line(tmp_path):
    """A sqlite file of another program: "rendering without walls" was warned above the error that it holds no
    trajectories."""
    import sqlite3

    with sqlite3.connect(tmp_path / "other.sqlite") as c:
        c.execute("create table foo(a)")
    r = runner.invoke(app, ["synth", str(tmp_path / "other.sqlite"), "--duration", "1", "--cache-dir",
                            str(tmp_path / "c")])
    assert r.exit_code == 2 and "trajectory_data" in r.output and "without walls" not in r.output, r.output
    assert "not not" not in r.output  # PedPy's wording, passed through
