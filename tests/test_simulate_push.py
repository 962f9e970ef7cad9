"""The enclosed push of the paper's Fig. 6, measured: compression against shear resistance for
standard MPM with eps = 1 and eps = 100 and for the crowd material, and the crowd they leave
packed against the closed end."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from crowdflow.io.grid import GridSpec
from crowdflow.mpm.params import MaterialParams
from crowdflow.mpm.rollout import advance
from crowdflow.mpm.scene import Scene
from crowdflow.mpm.state import ParticleState
from crowdflow.sim.spawn import hex_lattice
from crowdflow.sim.run import Material, make_crowd, simulate_scene
from crowdflow.sim.scene_file import load_scene

# How a crowd material resists compression and shear: the measurement behind the enclosed push.
#
# A block of people on a hexagonal lattice (no walls, no body forces) is given one affine velocity
# field of strain rate a, either a uniaxial compression v = (-a (x - xc), 0) or a simple shear
# v = (a (y - yc), 0), with the matching APIC affine velocity C. After `duration` seconds of the
# engine's material terms alone, the resisted fraction of the imposed motion over the block's
# interior is
#
#     R = 1 - <v(T), v(0)> / <v(0), v(0)>     (mass-weighted over people away from the edges)
#
# 0 when the material lets the motion go on, 1 when it has stopped it, > 1 when it pushed back.
# APIC carries affine fields exactly, so the grid itself resists neither mode: R is the material's.
# The paper's Fig. 6 claim in numbers: standard MPM's eps = 1 barely resists compression, eps = 100
# resists it; the crowd material resists compression and lets people slide (R_compress >> R_shear).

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
        state = advance(state, scene, p, duration).state  # the engine's loop, as simulate runs it
    inner = (rel.abs().max(dim=-1).values < size / 4)
    m = state.mass[inner].unsqueeze(-1)
    num = (m * state.v[inner] * v0[inner]).sum()
    den = (m * v0[inner] * v0[inner]).sum()
    return float(1.0 - num / den)


def measure_resistance(params: MaterialParams, **kw) -> Resistance:
    """R_compression and R_shear of a material."""
    return Resistance(compression=resisted_fraction(params, "compression", **kw),
                      shear=resisted_fraction(params, "shear", **kw))


MATERIALS = {"mpm-eps1": dict(eps=1.0, k=0.0), "mpm-eps100": dict(eps=100.0, k=0.0),
             "crowd": dict(eps=1.0, k=1.0)}


@pytest.fixture(autouse=True)
def _one_thread(one_torch_thread):
    """One torch thread (fastest for a few hundred people), restored afterwards."""


@pytest.fixture(scope="module")
def resistance():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    cfg = load_scene("enclosed-push")
    out = {name: measure_resistance(Material.from_values(vals).params(cfg.radius)) for name, vals in MATERIALS.items()}
    torch.set_num_threads(n)
    return out


def test_standard_mpm_has_no_shear_resistance_and_eps_sets_its_compression_resistance(resistance):
    soft, stiff = resistance["mpm-eps1"], resistance["mpm-eps100"]
    assert abs(soft.shear) < 1e-9 and abs(stiff.shear) < 1e-9  # a weakly compressible fluid: no shear stress
    assert abs(soft.compression) < 0.05  # eps = 1: the push goes on almost unresisted in 0.5 s
    assert stiff.compression > 0.3


def test_crowd_material_resists_compression_and_lets_people_slide(resistance):
    crowd = resistance["crowd"]
    assert crowd.compression > 0.3
    assert crowd.ratio > 5.0  # compression dominance (eq. 11)
    assert 0 < crowd.shear < 0.2 * crowd.compression


def test_pushed_into_the_closed_end_only_the_crowd_material_keeps_a_human_density():
    cfg = load_scene("enclosed-push").replace(fps=5.0)
    peak = {}
    for name, vals in MATERIALS.items():
        mat = Material.from_values({**cfg.material, **vals})
        crowd = make_crowd(cfg, duration=cfg.duration, rng=np.random.default_rng(0))
        rec, _ = simulate_scene(cfg, mat.params(cfg.radius), duration=cfg.duration, fps=cfg.fps, crowd=crowd)
        assert int(rec.alive[-1].sum()) == crowd.state.n  # all entered, nobody lost
        peak[name] = float(np.asarray(rec.density).max())
    # standard MPM's J-based stress does not see people piling up inside a cell: both collapse
    assert peak["mpm-eps1"] > 20 and peak["mpm-eps100"] > 20
    assert peak["crowd"] < 15 and peak["crowd"] < 0.5 * peak["mpm-eps100"]
