"""The bodies' silhouettes: extract marks them in its mask, grid gives each cell's share of them, and density counts
persons as that share over a body's area (peaks above the 7.96 m-2 the disc's occupancy stopped at)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from crowdflow.analysis.density import compute_density_from_bodies
from crowdflow.analysis.quantities import AnalysisOptions, compute_density
from crowdflow.cli.main import app
from crowdflow.datasets import BODY_AREA_M2
from crowdflow.errors import BadInput
from crowdflow.flow.gridding import GridParams, grid_flow
from crowdflow.flow.mask import BODY, BackgroundMask, body_of, body_silhouette, crowd_of
from crowdflow.io import names as N
from crowdflow.io.fields import open_fields
from crowdflow.io.flowfile import open_flow, write_flow
from crowdflow.learn.sampling import sample_from_frame

FLOOR = 120


def _scene(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(frame [96, 128] uint8 as a blurring camera sees it, true body mask): an isolated dark body, two with 4 px of
    floor between them, and a dark and a faint one (35 levels off the floor, the other 100) that touch."""
    img = np.full((96, 128), FLOOR, np.float32) + rng.normal(0, 1.5, (96, 128)).astype(np.float32)
    truth = np.zeros((96, 128), np.uint8)
    for (cx, cy), grey in (((30, 30), 40), ((80, 50), 20), ((97, 50), FLOOR - 35), ((30, 75), 60), ((52, 75), 45)):
        body = np.zeros_like(truth)
        cv2.ellipse(body, (cx, cy), (9, 6), 0, 0, 360, 1, -1)
        img[body > 0] = grey
        truth |= body
    return np.clip(cv2.GaussianBlur(img, (0, 0), 1.0) + 0.5, 0, 255).astype(np.uint8), truth


def test_silhouette_leaves_the_blur_halo_and_the_floor_between_people_where_the_crowd_mask_fills_them():
    gray, truth = _scene(np.random.default_rng(0))
    mask = BackgroundMask(background=cv2.GaussianBlur(np.full_like(gray, FLOOR), (3, 3), 0))
    crowd, body = mask(gray), body_silhouette(mask.difference(gray), threshold=mask.threshold)
    inter = (body & truth).sum()
    assert inter / (body | truth).sum() > 0.85  # the bodies, as drawn
    assert abs(int(body.sum()) - int(truth.sum())) < 0.08 * truth.sum()
    assert crowd.sum() > 1.15 * truth.sum()  # the closed crowd mask: halos, and the floor it closes over
    faint = np.zeros_like(truth)
    cv2.ellipse(faint, (97, 50), (9, 6), 0, 0, 360, 1, -1)
    assert (body & faint).sum() > 0.85 * faint.sum()  # where it touches the dark one its edge stays a body
    no_test = body_silhouette(mask.difference(gray), threshold=mask.threshold, peak_share=0.0)
    assert no_test.sum() > body.sum() + 0.05 * truth.sum()  # the half-maximum test is what removes the halo


def test_the_stored_mask_carries_crowd_and_bodies_in_two_bits():
    gray, _ = _scene(np.random.default_rng(1))
    mask = BackgroundMask(background=cv2.GaussianBlur(np.full_like(gray, FLOOR), (3, 3), 0))
    coded = mask.coded(gray)
    assert set(np.unique(coded)) <= {0, 1, 1 | BODY}
    assert np.array_equal(crowd_of(coded), mask(gray))  # the crowd bit is the crowd mask, unchanged
    assert np.array_equal(body_of(coded), body_silhouette(mask.difference(gray), threshold=mask.threshold)
                          & mask(gray))


def _flow_with_bodies(path, *, n: int = 3, bodies: bool = True):
    """A flow.h5 of n pairs (64 x 64 px, 1 px/frame to the right): crowd on the left half, bodies on its left half."""
    flow = np.zeros((n, 64, 64, 2), np.float32)
    flow[..., 0] = 1.0
    mask = np.zeros((n, 64, 64), np.uint8)
    mask[:, :, :32] = 1
    if bodies:
        mask[:, :, :16] |= BODY
    write_flow(path, flow, time=np.arange(n) / 10.0, fps=10.0, method="test", mask=mask)
    if bodies:
        import h5py

        with h5py.File(path, "a") as f:
            f.attrs[N.H5_ATTR_MASK_BODY] = 1
    return path


