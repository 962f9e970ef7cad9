"""Frame rates that would give silently wrong speeds or horizons are refused in one line (sweep 18b findings 2, 3,
4, 6, 14): a fields file whose fps attribute contradicts its time axis, a video's absurd container rate, a broken
PeTrack `# framerate` header, a synth --duration past the trajectories, and broken JuPedSim files."""

from __future__ import annotations

import math
import sqlite3
import struct
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from crowdflow.cli.main import app
from crowdflow.errors import BadInput
from crowdflow.flow.extract import ExtractParams, compute_flow
from crowdflow.flow.gridding import GridParams, grid_flow
from crowdflow.flow.video import VideoInfo, check_frame_rate
from crowdflow.io.fields import make_fields, open_fields, write_fields
from crowdflow.io.framerate import check_fps_matches_time
from crowdflow.io.grid import GridSpec
from crowdflow.io.trajectories import make_trajectories, read_trajectories, write_juelich_text
from tests.conftest import write_translation_video
from tests.test_trajectories import _walkers, _write_jupedsim_sqlite

runner = CliRunner()


def _one_line_error(res, *needles: str) -> None:
    assert res.exit_code != 0, res.output
    assert "Traceback" not in res.output and res.output.count("error:") == 1, res.output
    text = " ".join(res.output.split())
    for n in needles:
        assert n in text, res.output


def _fields_file(path: Path, times, fps: float) -> Path:
    grid = GridSpec(nx=4, ny=3, dx=1.0, x0=0.0, y0=0.0)
    u = np.ones((len(times), 3, 4))
    write_fields(make_fields(grid=grid, time=np.asarray(times, float), fps=fps, space_units="m", u=u,
                             v=np.zeros_like(u), mass=np.ones_like(u)), path)
    return path


# --- 2: the fps attribute must be the rate of the time axis --------------------------------------------------


def test_fields_whose_fps_attribute_contradicts_their_time_axis_are_refused_on_open(tmp_path):
    path = _fields_file(tmp_path / "f10.nc", np.arange(8) * 0.04, fps=10.0)
    with pytest.raises(BadInput, match=r"f10.nc: attribute fps = 10 but its time axis steps 0.04 s \(25 fps\)"):
        open_fields(path)
    res = runner.invoke(app, ["analyze", "speed", str(path), "-o", str(tmp_path / "out"),
                              "--cache-dir", str(tmp_path / "c")])
    _one_line_error(res, "attribute fps = 10 but its time axis steps 0.04 s (25 fps)", "fix one of them")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("times, fps", [
    (np.arange(8) / 30.0, 29.97),  # rounding of the rate
    (np.r_[np.arange(5), np.arange(9, 14)] * 0.04, 25.0),  # a gap of dropped frames
    (np.r_[0, 2, 4, 5, 7, 9, 11] * 0.04, 25.0),  # most steps skip a frame: the smallest step is the rate
    (np.arange(8) * 0.04, float("nan")),  # no attribute to contradict
    ([0.0], 10.0),  # a single frame has no step
])
def test_rounding_gaps_and_dropped_frames_are_not_a_contradiction(times, fps):
    check_fps_matches_time({"fps": fps}, times, where="f.nc")


def test_fields_gridded_from_every_other_pair_carry_the_rate_of_their_time_axis(tmp_path):
    video = tmp_path / "v.avi"
    write_translation_video(video, n=9)
    compute_flow(video, tmp_path / "flow.h5", ExtractParams(every=2, stride=1, mask="none"), show_progress=False)
    grid_flow(tmp_path / "flow.h5", tmp_path / "f.nc", GridParams(dx=32, mask="none"), show_progress=False)
    ds = open_fields(tmp_path / "f.nc")  # fps 25 over 0.08 s steps was refused
    assert ds.attrs["fps"] == pytest.approx(12.5) and np.diff(ds.time.values) == pytest.approx(0.08)


# --- 3: a video's container frame rate ------------------------------------------------------------------------


def _avi_reporting(path: Path, rate: int, scale: int) -> Path:
    """An MJPG AVI whose stream header says rate / scale frames per second (OpenCV's writer clamps the rate)."""
    write_translation_video(path, n=4)
    data = bytearray(path.read_bytes())
    struct.pack_into("<II", data, data.index(b"strh") + 8 + 20, scale, rate)  # strh dwScale, dwRate
    path.write_bytes(bytes(data))
    return path


@pytest.mark.parametrize("rate, scale, shown", [(1_000_000, 1, "1e+06"), (1, 1000, "0.001")])
def test_extract_refuses_a_video_whose_container_reports_an_absurd_rate(tmp_path, rate, scale, shown):
    video = _avi_reporting(tmp_path / "v.avi", rate, scale)
    res = runner.invoke(app, ["extract", str(video), "-o", str(tmp_path / "f.h5"), "--cache-dir", str(tmp_path / "c")])
    _one_line_error(res, f"video v.avi: its frame rate of {shown} frames per second is outside the sensible range of "
                         "0.1 to 1000", "re-encode it with its real frame rate")
    assert not (tmp_path / "f.h5").exists() and not list((tmp_path / "c").rglob("flow.h5"))


@pytest.mark.parametrize("fps, ok", [(0.001, False), (0.1, True), (25.0, True), (1000.0, True), (1e6, False),
                                     (math.nan, False)])
def test_a_frame_rate_outside_fps_range_is_refused(fps, ok):
    info = VideoInfo(path=Path("v.avi"), width=8, height=8, fps=fps, n_frames=10)
    if ok:
        assert check_frame_rate(info) is info
    else:
        with pytest.raises(BadInput, match="frames per second is outside the sensible range"):
            check_frame_rate(info)


