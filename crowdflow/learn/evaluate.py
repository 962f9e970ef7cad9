"""Evaluation: every predictor on every start frame of the test split, side by side.

`evaluate_predictors` rolls each (already fitted) predictor out from every start frame s of the
test split whose horizon fits in it (frames s+1 .. s+n predicted, n = horizon x fps), and pools
the squared errors (see `crowdflow.learn.metrics`) into curves over horizons, per trial.
`build_report` turns the rows into a versioned JSON-able dict (`REPORT_SCHEMA`,
`REPORT_VERSION`); `write_report` writes metrics.json, metrics.csv, curves.csv and curves.png.
`eval_stage_fn` is the cached `eval` stage; `run_eval` is what the CLI and the pipeline call.
"""

from __future__ import annotations

import csv
import json
import math
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from crowdflow.errors import BadInput, NumericalError
from crowdflow.io import names as N
from crowdflow.io.fields import grid_of
from crowdflow.cache.stage import Stage, StageResult, run_stage
from crowdflow.io.flowfile import FlowFile
from crowdflow.learn import metrics as M
from crowdflow.learn.noise import add_noise
from crowdflow.learn.predictor import Predictor

REPORT_SCHEMA = "crowdflow.eval"
REPORT_VERSION = 1
METRICS = ("errvel", "errvel_occupied", "errflow", "errflow_occupied")
METRIC_LABELS = {
    "errvel": "Errvel", "errvel_occupied": "Errvel occ.", "errflow": "Errflow", "errflow_occupied": "Errflow crowd",
}

_DURATION = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*(ms|s|sec|min)?\s*$")


def parse_duration(text: str | float, *, what: str = "--horizon") -> float:
    """`2s`, `500ms`, `1.5` (seconds), `0.5min` -> seconds (> 0); anything else a BadInput."""
    if isinstance(text, (int, float)):
        value, unit = float(text), "s"
    else:
        m = _DURATION.match(str(text))
        if not m:
            raise BadInput(f"{what} {text!r} is not a duration", "write e.g. 2s, 500ms or 1.5 (seconds)")
        value, unit = float(m.group(1)), m.group(2) or "s"
    seconds = value * {"ms": 1e-3, "s": 1.0, "sec": 1.0, "min": 60.0}[unit]
    if not (seconds > 0 and math.isfinite(seconds)):
        raise BadInput(f"{what} {text!r} must be a positive duration", "write e.g. 2s, 500ms or 1.5 (seconds)")
    return seconds


def frame_rate(fields: xr.Dataset) -> float:
    """Frames per second of the fields (attribute `fps`, else from the time axis)."""
    fps = float(fields.attrs.get(N.ATTR_FPS, 0.0) or 0.0)
    if fps > 0:
        return fps
    t = fields[N.DIM_TIME].values
    if len(t) > 1 and np.median(np.diff(t)) > 0:
        return float(1.0 / np.median(np.diff(t)))
    raise BadInput("the fields have no frame rate (attribute 'fps') and no time step", "grid them again")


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


@dataclass
class RowResult:
    """One predictor's evaluation.

    Attributes:
        name, n_params, n_input_frames, stochastic: from the predictor.
        errors: metric name -> pooled squared-error sums over every start frame.
        fit_s: seconds to fit; predict_s: seconds spent in predict; predicted_s: seconds predicted
            (starts x horizon x trials), so predict_s / predicted_s is the cost per predicted second.
    """

    name: str
    n_params: int
    n_input_frames: int
    stochastic: bool
    errors: dict[str, M.ErrorSums]
    fit_s: float = 0.0
    predict_s: float = 0.0
    predicted_s: float = 0.0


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
    from crowdflow.learn.baselines import torch_threads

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


