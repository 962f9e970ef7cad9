"""Trajectory readers and writer: round trips, units, headers, JuPedSim sqlite, PedPy's velocities."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pytest

from crowdflow.errors import BadInput
from crowdflow.io.trajectories import (central_velocity, make_trajectories, read_trajectories, to_image,
                                       write_juelich_text)

SHARED = Path(__file__).parents[1].parent / "shared" / "data"
JUELICH = SHARED / "juelich" / "040_c_56_h-.txt"


def _walkers(n_people: int = 4, n_frames: int = 30, fps: float = 25.0):
    rng = np.random.default_rng(1)
    ids = np.repeat(np.arange(1, n_people + 1), n_frames)
    frames = np.tile(np.arange(n_frames), n_people) + 3
    v = rng.uniform(-1, 1, (n_people, 2))
    x0 = rng.uniform(-3, 3, (n_people, 2))
    t = (frames - 3) / fps
    x = x0[ids - 1, 0] + v[ids - 1, 0] * t
    y = x0[ids - 1, 1] + v[ids - 1, 1] * t
    return make_trajectories(id=ids, frame=frames, x=x, y=y, fps=fps), v


@pytest.mark.parametrize("name", ["t.txt", "t.txt.gz"])
def test_text_round_trip_keeps_ids_frames_positions_and_fps(tmp_path, name):
    traj, _ = _walkers()
    write_juelich_text(traj, tmp_path / name, comment="made by a test")
    back = read_trajectories(tmp_path / name)
    assert back.fps == traj.fps
    np.testing.assert_array_equal(back.id, traj.id)
    np.testing.assert_array_equal(back.frame, traj.frame)
    np.testing.assert_allclose(back.x, traj.x, atol=1e-5)
    np.testing.assert_allclose(back.y, traj.y, atol=1e-5)


def test_constant_velocity_is_recovered_everywhere_including_the_ends():
    traj, v = _walkers()
    np.testing.assert_allclose(traj.vx, v[traj.id - 1, 0], atol=1e-9)
    np.testing.assert_allclose(traj.vy, v[traj.id - 1, 1], atol=1e-9)


def test_centimetre_header_gives_metres(tmp_path):
    p = tmp_path / "cm.txt"
    p.write_text("# framerate: 16 fps\n# id frame x/cm y/cm z/cm\n1 0 100 200 170\n1 1 116 200 170\n")
    t = read_trajectories(p)
    assert t.fps == 16
    np.testing.assert_allclose(t.x, [1.0, 1.16])
    np.testing.assert_allclose(t.vx, [16 * 0.16, 16 * 0.16])


def test_headerless_file_needs_fps_and_unit(tmp_path):
    p = tmp_path / "bare.txt"
    p.write_text("1 0 1.0 2.0\n1 1 1.1 2.0\n2 0 3.0 2.0\n")
    with pytest.raises(BadInput, match="frame rate"):
        read_trajectories(p)
    with pytest.raises(BadInput, match="unit"):
        read_trajectories(p, fps=10)
    t = read_trajectories(p, fps=10, unit="cm")
    np.testing.assert_allclose(t.x, [0.01, 0.011, 0.03])
    assert t.n_people == 2
    assert t.vx[2] == 0.0  # a person seen once does not move


def test_header_contradicting_the_options_is_an_error(tmp_path):
    p = tmp_path / "h.txt"
    p.write_text("# framerate: 25 fps\n# id frame x/m y/m z/m\n1 0 0 0 1.7\n1 1 0.1 0 1.7\n")
    with pytest.raises(BadInput, match="25"):
        read_trajectories(p, fps=30)


@pytest.mark.parametrize("text, match", [
    ("# framerate: 25 fps\n# x/m\n1 0 0 0\n1 0 1 1\n", "twice in frame 0"),
    ("# framerate: 25 fps\n# x/m\n1 0 0\n", "columns"),
    ("# framerate: 25 fps\n# x/m\n", "no trajectory rows"),
    ("# framerate: 25 fps\n# x/m\n1 0 a b\n", "non-numeric"),
])
def test_bad_files_are_one_clear_error(tmp_path, text, match):
    p = tmp_path / "bad.txt"
    p.write_text(text)
    with pytest.raises(BadInput, match=match):
        read_trajectories(p)


def test_missing_file_is_an_error(tmp_path):
    with pytest.raises(BadInput, match="not found"):
        read_trajectories(tmp_path / "nope.txt")


def _write_jupedsim_sqlite(path: Path, traj) -> None:
    """The tables JuPedSim's SqliteTrajectoryWriter writes (format version 2)."""
    with sqlite3.connect(path) as con:
        con.execute("CREATE TABLE trajectory_data (frame INTEGER NOT NULL, id INTEGER NOT NULL, pos_x REAL NOT NULL,"
                    " pos_y REAL NOT NULL, ori_x REAL NOT NULL, ori_y REAL NOT NULL)")
        con.execute("CREATE TABLE metadata(key TEXT NOT NULL UNIQUE PRIMARY KEY, value TEXT NOT NULL)")
        con.executemany("INSERT INTO metadata VALUES(?, ?)", [("version", "2"), ("fps", str(traj.fps))])
        con.executemany("INSERT INTO trajectory_data VALUES(?, ?, ?, ?, 1, 0)",
                        [(int(f), int(i), float(x), float(y)) for f, i, x, y in
                         zip(traj.frame, traj.id, traj.x, traj.y)])


