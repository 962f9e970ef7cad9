"""Speed against error of the predictors: time per predicted second against Errvel.

The scenes are the datasets with trajectories (the embedded `demo` and the Juelich
`bottleneck`): their true fields are P2G of the people's own velocities (central differences
over +-1 frame) on a grid of `DX_M` over the walkable area, in metres, so no rendering or flow
is needed and the error is against ground truth. Each scene is split 60 / 20 / 20 % in time
and every predictor (the baselines, and any trained model.pt on that grid) is evaluated at the
dataset's horizon through `crowdflow.evaluate.run`, one row per predictor and scene.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from crowdflow.errors import BadInput, require_file
from crowdflow.io.fields import make_fields
from crowdflow.io.grid import GridSpec

DX_M = 0.5
SCENES = ("demo", "bottleneck")
# the full bench trains every CrowdMPM variant of the ablation ladder on each scene's own training
# split (wall time bounded: a short training, so a row measures the variant's cost and an early error)
VARIANT_TRAIN_S = 45.0
VARIANT_EPOCHS = 8
VARIANT_STRIDE = 10  # every 10th test start: a learned rollout costs the most per start
VARIANT_TRIALS = 3


@dataclass(frozen=True, kw_only=True)
class ModelBenchOptions:
    """Attributes:
        quick: fewer start frames, a cheaper SimVP and fluid search, the demo scene only.
        scenes: dataset names; stride: every stride-th start frame; trials: stochastic trials.
        models: trained model.pt files to add as rows (on a scene whose grid they match); models_cached: they are
            the cache's, not the user's --model (a model of another grid is said as `cached model KEY skipped`).
        variants: train each variant of the ablation ladder (fluid ... full) on the scene's training
            split for `VARIANT_TRAIN_S` and give it a row (None: in the full bench only), scored on
            every `VARIANT_STRIDE`-th test start with `VARIANT_TRIALS` trials; variant_dir: their
            model.pt files (None: a temporary folder).
    """

    quick: bool = False
    scenes: tuple[str, ...] = SCENES
    stride: int = 1
    trials: int = 10
    models: tuple[Path, ...] = ()
    models_cached: bool = False
    variants: bool | None = None  # train each CrowdMPM variant as a row (None: in the full bench)
    variant_dir: Path | None = None  # where their model.pt files go (None: a temporary folder)


def trajectory_fields(name: str, *, dx: float = DX_M) -> xr.Dataset:
    """The true fields of a trajectory dataset: P2G of the people's velocities, metres (eq. 2)."""
    from crowdflow.datasets import require_dataset
    from crowdflow.io.trajectories import read_trajectories
    from crowdflow.io.geometry import parse_lines
    from crowdflow.synth.truth import people_fields

    ds = require_dataset(name)
    if ds.kind != "trajectories" or not ds.trajectories:
        raise BadInput(f"dataset '{name}' has no trajectories to take true fields from",
                       f"bench a trajectory dataset: {', '.join(SCENES)}")
    tr = read_trajectories(ds.file_path(ds.trajectories), fps=ds.traj_fps, unit=ds.unit, frame_step=1)
    geom = ds.geometry_text()
    x0, y0, x1, y1 = parse_lines(geom).bounds() if geom else tr.bounds()
    grid = GridSpec.covering(x0=x0, y0=y0, width=x1 - x0, height=y1 - y0, dx=dx)
    first, last = tr.frame_range
    n = last - first + 1
    u, v, m = (np.zeros((n, grid.ny, grid.nx), np.float32) for _ in range(3))
    order = np.argsort(tr.frame, kind="stable")
    bounds = np.searchsorted(tr.frame[order], np.arange(first, last + 2))
    for k in range(n):  # one P2G per frame (vectorised over its people)
        rows = order[bounds[k]:bounds[k + 1]]
        u[k], v[k], m[k] = people_fields(np.stack((tr.x[rows], tr.y[rows]), -1),
                                         np.stack((tr.vx[rows], tr.vy[rows]), -1), grid)
    return make_fields(grid=grid, time=np.arange(n) / tr.fps, frame=np.arange(first, last + 1), fps=tr.fps,
                       space_units="m", u=u, v=v, mass=m, source=f"{name} trajectories",
                       attrs={"particle_radius_m": 0.2, "horizon_s": float(ds.horizon)})


