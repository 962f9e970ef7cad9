"""The top-down camera: metres (world, y up) to image pixels (x right, y down), and rasterising.

The world point `origin` = (x_left, y_top) lies at the image's top-left corner; one metre is
`px_per_m` pixels. Pixel (r, c) covers [c, c + 1) x [r, r + 1) in px coordinates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from crowdflow.errors import BadInput
from crowdflow.io.geometry import WorldToPixel
from crowdflow.io.trajectories import Trajectories, to_image

MAX_SIDE_PX = 4096


@dataclass(frozen=True, kw_only=True)
class View:
    """A top-down camera.

    Attributes:
        px_per_m: image scale (px per metre).
        origin: (x_left, y_top) in metres, the world point at the image's top-left corner.
        width, height: image size (px).
    """

    px_per_m: float
    origin: tuple[float, float]
    width: int
    height: int

    @classmethod
    def covering(cls, bounds: tuple[float, float, float, float], *, px_per_m: float, margin: float = 0.0) -> View:
        """The view whose image covers (xmin, ymin, xmax, ymax) metres plus a margin, even-sized."""
        if not (math.isfinite(px_per_m) and px_per_m > 0):
            raise BadInput(f"--px-per-m {px_per_m:g} must be a positive number", "pass e.g. --px-per-m 40")
        xmin, ymin, xmax, ymax = bounds
        xmin, ymin, xmax, ymax = xmin - margin, ymin - margin, xmax + margin, ymax + margin
        fw, fh = (xmax - xmin) * px_per_m, (ymax - ymin) * px_per_m  # float first: 1e308 px/m overflows an int
        if max(fw, fh) > MAX_SIDE_PX:
            raise BadInput(f"the scene would be a {fw:.4g} x {fh:.4g} px video at {px_per_m:g} px/m",
                           f"lower --px-per-m so that neither side exceeds {MAX_SIDE_PX} px")
        w, h = 2 * math.ceil(fw / 2), 2 * math.ceil(fh / 2)
        if min(w, h) < 16:
            raise BadInput(f"the scene would be a {w} x {h} px video at {px_per_m:g} px/m", "raise --px-per-m")
        return cls(px_per_m=float(px_per_m), origin=(xmin, ymax), width=w, height=h)

    @property
    def transform(self) -> WorldToPixel:
        """Metres (y up) -> this view's px (y down), the transform written beside the video."""
        return WorldToPixel.top_down(self.px_per_m, self.origin)

    def to_px(self, xy: np.ndarray) -> np.ndarray:
        """[..., 2] metres -> [..., 2] px (`transform`, written as (x - x_left) s for exact pixels)."""
        xy = np.asarray(xy, dtype=np.float64)
        return np.stack(((xy[..., 0] - self.origin[0]) * self.px_per_m,
                         (self.origin[1] - xy[..., 1]) * self.px_per_m), axis=-1)

    def trajectories(self, traj: Trajectories) -> Trajectories:
        """Trajectories in this view's pixels."""
        return to_image(traj, px_per_m=self.px_per_m, origin=self.origin)

    def rasterise(self, geom) -> np.ndarray:
        """[H, W] bool: pixels whose centre lies inside a shapely (Multi)Polygon (holes excluded)."""
        img = np.zeros((self.height, self.width), np.uint8)
        polys = getattr(geom, "geoms", [geom])
        shift = 4  # sub-pixel precision of cv2.fillPoly
        for poly in polys:
            rings = [poly.exterior, *poly.interiors]
            pts = [np.round((self.to_px(np.asarray(r.coords)) - 0.5) * (1 << shift)).astype(np.int32)
                   for r in rings]
            cv2.fillPoly(img, pts, 1, lineType=cv2.LINE_8, shift=shift)
        return img.astype(bool)

    def to_dict(self) -> dict:
        return {"px_per_m": self.px_per_m, "origin": list(self.origin), "width": self.width, "height": self.height}
