"""How a crowd material resists compression and shear: the measurement behind the enclosed push.

A block of people on a hexagonal lattice (no walls, no body forces) is given one affine velocity
field of strain rate a, either a uniaxial compression v = (-a (x - xc), 0) or a simple shear
v = (a (y - yc), 0), with the matching APIC affine velocity C. After `duration` seconds of the
engine's material terms alone, the resisted fraction of the imposed motion over the block's
interior is

    R = 1 - <v(T), v(0)> / <v(0), v(0)>     (mass-weighted over people away from the edges)

0 when the material lets the motion go on, 1 when it has stopped it, > 1 when it pushed back.
APIC carries affine fields exactly, so the grid itself resists neither mode: R is the material's.
The paper's Fig. 6 claim in numbers: standard MPM's eps = 1 barely resists compression, eps = 100
resists it; the crowd material resists compression and lets people slide (R_compress >> R_shear).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from crowdflow.mpm.cfl import stable_dt, substeps
from crowdflow.mpm.grid import GridSpec
from crowdflow.mpm.params import MaterialParams
from crowdflow.mpm.scene import Scene
from crowdflow.mpm.state import ParticleState
from crowdflow.mpm.step import step_full
from crowdflow.sim.spawn import hex_lattice

MODES = ("compression", "shear", "slide")


@dataclass(frozen=True, kw_only=True)
class Resistance:
    """R for each mode and their ratio R_compression / R_shear."""

    compression: float
    shear: float

    @property
    def ratio(self) -> float:
        return self.compression / self.shear if abs(self.shear) > 1e-12 else math.inf


def lattice_block(*, density: float, size: float, seed: int = 0) -> np.ndarray:
    """[N, 2] people at `density` (persons m-2) on a slightly jittered hexagonal lattice in a square."""
    spacing = math.sqrt(2.0 / (math.sqrt(3.0) * density))
    pts = hex_lattice((0.0, 0.0, size, size), spacing)
    pts = pts[(pts[:, 0] <= size) & (pts[:, 1] <= size)]
    rng = np.random.default_rng(seed)
    return pts + rng.uniform(-0.05, 0.05, pts.shape) * spacing


def resisted_fraction(params: MaterialParams, mode: str, *, radius: float = 0.2, density: float = 6.0,
                      size: float = 6.0, rate: float = 0.5, duration: float = 0.5, dx: float = 0.25,
                      seed: int = 0) -> float:
    """R of one mode (see the module docstring)."""
    x = torch.as_tensor(lattice_block(density=density, size=size, seed=seed), dtype=torch.float64)
    c = size / 2
    rel = x - c
    if mode == "compression":
        v0 = torch.stack((-rate * rel[:, 0], torch.zeros_like(rel[:, 0])), -1)
        grad = torch.tensor([[-rate, 0.0], [0.0, 0.0]], dtype=torch.float64)
    elif mode == "shear":
        v0 = torch.stack((rate * rel[:, 1], torch.zeros_like(rel[:, 1])), -1)
        grad = torch.tensor([[0.0, rate], [0.0, 0.0]], dtype=torch.float64)
    elif mode == "slide":  # two layers sliding past each other at +-rate * size / 4 (not affine)
        u = rate * size / 4 * torch.sign(rel[:, 1])
        v0 = torch.stack((u, torch.zeros_like(u)), -1)
        grad = torch.zeros((2, 2), dtype=torch.float64)
    else:
        raise ValueError(f"mode {mode!r} not in {MODES}")
    state = ParticleState.create(x, v0, radius=radius, dtype=torch.float64)
    state = state.replace(C=grad.expand(state.n, 2, 2).clone())
    margin = 4 * dx
    grid = GridSpec.covering(x0=-margin, y0=-margin, width=size + 2 * margin, height=size + 2 * margin, dx=dx)
    scene = Scene.build(grid, dtype=torch.float64)
    p = params.replace(eps=torch.as_tensor(params.eps, dtype=torch.float64),
                       k=torch.as_tensor(params.k, dtype=torch.float64),
                       r_a=torch.as_tensor(params.r_a, dtype=torch.float64),
                       r_b=torch.as_tensor(params.r_b, dtype=torch.float64))
    with torch.no_grad():
        n = substeps(duration, stable_dt(state, scene, p))
        for _ in range(n):
            state, _ = step_full(state, scene, p, duration / n)
    inner = (rel.abs().max(dim=-1).values < size / 4)
    m = state.mass[inner].unsqueeze(-1)
    num = (m * state.v[inner] * v0[inner]).sum()
    den = (m * v0[inner] * v0[inner]).sum()
    return float(1.0 - num / den)


def measure_resistance(params: MaterialParams, **kw) -> Resistance:
    """R_compression and R_shear of a material."""
    return Resistance(compression=resisted_fraction(params, "compression", **kw),
                      shear=resisted_fraction(params, "shear", **kw))