def test_jupedsim_sqlite_round_trip(tmp_path):
    traj, _ = _walkers()
    db = tmp_path / "sim.sqlite"
    _write_jupedsim_sqlite(db, traj)
    back = read_trajectories(db)
    assert back.fps == traj.fps
    np.testing.assert_array_equal(back.id, traj.id)
    np.testing.assert_array_equal(back.frame, traj.frame)
    np.testing.assert_allclose(back.x, traj.x)
    np.testing.assert_allclose(back.vy, traj.vy)


def test_a_non_jupedsim_sqlite_is_an_error(tmp_path):
    db = tmp_path / "other.sqlite"
    with sqlite3.connect(db) as con:
        con.execute("CREATE TABLE t (a INTEGER)")
    with pytest.raises(BadInput, match="JuPedSim"):
        read_trajectories(db)


def test_image_coordinates_flip_y_and_scale():
    traj, _ = _walkers()
    px = to_image(traj, px_per_m=40, origin=(-3.5, 8.0))
    np.testing.assert_allclose(px.x, (traj.x + 3.5) * 40)
    np.testing.assert_allclose(px.y, (8.0 - traj.y) * 40)
    np.testing.assert_allclose(px.vy, -traj.vy * 40)
    assert px.units == "px"


def test_velocity_window_shrinks_at_the_ends_like_pedpy():
    ids = np.zeros(6, np.int64)
    frames = np.arange(6)
    x = np.array([0.0, 1.0, 4.0, 9.0, 16.0, 25.0])  # x = f^2
    vx, _ = central_velocity(id=ids, frame=frames, x=x, y=np.zeros(6), fps=1.0, frame_step=2)
    # f=0: one-sided over 2 frames; f=1: window 1; f=2,3: window 2; f=4: window 1; f=5: one-sided
    np.testing.assert_allclose(vx, [(4 - 0) / 2, (4 - 0) / 2, (16 - 0) / 4, (25 - 1) / 4, (25 - 9) / 2, (25 - 9) / 2])


@pytest.mark.realdata
def test_juelich_file_reads_and_matches_pedpy_velocities():
    if not JUELICH.is_file():
        pytest.skip(f"real data not found at {JUELICH}")
    import pedpy

    t = read_trajectories(JUELICH)
    assert (t.n_people, t.fps, t.frame_range) == (75, 25.0, (0, 1656))
    td = pedpy.load_trajectory(trajectory_file=JUELICH)
    ref = pedpy.compute_individual_speed(traj_data=td, frame_step=5, compute_velocity=True,
                                         speed_calculation=pedpy.SpeedCalculation.BORDER_ADAPTIVE)
    key = t.id * 100_000 + t.frame
    rk = ref["id"].to_numpy() * 100_000 + ref["frame"].to_numpy()
    pos = np.searchsorted(key, rk)
    assert len(ref) > 60_000
    np.testing.assert_allclose(t.vx[pos], ref["v_x"].to_numpy(), atol=1e-9)
    np.testing.assert_allclose(t.vy[pos], ref["v_y"].to_numpy(), atol=1e-9)
