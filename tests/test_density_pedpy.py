"""`analyze density` of the rendered Juelich bottleneck against PedPy's Voronoi density of the same
trajectories, in the 1.6 x 1.6 m in front of the entrance (x in -0.8..0.8 m, y in 0..1.6 m).

Whole run (66 s), clean camera, Farneback stride 2, 0.4 m cells over the area, person radius 0.2 m;
measured (frames of the video against PedPy's frames):
- `--mask auto`: r 0.979, mean absolute difference 0.56 persons/m^2, bias +0.47 (filling 0.56,
  dense 0.46, emptying 0.85); the empty floor at the end reads 0.49;
- `--mask median`: r 0.914, MAE 1.71, bias +1.65 (filling 2.94, dense 0.89, emptying 4.17); the
  empty floor reads 5.15, because the median of a pixel people keep covering is a person.
The test runs the whole run too and asserts the auto mask's MAE below 0.8 and below half the
median mask's. (Over the last 26 s alone the median does far better, 0.71 against auto's 0.61: its
31 samples then show the emptied floor.)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

SHARED = Path(__file__).parents[1].parent / "shared" / "data"
JUELICH = SHARED / "juelich" / "040_c_56_h-.txt"
START = 0.0  # s


def _pedpy_density(traj_file: Path, walkable) -> dict[int, float]:
    import pedpy
    import shapely

    tr = pedpy.load_trajectory_from_txt(trajectory_file=traj_file, default_frame_rate=25.0,
                                        default_unit=pedpy.TrajectoryUnit.METER)
    ind = pedpy.compute_individual_voronoi_polygons(traj_data=tr, walkable_area=pedpy.WalkableArea(walkable))
    area = pedpy.MeasurementArea(shapely.box(-0.8, 0.0, 0.8, 1.6))
    dens, _ = pedpy.compute_voronoi_density(individual_voronoi_data=ind, measurement_area=area)
    first = int(tr.data.frame.min())
    return {int(f) - first: float(v) for f, v in zip(dens["frame"], dens["density"])}


@pytest.mark.slow
@pytest.mark.realdata
def test_video_density_follows_pedpy_voronoi_density(tmp_path, monkeypatch):
    if not JUELICH.is_file():
        pytest.skip(f"real data not found at {JUELICH}")
    monkeypatch.setenv("CROWDFLOW_DATA", str(SHARED))
    from crowdflow.analysis.quantities import AnalysisOptions, compute_density
    from crowdflow.datasets import require_dataset
    from crowdflow.flow.extract import ExtractParams, compute_flow
    from crowdflow.flow.gridding import GridParams, grid_flow
    from crowdflow.io.fields import open_fields
    from crowdflow.io.geometry import parse_lines, read_transform
    from crowdflow.synth.accuracy import render_scene

    scene = render_scene("bottleneck", camera="clean", folder=tmp_path / "b", dxs_m=(0.4,), start=START,
                         duration=None)
    ds = require_dataset("bottleneck")
    ref = _pedpy_density(ds.file_path(ds.trajectories), parse_lines(ds.geometry_text()).walkable)
    t = read_transform(scene.folder / "video.world_to_px.json")
    (x0, y0), (x1, y1) = t.apply_xy(np.array([[-0.8, 1.6], [0.8, 0.0]]))
    roi = (min(x0, x1), min(y0, y1), max(x0, x1), max(y0, y1))
    mae = {}
    for mask in ("auto", "median"):
        compute_flow(scene.folder / "video.mp4", tmp_path / f"{mask}.h5",
                     ExtractParams(method="farneback", stride=2, mask=mask), show_progress=False)
        grid_flow(tmp_path / f"{mask}.h5", tmp_path / f"{mask}.nc", GridParams(dx=16.0, roi=roi), show_progress=False)
        fields = open_fields(tmp_path / f"{mask}.nc")
        rho = compute_density(fields, AnalysisOptions(radius=8.0, px_per_m=40.0)).mean(axis=(1, 2))
        frames = fields["frame"].values + int(round(START * 25))
        truth = np.array([ref.get(int(f), np.nan) for f in frames])
        ok = np.isfinite(truth)
        mae[mask] = float(np.abs(rho[ok] - truth[ok]).mean())
    assert mae["auto"] < 0.8 and mae["auto"] < 0.5 * mae["median"], mae
