"""Evaluation: every predictor on every start frame of the test split, side by side.

`evaluate_predictors` rolls each (already fitted) predictor out from every start frame s of the
test split whose horizon fits in it (frames s+1 .. s+n predicted, n = horizon x fps), and pools
the squared errors (see `crowdflow.evaluate.metrics`) into curves over horizons, per trial.
`run_evaluation` fits the baselines, evaluates them beside the trained models and adds the
robustness conditions; the report itself (JSON, CSV, PNG, tables) is `crowdflow.evaluate.report`.
`EVAL` is the cached `eval` stage; `run_eval` is what the CLI and the pipeline call.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from crowdflow.cache.stage import Stage, StageResult, run_stage
from crowdflow.durations import parse_duration
from crowdflow.errors import BadInput, NumericalError
from crowdflow.io import names as N
from crowdflow.io.fields import grid_of
from crowdflow.io.flowfile import FlowFile
from crowdflow.io.framerate import frame_rate
from crowdflow.evaluate import metrics as M
from crowdflow.evaluate.baselines import DEFAULT_BASELINES
from crowdflow.evaluate.report import (METRICS, RowResult, build_report, render_robustness, render_table,
                                         robustness_entry, write_report)
from crowdflow.evaluate.noise import add_noise
from crowdflow.evaluate.predictor import Predictor
from crowdflow.evaluate.trained import load_model, unique_names

def horizon_steps(fields: xr.Dataset, horizon_s: float) -> int:
    """Number of predicted frames of a horizon in seconds (at least one)."""
    fps = frame_rate(fields)
    n = int(round(horizon_s * fps))
    if n < 1:
        raise BadInput(f"horizon {horizon_s:g} s is shorter than one frame at {fps:g} fps",
                       f"use --horizon {1.0 / fps:g}s or longer")
    return n


def start_frames(test: slice, steps: int, *, n_input_frames: int = 1, stride: int = 1) -> np.ndarray:
    """Every start frame s of the test split with frames s+1..s+steps inside it."""
    first = max(test.start, n_input_frames - 1)
    starts = np.arange(first, test.stop - steps, max(1, stride))
    if len(starts) == 0:
        raise BadInput(f"the test split (frames {test.start}..{test.stop - 1}, {test.stop - test.start} frames) "
                       f"is too short for a horizon of {steps} frames",
                       "use a shorter --horizon or a longer recording")
    return starts


@dataclass
class FlowTruth:
    """The observed flow for Errflow, aligned to the fields by frame index.

    Attributes:
        flow: the open flow.h5; index: frame index -> pair index in the flow file.
        lattice: the fields' grid on the flow's pixels.
    """

    flow: FlowFile
    index: dict[int, int]
    lattice: M.PixelLattice

    @classmethod
    def open(cls, flow: FlowFile, fields: xr.Dataset, *, cut: int) -> FlowTruth:
        lattice = M.pixel_lattice(fields, grid_of(fields), height=flow.height, width=flow.width, cut=cut)
        index = {int(f): i for i, f in enumerate(flow.frame)}
        frames = fields[N.COORD_FRAME].values
        if not any(int(f) in index for f in frames):
            raise BadInput(f"the flow {flow.path.name} shares no frame index with the fields",
                           "pass the flow.h5 the fields were gridded from")
        return cls(flow=flow, index=index, lattice=lattice)

    def frames(self, field_frames: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """True flow [T, H, W, 2] (NaN where the flow lacks a frame), dt [T], crowd mask [T, H, W] or None."""
        f = self.flow
        out = np.full((len(field_frames), f.height, f.width, 2), np.nan, dtype=np.float32)
        dt = np.full(len(field_frames), 1.0 / f.fps)
        crowd = np.zeros((len(field_frames), f.height, f.width), dtype=bool) if f.has_mask else None
        for k, fr in enumerate(field_frames):
            i = self.index.get(int(fr))
            if i is None:
                continue
            out[k] = f.read(i)
            dt[k] = float(f.dt[i])
            if crowd is not None:
                crowd[k] = f.read_mask(i)
        return out, dt, crowd


def fit_predictors(predictors: Sequence[Predictor], train: list[xr.Dataset], val: list[xr.Dataset],
                   *, report=None) -> dict[str, float]:
    """Fit each predictor on the training split; seconds per predictor."""
    seconds = {}
    for p in predictors:
        t0 = time.perf_counter()
        p.fit(train, val)
        seconds[p.name] = time.perf_counter() - t0
        if report and seconds[p.name] > 1.0:
            report(f"{'eval':<9}fitted {p.name} in {seconds[p.name]:.1f} s")
    return seconds


def _predict(p: Predictor, fields: xr.Dataset, s: int, times: np.ndarray, trials: int, seed: int) -> np.ndarray:
    pred = np.asarray(p.predict(fields, int(s), times, trials=trials, seed=seed))
    want = (trials, len(times), fields.sizes[N.DIM_Y], fields.sizes[N.DIM_X], 2)
    if pred.shape != want:
        raise NumericalError(f"{p.name} predicted shape {pred.shape} from frame {s}, expected {want}")
    if not np.isfinite(pred).all():
        raise NumericalError(f"{p.name} predicted non-finite velocities from frame {s}",
                             "the model diverged; try a smaller time step or check its training")
    return pred


def evaluate_predictors(predictors: Sequence[Predictor], *, fields: xr.Dataset, starts: np.ndarray, steps: int,
                        trials: int = 10, seed: int = 0, cut: int = M.BOUNDARY_CELLS,
                        flow: FlowTruth | None = None, noise: str | None = None,
                        observed: xr.Dataset | None = None, progress_label: str = "eval") -> list[RowResult]:
    """Roll every predictor out from every start frame and pool its errors.

    Args:
        predictors: fitted predictors (deterministic ones run one trial).
        fields: the true fields (the truth the predictions are compared with).
        starts: start frames; steps: predicted frames per rollout.
        trials: stochastic trials; seed: base seed (start s uses seed + s).
        cut: boundary cells left out.
        flow: the observed flow for Errflow, or None.
        noise: noise spec added to the observations the predictors see (never to the truth).
        observed: the observations the predictors see (default: the fields, plus noise).
    """
    from crowdflow.ui import progress

    observed = add_noise(fields, noise, seed=seed + 7919) if observed is None else observed
    rows = []
    for p in predictors:
        k = trials if p.stochastic else 1
        names = METRICS if flow is not None else METRICS[:2]
        rows.append(RowResult(name=p.name, n_params=int(p.n_params), n_input_frames=int(p.n_input_frames),
                              stochastic=bool(p.stochastic), errors={m: M.ErrorSums.empty(k, steps) for m in names}))
    t = fields[N.DIM_TIME].values
    frames = fields[N.COORD_FRAME].values
    inner = M.interior_mask(fields.sizes[N.DIM_Y], fields.sizes[N.DIM_X], cut=cut)
    from crowdflow.evaluate.baselines import torch_threads

    # One torch thread: rollouts are many small ops, and on 2 shared cores a second thread made a
    # 2 s CrowdMPM rollout 25x slower (13 s against 0.5 s).
    with progress("starts", transient=True) as bar, torch_threads(1):
        task = bar.add_task(progress_label, total=len(starts))
        for s in starts:
            sl = slice(int(s) + 1, int(s) + 1 + steps)
            times = t[sl] - t[s]
            truth = M.velocity_of(fields, sl)
            occupied = M.occupied_mask(fields, sl)
            truth_flow = flow.frames(frames[sl]) if flow is not None else None
            for p, row in zip(predictors, rows):
                k = row.errors["errvel"].sums.shape[0]
                t0 = time.perf_counter()
                pred = _predict(p, observed, int(s), times, k, seed + int(s))
                row.predict_s += time.perf_counter() - t0
                row.predicted_s += float(times[-1]) * k
                row.errors["errvel"].add(*M.compute_frame_sums(predicted=pred, truth=truth, region=inner))
                row.errors["errvel_occupied"].add(
                    *M.compute_frame_sums(predicted=pred, truth=truth, region=inner & occupied))
                if truth_flow is not None:
                    _add_flow_errors(row, flow, pred, truth_flow)
            bar.advance(task)
    return rows


FLOW_CHUNK_VALUES = 8_000_000  # predicted flow values held at once (32 MB of float32)


def _add_flow_errors(row: RowResult, flow: FlowTruth, pred: np.ndarray, truth_flow) -> None:
    """Errflow sums, a chunk of frames at a time ([trials, chunk, H, W, 2] bounds the memory)."""
    true, dt, crowd = truth_flow
    k, n = pred.shape[:2]
    step = max(1, FLOW_CHUNK_VALUES // (k * true[0].size))
    for j in range(0, n, step):
        sl = slice(j, min(n, j + step))
        every, on_crowd = M.compute_flow_sums(lattice=flow.lattice, predicted=pred[:, sl], truth_flow=true[sl],
                                              dt=dt[sl], crowd=None if crowd is None else crowd[sl])
        row.errors["errflow"].sums[:, sl] += every[0]
        row.errors["errflow"].counts[sl] += every[1]
        row.errors["errflow_occupied"].sums[:, sl] += on_crowd[0]
        row.errors["errflow_occupied"].counts[sl] += on_crowd[1]


@dataclass(frozen=True, kw_only=True)
class EvalOptions:
    """What `eval` is asked (all result-changing: they make the stage key).

    Attributes:
        horizon_s: longest horizon (s); trials: stochastic trials; seed: base seed.
        baselines: baseline names (default: all of them); cut: boundary cells left out; stride: every stride-th start.
        noise: noise specs, each an extra robustness condition at evaluation.
        drop_frames: fractions of training frames dropped, each an extra condition (baselines refit).
        split: (train, val, test) fractions of the fields' frames in time.
    """

    horizon_s: float = 2.0
    trials: int = 10
    seed: int = 0
    baselines: tuple[str, ...] = DEFAULT_BASELINES
    cut: int = M.BOUNDARY_CELLS
    stride: int = 1
    noise: tuple[str, ...] = ()
    drop_frames: tuple[float, ...] = ()
    split: tuple[float, float, float] = (0.6, 0.2, 0.2)

    def to_params(self) -> dict[str, Any]:
        """The stage parameters (JSON-able)."""
        return {"horizon_s": self.horizon_s, "trials": self.trials, "seed": self.seed,
                "baselines": list(self.baselines), "cut": self.cut, "stride": self.stride,
                "noise": list(self.noise), "drop_frames": list(self.drop_frames), "split": list(self.split)}

    @classmethod
    def from_params(cls, p: dict[str, Any]) -> EvalOptions:
        return cls(horizon_s=float(p["horizon_s"]), trials=int(p["trials"]), seed=int(p["seed"]),
                   baselines=tuple(p["baselines"]), cut=int(p["cut"]), stride=int(p["stride"]),
                   noise=tuple(p["noise"]), drop_frames=tuple(float(x) for x in p["drop_frames"]),
                   split=tuple(float(x) for x in p["split"]))

    def check(self) -> EvalOptions:
        """A BadInput for any option out of range (before anything is computed)."""
        from crowdflow.evaluate.baselines import parse_baselines
        from crowdflow.evaluate.noise import parse_noise

        if self.trials < 1:
            raise BadInput(f"--trials {self.trials} must be at least 1", "e.g. --trials 10")
        if self.stride < 1:
            raise BadInput(f"--stride {self.stride} must be at least 1", "e.g. --stride 1 (every start frame)")
        if self.cut < 0:
            raise BadInput(f"--boundary-cells {self.cut} must be >= 0", "the paper cuts 3")
        parse_baselines(",".join(self.baselines) or "none")
        for spec in self.noise:
            parse_noise(spec)
        for f in self.drop_frames:
            if not 0.0 <= f < 1.0:
                raise BadInput(f"--drop-frames {f:g} must be in [0, 1)", "e.g. --drop-frames 0.5")
        return self


# --- one evaluation run: fit, evaluate, robustness ------------------------------------------


def _span(s: slice) -> list[int]:
    return [int(s.start), int(s.stop)]


def split_for(fields: xr.Dataset, train_fields: xr.Dataset | None, fractions: tuple[float, float, float]):
    """Train and validation fields, the test frames of `fields`, and the split's description.

    Same recording: `fields` split in time. Cross-behaviour: the train / validation parts of
    `train_fields` (its own test share unused) and every frame of `fields` as the test split.
    """
    from crowdflow.learn.splits import split_frames

    n = fields.sizes[N.DIM_TIME]
    if train_fields is None:
        tr, va, te = split_frames(n, fractions)
        desc = {"kind": "time", "fractions": list(fractions), "train": _span(tr), "val": _span(va),
                "test": _span(te)}
        return [fields.isel({N.DIM_TIME: tr})], [fields.isel({N.DIM_TIME: va})], te, desc
    tr, va, _ = split_frames(train_fields.sizes[N.DIM_TIME], fractions)
    desc = {"kind": "cross", "fractions": list(fractions), "train": _span(tr), "val": _span(va),
            "test": [0, n], "train_source": str(train_fields.attrs.get(N.ATTR_SOURCE, "")),
            "test_source": str(fields.attrs.get(N.ATTR_SOURCE, ""))}
    return ([train_fields.isel({N.DIM_TIME: tr})], [train_fields.isel({N.DIM_TIME: va})], slice(0, n), desc)


def run_evaluation(*, fields: xr.Dataset, options: EvalOptions, models: Sequence[Predictor] = (),
                   train_fields: xr.Dataset | None = None, flow: FlowFile | None = None,
                   source: dict[str, Any] | None = None, report=None) -> dict[str, Any]:
    """Fit the baselines, evaluate them and the (trained) models, add the robustness conditions.

    Returns:
        the report dict (see `build_report`).
    """
    from crowdflow.evaluate.baselines import make_baseline
    from crowdflow.evaluate.noise import drop_frames

    say = report or (lambda line: None)
    train, val, test, split = split_for(fields, train_fields, options.split)
    steps = horizon_steps(fields, options.horizon_s)
    baselines = [make_baseline(n) for n in options.baselines]
    if not models and not baselines:
        raise BadInput("nothing to evaluate: no model and no baseline", "pass --model or --baselines")
    predictors = [*models, *baselines]
    need = max(p.n_input_frames for p in predictors)
    starts = start_frames(test, steps, n_input_frames=max(need, 1), stride=options.stride)
    truth = FlowTruth.open(flow, fields, cut=options.cut) if flow is not None else None
    fit_s = fit_predictors(baselines, train, val, report=say)
    say(f"{'eval':<9}{len(predictors)} predictors x {len(starts)} start frames x {steps} frames "
        f"({steps / frame_rate(fields):g} s)")
    kw = dict(fields=fields, starts=starts, steps=steps, trials=options.trials, seed=options.seed, cut=options.cut,
              flow=truth)
    rows = evaluate_predictors(predictors, **kw)
    for r in rows:
        r.fit_s = fit_s.get(r.name, 0.0)
    out = build_report(rows, fields=fields, steps=steps, starts=starts, trials=options.trials, cut=options.cut,
                       split=split, source=source or {})
    for spec in options.noise:
        noisy = evaluate_predictors(predictors, noise=spec, progress_label=f"noise {spec}", **kw)
        out["robustness"].append(robustness_entry(f"noise {spec}", noisy, out))
    for frac in options.drop_frames:
        refit = [make_baseline(n) for n in options.baselines]
        fit_predictors(refit, [drop_frames(d, frac, seed=options.seed) for d in train], val)
        dropped = evaluate_predictors(refit, progress_label=f"drop {frac:g}", **kw)
        out["robustness"].append(robustness_entry(f"drop-frames {frac:g} (training)", dropped, out))
    return out


# --- the cached `eval` stage ----------------------------------------------------------------

EVAL_FILES = ("metrics.json", "metrics.csv", "curves.csv", "curves.png")


def _input_path(value: Any) -> Path:
    """A stage input as a file path: a Path as is, a cache Entry as its primary output."""
    from crowdflow.cache.store import Entry

    if isinstance(value, Entry):
        for name in ("fields.nc", "truth.nc"):  # grid's and synth's fields, where the entry has them
            if (value.path / name).is_file():
                return value.path / name
        return value.path / value.manifest["primary"]
    return Path(value)


def _eval_fn(ctx, report=None) -> dict[str, Any]:
    """The stage function: read the inputs, evaluate, write the report files (report: status lines)."""
    from crowdflow.io.fields import open_fields
    from crowdflow.io.flowfile import open_flow

    fields = open_fields(_input_path(ctx.inputs["fields"]))
    train = ctx.inputs.get("train_fields")
    train_fields = open_fields(_input_path(train)) if train is not None else None
    models = unique_names([load_model(_input_path(m)) for m in ctx.inputs.get("models", [])])
    flow = open_flow(_input_path(ctx.inputs["flow"])) if "flow" in ctx.inputs else None
    source = {k: (str(_input_path(v)) if not isinstance(v, list) else [str(_input_path(x)) for x in v])
              for k, v in ctx.inputs.items()}
    try:
        rep = run_evaluation(fields=fields, options=EvalOptions.from_params(ctx.params), models=models,
                             train_fields=train_fields, flow=flow, source=source, report=report)
    finally:
        if flow is not None:
            flow.close()
    write_report(rep, ctx.out_dir)
    return {"rows": {r["name"]: (r["errvel"] or {}).get("mean") for r in rep["rows"]},
            "horizon_s": rep["horizon_s"], "n_starts": rep["n_starts"]}


EVAL = Stage(name="eval", version=1, fn=_eval_fn, outputs=EVAL_FILES)


def run_eval(*, fields: Path | Any, options: EvalOptions, store, flow: Path | Any | None = None,
             models: Sequence[Path | Any] = (), train_fields: Path | Any | None = None, force: bool = False,
             out: Path | None = None, label: str = "", report=None) -> StageResult:
    """Run `eval` through the cache (what the CLI and the pipeline call).

    Args:
        fields: the fields to evaluate on (a fields.nc path or a cache Entry of grid / synth).
        options: what to evaluate (horizon, trials, baselines, robustness conditions).
        store: the cache; flow: flow.h5 (path or extract Entry) for Errflow, or None.
        models: trained models (model.pt paths or train Entries), each a row.
        train_fields: fields to fit the baselines on (cross-behaviour), or None (same recording).
        out: also place metrics.json here.
    """
    from crowdflow.cache.stage import Artifact, FileInput
    from crowdflow.cache.store import Entry

    def wrap(v):
        return Artifact(v) if isinstance(v, Entry) else FileInput(Path(v))

    options.check()
    inputs: dict[str, Any] = {"fields": wrap(fields)}
    if flow is not None:
        inputs["flow"] = wrap(flow)
    if models:
        inputs["models"] = [wrap(m) for m in models]
    if train_fields is not None:
        inputs["train_fields"] = wrap(train_fields)
    if not label:
        label = fields.manifest.get("label", "") if isinstance(fields, Entry) else Path(fields).name
    params = options.to_params()
    stage = dataclasses.replace(EVAL, fn=functools.partial(_eval_fn, report=report))  # same name, version: same key
    return run_stage(stage, inputs=inputs, params=params, store=store, force=force, out=out, label=label,
                     report=report)


# --- for pipelines: a [[stage]] table -> options; the printed report ---------------------------

_TABLE_KEYS = ("horizon", "trials", "seed", "baselines", "boundary_cells", "stride", "noise", "drop_frames", "split")


def options_from_table(table: dict[str, Any]) -> EvalOptions:
    """EvalOptions from a pipeline's eval table (keys as the CLI's options; unknown keys are a BadInput).

    Example: `{"horizon": "2s", "trials": 10, "baselines": "all", "noise": ["gaussian:0.1"]}`.
    """
    from crowdflow.evaluate.baselines import parse_baselines

    unknown = sorted(set(table) - set(_TABLE_KEYS))
    if unknown:
        raise BadInput(f"unknown key(s) {', '.join(unknown)} for stage 'eval'", f"valid keys: {', '.join(_TABLE_KEYS)}")
    base = table.get("baselines", "all")
    base = ",".join(base) if isinstance(base, (list, tuple)) else base
    noise = table.get("noise", ())
    drop = table.get("drop_frames", ())
    return EvalOptions(horizon_s=parse_duration(table.get("horizon", "2s"), what="horizon"), trials=int(table.get("trials", 10)),
                       seed=int(table.get("seed", 0)), baselines=tuple(parse_baselines(base)),
                       cut=int(table.get("boundary_cells", M.BOUNDARY_CELLS)), stride=int(table.get("stride", 1)),
                       noise=tuple([noise] if isinstance(noise, str) else noise),
                       drop_frames=tuple(float(x) for x in ([drop] if isinstance(drop, (int, float)) else drop)),
                       split=tuple(float(x) for x in table.get("split", (0.6, 0.2, 0.2)))).check()


def print_report(result: StageResult) -> dict[str, Any]:
    """Print an eval artifact's table (and robustness table); returns the report."""
    from crowdflow.ui import console

    report = json.loads(result.primary.read_text())
    console.print(render_table(report))
    rob = render_robustness(report)
    if rob is not None:
        console.print(rob)
    return report