def test_grid_gives_each_cell_the_share_its_bodies_cover_and_keeps_the_crowds_fields(tmp_path):
    coded = _flow_with_bodies(tmp_path / "coded.h5")
    plain = _flow_with_bodies(tmp_path / "plain.h5", bodies=False)
    with open_flow(coded) as f:
        assert f.has_body and f.read_mask(0).sum() == 64 * 32  # read_mask is the crowd alone
    with open_flow(plain) as f:
        assert not f.has_body
    grid_flow(coded, tmp_path / "coded.nc", GridParams(dx=8.0), show_progress=False)
    grid_flow(plain, tmp_path / "plain.nc", GridParams(dx=8.0), show_progress=False)
    a, b = open_fields(tmp_path / "coded.nc"), open_fields(tmp_path / "plain.nc")
    assert N.VAR_BODY in a and N.VAR_BODY not in b
    for name in (N.VAR_U, N.VAR_V, N.VAR_MASS, N.VAR_OCCUPANCY):
        assert np.array_equal(a[name].values, b[name].values)
    body = a[N.VAR_BODY].values[0]
    row = body[4]  # a row away from the top and bottom edges
    assert np.allclose(row[:1], 1.0, atol=1e-5) and np.allclose(row[-2:], 0.0, atol=1e-6)
    assert body.mean() == pytest.approx(0.25, abs=0.02)  # a quarter of the frame is bodies
    assert (a[N.VAR_BODY].values <= a[N.VAR_OCCUPANCY].values + 1e-6).all()
    grid_flow(coded, tmp_path / "metres.nc", GridParams(dx=0.4, px_per_m=20.0), show_progress=False)
    m = open_fields(tmp_path / "metres.nc")  # on the ground plane: the bodies' share of the ground each cell sees
    assert m[N.VAR_BODY].values[0].mean() == pytest.approx(0.25, abs=0.03)
    assert (m[N.VAR_BODY].values <= m[N.VAR_OCCUPANCY].values + 1e-6).all()


def test_density_from_bodies_reads_above_the_discs_ceiling_and_refuses_an_impossible_area(tmp_path):
    rho = compute_density_from_bodies(body=np.array([0.0, 0.45, 0.99]))
    assert rho[2] > 1.0 / (np.pi * 0.2**2) and rho[1] == pytest.approx(0.45 / BODY_AREA_M2)
    with pytest.raises(BadInput, match="body area"):
        compute_density_from_bodies(body=np.ones(2), body_area_m2=0.0)
    grid_flow(_flow_with_bodies(tmp_path / "f.h5"), tmp_path / "f.nc", GridParams(dx=8.0), show_progress=False)
    fields = open_fields(tmp_path / "f.nc")
    counts = compute_density(fields, AnalysisOptions(radius=2.0, px_per_m=20.0, voronoi=False))
    assert np.allclose(counts, fields[N.VAR_BODY].values / BODY_AREA_M2)  # no pixel scale needed: a share
    bigger = compute_density(fields, AnalysisOptions(radius=2.0, voronoi=False, body_area=2 * BODY_AREA_M2))
    assert np.allclose(bigger, counts / 2)


def test_analyze_refuses_an_impossible_body_area_in_one_line(tmp_path):
    grid_flow(_flow_with_bodies(tmp_path / "f.h5"), tmp_path / "f.nc", GridParams(dx=8.0), show_progress=False)
    r = CliRunner().invoke(app, ["analyze", "density", str(tmp_path / "f.nc"), "--body-area", "-1",
                                 "--cache-dir", str(tmp_path / "cache")])
    assert r.exit_code == 2 and "body area -1" in r.output and "Traceback" not in r.output
    assert not list((tmp_path / "cache").glob("analyze/*/*/"))


def test_the_people_stand_for_the_persons_the_bodies_show(tmp_path):
    grid_flow(_flow_with_bodies(tmp_path / "f.h5", n=1), tmp_path / "f.nc", GridParams(dx=8.0), show_progress=False)
    fields = open_fields(tmp_path / "f.nc").assign_attrs({N.ATTR_PX_PER_M: 20.0})
    state = sample_from_frame(fields, 0, radius=2.0, threshold=0.05, seed=0)
    persons = float(state.persons.sum())
    expected = float(fields[N.VAR_BODY].values[0].sum()) * 8.0**2 / (BODY_AREA_M2 * 20.0**2)
    assert persons == pytest.approx(expected, rel=0.1)
    unscaled = sample_from_frame(open_fields(tmp_path / "f.nc"), 0, radius=2.0, threshold=0.05, seed=0)
    assert float(unscaled.persons.max()) <= 1.0  # without a scale of their own: the occupancy's persons, as before


def test_extract_marks_the_bodies_and_grid_carries_their_share(tmp_path, translation_video):
    from crowdflow.flow.extract import ExtractParams, compute_flow

    video, _ = translation_video
    compute_flow(video, tmp_path / "flow.h5", ExtractParams(), show_progress=False)  # the default mask: auto
    with open_flow(tmp_path / "flow.h5") as f:
        assert f.has_body and int(f.attrs[N.H5_ATTR_MASK_BODY]) == 1
        assert set(np.unique(f.h5[N.H5_MASK][()])) <= {0, 1, 1 | BODY}
    grid_flow(tmp_path / "flow.h5", tmp_path / "fields.nc", GridParams(dx=16.0), show_progress=False)
    fields = open_fields(tmp_path / "fields.nc")
    assert (fields[N.VAR_BODY].values <= fields[N.VAR_OCCUPANCY].values + 1e-6).all()
    compute_flow(video, tmp_path / "motion.h5", ExtractParams(mask="motion"), show_progress=False)
    with open_flow(tmp_path / "motion.h5") as f:
        assert f.has_mask and not f.has_body  # a motion mask has no floor to tell bodies from
