"""Bad inputs of the front stages that a sweep found crashing (exit 1) or gridding wrong speeds (exit 0).

The promise of tests/test_bad_inputs.py (one `error:` line, exit 2, no traceback, nothing new in the cache or
at -o): a flow.h5 whose clocks contradict each other (fps, time, dt), whose mask or attributes are of another
type, a calibration that contradicts the flow's own camera or is in centimetres, durations past any recording.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import xarray as xr
from typer.testing import CliRunner

from crowdflow.cli.main import app
from crowdflow.durations import parse_duration
from crowdflow.errors import BadInput
from crowdflow.io.flowfile import write_flow
from crowdflow.io.geometry import WorldToPixel, write_transform
from tests.conftest import write_translation_video
from tests.test_bad_inputs import run_case

runner = CliRunner()
GRID = ["grid", "{f}", "--mask", "none", "--dx", "4"]


def _flow(path: Path, *, flow=None, attrs=None, **datasets) -> Path:
    """A hand-made flow.h5: 4 frames of 32 x 32 px, times 0.1 s apart, fps 10 unless `attrs` says otherwise."""
    flow = np.random.default_rng(0).normal(0, 1, (4, 32, 32, 2)).astype("f4") if flow is None else flow
    with h5py.File(path, "w") as f:
        f["flow"] = flow
        f["time"] = np.arange(flow.shape[0]) / 10.0
        for k, v in ({"fps": 10.0} if attrs is None else attrs).items():
            f.attrs[k] = v
        for k, v in datasets.items():
            f[k] = v
    return path


RNG = np.random.default_rng(1)
FLOWS = {  # case -> (keywords of _flow, what the line says)
    "fps-contradicts-time": ({"attrs": {"fps": 1000.0}},
                             "its time axis steps 0.1 s per video frame (10 fps), but its fps says 1000"),
    "dt-tiny": ({"dt": np.full(4, 1e-300)},
                "'dt' of pair 0 is 1e-300 s per frame, against the 0.1 s of its 10 fps over 0.3 s"),
    "dt-huge": ({"dt": np.full(4, 1e308)}, "'dt' of pair 0 is 1e+308 s per frame"),
    "fps-huge": ({"attrs": {"fps": 1e308}},
                 "its frame rate of 1e+308 frames per second is outside the sensible range of 0.1 to 1000"),
    "complex": ({"flow": np.ones((4, 32, 32, 2), "c8")}, "holds complex64, not real numbers"),
    "mask-float": ({"mask": RNG.random((4, 32, 32)).astype("f4")}, "dataset 'mask' holds float32, not the uint8"),
    "mask-body-word": ({"attrs": {"fps": 10.0, "mask_body": "yes"}, "mask": np.ones((4, 32, 32), "u1")},
                       "attribute mask_body = 'yes' is not 0 or 1"),
    "world-to-px-word": ({"attrs": {"fps": 10.0, "world_to_px": "hello"}},
                         "world_to_px = 'hello' is not six finite numbers"),
}


@pytest.mark.parametrize("case", list(FLOWS))
def test_a_flow_whose_clocks_or_types_contradict_is_one_line(tmp_path, case):
    kw, says = FLOWS[case]
    f = _flow(tmp_path / "f.h5", **kw)
    res = run_case(tmp_path, [a.format(f=f) for a in GRID])
    assert says in res.output, res.output


def test_the_clock_checks_pass_every_and_a_variable_rate(tmp_path):
    """`extract --every 3` steps its times 3 frames at a time, and a phone's variable rate spreads its dt: both
    grid (the checks compare per video frame, and dt within a factor 10)."""
    f = _flow(tmp_path / "f.h5", frame=np.arange(4) * 3, dt=np.array([0.1, 0.25, 0.05, 0.1]))
    with h5py.File(f, "r+") as h:
        h["time"][...] = np.arange(4) * 0.3
    res = runner.invoke(app, ["grid", str(f), "--mask", "none", "--dx", "4", "--cache-dir", str(tmp_path / "c"),
                              "-o", str(tmp_path / "f.nc")])
    assert res.exit_code == 0, res.output


def test_a_variable_rate_videos_fields_take_the_rate_of_their_time_axis(tmp_path):
    """A video at 6 fps, then 3, whose header gives the average 4.2: grid wrote fps 4.2, and every stage after it
    refused the fields ('attribute fps = 4.2 but its time axis steps 0.1667 s'; set fps = 6) (helper-76)."""
    from crowdflow.io.fields import open_fields

    time = np.array([0.0, 1, 2, 3, 4, 6, 8, 10]) / 6.0
    f = _flow(tmp_path / "f.h5", flow=np.random.default_rng(0).normal(0, 1, (8, 32, 32, 2)).astype("f4"),
              attrs={"fps": 4.2}, dt=np.diff(np.append(time, time[-1] + 1 / 3)))
    with h5py.File(f, "r+") as h:
        h["time"][...] = time
    res = runner.invoke(app, ["grid", str(f), "--mask", "none", "--dx", "4", "--cache-dir", str(tmp_path / "c"),
                              "-o", str(tmp_path / "f.nc")])
    assert res.exit_code == 0, res.output
    assert abs(float(open_fields(tmp_path / "f.nc").attrs["fps"]) - 6.0) < 1e-6
    res = runner.invoke(app, ["analyze", "divergence", str(tmp_path / "f.nc"), "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output


def test_a_pair_across_a_gap_in_the_timestamps_grids(tmp_path):
    """A CCTV recording that dropped a second: extract's pair across the gap has a dt of the gap (over the stride);
    the file grids (velocity = flow / gap), as before the clock checks."""
    time = np.array([0.0, 0.1, 3.2, 3.3])  # 3 s lost: the pair across it is 15 frame intervals long
    f = _flow(tmp_path / "f.h5", dt=np.array([0.1, 1.55, 0.1, 0.1]))
    with h5py.File(f, "r+") as h:
        h["time"][...] = time
    res = runner.invoke(app, ["grid", str(f), "--mask", "none", "--dx", "4", "--cache-dir", str(tmp_path / "c"),
                              "-o", str(tmp_path / "f.nc")])
    assert res.exit_code == 0, res.output


def test_a_flow_whose_times_stand_still_is_one_line(tmp_path):
    f = _flow(tmp_path / "f.h5")
    with h5py.File(f, "r+") as h:
        h["time"][...] = 0.5  # the per-frame step divided by zero in the message, a traceback
    res = run_case(tmp_path, [a.format(f=f) for a in GRID])
    assert "'time' is not finite and increasing" in res.output, res.output


def test_a_duration_past_any_recording_is_refused():
    with pytest.raises(BadInput, match=r"--start '1e308' is 1e\+308 s, longer than any recording"):
        parse_duration("1e308", what="--start", zero=True)
    assert parse_duration("120min", what="--duration") == 7200.0  # hours of video still pass


def test_extract_with_a_start_past_any_recording_is_one_line(tmp_path):
    write_translation_video(tmp_path / "v.avi", n=8)
    res = run_case(tmp_path, ["extract", str(tmp_path / "v.avi"), "--start", "1e308"])
    assert "longer than any recording" in res.output, res.output


def test_synth_at_an_overflowing_scale_is_one_line(tmp_path):
    res = run_case(tmp_path, ["synth", "demo", "--duration", "0.5s", "--fps", "10", "--px-per-m", "1e308"])
    assert "lower --px-per-m so that neither side exceeds 4096 px" in res.output, res.output


@pytest.mark.parametrize("text, says", [('{"world_to_px": "abc"}', "world_to_px = 'abc' is not six finite numbers"),
                                        ("[]", 'no "world_to_px" key in a JSON object'),
                                        (None, "is a folder, where the video's world_to_px transform goes")])
def test_a_broken_transform_beside_the_video_is_one_line(tmp_path, text, says):
    write_translation_video(tmp_path / "v.avi", n=8)
    side = tmp_path / "v.world_to_px.json"
    side.mkdir() if text is None else side.write_text(text)  # a folder of that name was skipped without a word
    res = run_case(tmp_path, ["extract", str(tmp_path / "v.avi")])
    assert says in res.output, res.output


# --- calibrations -------------------------------------------------------------------------------------

@pytest.fixture
def camera_flow(tmp_path) -> Path:
    """A flow.h5 that carries a top-down camera of 20 px/m, 140 x 140 px, as synth's and `datasets add`'s do."""
    path = tmp_path / "cam.h5"
    write_flow(path, np.full((4, 140, 140, 2), 0.2, np.float32), time=np.arange(4) / 10.0, fps=10.0)
    with h5py.File(path, "r+") as f:
        f.attrs["world_to_px"] = WorldToPixel.top_down(20.0, (0.0, 7.0)).to_attr()
    return path


def test_a_calibration_file_that_contradicts_the_flows_camera_is_refused(tmp_path, camera_flow):
    wrong = tmp_path / "v40.json"
    wrong.write_text(json.dumps({"world_to_px": [40, 0, 0, -40, 0, 140]}))  # 40 px/m: every speed halved, exit 0
    res = run_case(tmp_path, ["grid", str(camera_flow), "--mask", "none", "--calibration", str(wrong)])
    assert "contradicts the camera the flow carries" in res.output and "--px-per-m 20" in res.output, res.output
    same = tmp_path / "same.json"
    same.write_text(json.dumps({"world_to_px": WorldToPixel.top_down(20.0, (0.0, 7.0)).to_attr()}))
    ok = runner.invoke(app, ["grid", str(camera_flow), "--mask", "none", "--calibration", str(same),
                             "--cache-dir", str(tmp_path / "c"), "-o", str(tmp_path / "same.nc")])
    assert ok.exit_code == 0, ok.output


def _points(path: Path, rows) -> Path:
    path.write_text("u_px,v_px,x_m,y_m\n" + "".join(f"{a},{b},{c},{d}\n" for a, b, c, d in rows))
    return path


def test_survey_coordinates_far_from_the_origin_calibrate(tmp_path):
    """A 7 m square at UTM x 356000, y 5645000: the translation dwarfed the rest of H, and the degeneracy test
    refused a good square (`no homography fits these points`)."""
    flow = tmp_path / "f.h5"
    write_flow(flow, np.full((4, 140, 140, 2), 0.2, np.float32), time=np.arange(4) / 10.0, fps=10.0)
    x0, y0 = 356000.0, 5645000.0
    pts = _points(tmp_path / "utm.csv", [(0, 140, x0, y0), (140, 140, x0 + 7, y0), (140, 0, x0 + 7, y0 + 7),
                                         (0, 0, x0, y0 + 7)])
    res = runner.invoke(app, ["grid", str(flow), "--mask", "none", "--calibration", str(pts),
                              "--cache-dir", str(tmp_path / "c"), "-o", str(tmp_path / "f.nc")])
    assert res.exit_code == 0, res.output
    with xr.open_dataset(tmp_path / "f.nc") as ds:
        assert float(ds.x.min()) == pytest.approx(x0 + 0.25) and float(ds.y.max()) == pytest.approx(y0 + 6.75)
        # 0.2 px/frame (stored as 13/64 px) at 10 fps and 20 px/m
        assert float(ds.u.median()) == pytest.approx(0.203125 * 10 / 20, rel=1e-4)


def test_points_in_centimetres_under_the_metre_header_are_refused(tmp_path):
    flow = tmp_path / "f.h5"
    write_flow(flow, np.full((4, 140, 140, 2), 0.2, np.float32), time=np.arange(4) / 10.0, fps=10.0)
    cm = _points(tmp_path / "cm.csv", [(0, 140, 0, 0), (140, 140, 700, 0), (140, 0, 700, 700), (0, 0, 0, 700)])
    res = run_case(tmp_path, ["grid", str(flow), "--mask", "none", "--calibration", str(cm)])
    assert "at most 0.2 px per metre anywhere in the frame" in res.output and "in cm or mm?" in res.output, res.output


def test_a_level_street_camera_whose_horizon_crosses_the_frame_calibrates():
    """A camera 1.7 m up, looking level, f = 100 px: its horizon is the frame's middle row, where a pixel spans
    kilometres, but its near pixels see 40 px per metre; the scale test at the centre alone refused it."""
    from crowdflow.io.calibration import Calibration, check_person_scale

    f, h, c = 100.0, 1.7, 70.0
    ground = np.array([[-1.0, 3.0], [1.0, 3.0], [1.0, 6.0], [-1.0, 6.0]])  # (x across, z ahead) metres
    image = np.stack((c + f * ground[:, 0] / ground[:, 1], c + f * h / ground[:, 1]), axis=-1)
    cal = Calibration.from_points(image, ground)
    check_person_scale(cal, 140, 140, where="street.csv")  # passes
    with pytest.raises(BadInput, match="at most .* px per metre anywhere in the frame"):
        check_person_scale(Calibration.from_points(image, ground * 100), 140, 140, where="street_cm.csv")


def test_a_calibration_json_may_write_its_matrix_as_three_rows(tmp_path):
    flow = tmp_path / "f.h5"
    write_flow(flow, np.full((4, 140, 140, 2), 0.2, np.float32), time=np.arange(4) / 10.0, fps=10.0)
    rows = tmp_path / "rows.json"
    rows.write_text(json.dumps({"image_to_ground": [[0.05, 0, 0], [0, -0.05, 7], [0, 0, 1]]}))
    res = runner.invoke(app, ["grid", str(flow), "--mask", "none", "--calibration", str(rows),
                              "--cache-dir", str(tmp_path / "c"), "-o", str(tmp_path / "f.nc")])
    assert res.exit_code == 0, res.output


# --- options that did nothing or said the wrong thing ------------------------------------------------

def test_a_mask_threshold_without_a_mask_is_refused(tmp_path):
    write_translation_video(tmp_path / "v.avi", n=8)
    res = run_case(tmp_path, ["extract", str(tmp_path / "v.avi"), "--mask", "none", "--mask-threshold", "5"])
    assert "--mask none makes no mask" in res.output, res.output


def test_an_empty_mask_option_is_named(tmp_path):
    f = _flow(tmp_path / "f.h5")
    res = run_case(tmp_path, ["grid", str(f), "--mask", ""])
    assert "--mask '' is empty" in res.output, res.output


@pytest.mark.parametrize("args", [["list"], ["verify"], ["show", "897a"]])  # verify and show said all was well
def test_cache_list_of_a_folder_that_is_not_there_says_so(tmp_path, args):
    res = runner.invoke(app, ["cache", *args, "--cache-dir", str(tmp_path / "typo")])
    assert res.exit_code == 2 and f"there is no cache at {tmp_path / 'typo'}" in res.output.replace("\n", "")


def test_cache_show_of_an_empty_key_is_refused(tmp_path):
    res = runner.invoke(app, ["cache", "show", "", "--cache-dir", str(tmp_path)])  # "'' matches 11 artifacts"
    assert res.exit_code == 2 and "cache show needs a key or its first characters" in res.output, res.output


def _synth_video(tmp_path: Path, px_per_m: float) -> Path:
    write_translation_video(tmp_path / "v.avi", n=30)
    write_transform(tmp_path / "v.avi", WorldToPixel.top_down(px_per_m, (0.0, 96 / px_per_m)))
    return tmp_path / "v.avi"


@pytest.mark.parametrize("args, says", [
    (["--px-per-m", "20", "--horizon", "0.5"], "--px-per-m 20 contradicts v.world_to_px.json"),
    (["--horizon", "1e-4"], "--horizon 0.0001 s is shorter than one frame"),
    (["--body-force", "", "--horizon", "0.5"], "--body-force '' is not one of")])
def test_datasets_add_refuses_what_its_first_train_would(tmp_path, args, says):
    video = _synth_video(tmp_path, 30.0)
    res = runner.invoke(app, ["datasets", "add", "mine", "--video", str(video), *args])
    assert res.exit_code == 2 and says in res.output.replace("\n", " "), res.output
    assert "Traceback" not in res.output


def test_grid_in_segments_advances_one_bar_over_every_frame(tmp_path, monkeypatch):
    """A segmented grid (the CLI's path) showed no bar at all: each segment's own was hidden."""
    from crowdflow.flow import grid_segments
    from crowdflow.flow.gridding import GridParams

    advanced: list[tuple[int, int]] = []

    class Bar:
        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return None

        def add_task(self, name, total, completed):
            advanced.append((total, completed))
            return 0

        def advance(self, task, k):
            advanced.append((-1, k))

    monkeypatch.setattr(grid_segments, "progress", lambda unit: Bar())
    write_flow(tmp_path / "f.h5", np.full((40, 32, 32, 2), 0.1, np.float32), time=np.arange(40) / 10.0, fps=10.0)
    grid_segments.grid_in_segments(tmp_path / "f.h5", tmp_path / "f.nc", GridParams(dx=8, mask="none", segment=1.0))
    assert advanced[0] == (40, 0) and sum(k for t, k in advanced[1:]) == 40 and len(advanced) > 2


@pytest.mark.parametrize("fps, time", [
    (120.0, np.round(np.arange(200) / 120.0 * 1000) / 1000),  # ms timestamps: steps of 8 and 9 ms
    (30.0, (36000 + np.arange(300) / 30.0).astype(np.float32).astype(float)),  # float32 times ten hours in
], ids=["ms", "float32"])
def test_a_constant_rate_whose_timestamps_are_rounded_keeps_its_header_rate(fps, time):
    """The variable-rate fallback took 1 / the median step: 125 fps for a 120 fps video timed in ms (review,
    helper-77); over 10 frames the rounding averages out and the header's rate stands."""
    from types import SimpleNamespace

    from crowdflow.flow.gridding import sample_rate

    assert sample_rate(SimpleNamespace(n=len(time), frame=np.arange(len(time)), fps=fps, time=time)) == fps
