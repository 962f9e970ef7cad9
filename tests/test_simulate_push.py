"""The enclosed push of the paper's Fig. 6, measured: compression against shear resistance for
standard MPM with eps = 1 and eps = 100 and for the crowd material, and the crowd they leave
packed against the closed end."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crowdflow.sim.material_test import measure_resistance
from crowdflow.sim.run import Material, make_crowd, simulate_scene
from crowdflow.sim.scene_file import load_scene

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
