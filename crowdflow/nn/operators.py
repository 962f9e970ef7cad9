"""Finite-difference operators on grid vector fields, on any grid size.

Fields are [..., ny, nx, 2] (u, v) with spacing dx; x along the last grid axis, y along the
first (image convention). Derivatives are central inside and one-sided at the edges
(`torch.gradient`'s, written out in slices: `derivative`); the Laplacian is the 5-point stencil
f[i+1] + f[i-1] - 2 f[i] per axis (the research code's stencil lacked the 2) with zero-flux
(replicated) edges. An axis of one cell has zero derivatives.
"""

from __future__ import annotations

import torch


def partial(f: torch.Tensor, axis: str, dx: float) -> torch.Tensor:
    """d f / d x (axis 'x', the last grid axis) or d f / d y (axis 'y'), f: [..., ny, nx]."""
    return derivative(f, -1 if axis == "x" else -2, dx)


def derivative(f: torch.Tensor, dim: int, dx: float) -> torch.Tensor:
    """d f along `dim`: central inside, one-sided at the two edges (`torch.gradient`'s, edge order 1), 0 along an
    axis of one cell. Written out in slices: `torch.gradient` costs several times more on the CVAE's small grids."""
    n = f.shape[dim]
    if n < 2:
        return torch.zeros_like(f)
    first, last = f.narrow(dim, 1, 1) - f.narrow(dim, 0, 1), f.narrow(dim, n - 1, 1) - f.narrow(dim, n - 2, 1)
    inner = (f.narrow(dim, 2, n - 2) - f.narrow(dim, 0, n - 2)) / (2.0 * dx)
    return torch.cat((first / dx, inner, last / dx), dim=dim)


def laplacian_scalar(f: torch.Tensor, dx: float) -> torch.Tensor:
    """5-point Laplacian of [..., ny, nx] with replicated (zero-flux) edges."""
    xp = torch.cat((f[..., 1:], f[..., -1:]), dim=-1)
    xm = torch.cat((f[..., :1], f[..., :-1]), dim=-1)
    yp = torch.cat((f[..., 1:, :], f[..., -1:, :]), dim=-2)
    ym = torch.cat((f[..., :1, :], f[..., :-1, :]), dim=-2)
    return (xp + xm - 2.0 * f + yp + ym - 2.0 * f) / dx**2


def divergence(v: torch.Tensor, dx: float) -> torch.Tensor:
    """div v = du/dx + dv/dy: [..., ny, nx, 2] -> [..., ny, nx]."""
    return partial(v[..., 0], "x", dx) + partial(v[..., 1], "y", dx)


def grad_div(v: torch.Tensor, dx: float) -> torch.Tensor:
    """grad(div v): [..., ny, nx, 2]."""
    d = divergence(v, dx)
    return torch.stack((partial(d, "x", dx), partial(d, "y", dx)), dim=-1)


def laplacian(v: torch.Tensor, dx: float) -> torch.Tensor:
    """Vector Laplacian, per component: [..., ny, nx, 2]."""
    return torch.stack((laplacian_scalar(v[..., 0], dx), laplacian_scalar(v[..., 1], dx)), dim=-1)


def advection(v: torch.Tensor, dx: float) -> torch.Tensor:
    """(v . grad) v: [..., ny, nx, 2]."""
    u, w = v[..., 0:1], v[..., 1:2]
    ddx = torch.stack((partial(v[..., 0], "x", dx), partial(v[..., 1], "x", dx)), dim=-1)
    ddy = torch.stack((partial(v[..., 0], "y", dx), partial(v[..., 1], "y", dx)), dim=-1)
    return u * ddx + w * ddy


def toner_tu_condition(v: torch.Tensor, dx: float) -> torch.Tensor:
    """The CVAE's condition (eq. 14): (|v|^2 v, grad(div v), laplacian v, (v . grad) v).

    Args:
        v: [..., ny, nx, 2] velocity (dimensionless: divided by a velocity scale).
        dx: grid spacing in the same length unit as v's (1 for node units).

    Returns:
        [..., ny, nx, 8].
    """
    # the same terms as `grad_div`, `laplacian` and `advection`, both components at a time (the CVAE's every call)
    speed2 = (v * v).sum(-1, keepdim=True)
    ddx, ddy = derivative(v, -2, dx), derivative(v, -3, dx)  # [..., ny, nx, 2]: d(u, v)/dx, d(u, v)/dy
    div = (ddx[..., 0] + ddy[..., 1]).unsqueeze(-1)
    grad = torch.cat((derivative(div, -2, dx), derivative(div, -3, dx)), dim=-1)
    xp = torch.cat((v[..., 1:, :], v[..., -1:, :]), dim=-2)
    xm = torch.cat((v[..., :1, :], v[..., :-1, :]), dim=-2)
    yp = torch.cat((v[..., 1:, :, :], v[..., -1:, :, :]), dim=-3)
    ym = torch.cat((v[..., :1, :, :], v[..., :-1, :, :]), dim=-3)
    lap = (xp + xm - 2.0 * v + yp + ym - 2.0 * v) / dx**2
    adv = v[..., 0:1] * ddx + v[..., 1:2] * ddy
    return torch.cat((speed2 * v, grad, lap, adv), dim=-1)