def _add_flow_errors(row: RowResult, flow: FlowTruth, pred: np.ndarray, truth_flow) -> None:
    """Errflow sums frame by frame (a [trials, H, W, 2] prediction at a time bounds memory)."""
    true, dt, crowd = truth_flow
    for j in range(pred.shape[1]):
        every, on_crowd = M.compute_flow_sums(
            lattice=flow.lattice, predicted=pred[:, j:j + 1], truth_flow=true[j:j + 1], dt=dt[j:j + 1],
            crowd=None if crowd is None else crowd[j:j + 1])
        row.errors["errflow"].sums[:, j] += every[0][:, 0]
        row.errors["errflow"].counts[j] += every[1][0]
        row.errors["errflow_occupied"].sums[:, j] += on_crowd[0][:, 0]
        row.errors["errflow_occupied"].counts[j] += on_crowd[1][0]


# --- the report -----------------------------------------------------------------------------


def _finite_or_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def row_summary(row: RowResult) -> dict[str, Any]:
    """One row of the report: errors at the horizon (mean and best over trials) and curves."""
    out: dict[str, Any] = {
        "name": row.name, "n_params": row.n_params, "n_input_frames": row.n_input_frames,
        "stochastic": row.stochastic, "trials": int(row.errors["errvel"].sums.shape[0]),
        "fit_s": round(row.fit_s, 3),
        "s_per_predicted_s": _finite_or_none(row.predict_s / row.predicted_s) if row.predicted_s else None,
    }
    curves = {}
    for m in METRICS:
        acc = row.errors.get(m)
        if acc is None or acc.counts.sum() == 0:
            out[m] = None
            curves[m] = None
            continue
        c = acc.curve()  # [trials, T]
        out[m] = {k: _finite_or_none(v) for k, v in M.summarise_trials(c[:, -1]).items()}
        curves[m] = {"mean": [_finite_or_none(v) for v in np.nanmean(c, axis=0)],
                     "best": [_finite_or_none(v) for v in np.nanmin(c, axis=0)]}
    out["curves"] = curves
    return out


def value_at(row: dict, metric: str, horizon_s: float, horizons: Sequence[float], which: str = "mean") -> float | None:
    """A row's error at the predicted frame closest to horizon_s (from its curves)."""
    curve = (row.get("curves") or {}).get(metric)
    if not curve:
        return None
    k = int(np.argmin(np.abs(np.asarray(horizons) - horizon_s)))
    return curve[which][k]


def build_report(rows: Sequence[RowResult], *, fields: xr.Dataset, steps: int, starts: np.ndarray, trials: int,
                 cut: int, split: dict[str, Any], source: dict[str, Any], noise: str | None = None,
                 robustness: list[dict] | None = None) -> dict[str, Any]:
    """The versioned report (schema `crowdflow.eval`, version `REPORT_VERSION`)."""
    fps = frame_rate(fields)
    units = str(fields.attrs.get(N.ATTR_UNITS, "px s-1"))
    horizons = [round((k + 1) / fps, 6) for k in range(steps)]
    return {
        "schema": REPORT_SCHEMA, "schema_version": REPORT_VERSION,
        "units": {"errvel": f"({units})^2", "errflow": "(px frame-1)^2"},
        "convention": M.COMPONENT_CONVENTION + "; interior nodes, " + f"{cut} boundary cells cut off; "
                      "pooled over predicted frames 1..T, nodes and start frames; occupied = true mass or "
                      "occupancy > 0; mean and best over trials",
        "horizon_s": horizons[-1], "horizon_frames": steps, "fps": fps, "trials": trials, "boundary_cells": cut,
        "n_starts": int(len(starts)), "first_start": int(starts[0]), "last_start": int(starts[-1]),
        "split": split, "source": source, "noise": noise,
        "horizons_s": horizons,
        "rows": [row_summary(r) for r in rows],
        "robustness": robustness or [],
    }


def best_baseline(report: dict, names: Sequence[str], metric: str = "errvel") -> dict | None:
    """The row with the lowest mean error among the named rows."""
    rows = [r for r in report["rows"] if r["name"] in names and r.get(metric)]
    return min(rows, key=lambda r: r[metric]["mean"]) if rows else None


