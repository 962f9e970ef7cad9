"""`analyze` in segments: the same bytes whatever the segment length, a killed run goes on from its finished maps."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import crowdflow.analysis.segments as seg
from crowdflow.analysis.segments import MapPlan
from crowdflow.cache import Store
from crowdflow.cli.main import app
from crowdflow.io.fields import make_fields, write_fields
from crowdflow.io.grid import GridSpec

runner = CliRunner()
GRID = GridSpec(x0=0.0, y0=0.0, dx=0.5, nx=12, ny=10)


def _fields(path: Path, n: int = 23) -> Path:
    """n frames at 10 fps of a swirl that grows: every frame's map differs."""
    x, y = np.meshgrid(GRID.x_centres(), GRID.y_centres())
    u = np.stack([-(y - 2.5) * (0.2 + 0.05 * k) for k in range(n)])
    v = np.stack([(x - 3.0) * (0.2 + 0.05 * k) + 0.01 * k for k in range(n)])
    write_fields(make_fields(grid=GRID, time=np.arange(n) * 0.1, fps=10.0, space_units="m", u=u, v=v,
                             mass=np.ones_like(u)), path)
    return path


def _files(folder: Path) -> dict[str, bytes]:
    return {f.name: f.read_bytes() for f in sorted(folder.iterdir()) if f.is_file() and f.name != ".crowdflow-placed"}


def _analyze(fields: Path, out: Path, cache: Path, *extra: str):
    return runner.invoke(app, ["analyze", "curl", str(fields), "-o", str(out), "--png", "--video", "--every", "2",
                               "--cache-dir", str(cache), *extra])


def test_plan_draws_every_nth_step_once_across_segments():
    plan = MapPlan(steps=23, per_segment=5, every=2, segment_s=0.5)
    drawn = [plan.drawn(i) for i in range(plan.count)]
    assert plan.count == 5
    assert np.array_equal(np.concatenate(drawn), np.arange(0, 23, 2))  # each drawn step once, in order
    assert MapPlan(steps=23, per_segment=5, every=2, segment_s=0.5, draw=False).count == 1


def test_the_segment_length_changes_no_byte(tmp_path):
    fields = _fields(tmp_path / "f.nc")
    one, many = tmp_path / "one", tmp_path / "many"
    a = _analyze(fields, one, tmp_path / "c1", "--segment", "60s")
    b = _analyze(fields, many, tmp_path / "c2", "--segment", "0.3s")  # 3 steps per segment: 8 segments
    assert a.exit_code == 0 and b.exit_code == 0, a.output + b.output
    files = _files(one)
    assert files == _files(many)
    assert sum(name.endswith(".png") and name.startswith("curl_") for name in files) == 12  # every 2nd of 23
    assert "analysis.mp4" in files and "analysis.nc" in files and "summary.png" in files
    # the segment length is not in the key: the other length finds the entry
    again = _analyze(fields, tmp_path / "again", tmp_path / "c1", "--segment", "0.3s")
    assert again.exit_code == 0 and "cached" in again.output


def test_a_rerun_into_the_same_folder_leaves_one_run_and_the_users_own_files(tmp_path):
    fields, out, cache = _fields(tmp_path / "f.nc"), tmp_path / "maps", tmp_path / "c"
    r = runner.invoke(app, ["analyze", "curl", str(fields), "-o", str(out), "--png", "--cache-dir", str(cache)])
    assert r.exit_code == 0, r.output
    assert sum(f.startswith("curl_") for f in _files(out)) == 23
    (out / "notes.txt").write_text("mine")
    r = _analyze(fields, out, cache)  # every 2nd map: the 11 odd ones of the first run stayed, a mix of two runs
    assert r.exit_code == 0 and "11 files of its last run there removed" in r.output, r.output
    files = _files(out)
    assert sum(f.startswith("curl_") for f in files) == 12 and files["notes.txt"] == b"mine"
    assert _analyze(fields, tmp_path / "fresh", cache).exit_code == 0
    assert files.keys() - {"notes.txt"} == _files(tmp_path / "fresh").keys()  # the folder of that run alone
    # another command's outputs, and a file of a placed name that the user wrote since, stay
    sim = runner.invoke(app, ["simulate", "--scene", "bottleneck", "--duration", "0.5s", "--no-video", "-o",
                              str(out), "--cache-dir", str(cache)])
    assert sim.exit_code == 0 and (out / "fields.nc").is_file(), sim.output
    (out / "curl_0000.png").write_bytes(b"mine now")
    r = runner.invoke(app, ["analyze", "curl", str(out / "fields.nc"), "-o", str(out), "--cache-dir", str(cache)])
    assert r.exit_code == 0, r.output  # no maps this time: analyze's 11 other maps go, its input and mine stay
    after = _files(out)
    assert (out / "fields.nc").is_file() and after["curl_0000.png"] == b"mine now" and after["notes.txt"] == b"mine"
    assert sum(f.startswith("curl_") for f in after) == 1


