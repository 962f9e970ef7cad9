"""The real CLI on bad input: one clear line, exit 2, no traceback, nothing left behind."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from crowdflow.cache import Store
from crowdflow.cli.main import app
from crowdflow.io.flowfile import write_flow
from tests.conftest import write_translation_video

runner = CliRunner()


def invoke(*args: str):
    return runner.invoke(app, list(args), catch_exceptions=False)


def assert_one_clear_line(result, *words: str) -> None:
    assert result.exit_code == 2, result.output
    text = result.output.strip()
    assert "Traceback" not in text
    err = [line for line in text.splitlines() if line.startswith("error:")]
    assert len(err) == 1, text
    for w in words:
        assert w in err[0], err[0]


def _nothing_cached(cache: Path) -> None:
    assert Store(cache).entries() == []
    assert not list(cache.glob("*/*/.tmp-*"))


@pytest.fixture
def cache(tmp_path) -> Path:
    return tmp_path / "cache"


def test_version_and_help_list_the_stages():
    r = invoke("--version")
    assert r.exit_code == 0 and r.output.startswith("crowdflow ")
    r = invoke("--help")
    for verb in ("extract", "grid", "cache"):
        assert verb in r.output


def _option_helps() -> list[tuple[str, str, str]]:
    """(command, option, help text) of every option of every command, as the source writes it."""
    import typer.main

    group = typer.main.get_command(app)
    out = []
    for name, cmd in group.commands.items():
        for sub_name, sub in (getattr(cmd, "commands", None) or {name: cmd}).items():
            for param in sub.params:
                if getattr(param, "help", None):
                    out.append((f"{name} {sub_name}" if sub is not cmd else name, param.opts[-1], param.help))
    return out


@pytest.mark.parametrize("command, option, text", [h for h in _option_helps() if "default:" in h[2]],
                         ids=lambda v: v if isinstance(v, str) and v.startswith("-") else None)
def test_every_default_an_option_help_states_is_shown(command, option, text):
    """rich took '[default: 20 px, 0.5 m]' in a help text for a markup tag and dropped it: `grid --help` said
    'Cell size in px.' and no default (11 options)."""
    said = " ".join(runner.invoke(app, [*command.split(), "--help"], env={"COLUMNS": "400"}).output.split())
    default = text[text.index("default:"):].replace("\\[", "[")
    shown = " ".join(default.split("]")[0].split(")")[0].split())
    assert shown in said, (option, shown)


def test_missing_video(cache):
    assert_one_clear_line(invoke("extract", "nope.mp4", "--cache-dir", str(cache)), "not found", "nope.mp4")


@pytest.mark.parametrize("name,content,words", [
    ("text.mp4", b"hello, not a video", ("is a text file, not a video",)),
    ("empty.mp4", b"", ("empty",)),
    ("flow.mp4", b"\x89HDF\r\n\x1a\n" + bytes(64), ("is an HDF5 / netCDF-4 file, not a video",)),
    ("model.mp4", b"PK\x03\x04" + bytes(64), ("is a zip archive",)),
])
def test_not_a_video(tmp_path, cache, name, content, words):
    p = tmp_path / name
    p.write_bytes(content)
    assert_one_clear_line(invoke("extract", str(p), "--cache-dir", str(cache)), *words)
    _nothing_cached(cache)


def test_a_y4m_video_whose_frames_read_as_text_is_a_video(tmp_path, cache):
    """Its header is text and dark frames (bytes 16..80) decode as UTF-8: it was refused as 'a text file'."""
    rng = np.random.default_rng(0)
    frames = []
    for k in range(6):
        y = np.full((32, 32), 16, np.uint8)
        y[8:24, 4 + k:20 + k] = rng.integers(40, 80, (16, 16))  # a dark patch moving right
        frames.append(b"FRAME\n" + y.tobytes() + bytes([64]) * (2 * 16 * 16))
    (tmp_path / "dark.y4m").write_bytes(b"YUV4MPEG2 W32 H32 F10:1 Ip A1:1 C420jpeg\n" + b"".join(frames))
    r = invoke("extract", str(tmp_path / "dark.y4m"), "--mask", "none", "--cache-dir", str(cache))
    assert r.exit_code == 0 and "computed" in r.output, r.output


def test_one_frame_video(tmp_path, cache):
    p = tmp_path / "one.avi"
    write_translation_video(p, n=1)
    assert_one_clear_line(invoke("extract", str(p), "--cache-dir", str(cache)), "1 frame")
    _nothing_cached(cache)


def test_truncated_video(tmp_path, cache):
    p = tmp_path / "v.avi"
    write_translation_video(p, n=30)
    data = p.read_bytes()
    t = tmp_path / "trunc.avi"
    t.write_bytes(data[: len(data) // 2])
    out = tmp_path / "flow.h5"
    assert_one_clear_line(invoke("extract", str(t), "-o", str(out), "--cache-dir", str(cache)), "truncated")
    _nothing_cached(cache)
    assert not out.exists()


@pytest.mark.parametrize("opt", [["--stride", "0"], ["--scale", "1.5"], ["--preset", "slow"],
                                 ["--method", "lucas"], ["--finest-scale", "9"], ["--duration", "-1"]])
def test_impossible_extract_parameters(translation_video, cache, opt):
    video, _ = translation_video
    assert_one_clear_line(invoke("extract", str(video), *opt, "--cache-dir", str(cache)))
    _nothing_cached(cache)


@pytest.mark.parametrize("opt", [["--preset", "fast"], ["--finest-scale", "2"]])
def test_a_dis_option_with_farneback_is_refused_not_ignored(translation_video, cache, opt):
    """It was ignored and keyed a cache entry of its own, holding the default's flow byte for byte."""
    video, _ = translation_video
    res = invoke("extract", str(video), "--method", "farneback", *opt, "--cache-dir", str(cache))
    assert_one_clear_line(res)
    assert "is an option of the DIS method" in res.output
    _nothing_cached(cache)


