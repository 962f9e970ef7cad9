"""`analyze density` of the rendered Juelich bottleneck against PedPy's Voronoi density of the same
trajectories, in the 1.6 x 1.6 m in front of the entrance (x in -0.8..0.8 m, y in 0..1.6 m).

Whole run (66 s), Farneback stride 2, `--mask auto`, 0.4 m cells over the whole frame (the area is
4 x 4 of them), person radius 0.2 m; the mean of the area's cells against PedPy's density, frame by
frame, over the run and in its phases (filling: until PedPy's density first reaches 5 m-2; dense:
until it last does; emptying: after). Mean absolute difference (persons m-2), measured:

    camera  density                           whole  filling  dense  emptying  highest cell
    clean   bodies, Voronoi                   0.37   0.23     0.36   0.40      10.03
    clean   bodies, count per cell            0.46   0.33     0.29   0.79
    cctv    bodies, Voronoi                   0.40   0.51     0.35   0.50      10.73
    cctv    bodies, count per cell            0.53   0.62     0.31   0.94
    clean   bodies over 0.09 m^2, Voronoi     0.49   0.08     0.65   0.23      9.36
    cctv    bodies over 0.09 m^2, Voronoi     0.45   0.23     0.54   0.31      10.02
    clean   crowd occupancy, Voronoi          0.38   0.41     0.37   0.40      7.96
    cctv    crowd occupancy, Voronoi          0.51   0.81     0.40   0.69      7.96

The density is the share of each cell the bodies' silhouettes cover over the area they cover per person
(`crowdflow.datasets.BODY_AREA_M2`, 0.084 m^2, measured by `crowdflow.bench.body_area` on the rendered
demo and a Juelich corridor run, not on this scene; `crowdflow.flow.mask.body_silhouette`). The rows over
0.09 m^2 are the previous release's, the rendered bodies' own plan area: in a crowd the bodies hide parts of
one another, and the dense phase read 0.45-0.64 low. Before the silhouettes, the crowd mask's occupancy
over a 0.2 m disc, which cannot exceed 1 / (pi r^2) = 7.96 (the last two rows). The truth's own per-cell
density (truth.nc, the trajectories on 0.4 m cells of the whole frame) peaks at 11.2, with a cell above 8 in
57 % of the frames; the bodies put one above 8 in 58 % (clean) and 65 % (CCTV) of them. What is left: the
CCTV camera's silhouettes read high where the crowd is thin (its filling phase 0.51: its blur and noise
widen a lone body more than a packed one's), and in front of the entrance the floor shows in under a fifth
of the sampled frames on about a tenth of the area, where the background estimate is often a person's look.
The counts overestimate the emptying: the last people's bodies fill the area while their Voronoi cells reach
far into the emptied room. The test asserts both cameras within 0.45 over the run and in the dense phase and
within 0.55 while the area fills and empties, a cell above 8, and Voronoi below the counts.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

SHARED = Path(__file__).parents[1].parent / "shared" / "data"
JUELICH = SHARED / "juelich" / "040_c_56_h-.txt"
AREA_M = (-0.8, 0.0, 0.8, 1.6)  # x0, y0, x1, y1
DX_PX = 16.0  # 0.4 m at 40 px/m


def _pedpy_density(traj_file: Path, walkable) -> dict[int, float]:
    import pedpy
    import shapely

    tr = pedpy.load_trajectory_from_txt(trajectory_file=traj_file, default_frame_rate=25.0,
                                        default_unit=pedpy.TrajectoryUnit.METER)
    ind = pedpy.compute_individual_voronoi_polygons(traj_data=tr, walkable_area=pedpy.WalkableArea(walkable))
    area = pedpy.MeasurementArea(shapely.box(*AREA_M))
    dens, _ = pedpy.compute_voronoi_density(individual_voronoi_data=ind, measurement_area=area)
    first = int(tr.data.frame.min())
    return {int(f) - first: float(v) for f, v in zip(dens["frame"], dens["density"])}


def phase_errors(estimate: np.ndarray, truth: np.ndarray, *, dense: float = 5.0) -> dict[str, float]:
    """Mean absolute difference over the run and in its filling, dense and emptying phases (the
    truth before it first reaches `dense`, up to when it last does, after)."""
    ok = np.isfinite(truth)
    above = np.flatnonzero(ok & (truth >= dense))
    k = np.arange(len(truth))
    phase = {"filling": k < above[0], "dense": (k >= above[0]) & (k <= above[-1]), "emptying": k > above[-1]}
    err = np.abs(estimate - truth)
    return {"whole": float(err[ok].mean()), **{p: float(err[ok & m].mean()) for p, m in phase.items()}}


def _area_grid(t, width: int, height: int) -> tuple[tuple[float, float, float, float], slice, slice]:
    """A grid ROI (px) over the whole frame whose cells fit the area exactly, and the area's cells."""
    (x0, y0), (x1, y1) = t.apply_xy(np.array([[AREA_M[0], AREA_M[3]], [AREA_M[2], AREA_M[1]]]))
    ax0, ay0, ax1, ay1 = min(x0, x1), min(y0, y1), max(x0, x1), max(y0, y1)
    gx0, gy0 = ax0 - DX_PX * (ax0 // DX_PX), ay0 - DX_PX * (ay0 // DX_PX)
    gx1 = ax1 + DX_PX * ((width - ax1) // DX_PX)
    gy1 = ay1 + DX_PX * ((height - ay1) // DX_PX)
    cx, cy = int(round((ax0 - gx0) / DX_PX)), int(round((ay0 - gy0) / DX_PX))
    n = int(round((ax1 - ax0) / DX_PX))
    return (gx0, gy0, gx1, gy1), slice(cy, cy + n), slice(cx, cx + n)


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
    from crowdflow.flow.video import probe
    from crowdflow.io import names as N
    from crowdflow.io.fields import open_fields
    from crowdflow.io.geometry import parse_lines, read_transform
    from crowdflow.synth.accuracy import render_scene

    ds = require_dataset("bottleneck")
    ref = _pedpy_density(ds.file_path(ds.trajectories), parse_lines(ds.geometry_text()).walkable)
    mae, peak = {}, {}
    for camera in ("clean", "cctv"):
        scene = render_scene("bottleneck", camera=camera, folder=tmp_path / camera, dxs_m=(0.4,), duration=None)
        video = scene.folder / "video.mp4"
        info = probe(video)
        roi, ys, xs = _area_grid(read_transform(scene.folder / "video.world_to_px.json"), info.width, info.height)
        compute_flow(video, tmp_path / f"{camera}.h5", ExtractParams(method="farneback", stride=2, mask="auto"),
                     show_progress=False)
        grid_flow(tmp_path / f"{camera}.h5", tmp_path / f"{camera}.nc", GridParams(dx=DX_PX, roi=roi),
                  show_progress=False)
        fields = open_fields(tmp_path / f"{camera}.nc")
        truth = np.array([ref.get(int(f), np.nan) for f in fields["frame"].values])
        assert N.VAR_BODY in fields
        for voronoi in (True, False):
            rho = compute_density(fields, AnalysisOptions(radius=8.0, px_per_m=40.0, voronoi=voronoi))
            mae[camera, voronoi] = phase_errors(rho[:, ys, xs].mean(axis=(1, 2)), truth)
            peak[camera] = max(peak.get(camera, 0.0), float(rho.max()))
    for c in ("clean", "cctv"):
        e = mae[c, True]
        assert e["whole"] <= 0.45 and e["dense"] <= 0.45 and e["filling"] <= 0.55 and e["emptying"] <= 0.55, mae
        assert e["whole"] < mae[c, False]["whole"], mae
        assert peak[c] > 8.0, peak