def test_a_killed_analyze_goes_on_from_its_finished_maps(tmp_path, monkeypatch):
    fields = _fields(tmp_path / "f.nc")
    whole = _analyze(fields, tmp_path / "whole", tmp_path / "c0", "--segment", "0.3s")
    assert whole.exit_code == 0, whole.output
    real = seg.draw_segment
    drawn: list[int] = []
    dying = [True]

    def dies_at_segment_3(work, i, source, *, advance=None):
        if not (seg.segment_dir(work, i) / seg.MAPS_FILE).is_file():
            if i == 3 and dying[0]:
                raise RuntimeError("killed")  # the process dies while drawing segment 3
            drawn.append(i)
        return real(work, i, source, advance=advance)

    monkeypatch.setattr(seg, "draw_segment", dies_at_segment_3)
    cache = tmp_path / "c"
    dead = _analyze(fields, tmp_path / "out", cache, "--segment", "0.3s")
    assert dead.exit_code == 1 and "killed" in dead.output
    assert not Store(cache).entries() and not (tmp_path / "out").exists()
    kept = sorted(p.name for p in cache.glob("analyze/*/*.work/segment-*"))
    assert kept == [f"segment-{i:06d}" for i in range(3)]
    dying[0] = False  # the rerun is not killed
    drawn.clear()
    res = _analyze(fields, tmp_path / "out", cache, "--segment", "0.3s")
    assert res.exit_code == 0, res.output
    assert "resuming: 3 of 8 segment(s) of maps kept" in res.output
    assert drawn == [3, 4, 5, 6, 7]  # the finished segments' maps were not drawn again
    assert _files(tmp_path / "out") == _files(tmp_path / "whole")


@pytest.mark.parametrize("fourcc, suffix", [("mp4v", ".mp4"), ("MJPG", ".avi")])
def test_a_segment_late_in_the_video_reads_the_frames_decoding_from_the_start_would(tmp_path, fourcc, suffix):
    # the maps of a segment drawn --over a video start at its own frame (a seek, where the frame rate is
    # constant), not by decoding every frame before it; the frames are the ones read in order
    import cv2

    from crowdflow.analysis.render import video_frames

    path = tmp_path / f"v{suffix}"
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 25.0, (64, 48))
    rng = np.random.default_rng(0)
    for _ in range(60):
        wr.write(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    wr.release()
    in_order = list(video_frames(path, np.arange(60)))
    for first in (1, 17, 41, 59):
        wanted = np.arange(first, 60, 7)
        for k, frame in zip(wanted, video_frames(path, wanted)):
            assert np.array_equal(frame, in_order[k]), (first, k)


def test_every_maps_title_gives_its_time_in_seconds(tmp_path, monkeypatch):
    """analysis.nc was reopened with its time decoded as datetime64: a map 0.8 s in was titled t = 800000000 s."""
    titles = []
    real = seg.frame_title
    monkeypatch.setattr(seg, "frame_title", lambda name, t, frame, scene="": titles.append((t, frame)) or
                        real(name, t, frame, scene))
    res = _analyze(_fields(tmp_path / "f.nc"), tmp_path / "out", tmp_path / "c")
    assert res.exit_code == 0, res.output
    drawn = sorted(set(titles))  # the renderer's first title and one per drawn map: frames 0, 2, ..., 22
    assert [f for _, f in drawn] == list(range(0, 23, 2))
    assert np.allclose([t for t, _ in drawn], 0.1 * np.arange(0, 23, 2)), drawn