def robustness_entry(condition: str, rows: Sequence[RowResult], clean: dict) -> dict[str, Any]:
    """How much a condition (noise or dropped frames) changes each row's Errvel and Errflow."""
    base = {r["name"]: r for r in clean["rows"]}
    out = []
    for r in rows:
        s = row_summary(r)
        item: dict[str, Any] = {"name": r.name}
        for m in ("errvel", "errflow"):
            now = s[m]["mean"] if s.get(m) else None
            ref = base.get(r.name, {}).get(m)
            ref = ref["mean"] if ref else None
            item[m] = now
            item[f"{m}_change_pct"] = (100.0 * (now - ref) / ref) if (now is not None and ref) else None
        out.append(item)
    return {"condition": condition, "rows": out}


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.4g}"


def render_table(report: dict):
    """The report as a rich Table (one row per predictor; errors at the horizon, mean / best)."""
    from rich.table import Table

    u = report["units"]
    title = (f"Errvel {u['errvel']}, Errflow {u['errflow']} at {report['horizon_s']:g} s "
             f"({report['n_starts']} start frames, mean / best of {report['trials']} trials)")
    table = Table(title=title, title_justify="left")
    for col in ("predictor", "params", "inputs"):
        table.add_column(col, justify="left" if col == "predictor" else "right", no_wrap=col == "predictor")
    shown = [m for m in METRICS if any(r.get(m) for r in report["rows"])]
    for m in shown:
        table.add_column(METRIC_LABELS[m], justify="right")
    table.add_column("s / pred. s", justify="right")
    best = {m: min((r[m]["mean"] for r in report["rows"] if r.get(m) and r[m]["mean"] is not None), default=None)
            for m in shown}
    for r in report["rows"]:
        cells = [r["name"], f"{r['n_params']:,}", str(r["n_input_frames"])]
        for m in shown:
            v = r.get(m)
            if not v:
                cells.append("-")
                continue
            text = _fmt(v["mean"]) if not r["stochastic"] else f"{_fmt(v['mean'])} / {_fmt(v['best'])}"
            cells.append(f"[bold]{text}[/]" if v["mean"] is not None and v["mean"] == best[m] else text)
        cost = r["s_per_predicted_s"]
        cells.append("-" if cost is None else f"{cost:.2g}")
        table.add_row(*cells)
    return table


def render_robustness(report: dict):
    """The robustness conditions as a rich Table of % changes, or None."""
    from rich.table import Table

    if not report["robustness"]:
        return None
    table = Table(title="change against clean (Errvel / Errflow, %)", title_justify="left")
    table.add_column("condition")
    names = [r["name"] for r in report["rows"]]
    for n in names:
        table.add_column(n, justify="right")
    for cond in report["robustness"]:
        by = {r["name"]: r for r in cond["rows"]}
        cells = [cond["condition"]]
        for n in names:
            r = by.get(n)
            if r is None:
                cells.append("-")
                continue
            a, b = r["errvel_change_pct"], r["errflow_change_pct"]
            cells.append(f"{a:+.1f}" + ("" if b is None else f" / {b:+.1f}") if a is not None else "-")
        table.add_row(*cells)
    return table