def test_unwritable_output(translation_video, cache, tmp_path):
    video, _ = translation_video
    r = invoke("extract", str(video), "-o", str(tmp_path / "no" / "dir" / "flow.h5"), "--cache-dir", str(cache))
    assert_one_clear_line(r, "cannot write")
    _nothing_cached(cache)


def test_grid_without_upstream_says_what_to_run(cache):
    assert_one_clear_line(invoke("grid", "--cache-dir", str(cache)), "no extract artifact")


def test_extract_then_bare_grid_chains_through_the_cache(translation_video, cache, tmp_path):
    video, _ = translation_video
    r = invoke("extract", str(video), "--cache-dir", str(cache))
    assert r.exit_code == 0 and "extract  computed" in r.output
    r = invoke("grid", "--cache-dir", str(cache), "--dx", "16", "-o", str(tmp_path / "f.nc"))
    assert r.exit_code == 0, r.output
    assert "grid     <- extract" in r.output and "(shift.avi)" in r.output and "grid     computed" in r.output
    assert (tmp_path / "f.nc").is_file()
    r = invoke("grid", "--cache-dir", str(cache), "--dx", "16")
    assert "grid     cached" in r.output
    r = invoke("cache", "list", "--cache-dir", str(cache))
    assert "2 artifact(s)" in r.output
    r = invoke("cache", "verify", "--cache-dir", str(cache))
    assert r.exit_code == 0 and "2 artifact(s) verified" in r.output


@pytest.mark.parametrize("args,words", [
    (["--dx", "0"], ("--dx",)),
    (["--dx", "1000"], ("larger than",)),
    (["--roi", "0,0,500,20"], ("reaches beyond",)),
    (["--roi", "1,2,3"], ("X0,Y0,X1,Y1",)),
    (["--mask", "missing.png"], ("not found",)),
])
def test_bad_grid_parameters(tmp_path, cache, args, words):
    flow = tmp_path / "flow.h5"
    write_flow(flow, np.zeros((2, 40, 60, 2), np.float32), time=[0, 0.1], fps=10)
    assert_one_clear_line(invoke("grid", str(flow), "--mask", "none", *args, "--cache-dir", str(cache)) if
                          "--mask" not in args else invoke("grid", str(flow), *args, "--cache-dir", str(cache)), *words)
    _nothing_cached(cache)


def test_flow_of_another_layout(tmp_path, cache):
    p = tmp_path / "other.h5"
    with h5py.File(p, "w") as h:
        h["flow"] = np.zeros((3, 10, 10))
        h["time"] = np.zeros(3)
    assert_one_clear_line(invoke("grid", str(p), "--cache-dir", str(cache)), "shape")
    q = tmp_path / "notflow.h5"
    q.write_text("plain text")
    assert_one_clear_line(invoke("grid", str(q), "--cache-dir", str(cache)), "not an HDF5 file")


def test_nan_flow(tmp_path, cache):
    flow = np.zeros((3, 20, 20, 2), np.float32)
    flow[2] = np.nan
    p = tmp_path / "nan.h5"
    write_flow(p, flow, time=[0, 0.1, 0.2], fps=10)
    assert_one_clear_line(invoke("grid", str(p), "--mask", "none", "--cache-dir", str(cache)), "NaN")
    _nothing_cached(cache)


def test_grid_background_mask_needs_a_mask_in_the_flow(tmp_path, cache):
    p = tmp_path / "nomask.h5"
    write_flow(p, np.zeros((2, 20, 20, 2), np.float32), time=[0, 0.1], fps=10)
    assert_one_clear_line(invoke("grid", str(p), "--cache-dir", str(cache)), "no crowd mask")


def test_killed_mid_stage_leaves_nothing_valid(tmp_path):
    video = tmp_path / "long.avi"
    write_translation_video(video, n=120, h=240, w=320)
    cache = tmp_path / "cache"
    env = {**os.environ, "CROWDFLOW_CACHE": str(cache)}
    cmd = [sys.executable, "-m", "crowdflow.cli.main", "extract", str(video), "--method", "dis", "--finest-scale", "0"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    def writing():  # the flow being written: a segment in the key's work folder (or flow.h5 in .tmp-)
        return list(cache.glob("extract/*/*.work/.tmp-*segment-*.h5")) + list(cache.glob("extract/*/.tmp-*/flow.h5"))

    while time.time() < deadline and not writing():
        time.sleep(0.05)
    time.sleep(0.3)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert Store(cache).entries() == []  # the half-written flow is in a temporary folder, not an entry
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)  # the same key: recomputed, not taken
    assert r.returncode == 0 and "computed" in r.stdout, r.stdout + r.stderr
    assert not list(cache.glob("extract/*/.tmp-*"))  # the killed run's leftover was swept under the key's lock
    assert len(Store(cache).entries()) == 1
