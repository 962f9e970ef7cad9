"""One duration reader for every time option: `10s`, `500ms`, `2min`, plain seconds; impossible
durations are one BadInput line, never a traceback."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from crowdflow.cli.main import app
from crowdflow.durations import optional_duration, parse_duration
from crowdflow.errors import BadInput
from crowdflow.flow.extract import ExtractParams
from crowdflow.sim.events import parse_event
from crowdflow.synth.synthesize import SynthParams

runner = CliRunner()
IMPOSSIBLE = ("inf", "-inf", "nan", "1e400", "1e400s", "-1", "-2s", "2h", "s", "", "ten", "1,5s", "1e400ms")


@pytest.mark.parametrize("text, seconds", [
    ("10s", 10.0), ("500ms", 0.5), ("2min", 120.0), ("1.5", 1.5), ("0.5 s", 0.5), (".25s", 0.25),
    ("3sec", 3.0), ("1e-1s", 0.1), ("2MIN", 120.0), (4, 4.0), (2.5, 2.5), (" 7 ", 7.0),
])
def test_every_spelling_reads_as_seconds(text, seconds):
    assert parse_duration(text, what="--x") == pytest.approx(seconds)


@pytest.mark.parametrize("text", [*IMPOSSIBLE, float("inf"), float("nan"), -1.0, True])
def test_impossible_durations_are_bad_input_naming_the_option(text):
    with pytest.raises(BadInput, match="--horizon"):
        parse_duration(text, what="--horizon")


def test_zero_is_a_start_not_a_duration():
    assert parse_duration("0", what="--start", zero=True) == 0.0
    assert optional_duration(None, what="--duration") is None
    with pytest.raises(BadInput, match="must be > 0 seconds"):
        parse_duration("0s", what="--duration")
    with pytest.raises(BadInput, match="must be >= 0 seconds"):
        parse_duration("-1s", what="--start", zero=True)


def test_stage_parameters_take_duration_text_and_store_seconds():
    p = ExtractParams(start="2s", duration="500ms")
    assert (p.start, p.duration) == (2.0, 0.5)
    assert ExtractParams(start="2s", duration="0.5") == ExtractParams(start=2, duration=0.5)  # one cache key
    s = SynthParams(start="1min", duration=3)
    assert (s.start, s.duration) == (60.0, 3.0)
    with pytest.raises(BadInput, match="--duration"):
        ExtractParams(duration="inf")


def test_event_times_take_units():
    ev = parse_event("repel@500ms POINT (3 4) radius=1.5 until=2s")
    assert ev.time == 0.5 and ev.until == 2.0
    assert parse_event("repel@3 POINT (3 4)").time == 3.0
    with pytest.raises(BadInput, match="until"):
        parse_event("repel@1s POINT (3 4) until=1e400")


@pytest.mark.parametrize("args", [
    ["extract", "video.mp4", "--duration", "{bad}"],
    ["extract", "video.mp4", "--start", "{bad}"],
    ["synth", "demo", "--duration", "{bad}"],
    ["simulate", "--scene", "evacuation", "--duration", "{bad}"],
    ["eval", "--horizon", "{bad}"],
    ["predict", "--horizon", "{bad}"],
    ["train", "--clip", "{bad}"],
])
@pytest.mark.parametrize("bad", ["inf", "-3s", "nan", "1e400"])
def test_every_time_option_refuses_impossible_durations_in_one_line(tmp_path, args, bad):
    (tmp_path / "video.mp4").write_bytes(b"")
    argv = [a.format(bad=bad) for a in args] + ["--cache-dir", str(tmp_path / "c")]
    argv = [str(tmp_path / a) if a == "video.mp4" else a for a in argv]
    res = runner.invoke(app, argv)
    assert res.exit_code == 2, res.output
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
    assert "error:" in res.output and "Traceback" not in res.output
    assert "duration" in res.output or "seconds" in res.output, res.output


def test_extract_takes_a_duration_with_units(tmp_path, translation_video):
    small_video, _ = translation_video
    res = runner.invoke(app, ["extract", str(small_video), "--start", "100ms", "--duration", "1s", "--stride", "1",
                              "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output


@pytest.mark.parametrize("ms, s", [("700ms", "0.7s"), ("300ms", "0.3"), ("1100ms", "1.1s"), ("70ms", "0.07"),
                                   ("0.03min", "1.8s"), ("0.07min", "4.2")])  # 0.03 * 60 is 1.7999999999999998
def test_a_duration_in_ms_is_the_same_number_as_in_s(ms, s):
    """700 * 1e-3 is 0.7000000000000001: `--duration 700ms` and `0.7s` keyed two cache entries (helper-76)."""
    assert parse_duration(ms) == parse_duration(s)