def quick_baselines():
    """The baselines, with a SimVP budget and a fluid search small enough for `--quick`."""
    from crowdflow.evaluate.baselines import ConstantAcceleration, Fluid, MeanField, Persistence
    from crowdflow.evaluate.simvp import SimVP, SimVPConfig

    fluid = Fluid(radius=0.2)
    fluid.EPS_FACTORS = (0.1, 1.0, 10.0)
    fluid.VAL_STARTS = 2
    return [Persistence(), ConstantAcceleration(), MeanField(), fluid,
            SimVP(SimVPConfig(channels=8, hidden=32, epochs=4, max_seconds=4.0))]


BENCH_SIMVP_S = 300.0  # the full bench's SimVP fit at most this long: at load 8-10 its 40 epochs took 628 s of 2012


def full_baselines():
    """The baselines as eval fits them, SimVP's fit bounded to `BENCH_SIMVP_S` (its fit_s is in its row)."""
    from crowdflow.evaluate.baselines import ConstantAcceleration, Fluid, MeanField, Persistence
    from crowdflow.evaluate.simvp import SimVP, SimVPConfig

    return [Persistence(), ConstantAcceleration(), MeanField(), Fluid(radius=0.2),
            SimVP(SimVPConfig(max_seconds=BENCH_SIMVP_S))]


def check_models(paths: list[Path]) -> None:
    """BadInput for a given --model that is no trained model.pt (missing, a folder, another file),
    before any benchmark starts: a row it cannot give is an error, not a skipped scene."""
    from crowdflow.learn.checkpoint import load_checkpoint

    for p in paths:
        load_checkpoint(require_file(p, "--model file", "pass a model.pt written by `crowdflow train`"))


def _models_on(fields: xr.Dataset, paths: tuple[Path, ...], *, scene: str = "", report=None,
               cached: bool = False) -> list:
    """The trained models of `paths` that were trained on this scene's grid; each other one is said to be left out
    (it was dropped without a word: a table of the baselines alone, exit 0). `cached`: the paths are the cache's
    trained models, which the user never passed: said as `cached model KEY skipped`, one line per reason, not as a
    --model of theirs."""
    from crowdflow.io.fields import grid_of
    from crowdflow.learn.checkpoint import same_grid
    from crowdflow.evaluate.trained import TrainedModel

    out, skipped = [], {}
    here = grid_of(fields)
    own = str(fields.attrs.get("space_units", "px"))
    for p in paths:
        m = TrainedModel(p)
        if same_grid(m.checkpoint.grid, here):
            m.name = model_row_name(m.name, Path(p))
            out.append(m)
        else:
            skipped.setdefault(_off_grid(m.checkpoint, here, own), []).append(Path(p))
    if report:
        _say_skipped(skipped, scene, report, cached=cached)
    return out


def _say_skipped(skipped: dict[str, list[Path]], scene: str, report, *, cached: bool) -> None:
    """One line per user's --model left out; the cache's models, which the user never named, by key, one line per
    reason (ten cached models of one video were ten lines of `--model /long/cache/path`)."""
    for why, left in skipped.items():
        if cached:
            keys = ", ".join(_cache_key(p) for p in left)
            report(f"{'bench':<9}cached model{'s' * (len(left) > 1)} {keys} [yellow]skipped[/] on {scene}: {why}")
        else:
            for p in left:
                report(f"{'bench':<9}[yellow]left out[/] --model {p} on {scene}: {why}")


