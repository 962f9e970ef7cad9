"""Differential quantities of a velocity field on a regular grid: divergence, curl, speed.

Central differences in the interior and second-order one-sided differences at the edges
(`numpy.gradient`, edge_order=2), so every linear field (uniform, solid rotation, radial
expansion) is differentiated exactly, edges included. Arrays are [..., ny, nx] with x to the
right and y down (the grid convention of `crowdflow.io.grid`); velocities in space units per
second and dx in space units give rates in s-1.

Because y points down, the curl w = dv/dx - du/dy is positive for a rotation that is clockwise
on the screen (counter-clockwise in the usual y-up frame).
"""

from __future__ import annotations

import numpy as np

from crowdflow.errors import BadInput


def _gradients(f: np.ndarray, dx: float) -> tuple[np.ndarray, np.ndarray]:
    """(d f / d y, d f / d x) of [..., ny, nx] values on a grid of spacing dx."""
    if f.shape[-1] < 3 or f.shape[-2] < 3:
        raise BadInput(f"a grid of {f.shape[-1]} x {f.shape[-2]} cells is too small for derivatives",
                       "grid with at least 3 x 3 cells (a smaller --dx)")
    dfdy, dfdx = np.gradient(np.asarray(f, dtype=np.float64), dx, axis=(-2, -1), edge_order=2)
    return dfdy, dfdx


def compute_divergence(*, u: np.ndarray, v: np.ndarray, dx: float) -> np.ndarray:
    """div v = du/dx + dv/dy (s-1): positive where the crowd spreads out, negative where it compresses.

    Args:
        u, v: [..., ny, nx] velocity components (space units s-1).
        dx: cell size (space units).
    """
    return _gradients(u, dx)[1] + _gradients(v, dx)[0]


def compute_curl(*, u: np.ndarray, v: np.ndarray, dx: float) -> np.ndarray:
    """The scalar curl (vorticity) w = dv/dx - du/dy (s-1); 2 omega for a solid rotation at rate omega.

    Args:
        u, v: [..., ny, nx] velocity components (space units s-1).
        dx: cell size (space units).
    """
    return _gradients(v, dx)[1] - _gradients(u, dx)[0]


def compute_speed(*, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """|v| = sqrt(u^2 + v^2) (space units s-1)."""
    return np.hypot(np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64))
