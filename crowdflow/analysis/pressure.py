"""Crowd pressure: local density times the local variance of velocity.

Helbing, Johansson and Al-Abideen, "Dynamics of crowd disasters: an empirical study",
Phys. Rev. E 75, 046109 (2007), doi 10.1103/PhysRevE.75.046109:

    P(r, t) = rho(r, t) Var_r(V),   Var_r(V) = < |V - <V>_r|^2 >_r,

where < . >_r is an average over the neighbourhood of r with the Gaussian weight
f(d) = exp(-d^2 / R^2). Here the average over a neighbourhood is taken on the grid, each
cell weighted by how much crowd it holds (its mass or density), so empty floor does not
dilute the variance. Units: persons m-2 x (m s-1)^2 = s-2. They found crowd turbulence,
the precursor of the Mina 2006 disaster, where P exceeded about 0.02 s-2.
"""

from __future__ import annotations

import math

import numpy as np

from crowdflow.errors import BadInput

DANGER_PRESSURE = 0.02  # s-2, onset of crowd turbulence in Helbing et al. (2007)
PRESSURE_RADIUS_M = 1.0  # m, the length R of the Gaussian neighbourhood


def gaussian_matrix(n: int, sigma_cells: float) -> np.ndarray:
    """[n, n] Gaussian weights exp(-(i - j)^2 / (2 sigma^2)) between the cells of one axis (not normalised)."""
    i = np.arange(n, dtype=np.float64)
    return np.exp(-((i[:, None] - i[None, :]) ** 2) / (2.0 * sigma_cells**2))


def local_average(values: np.ndarray, weight: np.ndarray, *, sigma_cells: float) -> tuple[np.ndarray, np.ndarray]:
    """Weighted Gaussian average over each cell's neighbourhood, separable per axis.

    Args:
        values: [..., ny, nx].
        weight: [..., ny, nx] non-negative weights (crowd mass or density per cell).
        sigma_cells: the Gaussian's standard deviation in cells.

    Returns:
        (the average, the summed weight) both [..., ny, nx]; the average is 0 where no weight is near.
    """
    ny, nx = values.shape[-2:]
    gy, gx = gaussian_matrix(ny, sigma_cells), gaussian_matrix(nx, sigma_cells)
    wsum = gy @ weight @ gx.T
    num = gy @ (weight * values) @ gx.T
    avg = np.divide(num, wsum, out=np.zeros_like(num), where=wsum > 1e-12 * max(float(wsum.max(initial=0.0)), 1e-300))
    return avg, wsum


def compute_velocity_variance(*, u: np.ndarray, v: np.ndarray, weight: np.ndarray, dx: float,
                              radius: float) -> np.ndarray:
    """Var_r(V) = <|V|^2>_r - |<V>_r|^2 over a Gaussian neighbourhood exp(-d^2 / R^2) (velocity units^2).

    Args:
        u, v: [..., ny, nx] velocity components.
        weight: [..., ny, nx] crowd weight per cell (mass or density).
        dx: cell size; radius: R, both in space units.
    """
    if not (radius > 0 and math.isfinite(radius)):
        raise BadInput(f"pressure radius {radius} must be a positive length", "pass --pressure-radius in metres, e.g. 1")
    sigma_cells = max(radius / math.sqrt(2.0) / dx, 1e-6)  # exp(-d^2/R^2) = exp(-d^2/(2 sigma^2))
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    w = np.clip(np.nan_to_num(np.asarray(weight, dtype=np.float64)), 0.0, None)
    mu, _ = local_average(u, w, sigma_cells=sigma_cells)
    mv, _ = local_average(v, w, sigma_cells=sigma_cells)
    m2, _ = local_average(u * u + v * v, w, sigma_cells=sigma_cells)
    return np.clip(m2 - mu * mu - mv * mv, 0.0, None)


def compute_crowd_pressure(*, u: np.ndarray, v: np.ndarray, density: np.ndarray, dx: float, radius: float,
                           m_per_unit: float = 1.0) -> np.ndarray:
    """Crowd pressure P = rho Var_r(V) (s-2), Helbing et al. 2007.

    Args:
        u, v: [..., ny, nx] velocity (space units s-1).
        density: [..., ny, nx] persons m-2 (also the weight of each cell in the local average).
        dx: cell size (space units).
        radius: Gaussian neighbourhood R (space units).
        m_per_unit: metres per space unit, so the variance is in m^2 s-2.
    """
    var = compute_velocity_variance(u=u, v=v, weight=density, dx=dx, radius=radius) * m_per_unit**2
    return np.asarray(density, dtype=np.float64) * var