def write_report(report: dict, out_dir: Path) -> dict[str, Path]:
    """metrics.json, metrics.csv (one row per predictor), curves.csv (long) and curves.png."""
    out_dir = Path(out_dir)
    paths = {k: out_dir / f for k, f in (("json", "metrics.json"), ("csv", "metrics.csv"),
                                           ("curves", "curves.csv"), ("png", "curves.png"))}
    paths["json"].write_text(json.dumps(report, indent=2, sort_keys=False) + "\n")
    with open(paths["csv"], "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["predictor", "n_params", "n_input_frames", "stochastic", "horizon_s"]
                   + [f"{m}_{k}" for m in METRICS for k in ("mean", "best")] + ["fit_s", "s_per_predicted_s"])
        for r in report["rows"]:
            w.writerow([r["name"], r["n_params"], r["n_input_frames"], r["stochastic"], report["horizon_s"]]
                       + [("" if not r.get(m) or r[m][k] is None else f"{r[m][k]:.6g}")
                          for m in METRICS for k in ("mean", "best")]
                       + [r["fit_s"], "" if r["s_per_predicted_s"] is None else f"{r['s_per_predicted_s']:.4g}"])
    with open(paths["curves"], "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["predictor", "metric", "horizon_s", "mean", "best"])
        for r in report["rows"]:
            for m, c in r["curves"].items():
                if not c:
                    continue
                for h, a, b in zip(report["horizons_s"], c["mean"], c["best"]):
                    w.writerow([r["name"], m, h, "" if a is None else f"{a:.6g}", "" if b is None else f"{b:.6g}"])
    plot_curves(report, paths["png"])
    return paths


def plot_curves(report: dict, path: Path) -> None:
    """Error against horizon per predictor (the paper's Fig. 4): Errvel and, if any, Errflow."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [m for m in ("errvel", "errvel_occupied", "errflow") if any(r["curves"].get(m) for r in report["rows"])]
    fig, axes = plt.subplots(1, len(shown), figsize=(4.6 * len(shown), 3.6), squeeze=False)
    h = report["horizons_s"]
    for ax, m in zip(axes[0], shown):
        for r in report["rows"]:
            c = r["curves"].get(m)
            if not c:
                continue
            line, = ax.plot(h, [np.nan if v is None else v for v in c["mean"]], label=r["name"])
            if r["stochastic"]:
                ax.plot(h, [np.nan if v is None else v for v in c["best"]], ls="--", color=line.get_color(), lw=0.8)
        unit = report["units"]["errflow" if m.startswith("errflow") else "errvel"]
        ax.set_xlabel("horizon (s)")
        ax.set_ylabel(f"{METRIC_LABELS[m]} {unit}")
        ax.set_yscale("log")  # rows differ by orders of magnitude (constant acceleration diverges)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"error against horizon, {report['n_starts']} start frames", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


@dataclass(frozen=True, kw_only=True)
class EvalOptions:
    """What `eval` is asked (all result-changing: they make the stage key).

    Attributes:
        horizon_s: longest horizon (s); trials: stochastic trials; seed: base seed.
        baselines: baseline names; cut: boundary cells left out; stride: every stride-th start.
        noise: noise specs, each an extra robustness condition at evaluation.
        drop_frames: fractions of training frames dropped, each an extra condition (baselines refit).
        split: (train, val, test) fractions of the fields' frames in time.
    """

    horizon_s: float = 2.0
    trials: int = 10
    seed: int = 0
    baselines: tuple[str, ...] = ()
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
        from crowdflow.learn.baselines import parse_baselines
        from crowdflow.learn.noise import parse_noise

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
    from crowdflow.learn.baselines import make_baseline
    from crowdflow.learn.noise import drop_frames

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


class TrainedModel:
    """A trained CrowdMPM variant (model.pt) as a Predictor: rolled out from one observed frame.

    Uses the training stage's own rollout (`crowdflow.learn.predict.rollout_trials`), so eval
    and `crowdflow predict` give the same fields.
    """

    n_input_frames = 1

    def __init__(self, path: Path) -> None:
        from crowdflow.learn.checkpoint import load_checkpoint

        self.path = Path(path)
        self.checkpoint = load_checkpoint(self.path)
        self.name = self.checkpoint.variant.name
        dropped = float(self.checkpoint.train_params.get("drop_frames", 0.0) or 0.0)
        if dropped > 0:  # a robustness row (paper table 2): say how it was trained
            self.name = f"{self.name} (drop {dropped:g})"
        self.stochastic = bool(self.checkpoint.variant.stochastic)
        self.n_params = int(self.checkpoint.model().n_params)

    def fit(self, train: list[xr.Dataset], val: list[xr.Dataset]) -> None:
        """Trained already (by `crowdflow train`)."""

    def predict(self, fields: xr.Dataset, start: int, times: np.ndarray, *, trials: int = 1,
                seed: int = 0) -> np.ndarray:
        from crowdflow.learn.predict import rollout_trials

        try:
            vel, _, _ = rollout_trials(self.checkpoint, fields, start, np.asarray(times, dtype=float),
                                       trials=trials, seed=seed)
        except BadInput as exc:
            if "no crowd" not in exc.message:
                raise
            vel = np.zeros((trials, len(times), fields.sizes[N.DIM_Y], fields.sizes[N.DIM_X], 2))
        return vel


def load_model(path: Path) -> Predictor:
    """A trained CrowdMPM variant from its model.pt, as a Predictor."""
    return TrainedModel(path)


def _unique_names(models: list[Predictor]) -> list[Predictor]:
    """Two models of one variant get their file's folder in the row name."""
    seen: dict[str, int] = {}
    for m in models:
        seen[m.name] = seen.get(m.name, 0) + 1
    for m in models:
        if seen[m.name] > 1 and isinstance(m, TrainedModel):
            m.name = f"{m.name} ({m.path.parent.name[:8]})"
    return models


def _eval_fn(ctx) -> dict[str, Any]:
    from crowdflow.io.fields import open_fields
    from crowdflow.io.flowfile import open_flow

    fields = open_fields(_input_path(ctx.inputs["fields"]))
    train = ctx.inputs.get("train_fields")
    train_fields = open_fields(_input_path(train)) if train is not None else None
    models = _unique_names([load_model(_input_path(m)) for m in ctx.inputs.get("models", [])])
    flow = open_flow(_input_path(ctx.inputs["flow"])) if "flow" in ctx.inputs else None
    source = {k: (str(_input_path(v)) if not isinstance(v, list) else [str(_input_path(x)) for x in v])
              for k, v in ctx.inputs.items()}
    try:
        rep = run_evaluation(fields=fields, options=EvalOptions.from_params(ctx.params), models=models,
                             train_fields=train_fields, flow=flow, source=source, report=ctx.params.get("_say"))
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
    stage = Stage(name=EVAL.name, version=EVAL.version, fn=_with_reporter(report), outputs=EVAL.outputs,
                  ignore=EVAL.ignore)
    return run_stage(stage, inputs=inputs, params=params, store=store, force=force, out=out, label=label,
                     report=report)


def _with_reporter(report):
    """The eval stage function with progress lines going to `report` (not part of the key)."""
    def fn(ctx):
        ctx.params = {**ctx.params, "_say": report}
        return _eval_fn(ctx)
    return fn


# --- for pipelines: a [[stage]] table -> options; the printed report ---------------------------

_TABLE_KEYS = ("horizon", "trials", "seed", "baselines", "boundary_cells", "stride", "noise", "drop_frames", "split")


def options_from_table(table: dict[str, Any]) -> EvalOptions:
    """EvalOptions from a pipeline's eval table (keys as the CLI's options; unknown keys are a BadInput).

    Example: `{"horizon": "2s", "trials": 10, "baselines": "all", "noise": ["gaussian:0.1"]}`.
    """
    from crowdflow.learn.baselines import parse_baselines

    unknown = sorted(set(table) - set(_TABLE_KEYS))
    if unknown:
        raise BadInput(f"unknown key(s) {', '.join(unknown)} for stage 'eval'", f"valid keys: {', '.join(_TABLE_KEYS)}")
    base = table.get("baselines", "all")
    base = ",".join(base) if isinstance(base, (list, tuple)) else base
    noise = table.get("noise", ())
    drop = table.get("drop_frames", ())
    return EvalOptions(horizon_s=parse_duration(table.get("horizon", "2s")), trials=int(table.get("trials", 10)),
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
