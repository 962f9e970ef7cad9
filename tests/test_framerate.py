"""One frame-rate reader for fields, predictions, analyses and flow files: the `fps` attribute,
else the time step, else a BadInput; never an assumed rate."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import xarray as xr

from crowdflow.errors import BadInput
from crowdflow.evaluate.run import horizon_steps
from crowdflow.io.flowfile import open_flow, write_flow
from crowdflow.io.framerate import fps_from, frame_interval, frame_rate


def fields(times, **attrs) -> xr.Dataset:
    t = np.asarray(times, dtype=float)
    return xr.Dataset({"u": (("time", "y", "x"), np.zeros((len(t), 2, 3)))}, coords={"time": t}, attrs=attrs)


def test_the_fps_attribute_wins_over_the_time_axis():
    assert frame_rate(fields([0, 0.5, 1.0], fps=25.0)) == 25.0
    assert frame_interval(fields([0], fps=4.0)) == 0.25


@pytest.mark.parametrize("attrs", [{}, {"fps": 0.0}, {"fps": -3.0}, {"fps": float("nan")}, {"fps": "fast"}])
def test_without_a_usable_attribute_the_median_time_step_gives_the_rate(attrs):
    assert frame_rate(fields([0.0, 0.1, 0.2, 0.4], **attrs)) == pytest.approx(10.0)


@pytest.mark.parametrize("times", [[0.0], [1.0, 1.0], []])
def test_no_attribute_and_no_time_step_is_bad_input_naming_the_source(times):
    with pytest.raises(BadInput, match="prediction.nc has no frame rate"):
        frame_rate(fields(times), where="prediction.nc")
    with pytest.raises(BadInput, match="the fields have no frame rate"):
        fps_from({}, times)


def test_eval_horizon_uses_the_time_axis_of_fields_without_fps():
    assert horizon_steps(fields(np.arange(10) * 0.2), 1.0) == 5  # 5 fps, not an assumed 1, 10 or 25


def test_a_flow_file_without_fps_reads_its_rate_from_time_or_says_it_has_none(tmp_path):
    path = tmp_path / "flow.h5"
    write_flow(path, np.zeros((4, 6, 8, 2), np.float32), time=np.arange(4) / 8.0, fps=8.0)
    with h5py.File(path, "a") as h5:
        del h5.attrs["fps"]
    f = open_flow(path)
    assert f.fps == pytest.approx(8.0) and frame_rate(f) == pytest.approx(8.0)
    f.close()
    one = tmp_path / "one.h5"
    write_flow(one, np.zeros((1, 6, 8, 2), np.float32), time=np.zeros(1), fps=8.0)
    with h5py.File(one, "a") as h5:
        h5.attrs["fps"] = 0.0
    with pytest.raises(BadInput, match="one.h5 has no frame rate"):
        open_flow(one)