def _cache_key(path: Path) -> str:
    """A cached model.pt by its entry's key, first 8 digits (as its row is named); another file by its path."""
    return path.parent.name[:8] if path.name == "model.pt" else str(path)


def _off_grid(ck, here: GridSpec, own: str) -> str:
    """Why a model trained on grid `ck.grid` is no row on a scene's grid `here` (in `own` units), and what to bench.

    A model trained on px fields is not matched to a scene in metres even where its grid, at the checkpoint's
    px per m, is the scene's (the demo's 20 px cells at 40 px/m are its 0.5 m): its mass is crowd pixels of a video,
    the scene's one per person; its image y axis points down; its velocity scale, radius and walls are in px. Its
    video gridded in metres (grid --px-per-m) trains a model that is.
    """
    g, units = ck.grid, ck.scales.space_units
    why = (f"trained on a {g.nx} x {g.ny} grid of {g.dx:g} {units} cells, the scene's is {here.nx} x {here.ny} "
           f"of {here.dx:g} {own}")
    ppm = ck.px_per_m
    if units == "px" and own == "m" and ppm and (g.nx, g.ny) == (here.nx, here.ny) and \
            abs(g.dx / ppm - here.dx) <= 1e-6 * here.dx:
        return (f"{why} (its {g.dx:g} px cells are {here.dx:g} m at {ppm:g} px per m, but it learned a video's px "
                f"fields, crowd-pixel mass and y down, not metres: grid the video in metres, --px-per-m {ppm:g} "
                f"--dx {here.dx:g}, and train on that)")
    return f"{why} (bench a model trained on it)"


def model_row_name(variant: str, path: Path) -> str:
    """A trained model's row: `CrowdMPM <variant> (<file>)`, as the ladder's rows, apart from the untrained `fluid`
    baseline's; a cache entry's model.pt by its key's first 8 digits."""
    return f"CrowdMPM {variant} ({path.parent.name[:8] if path.stem == 'model' else path.stem})"


def train_variants(name: str, train: list[xr.Dataset], val: list[xr.Dataset], folder: Path, *,
                   report=None) -> tuple[list, dict[str, float]]:
    """Every variant of the ablation ladder trained on the scene's training split, as predictors
    named `CrowdMPM <variant>`, and the training seconds of each."""
    from crowdflow.evaluate.select import LADDER
    from crowdflow.evaluate.trained import TrainedModel
    from crowdflow.learn.checkpoint import save_checkpoint
    from crowdflow.learn.data import series_from_fields
    from crowdflow.learn.scene import dataset_scene
    from crowdflow.learn.train import TrainOptions, train as fit
    from crowdflow.learn.variants import load_variant

    scene = dataset_scene(name, train[0])
    tr = [series_from_fields(ds, label=f"{name} train") for ds in train]
    va = [series_from_fields(ds, label=f"{name} val") for ds in val]
    models, seconds = [], {}
    for v in LADDER:
        path = Path(folder) / f"{name}-{v}.pt"
        opts = TrainOptions(epochs=VARIANT_EPOCHS, time_budget_s=VARIANT_TRAIN_S, radius=float(
            train[0].attrs.get("particle_radius_m", 0.2)), dataset=name, scene=scene, threads=1)
        t0 = time.perf_counter()
        save_checkpoint(fit(load_variant(v), tr, va, opts=opts, out_path=path), path)
        m = TrainedModel(path)
        m.name = f"CrowdMPM {v}"
        seconds[m.name] = time.perf_counter() - t0
        if report:
            report(f"{'bench':<9}trained {m.name} on {name} in {seconds[m.name]:.0f} s")
        models.append(m)
    return models, seconds


