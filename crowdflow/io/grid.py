"""The Eulerian grid: a static description of nodes shared by `grid`, fields.nc and the engine.

Nodes sit at cell centres: node (j, i) is at x = x0 + (i + 0.5) dx, y = y0 + (j + 0.5) dx,
x to the right, y down (image convention). Arrays on the grid are [ny, nx] (row = y).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from crowdflow.errors import BadInput


@dataclass(frozen=True, kw_only=True)
class GridSpec:
    """A regular grid of square cells.

    Args:
        x0, y0: top-left corner of the gridded region (space units: px or m).
        dx: cell size (space units), > 0.
        nx, ny: number of cells along x and y.
    """

    x0: float
    y0: float
    dx: float
    nx: int
    ny: int

    def __post_init__(self) -> None:
        if not (self.dx > 0 and math.isfinite(self.dx)):
            raise BadInput(f"grid spacing dx={self.dx} must be a positive number")
        if self.nx < 1 or self.ny < 1:
            raise BadInput(f"grid of {self.nx} x {self.ny} cells is empty")

    @classmethod
    def covering(cls, *, x0: float, y0: float, width: float, height: float, dx: float) -> GridSpec:
        """The grid of spacing dx whose cells cover [x0, x0 + width) x [y0, y0 + height)."""
        if not (dx > 0 and math.isfinite(dx)):
            raise BadInput(f"grid spacing dx={dx} must be a positive number", "pass --dx > 0")
        if dx > max(width, height):
            raise BadInput(
                f"grid spacing dx={dx:g} is larger than the region ({width:g} x {height:g})",
                "pass a smaller --dx",
            )
        return cls(x0=x0, y0=y0, dx=dx, nx=_cells(width, dx), ny=_cells(height, dx))

    def widened(self, left: int = 0, right: int = 0, low: int = 0, high: int = 0) -> GridSpec:
        """The grid with whole cells added on each side (`low`: before y0, `high`: after the last row); its cells
        lie where the same cells of a larger grid of this one's origin and dx lie."""
        return GridSpec(x0=self.x0 - left * self.dx, y0=self.y0 - low * self.dx, dx=self.dx,
                        nx=self.nx + left + right, ny=self.ny + low + high)

    @property
    def shape(self) -> tuple[int, int]:
        """(ny, nx)."""
        return (self.ny, self.nx)

    @property
    def n_cells(self) -> int:
        return self.nx * self.ny

    def x_centres(self) -> np.ndarray:
        """[nx] x of node centres."""
        return self.x0 + (np.arange(self.nx) + 0.5) * self.dx

    def y_centres(self) -> np.ndarray:
        """[ny] y of node centres."""
        return self.y0 + (np.arange(self.ny) + 0.5) * self.dx

    def to_dict(self) -> dict:
        return {"x0": self.x0, "y0": self.y0, "dx": self.dx, "nx": self.nx, "ny": self.ny}


def _cells(extent: float, dx: float) -> int:
    """Cells of dx that cover extent: a whole number of them within rounding (7.000000000000001 / 0.5) is that
    many, not one more."""
    n = extent / dx
    return max(1, math.ceil(n - 1e-9 * max(1.0, n)))