# --- 4: the PeTrack `# framerate` header ------------------------------------------------------------------------


def _petrack(path: Path, *header: str) -> Path:
    path.write_text("".join(f"# {h}\n" for h in header) + "# id frame x/m y/m z/m\n"
                    + "".join(f"1 {f} {0.1 * f:.2f} 1.0 1.76\n" for f in range(6)))
    return path


@pytest.mark.parametrize("header, match", [
    (["framerate: 2,5 fps"], r"t.txt line 1: framerate '2,5' is not a positive number; use a dot: 2.5"),
    (["a comment", "framerate: -25 fps"], r"t.txt line 2: framerate '-25' is not a positive number"),
    (["framerate: abc fps"], r"t.txt line 1: framerate 'abc' is not a positive number"),
    (["framerate: 0 fps"], r"t.txt line 1: framerate '0' is not a positive number"),
    (["framerate: 25 fps", "framerate: 10 fps"], r"t.txt lines 1 and 2: framerate 25 and 10 disagree"),
])
def test_a_framerate_line_that_is_not_one_positive_number_or_disagrees_is_refused(tmp_path, header, match):
    with pytest.raises(BadInput, match=match):
        read_trajectories(_petrack(tmp_path / "t.txt", *header))


@pytest.mark.parametrize("header, fps", [(["framerate: 2.5 fps"], 2.5), (["framerate:25fps", "framerate: 25 fps"], 25),
                                         (["the framerate was measured", "framerate 16"], 16)])
def test_good_framerate_lines_still_read(tmp_path, header, fps):
    assert read_trajectories(_petrack(tmp_path / "t.txt", *header)).fps == fps


# --- 6 and 14: synth's window and frame rate ----------------------------------------------------------------------


def _short_walk(path: Path) -> Path:
    """4 people walking 30 frames at 25 fps (1.16 s)."""
    traj, _ = _walkers()
    write_juelich_text(make_trajectories(id=traj.id, frame=traj.frame - 3, x=traj.x + 5, y=traj.y + 5, fps=25.0),
                       path)
    return path


@pytest.mark.parametrize("args, needles", [
    (["--duration", "100s"], ["--duration 100 s is longer than the trajectories from 0 s (1.2 s, 30 frames at 25 fps)",
                              "pass --duration 1.2s or less"]),
    (["--fps", "0.5"], ["the video at --fps 0.5 would have a single frame (the trajectories last 1.16 s)",
                        "raise --fps above 0.862, or pass a longer --duration"]),
])
def test_synth_refuses_a_window_or_rate_the_trajectories_cannot_fill(tmp_path, args, needles):
    res = runner.invoke(app, ["synth", str(_short_walk(tmp_path / "t.txt")), *args, "-o", str(tmp_path / "out"),
                              "--cache-dir", str(tmp_path / "c")])
    _one_line_error(res, *needles)
    assert not (tmp_path / "out").exists() and not list((tmp_path / "c").rglob("video.mp4"))


def test_a_jupedsim_file_with_frame_rate_0_says_the_file_is_broken_not_pass_fps(tmp_path):
    traj, _ = _walkers()
    db = tmp_path / "sim.sqlite"
    _write_jupedsim_sqlite(db, traj)
    with sqlite3.connect(db) as con:
        con.execute("UPDATE metadata SET value = '0' WHERE key = 'fps'")
    with pytest.raises(BadInput, match=r"sim.sqlite: its frame rate is broken \(fps = 0 in its metadata") as e:
        read_trajectories(db)
    assert "--fps" not in str(e.value)


def test_a_truncated_or_empty_jupedsim_file_is_called_damaged(tmp_path):
    traj, _ = _walkers(n_people=40, n_frames=200)
    db = tmp_path / "sim.sqlite"
    _write_jupedsim_sqlite(db, traj)
    data = db.read_bytes()
    (tmp_path / "cut.sqlite").write_bytes(data[:len(data) // 2])
    with pytest.raises(BadInput, match="cut.sqlite is damaged: not a readable SQLite database"):
        read_trajectories(tmp_path / "cut.sqlite")
    (tmp_path / "zero.sqlite").write_bytes(b"")
    with pytest.raises(BadInput, match=r"zero.sqlite is empty \(0 bytes\)"):
        read_trajectories(tmp_path / "zero.sqlite")
    res = runner.invoke(app, ["synth", str(tmp_path / "cut.sqlite"), "-o", str(tmp_path / "out"),
                              "--cache-dir", str(tmp_path / "c")])
    _one_line_error(res, "cut.sqlite is damaged")
    assert "warning" not in res.output  # not "cannot read the geometry ... rendering without walls" first


def test_a_forecast_at_chosen_times_opens_and_analyses(tmp_path):
    """prediction.nc of `predict --times 0.2s,0.5s,1s` keeps its source's fps beside times 0.3 and 0.5 s apart: no
    contradiction (its `start_frame` says it is a forecast), and its analysis opens too."""
    path = _fields_file(tmp_path / "p.nc", [0.2, 0.5, 1.0], 25.0)
    with pytest.raises(BadInput, match="attribute fps = 25"):
        open_fields(path)  # observed fields at these times would contradict their fps
    import xarray as xr

    with xr.open_dataset(path) as d:
        forecast = d.load().assign_attrs(start_frame=25, start_time=1.0)
    write_fields(forecast, tmp_path / "forecast.nc")
    assert open_fields(tmp_path / "forecast.nc").sizes["time"] == 3
    res = CliRunner().invoke(app, ["analyze", "speed", str(tmp_path / "forecast.nc"), "-o", str(tmp_path / "an"),
                                   "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
