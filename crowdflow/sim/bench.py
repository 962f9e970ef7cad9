"""Steps per second of what-if runs on the demo-like bottleneck at 75, 1e3, 1e4 people.

The geometry is scaled about its origin by sqrt(N / N_scene) so the density stays the scene's
(~5 persons m-2 in the room): the engine is timed at the crowd it is made for, not at 300
persons m-2. Only the stepping is timed (CFL substeps, event forces, the engine's step), not
the recording of frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from shapely import affinity

from crowdflow.sim.run import Material, make_crowd, simulate_scene
from crowdflow.sim.scene_file import SceneConfig, Spawn, load_scene


@dataclass(frozen=True, kw_only=True)
class BenchResult:
    people: int
    threads: int
    steps: int
    seconds: float
    cells: int
    left: int

    @property
    def ms_per_step(self) -> float:
        return 1e3 * self.seconds / self.steps

    @property
    def steps_per_s(self) -> float:
        return self.steps / self.seconds


def scaled_scene(cfg: SceneConfig, people: int) -> SceneConfig:
    """The scene with every length scaled by sqrt(people / its spawn count), at the same density."""
    n0 = sum(s.people or 0 for s in cfg.spawn) or people
    f = math.sqrt(people / n0)

    def sc(g):
        return affinity.scale(g, xfact=f, yfact=f, origin=(0, 0))
    spawn = tuple(Spawn(area=sc(s.area), people=people if len(cfg.spawn) == 1 else s.people, density=s.density,
                        velocity=s.velocity) for s in cfg.spawn)
    geometry = cfg.geometry.mapped(sc, scale=f).replace(centre=cfg.geometry.centre)
    return cfg.replace(geometry=geometry, spawn=spawn)


def bench_bottleneck(people: int, *, seconds: float = 2.0, threads: int = 1, scene: str = "bottleneck",
                     seed: int = 0) -> BenchResult:
    """Time `seconds` of simulated time of the scaled bottleneck with `people` people."""
    torch.set_num_threads(threads)
    cfg = scaled_scene(load_scene(scene), people)
    mat = Material.from_values(cfg.material)
    crowd = make_crowd(cfg, duration=seconds, rng=np.random.default_rng(seed))
    rec, grid = simulate_scene(cfg, mat.params(cfg.radius), duration=seconds, fps=cfg.fps, crowd=crowd)
    return BenchResult(people=crowd.state.n, threads=threads, steps=rec.steps, seconds=rec.seconds,
                       cells=grid.n_cells, left=int(np.isfinite(rec.left_time).sum()))


def main() -> None:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--people", type=int, nargs="+", default=[75, 1000, 10000])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--seconds", type=float, default=2.0)
    args = ap.parse_args()
    for n in args.people:
        for th in args.threads:
            r = bench_bottleneck(n, seconds=args.seconds, threads=th)
            print(f"N={r.people:>6} threads={th} cells={r.cells:>6} steps={r.steps:>4} "
                  f"(dt {args.seconds / r.steps * 1e3:.1f} ms) {r.ms_per_step:8.3f} ms/step {r.steps_per_s:8.1f} "
                  f"steps/s, {r.seconds / args.seconds:.3f} s per simulated s")


if __name__ == "__main__":
    main()
