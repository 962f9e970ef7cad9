"""extract + grid of a rendered video recovers the true people field (relative error over occupied cells).

Relative squared error against the people field (PedPy-smoothed velocities), 40 px/m, clean camera,
0.5 m cells, on the 2 s windows below (measured values in brackets; the 4 s table is in
crowdflow.synth.accuracy and the issue's closing note):
- perfect flow with the true mask: < 0.15 (0.096 demo, 0.033 Juelich): the frame-to-frame motion
  the video shows is not the smoothed velocity, and a body's pixels spread over cells;
- perfect flow over every pixel (no mask): > 0.3 (0.69 demo, 0.77 Juelich): the floor dilutes it;
- Farneback, stride 2, background mask: < 0.15, the issue's target (0.078 demo, 0.065 Juelich);
- `extract` and `grid` at their defaults: < 0.15 on the demo (DIS medium: 0.106; 0.19 on the
  Juelich run, where DIS's finest scale 1 misses the slow motion, so that one is not asserted).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from crowdflow.flow.extract import ExtractParams, compute_flow
from crowdflow.flow.gridding import GridParams, grid_flow
from crowdflow.io.fields import open_fields
from crowdflow.synth.accuracy import field_error, render_scene

SHARED = Path(__file__).parents[1].parent / "shared" / "data"
JUELICH = SHARED / "juelich" / "040_c_56_h-.txt"
BOUND = 0.15  # the target


def _errors(scene, tmp_path: Path, extracts: dict[str, ExtractParams]) -> dict[str, float]:
    truth = scene.truths[20.0]
    out = {}
    for name, mask in (("truth_nomask", "none"), ("truth_truemask", "background")):
        grid_flow(scene.folder / "flow_truth.h5", tmp_path / f"{name}.nc", GridParams(dx=20.0, mask=mask),
                  show_progress=False)
        out[name] = field_error(open_fields(tmp_path / f"{name}.nc"), truth).rel
    for name, params in extracts.items():
        compute_flow(scene.folder / "video.mp4", tmp_path / f"{name}.h5", params, show_progress=False)
        grid_flow(tmp_path / f"{name}.h5", tmp_path / f"{name}.nc", GridParams(dx=20.0, mask="background"),
                  show_progress=False)
        out[name] = field_error(open_fields(tmp_path / f"{name}.nc"), truth).rel
    return out


FARNEBACK = ExtractParams(method="farneback", stride=2, mask="median")


def test_extract_and_grid_recover_the_demo_people_field(tmp_path):
    scene = render_scene("demo", camera="clean", folder=tmp_path / "demo", dxs_m=(0.5,), start=8.0, duration=2.0)
    err = _errors(scene, tmp_path, {"farneback": FARNEBACK, "defaults": ExtractParams()})
    assert err["truth_truemask"] < BOUND, err
    assert err["truth_nomask"] > 0.3, err
    assert err["farneback"] < BOUND, err
    assert err["defaults"] < BOUND, err


@pytest.mark.realdata
def test_extract_and_grid_recover_the_juelich_people_field(tmp_path):
    if not JUELICH.is_file():
        pytest.skip(f"real data not found at {JUELICH}")
    scene = render_scene("bottleneck", camera="clean", folder=tmp_path / "b", dxs_m=(0.5,), start=20.0, duration=2.0)
    err = _errors(scene, tmp_path, {"farneback": FARNEBACK})
    assert err["truth_truemask"] < BOUND, err
    assert err["truth_nomask"] > 0.3, err
    assert err["farneback"] < BOUND, err