def _rows_of(results, name: str, starts, steps: int, fields, fit_s: dict, trials: int) -> list[dict[str, Any]]:
    from crowdflow.evaluate.report import row_summary
    from crowdflow.io.framerate import frame_rate

    out = []
    for r in results:
        r.fit_s = fit_s.get(r.name, 0.0)
        s = row_summary(r)
        out.append({"group": "models", "scene": name, "name": r.name,
                    "config": {"n_params": r.n_params, "n_input_frames": r.n_input_frames, "dx_m": DX_M,
                               "horizon_s": round(steps / frame_rate(fields), 6), "starts": int(len(starts)),
                               "trials": trials},
                    "cost": s["s_per_predicted_s"], "cost_unit": "s per predicted s",
                    "error": (s["errvel"] or {}).get("mean"), "error_unit": "Errvel (m s-1)^2",
                    "error_occupied": (s["errvel_occupied"] or {}).get("mean"), "fit_s": s["fit_s"]})
    return out


def bench_scene(name: str, opts: ModelBenchOptions, *, report=None) -> list[dict[str, Any]]:
    """Rows (speed, error) of every predictor on one scene."""
    import tempfile

    from crowdflow.evaluate.run import evaluate_predictors, fit_predictors, horizon_steps, split_for, start_frames

    fields = trajectory_fields(name)
    train, val, test, _ = split_for(fields, None, (0.6, 0.2, 0.2))
    horizon = float(fields.attrs["horizon_s"])
    steps = horizon_steps(fields, horizon)
    baselines = quick_baselines() if opts.quick else full_baselines()
    fit_s = fit_predictors(baselines, train, val, report=report)
    predictors = [*_models_on(fields, opts.models, scene=name, report=report, cached=opts.models_cached),
                  *baselines]
    stride = max(opts.stride, 10 if opts.quick else 1)
    trials = 2 if opts.quick else opts.trials
    starts = start_frames(test, steps, n_input_frames=max(p.n_input_frames for p in predictors), stride=stride)
    t0 = time.perf_counter()
    rows = evaluate_predictors(predictors, fields=fields, starts=starts, steps=steps,
                               trials=trials, progress_label=f"bench {name}")
    out = _rows_of(rows, name, starts, steps, fields, fit_s, trials)
    if report:
        report(f"{'bench':<9}models on {name}: {len(rows)} predictors x {len(starts)} starts "
               f"in {time.perf_counter() - t0:.1f} s")
    if opts.variants if opts.variants is not None else not opts.quick:
        from crowdflow.limits import torch_threads

        with tempfile.TemporaryDirectory(prefix="crowdflow-bench-variants-") as tmp, torch_threads(1):
            folder = Path(opts.variant_dir or tmp)
            folder.mkdir(parents=True, exist_ok=True)
            variants, train_s = train_variants(name, train, val, folder, report=report)
            vstarts = start_frames(test, steps, n_input_frames=max(p.n_input_frames for p in variants),
                                   stride=max(stride, VARIANT_STRIDE))
            t0 = time.perf_counter()
            vrows = evaluate_predictors(variants, fields=fields, starts=vstarts, steps=steps,
                                        trials=min(trials, VARIANT_TRIALS), progress_label=f"bench {name} variants")
            out += _rows_of(vrows, name, vstarts, steps, fields, train_s, min(trials, VARIANT_TRIALS))
        if report:
            report(f"{'bench':<9}variants on {name}: {len(vrows)} x {len(vstarts)} starts "
                   f"in {time.perf_counter() - t0:.1f} s")
    return out


def bench_models(opts: ModelBenchOptions, *, report=None) -> list[dict[str, Any]]:
    """Model rows for every scene (the bottleneck only in quick mode); a missing dataset is skipped."""
    scenes = ("demo",) if opts.quick and opts.scenes == SCENES else opts.scenes
    rows = []
    for name in scenes:
        try:
            rows.extend(bench_scene(name, opts, report=report))
        except BadInput as exc:
            if report:
                report(f"{'bench':<9}[yellow]skipped[/] models on {name}: {exc.line()}")
    return rows
