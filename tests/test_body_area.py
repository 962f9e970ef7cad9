"""The body area density is read with, measured on a scene whose people and their bodies' size are known."""

import json
import math

import cv2
import numpy as np
import pytest

from crowdflow.bench.body_area import cell_density, cell_share, fit_body_area, main, scene_body_area

PX_PER_M = 40.0


def test_the_fit_is_the_least_squares_area_per_person():
    rng = np.random.default_rng(0)
    density = rng.uniform(0.0, 8.0, size=500)
    share = 0.084 * density + rng.normal(0.0, 0.01, size=500)
    assert fit_body_area(share=share, density=density) == pytest.approx(0.084, rel=0.01)
    with pytest.raises(ValueError, match="no cell holds a person"):
        fit_body_area(share=np.zeros(4), density=np.zeros(4))


def test_cells_count_persons_per_square_metre_and_the_share_they_cover():
    mask = np.zeros((80, 120), np.uint8)
    mask[:40, :40] = 1  # the first 1 m cell full, at 40 px per m
    assert cell_share(mask, 40).tolist() == [[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    d = cell_density(np.array([5.0, 10.0, 100.0, 200.0]), np.array([5.0, 30.0, 70.0, 5.0]), shape=mask.shape,
                     cell_px=40, px_per_m=PX_PER_M)
    assert d.tolist() == [[2.0, 0.0, 0.0], [0.0, 0.0, 1.0]]  # the person outside the frame is nobody's


def _disc_scene(folder, *, radius_px: int, n_frames: int = 30):
    """Discs of one radius walking over a textured floor, filmed from above: video, trajectories, transform."""
    rng = np.random.default_rng(1)
    h, w = 160, 320
    floor = np.clip(120 + rng.normal(0, 3, (h, w)), 0, 255).astype(np.uint8)
    gy, gx = np.mgrid[16:h - 8:24, -48:w - 8:24]  # a jittered lattice: discs 24 px apart never touch
    x0 = gx.ravel() + rng.uniform(-3, 3, gx.size)
    y0 = gy.ravel() + rng.uniform(-3, 3, gy.size)
    keep = rng.random(x0.size) < 0.7
    x0, y0 = x0[keep], y0[keep]
    grey = np.where(rng.random(x0.size) < 0.5, rng.uniform(30, 80, x0.size), rng.uniform(170, 230, x0.size))
    wr = cv2.VideoWriter(str(folder / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (w, h))
    rows = []
    for k in range(n_frames):
        img = floor.copy()
        xs = x0 + 2.0 * k  # everybody walks right, 2 px a frame, so the floor shows under every pixel
        for i, (x, y) in enumerate(zip(xs, y0)):
            cv2.circle(img, (int(round(x * 4)), int(round(y * 4))), radius_px * 4, int(grey[i]), -1, cv2.LINE_AA,
                       shift=2)
            rows.append(f"{i},{k},{k / 10:.2f},{x:.2f},{y:.2f}")
        wr.write(cv2.cvtColor(cv2.GaussianBlur(img, (3, 3), 0), cv2.COLOR_GRAY2BGR))
    wr.release()
    (folder / "trajectories_px.csv").write_text("id,frame,time_s,x_px,y_px\n" + "\n".join(rows) + "\n")
    (folder / "video.world_to_px.json").write_text(json.dumps({"world_to_px": [PX_PER_M, 0, 0, -PX_PER_M, 0, h]}))


def _drawn_area_px(radius_px: int) -> int:
    """Pixels one disc covers as `_disc_scene` draws it (OpenCV's filled circle reaches half a pixel beyond r)."""
    img = np.zeros((64, 64), np.uint8)
    cv2.circle(img, (32 * 4, 32 * 4), radius_px * 4, 255, -1, cv2.LINE_AA, shift=2)
    return int((img >= 128).sum())


def test_a_scene_of_discs_gives_the_discs_area(tmp_path):
    _disc_scene(tmp_path, radius_px=6)
    fit = scene_body_area(tmp_path, cell_m=2.0, frames=30)
    assert fit.frames == 30 and fit.cells == 8  # 2 x 4 cells of 80 px
    area = _drawn_area_px(6) / PX_PER_M**2
    assert area > 1.1 * math.pi * 6**2 / PX_PER_M**2
    assert fit.area_m2 == pytest.approx(area, rel=0.05)


def test_a_folder_that_is_not_a_scene_is_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([str(tmp_path)])
    assert exit_.value.code == 2
    assert capsys.readouterr().err == (f"error: {tmp_path} has no video.mp4; pass a synth folder (crowdflow synth "
                                       "writes one per scene)\n")
