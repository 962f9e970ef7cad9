"""The cells of a ground grid that its camera never sees.

A tilted camera's ground footprint is a quadrilateral (a trapezoid, the far side shrunk), and `grid`
covers its bounding box by default: the cells beyond the footprint's slanted sides hold no pixel, and
those beyond the P2G's reach of any pixel read zero velocity and zero crowd. An analysis of them is not
empty floor but no observation at all, so `out_of_view` finds them: `analyze` leaves them blank (NaN), so
that the maps show the view's edge and the peaks and the share above a danger threshold count only what
was seen, and `eval`, `train`'s loss and the output map fitted after training leave them out of Errvel's
region (the zeros there are no crowd's velocity).
"""

from __future__ import annotations

import math

import numpy as np
import xarray as xr

from crowdflow.io import names as N


REACH_CELLS = 1.5 * math.sqrt(2.0)  # cells: how far from a pixel its P2G weight reaches, at most (a diagonal)


def out_of_view(ds: xr.Dataset) -> np.ndarray | None:
    """[ny, nx] bool: the cells of a calibrated grid (fields with `image_to_ground` and the frame's size) that no
    pixel of the frame reaches: the node lies farther from the frame's ground footprint than REACH_CELLS cells,
    beyond the quadratic B-spline's support of 1.5 cells along each axis, so its P2G weight is zero; None where
    nothing is out of view, the fields are not calibrated, or the horizon lies in the frame (its ground is
    unbounded). Cells nearer the footprint hold the spread of the pixels seen, as cells at a crowd's edge do."""
    if N.ATTR_IMAGE_TO_GROUND not in ds.attrs or not {"frame_width", "frame_height"} <= set(ds.attrs):
        return None
    import shapely

    from crowdflow.flow.calibration import frame_corners, horizon_in_view
    from crowdflow.io.calibration import Calibration
    from crowdflow.io.fields import grid_of
    from crowdflow.mpm.navigation import walkable_cells

    width, height = float(ds.attrs["frame_width"]), float(ds.attrs["frame_height"])
    cal = Calibration.from_attr(ds.attrs[N.ATTR_IMAGE_TO_GROUND], where="the fields' image_to_ground")
    if not (width > 0 and height > 0) or horizon_in_view(cal, width, height):
        return None
    grid = grid_of(ds)
    footprint = shapely.Polygon(cal.to_ground(frame_corners(width, height)))
    if not footprint.is_valid or footprint.area <= 0:
        return None
    unseen = ~walkable_cells(grid, footprint.buffer(REACH_CELLS * grid.dx))
    return unseen if unseen.any() else None
