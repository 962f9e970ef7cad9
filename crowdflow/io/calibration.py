"""Ground-plane calibration of a camera: a 3 x 3 homography from image pixels to metres.

An image point (x right, y down, px of the original video) maps to the ground (metres, in the
frame of the points or scene the user gives) by

    [X, Y, W]^T = H [x, y, 1]^T,   ground = (X / W, Y / W).

Two ways to get H: a scale for a top-down camera (`from_scale`: metres from the frame's bottom-left
corner, x right and y up, as a floor plan and `crowdflow datasets add --px-per-m` place a scene), or
four or more image-to-ground point pairs (`from_points`, least squares via OpenCV's findHomography;
the ground frame is the points'). The points file is a CSV a user writes by hand:

    u_px,v_px,x_m,y_m
    102,388,0,0
    611,379,8,0
    ...

A calibration JSON (`{"image_to_ground": [9 numbers, row-major]}`, or `{"px_per_m": 40}` with an
optional `"origin_px": [x, y]`, the image point of the ground origin, y up from it; or a video's
`{"world_to_px": [6 numbers]}`) is read as well. Before grid stage version 3 a `px_per_m` ground
ran y down from `origin_px`. The matrix is kept in fields.nc as the attribute `image_to_ground`
(9 numbers, row-major).
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from crowdflow.errors import BadInput, require_file
from crowdflow.limits import PX_PER_M_RANGE as CROWD_PX_PER_M
from crowdflow.limits import SCALE_RANGE

POINTS_HEADER = ("u_px", "v_px", "x_m", "y_m")
MIN_POINTS = 4
COLLINEAR_RATIO = 1e-3  # smaller / larger spread of a point set below which it is a line


@dataclass(frozen=True)
class Calibration:
    """Image (px) -> ground (m) homography.

    Attributes:
        matrix: [3, 3] float64, ground ~ matrix @ (x, y, 1).
        kind: `scale` (top-down camera), `points` (fitted homography), `camera` (a video's world_to_px) or
            `matrix` (a matrix as given).
        rms_m: root-mean-square ground error of the fitted points (m); 0 for a scale.
        n_points: number of point pairs fitted (0 for a scale).
    """

    matrix: np.ndarray
    kind: str = "points"
    rms_m: float = 0.0
    n_points: int = 0

    def __post_init__(self) -> None:
        m = np.asarray(self.matrix, dtype=np.float64)
        if m.shape != (3, 3) or not np.isfinite(m).all():
            raise BadInput("the image-to-ground matrix is not a 3 x 3 matrix of finite numbers",
                           "give 9 finite numbers of an invertible homography, or fit one from points")
        with np.errstate(over="ignore", under="ignore", invalid="ignore"):  # an overflowing one is said below
            det = np.linalg.det(m)
        if not math.isfinite(det):
            raise BadInput(f"the image-to-ground matrix {m.ravel().tolist()} is out of range (its determinant "
                           "overflows): it maps one pixel onto more ground than there is",
                           "check its numbers (a top-down camera sees tens to hundreds of px per metre)")
        if abs(det) < 1e-300:
            raise BadInput(f"the image-to-ground matrix {m.ravel().tolist()} is singular (determinant 0): it maps "
                           "the image onto a line or a point, not onto the ground",
                           "fit it from four or more non-collinear point pairs (a CSV of u_px,v_px,x_m,y_m)")
        object.__setattr__(self, "matrix", m / (m[2, 2] if abs(m[2, 2]) > 1e-12 else 1.0))

    @classmethod
    def from_scale(cls, px_per_m: float, *, height_px: float,
                   origin_px: tuple[float, float] | None = None) -> Calibration:
        """A top-down camera: x_m = (x - ox) / s, y_m = (oy - y) / s, y up as on a floor plan.

        The ground origin is the image point origin_px, by default the frame's bottom-left corner
        (0, height_px): the frame covers x 0..W / s and y 0..H / s, where `crowdflow datasets add
        --px-per-m` puts a scene's metres too (`io.geometry.WorldToPixel.top_down`)."""
        if isinstance(px_per_m, bool):
            px_per_m = float("nan")
        try:
            s = float(px_per_m)
        except (TypeError, ValueError):
            s = float("nan")
        if not (math.isfinite(s) and s > 0):
            raise BadInput(f"--px-per-m {px_per_m!r} must be a positive number", "give pixels per metre, e.g. 40")
        if not SCALE_RANGE[0] <= s <= SCALE_RANGE[1]:
            raise BadInput(f"--px-per-m {s:g} is out of range: a camera sees {SCALE_RANGE[0]:g} to "
                           f"{SCALE_RANGE[1]:g} px per metre", "give pixels per metre, e.g. 40")
        ox, oy = (0.0, float(height_px)) if origin_px is None else origin_px
        return cls(np.array([[1 / s, 0, -ox / s], [0, -1 / s, oy / s], [0, 0, 1.0]]), kind="scale")

    @classmethod
    def from_points(cls, image_px: np.ndarray, ground_m: np.ndarray, *, where: str = "the points") -> Calibration:
        """Fit H to N >= 4 pairs: image_px [N, 2] (px), ground_m [N, 2] (m)."""
        img = np.asarray(image_px, dtype=np.float64).reshape(-1, 2)
        gnd = np.asarray(ground_m, dtype=np.float64).reshape(-1, 2)
        fix = "give at least 4 image-to-ground pairs that span an area (no three of four on one line)"
        if len(img) != len(gnd) or len(img) < MIN_POINTS:
            raise BadInput(f"{where}: {min(len(img), len(gnd))} point pair(s), a homography needs {MIN_POINTS}", fix)
        if not (np.isfinite(img).all() and np.isfinite(gnd).all()):
            raise BadInput(f"{where}: a coordinate is not a finite number", fix)
        for name, pts in (("image", img), ("ground", gnd)):
            if _degenerate(pts):
                raise BadInput(f"{where}: the {name} points are collinear or repeated", fix)
        h = _fit_homography(img, gnd)
        if h is None:
            raise BadInput(f"{where}: no homography fits these points (degenerate configuration)", fix)
        check_points_agree(img, gnd, where=where)
        cal = cls(h, kind="points", n_points=len(img))
        rms = float(np.sqrt(np.mean(np.sum((cal.to_ground(img) - gnd) ** 2, axis=1))))
        return cls(cal.matrix, kind="points", rms_m=rms, n_points=len(img))

    def to_ground(self, xy: np.ndarray) -> np.ndarray:
        """[..., 2] image px -> [..., 2] ground m."""
        return _apply(self.matrix, xy)

    def to_image(self, xy: np.ndarray) -> np.ndarray:
        """[..., 2] ground m -> [..., 2] image px."""
        return _apply(np.linalg.inv(self.matrix), xy)

    def w(self, xy: np.ndarray) -> np.ndarray:
        """[...] the homogeneous coordinate of image points (one sign on the ground side of the horizon)."""
        xy = np.asarray(xy, dtype=np.float64)
        return self.matrix[2, 0] * xy[..., 0] + self.matrix[2, 1] * xy[..., 1] + self.matrix[2, 2]

    def pixel_area(self, xy: np.ndarray) -> np.ndarray:
        """[...] ground area (m^2) of one square pixel at image points xy: |det dG/dx| = |det H| / w^3."""
        return np.abs(np.linalg.det(self.matrix) / self.w(xy) ** 3)

    def to_attr(self) -> list[float]:
        """The 9 numbers (row-major) of the `image_to_ground` attribute."""
        return [float(v) for v in self.matrix.ravel()]

    @classmethod
    def from_attr(cls, value: Any, *, where: str) -> Calibration:
        try:
            m = np.asarray(value, dtype=np.float64).reshape(3, 3)
        except (TypeError, ValueError):
            raise BadInput(f"{where}: image_to_ground = {value!r} is not 9 numbers",
                           'write {"image_to_ground": [9 numbers, row-major]}') from None
        return cls(m, kind="matrix")

    def mirrors(self, frame_width: float, frame_height: float) -> bool:
        """Whether the ground frame is the image's mirror image (det dG/dp < 0 at the frame's centre): a
        floor plan's x right, y up seen by a camera's x right, y down. Maps draw such a ground y up."""
        x, y = 0.5 * float(frame_width), 0.5 * float(frame_height)
        return bool(np.linalg.det(self.matrix) * self.w(np.array([x, y])) < 0)  # det dG/dp = det(H) / w^3

    def describe(self) -> str:
        if self.kind == "scale":
            return f"top-down scale {1 / self.matrix[0, 0]:g} px/m"
        if self.kind == "points":
            return f"homography from {self.n_points} points, rms {self.rms_m:.3g} m"
        if self.kind == "camera":
            return f"the video's camera (world_to_px), {self.affine_px_per_m:g} px/m"
        return "homography"

    @property
    def affine_px_per_m(self) -> float:
        """px per metre of an affine calibration: 1 / sqrt(|det|) of its linear part (m per px squared)."""
        return float(1.0 / math.sqrt(abs(np.linalg.det(self.matrix[:2, :2]))))


def _fit_homography(img: np.ndarray, gnd: np.ndarray) -> np.ndarray | None:
    """[3, 3] least-squares H of the pairs img [N, 2] px -> gnd [N, 2] m (OpenCV), or None where none fits."""
    import cv2

    # fitted about the ground points' mean: survey or UTM coordinates (x 356000 m) made the translation dwarf
    # the rest of H, and a good square failed the degeneracy test
    centre = gnd.mean(axis=0)
    h, _ = cv2.findHomography(img, gnd - centre, 0)
    if h is None or not np.isfinite(h).all() or abs(np.linalg.det(h)) < 1e-12 * np.abs(h).max() ** 3:
        return None
    return np.array([[1.0, 0.0, centre[0]], [0.0, 1.0, centre[1]], [0.0, 0.0, 1.0]]) @ h


CONSENSUS_PX = 8.0  # px: RANSAC's inlier distance in the image, a few clicks' error
MISPLACED_PX = 25.0  # px: a pair this far off the fits in the image (and ...
MISPLACED_RATIO = 6.0  # ... this many times the others' median off the fit without it) is a typing or clicking slip
BENT_RATIO = 3.0  # ... and still this many times the others' median off the fit of all the pairs


def _image_offsets(fit_img: np.ndarray, fit_gnd: np.ndarray, img: np.ndarray, gnd: np.ndarray) -> np.ndarray:
    """[N] px from each image point to where the least-squares ground -> image fit of the pairs (fit_img, fit_gnd)
    puts its ground point (NaN where none fits)."""
    import cv2

    centre = fit_gnd.mean(axis=0)
    h, _ = cv2.findHomography(fit_gnd - centre, fit_img, 0)
    if h is None:
        return np.full(len(img), np.nan)
    with np.errstate(all="ignore"):
        return np.hypot(*(_apply(h, gnd - centre) - img).T)


def check_points_agree(img: np.ndarray, gnd: np.ndarray, *, where: str) -> None:
    """BadInput naming a pair that the others place far from it, from 6 pairs on: one mistyped or misclicked pair
    bends a least-squares homography over the whole view, and the fit spreads its error over all the points, so
    that its rms alone does not say which. A pair is blamed only where three say so, in the image (where a
    click's error is the same everywhere; in metres a far pair's would be larger): OpenCV's RANSAC fit of
    ground -> image leaves it out of its consensus; the least-squares fit of the others leaves it MISPLACED_PX and
    MISPLACED_RATIO x their median off; and the fit of all the pairs still leaves it MISPLACED_PX and BENT_RATIO x
    the others' median off. RANSAC alone blamed sound pairs: its models go exactly through 4 pairs, so with noisy
    clicks one pair is left out and extrapolated far. Measured on 300 sets of 6-11 random pairs per case, tilted
    views of 768 x 576, 1920 x 1080 and 3840 x 2160 px: none refused with 2, 3 or 5 px click errors, nor at
    1080p with radial lens distortion k1 = -0.05 or -0.1 (3 at -0.2, a lens no homography fits); a slip of 1-5 m
    in one coordinate caught in 170-189 of 300 with 2-3 px clicks (77-88 with 5 px). Pairs [N, 2] px and m."""
    import cv2

    n = len(img)
    if n < MIN_POINTS + 2:  # with five, four fit exactly and the fifth may be the one that is right
        return
    centre = gnd.mean(axis=0)
    h, inlier = cv2.findHomography(gnd - centre, img, cv2.RANSAC, CONSENSUS_PX, maxIters=2000, confidence=0.999)
    if h is None or inlier is None:
        return
    inlier = inlier.ravel().astype(bool)
    if inlier.all() or inlier.sum() < max(MIN_POINTS + 1, n - 2):  # no consensus of nearly all the others
        return
    bent = _image_offsets(img, gnd, img, gnd)
    worst = int(np.argmax(np.where(inlier, -1.0, np.nan_to_num(bent))))
    keep = np.arange(n) != worst
    off = _image_offsets(img[keep], gnd[keep], img, gnd)
    if not (np.isfinite(bent).all() and np.isfinite(off).all()):
        return
    typical = float(np.median(off[keep]))
    if (off[worst] > MISPLACED_PX and off[worst] > MISPLACED_RATIO * typical and bent[worst] > MISPLACED_PX
            and bent[worst] > BENT_RATIO * float(np.median(bent[keep]))):
        u, v = (f"{c:g}" for c in img[worst])
        x, y = (f"{c:g}" for c in gnd[worst])
        raise BadInput(f"{where}: pair {worst + 1} ({u},{v} px -> {x},{y} m) lies {off[worst]:.0f} px from where "
                       f"the other {n - 1} pairs put it (they fit within {typical:.2g} px, median)",
                       "check its numbers (a typing slip, or the wrong spot clicked), or delete that line")


def _apply(m: np.ndarray, xy: np.ndarray) -> np.ndarray:
    xy = np.asarray(xy, dtype=np.float64)
    x, y = xy[..., 0], xy[..., 1]
    w = m[2, 0] * x + m[2, 1] * y + m[2, 2]
    return np.stack(((m[0, 0] * x + m[0, 1] * y + m[0, 2]) / w, (m[1, 0] * x + m[1, 1] * y + m[1, 2]) / w), -1)


def _degenerate(pts: np.ndarray) -> bool:
    """True where the points lie on one line (or coincide), or 4 points have 3 on one line."""
    c = pts - pts.mean(axis=0)
    s = np.linalg.svd(c, compute_uv=False)
    if s[0] <= 1e-12 or s[1] / s[0] < COLLINEAR_RATIO:
        return True
    if len(pts) == MIN_POINTS:  # four points fix H exactly only in general position
        scale = s[0] ** 2
        for k in range(4):
            a, b, d = (pts[j] for j in range(4) if j != k)
            cross = (b[0] - a[0]) * (d[1] - a[1]) - (b[1] - a[1]) * (d[0] - a[0])
            if abs(cross) < COLLINEAR_RATIO * scale:
                return True
    return False


def read_points(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A points CSV (header u_px,v_px,x_m,y_m; `#` comments) -> (image [N, 2] px, ground [N, 2] m)."""
    path = Path(path)
    fix = f"write a CSV with the header {','.join(POINTS_HEADER)} and one image-to-ground pair per line"
    data = path.read_bytes()
    if b"\x00" in data[:4096]:  # a video, an image: no text file holds NUL bytes
        raise BadInput(f"{path} is a binary file, not a points CSV or calibration JSON", fix)
    try:
        text = data.decode("utf-8-sig")  # a spreadsheet's "CSV UTF-8" starts with a byte-order mark
    except UnicodeDecodeError:  # a spreadsheet's older "CSV" (cp1252, Latin-1): the numbers read the same
        text = data.decode("latin-1")
    # (line number in the file, text) of the lines that are neither blank nor `#` comments
    lines = [(k, r) for k, r in enumerate(text.splitlines(), start=1) if r.strip() and not r.lstrip().startswith("#")]
    reader = [(k, row) for (k, _), row in zip(lines, csv.reader([r for _, r in lines]))]
    if not reader or tuple(c.strip() for c in reader[0][1]) != POINTS_HEADER:
        raise BadInput(f"{path}: the first line must be the header {','.join(POINTS_HEADER)}", fix)
    vals = []
    for i, r in reader[1:]:
        try:
            if len(r) != 4:
                raise ValueError
            vals.append([float(c) for c in r])
        except ValueError:
            raise BadInput(f"{path}: line {i} ({','.join(r)}) is not four numbers", fix) from None
    a = np.asarray(vals, dtype=np.float64).reshape(-1, 4)
    return a[:, :2], a[:, 2:]


# image_to_ground, or px_per_m (and origin_px), or world_to_px (a video's transform file, `io.geometry`); the last
# three are what `write_calibration` writes beside the matrix
def calibration_from(path: Path | None, px_per_m: float | None, *, height_px: float,
                     width_px: float | None = None, camera=None) -> Calibration | None:
    """The ground calibration of a grid run: the file's (`read_calibration`), else the top-down scale's
    (`Calibration.from_scale`), else None (pixels); height_px, width_px: the video's frame size.

    camera: the `WorldToPixel` a flow carries (a synth or `datasets add` video's): a scale given for such a flow
    grids on the camera's own ground (the scene's metres, where its geometry lies), not one whose origin is the
    frame's corner, and a scale other than the camera's is refused."""
    if path is not None and px_per_m is not None:
        raise BadInput("both a calibration file and px_per_m were given", "give one of them")
    if path is not None:
        cal = read_calibration(Path(path), height_px=height_px, width_px=width_px)
        if width_px is not None:
            check_person_scale(cal, width_px, height_px, where=str(path))
            if camera is not None:
                check_agrees_with_camera(cal, camera_calibration(camera), width_px, height_px, where=str(path))
        return cal
    if px_per_m is None:
        return None
    if camera is not None:
        own = camera.px_per_m
        if not math.isclose(float(px_per_m), own, rel_tol=1e-6):
            raise BadInput(f"--px-per-m {px_per_m:g} contradicts the camera the flow carries ({own:g} px/m, the "
                           "world_to_px of its video)", f"pass --px-per-m {own:.10g}, or drop it to grid in pixels")
        return camera_calibration(camera)
    return Calibration.from_scale(px_per_m, height_px=height_px)


def check_person_scale(cal: Calibration, width_px: float, height_px: float, *, where: str) -> None:
    """BadInput where a calibration file's scale (px per m) is no camera's view of a crowd anywhere in the frame:
    ground coordinates in cm or mm under the x_m, y_m header (0.2 px per "m", cells a tenth of a pixel), or in km.
    Such a unit scales every pixel alike, so the test is the largest scale of a 9 x 9 sample of pixels against the
    low end and the smallest against the high end: a level street camera, whose horizon crosses the frame, keeps
    its near pixels' scale and passes."""
    u, v = np.meshgrid(np.linspace(0.5, width_px - 0.5, 9), np.linspace(0.5, height_px - 0.5, 9))
    p = np.stack((u.ravel(), v.ravel()), axis=-1)
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):  # pixels at the horizon
        g0, gx, gy = cal.to_ground(p), cal.to_ground(p + [1.0, 0.0]), cal.to_ground(p + [0.0, 1.0])
        (ax, ay), (bx, by) = (gx - g0).T, (gy - g0).T
        scale = 1.0 / np.sqrt(np.abs(ax * by - ay * bx))  # px per m: 1 / sqrt(the pixel's m^2)
    scale = scale[np.isfinite(scale) & (scale > 0)]
    lo, hi = CROWD_PX_PER_M  # a person 0.4 px (a drone's far view) to 4,000 px across
    if scale.size and (scale.max() < lo or scale.min() > hi):
        small = scale.max() < lo
        shown = scale.max() if small else scale.min()
        raise BadInput(f"{where} makes {'at most' if small else 'at least'} {shown:.3g} px per metre anywhere in the "
                       f"frame, outside the {lo:g}-{hi:g} of a camera that sees people (ground coordinates in "
                       f"{'cm or mm' if small else 'km'}?)", "write the ground coordinates in metres")


CAMERA_AGREEMENT = 0.02  # of the frame's ground diagonal: a user's surveyed points against the camera's metres


def check_agrees_with_camera(cal: Calibration, camera: Calibration, width_px: float, height_px: float, *,
                             where: str) -> None:
    """BadInput where a calibration file puts the frame's corners (px) elsewhere on the ground than the camera the
    flow carries does, by more than CAMERA_AGREEMENT of the frame's ground diagonal (m): the camera is the video's
    own (synth, `datasets add`), so a file that contradicts it gridded every speed at another scale, exit 0."""
    corners = np.array([[0.0, 0.0], [width_px, 0.0], [width_px, height_px], [0.0, height_px]])
    own, theirs = camera.to_ground(corners), cal.to_ground(corners)
    diagonal = float(np.hypot(*(own[2] - own[0])))
    off = np.hypot(*(theirs - own).T)
    k = int(np.argmax(off))
    if not off[k] <= CAMERA_AGREEMENT * diagonal:  # NaN (a corner beyond the horizon) fails too
        u, v = corners[k]
        raise BadInput(f"{where} contradicts the camera the flow carries (the world_to_px of its video): it puts "
                       f"pixel ({u:g}, {v:g}) at ({theirs[k][0]:.3g}, {theirs[k][1]:.3g}) m, the camera at "
                       f"({own[k][0]:.3g}, {own[k][1]:.3g}) m", "drop --calibration: the flow grids on its "
                       f"camera's metres with --px-per-m {camera.affine_px_per_m:.10g}")


def camera_calibration(camera) -> Calibration:
    """The ground of a video's `WorldToPixel` (metres -> px, affine) as a calibration (px -> metres)."""
    a, b, d, e, xo, yo = camera.matrix
    return Calibration(np.linalg.inv(np.array([[a, b, xo], [d, e, yo], [0.0, 0.0, 1.0]])), kind="camera")


JSON_KEYS = ("image_to_ground", "px_per_m", "origin_px", "world_to_px", "kind", "rms_m", "n_points")
_JSON_FIX = 'write {"image_to_ground": [9 numbers, row-major]} or {"px_per_m": 40}'


def read_calibration(path: Path, *, height_px: float, width_px: float | None = None) -> Calibration:
    """A calibration from a points CSV or a JSON holding `image_to_ground` or `px_per_m` (height_px: the video's
    frame height, where a scale's ground origin is by default); with width_px too, a CSV's image points must
    mostly lie in the frame (`check_points_in_frame`)."""
    path = require_file(path, "calibration file", "give a points CSV (u_px,v_px,x_m,y_m) or a JSON")
    if path.suffix.lower() != ".json":
        img, gnd = read_points(path)
        if width_px is not None:
            check_points_in_frame(img, width_px, height_px, where=str(path), gnd=gnd)
        return Calibration.from_points(img, gnd, where=str(path))
    try:
        data = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as exc:
        raise BadInput(f"{path} is not JSON ({exc})", _JSON_FIX) from None
    if not isinstance(data, dict):
        raise BadInput(f"{path} is not a JSON object of calibration keys", _JSON_FIX)
    unknown = sorted(set(data) - set(JSON_KEYS))
    if unknown:
        raise BadInput(f"{path}: unknown key {unknown[0]!r}", f"the keys are {', '.join(JSON_KEYS[:4])}")
    given = [k for k in ("image_to_ground", "px_per_m", "world_to_px") if k in data]
    if len(given) > 1:
        raise BadInput(f"{path} gives both {given[0]} and {given[1]}", "give one of them")
    if "origin_px" in data and "px_per_m" not in data:
        raise BadInput(f"{path}: origin_px goes with px_per_m, not with {given[0] if given else 'nothing'}",
                       "drop origin_px (a matrix places the ground itself)")
    if "world_to_px" in data:  # the affine ground (m) -> px a synth or `datasets add` wrote beside a video
        from crowdflow.io.geometry import WorldToPixel

        return camera_calibration(WorldToPixel.from_attr(data["world_to_px"], where=str(path)))
    if "image_to_ground" in data:
        value = data["image_to_ground"]
        if isinstance(value, list) and len(value) == 3 and all(isinstance(r, list) and len(r) == 3 for r in value):
            value = [v for r in value for v in r]  # the 3 x 3 rows a numpy user writes: the same row-major nine
        return Calibration.from_attr(_numbers(value, 9, "image_to_ground", path), where=str(path))
    if "px_per_m" in data:
        (s,) = _numbers([data["px_per_m"]], 1, "px_per_m", path)
        if not s > 0:
            raise BadInput(f"{path}: px_per_m = {s:g} is not a positive number", _JSON_FIX)
        if not SCALE_RANGE[0] <= s <= SCALE_RANGE[1]:
            raise BadInput(f"{path}: px_per_m = {s:g} is out of range: a camera sees {SCALE_RANGE[0]:g} to "
                           f"{SCALE_RANGE[1]:g} px per metre", _JSON_FIX)
        origin = data.get("origin_px")
        origin = None if origin is None else tuple(_numbers(origin, 2, "origin_px", path))
        return Calibration.from_scale(s, height_px=height_px, origin_px=origin)
    raise BadInput(f"{path} holds none of image_to_ground, px_per_m, world_to_px", _JSON_FIX)


FRAME_MARGIN = 0.05  # of the frame's size: image points this far beyond its edge still count as in it
MIN_POINT_SPREAD = 0.1  # of the frame's width and height: image points spread over less of both fit no view


def check_points_in_frame(img: np.ndarray, width: float, height: float, *, where: str,
                          gnd: np.ndarray | None = None) -> None:
    """BadInput where half or more of the image points [N, 2] (px) lie outside the frame (beyond FRAME_MARGIN):
    they were measured on another image (another resolution, a crop), and the homography would be of it; where
    four or more spread over under MIN_POINT_SPREAD of the frame both ways while their ground points `gnd` [N, 2]
    (m) span more than they do: the metres in the pixel columns; or where one lies far outside the frame."""
    img = np.asarray(img, dtype=np.float64).reshape(-1, 2)
    mx, my = FRAME_MARGIN * width, FRAME_MARGIN * height
    inside = ((img[:, 0] >= -mx) & (img[:, 0] <= width + mx) & (img[:, 1] >= -my) & (img[:, 1] <= height + my))
    if len(img) and inside.mean() <= 0.5:
        raise BadInput(f"{where}: {int((~inside).sum())} of {len(img)} image points lie outside the {width:g} x "
                       f"{height:g} px frame (u {img[:, 0].min():g}..{img[:, 0].max():g}, v {img[:, 1].min():g}.."
                       f"{img[:, 1].max():g} px)", "give the points in px of this video (measured on a frame of "
                                                   "another size? scale them to it)")
    span = np.ptp(img, axis=0) if len(img) else np.zeros(2)
    ground = np.ptp(np.asarray(gnd, dtype=np.float64).reshape(-1, 2), axis=0) if gnd is not None else span
    if len(img) >= 4 and span[0] < MIN_POINT_SPREAD * width and span[1] < MIN_POINT_SPREAD * height \
            and ground.max() > span.max():  # more "metres" than pixels: the columns swapped (a corner patch is not)
        raise BadInput(f"{where}: the image points span only {span[0]:g} x {span[1]:g} px of the {width:g} x "
                       f"{height:g} px frame: the homography would stretch that patch over the whole view (the "
                       "metres in the pixel columns?)", "put the pixels first (u_px,v_px,x_m,y_m), points spread "
                                                       "over the frame")
    far = ((img[:, 0] < -width) | (img[:, 0] > 2 * width) | (img[:, 1] < -height) | (img[:, 1] > 2 * height))
    if far.any():  # a point no camera shows: a typo or another unit, and it would dominate the fit
        k = int(np.flatnonzero(far)[0])
        raise BadInput(f"{where}: the image point ({img[k, 0]:g}, {img[k, 1]:g}) px lies far outside the "
                       f"{width:g} x {height:g} px frame", "check that point: image points are pixels of this video")


def _numbers(value: Any, n: int, key: str, path: Path) -> list[float]:
    """value as n finite numbers (JSON numbers, not true / false or strings), else a BadInput naming the key."""
    ok = (isinstance(value, list) and len(value) == n
          and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value))
    if not ok:
        what = "a positive number" if n == 1 else f"{n} finite numbers"
        what += " [x_px, y_px]" if key == "origin_px" else ""
        shown = value[0] if n == 1 and isinstance(value, list) and len(value) == 1 else value
        raise BadInput(f"{path}: {key} = {json.dumps(shown)} is not {what}", _JSON_FIX)
    return [float(v) for v in value]


def write_calibration(path: Path, cal: Calibration) -> Path:
    """The calibration as JSON (`image_to_ground`, row-major) for reuse with another video."""
    Path(path).write_text(json.dumps({"image_to_ground": cal.to_attr(), "kind": cal.kind, "rms_m": cal.rms_m,
                                      "n_points": cal.n_points}, indent=1) + "\n")
    return Path(path)
