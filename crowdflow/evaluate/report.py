"""The evaluation report: rows of pooled errors -> a versioned dict, tables, JSON, CSV, PNG.

`RowResult` holds one predictor's pooled squared-error sums (see `crowdflow.evaluate.metrics`);
`build_report` turns rows into the report (schema `REPORT_SCHEMA`, version `REPORT_VERSION`: a
change of its keys bumps the version); `render_table` / `render_robustness` print it;
`write_report` writes metrics.json, metrics.csv, curves.csv and curves.png (paper Fig. 4).
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from crowdflow.io import names as N
from crowdflow.io.framerate import frame_rate
from crowdflow.evaluate import metrics as M

REPORT_SCHEMA = "crowdflow.eval"
REPORT_VERSION = 3  # 3: the `danger` entry (crowdflow.analysis.danger)
REPORT_HORIZONS_S = (0.5, 1.0, 2.0, 4.0)  # Errvel shown at these horizons (those the run reaches) and at its longest
METRICS = ("errvel", "errvel_occupied", "errflow", "errflow_occupied")
METRIC_LABELS = {
    "errvel": "Errvel", "errvel_occupied": "occupied", "errflow": "Errflow", "errflow_occupied": "crowd px",
}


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


def report_horizons(horizons: Sequence[float]) -> list[float]:
    """The horizons a table shows: `REPORT_HORIZONS_S` up to the longest evaluated, and the longest."""
    top = horizons[-1]
    fps_step = horizons[0]
    out = [h for h in REPORT_HORIZONS_S if h <= top + 1e-9 and h >= fps_step - 1e-9]
    if not out or abs(out[-1] - top) > 0.5 * fps_step:
        out.append(top)
    return out


def errvel_at(row: dict, horizons: Sequence[float], shown: Sequence[float]) -> dict[str, dict[str, float | None]]:
    """{metric: {"0.5": mean Errvel at 0.5 s, ...}} for interior and occupied cells."""
    return {m: {f"{h:g}": value_at(row, m, h, horizons) for h in shown} for m in ("errvel", "errvel_occupied")}


def build_report(rows: Sequence[RowResult], *, fields: xr.Dataset, steps: int, starts: np.ndarray, trials: int,
                 cut: int, split: dict[str, Any], source: dict[str, Any], noise: str | None = None,
                 robustness: list[dict] | None = None, px_per_m: float | None = None) -> dict[str, Any]:
    """The versioned report (schema `crowdflow.eval`, version `REPORT_VERSION`).

    px_per_m: the image scale of px fields (default: their attribute), for the metric conversion."""
    fps = frame_rate(fields)
    units = str(fields.attrs.get(N.ATTR_UNITS, "px s-1"))
    horizons = [round((k + 1) / fps, 6) for k in range(steps)]
    shown = report_horizons(horizons)
    summaries = [row_summary(r) for r in rows]
    for r in summaries:
        r["at"] = errvel_at(r, horizons, shown)
    ppm = px_per_m or fields.attrs.get(N.ATTR_PX_PER_M)
    space = str(fields.attrs.get(N.ATTR_SPACE_UNITS, "px"))
    return {
        "schema": REPORT_SCHEMA, "schema_version": REPORT_VERSION,
        "units": {"errvel": f"({units})^2", "errflow": "(px frame-1)^2"},
        "px_per_m": float(ppm) if ppm and space == "px" else None,
        "report_horizons_s": shown,
        "convention": M.COMPONENT_CONVENTION + "; interior nodes, " + f"{cut} boundary cells cut off; "
                      "pooled over predicted frames 1..T, nodes and start frames; occupied = true mass or "
                      "occupancy > 0; mean and best over trials",
        "horizon_s": horizons[-1], "horizon_frames": steps, "fps": fps, "trials": trials, "boundary_cells": cut,
        "n_starts": int(len(starts)), "first_start": int(starts[0]), "last_start": int(starts[-1]),
        "split": split, "source": source, "noise": noise,
        "horizons_s": horizons,
        "rows": summaries,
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
    return "-" if x is None else f"{x:.3g}"


def _count(n: int) -> str:
    """1234 -> 1.2k, 263986 -> 264k, 3060000 -> 3.06M."""
    if n < 1000:
        return str(n)
    if n < 1_000_000:
        return f"{n / 1000:.3g}k"
    return f"{n / 1e6:.3g}M"


def _table_title(report: dict, *, scored_flow: bool) -> str:
    """The table's header: the errors it shows and their units; Errflow only where a row scored it, and stochastic
    rows only where there are any (without --flow the header described an Errflow column the table did not have)."""
    u, horizon, trials = report["units"], report["horizon_s"], report["trials"]
    scale = (f"; in (m s-1)^2 divide by {report['px_per_m'] ** 2:g} ({report['px_per_m']:g} px per m)"
             if report.get("px_per_m") else "")
    stochastic = any(r.get("stochastic") for r in report["rows"])
    more = f"; Errflow {u['errflow']} at {horizon:g} s (interior, crowd pixels)" if scored_flow else ""
    if stochastic:
        more += (f"; stochastic rows: mean (Errflow mean / best of {trials} trials)" if scored_flow
                 else f"; stochastic rows: mean of {trials} trials")
    return (f"{report['n_starts']} start frames, horizons to {horizon:g} s: Errvel {u['errvel']} "
            f"interior / occupied cells{scale}{more}; cost: s per predicted s")


def render_table(report: dict):
    """The report as a rich Table, one row per predictor: Errvel over interior / occupied cells at
    each of `report_horizons_s`, Errflow at the longest horizon (mean / best of a stochastic row's trials)."""
    from rich import box
    from rich.table import Table

    shown_h = report.get("report_horizons_s") or [report["horizon_s"]]
    flows = [m for m in METRICS[2:] if any(r.get(m) for r in report["rows"])]
    table = Table(title=_table_title(report, scored_flow=bool(flows)), title_justify="left", box=box.SIMPLE_HEAD,
                  pad_edge=False)
    for col in ("predictor", "params", "inputs"):
        table.add_column(col, justify="left" if col == "predictor" else "right", no_wrap=col == "predictor")
    for h in shown_h:
        table.add_column(f"{h:g} s", justify="right")
    for m in flows:
        table.add_column(METRIC_LABELS[m], justify="right", min_width=len(METRIC_LABELS[m]))
    table.add_column("cost", justify="right")

    def at(r, m, h):
        return ((r.get("at") or {}).get(m) or {}).get(f"{h:g}")

    best_at = {(m, h): min((v for r in report["rows"] if (v := at(r, m, h)) is not None), default=None)
               for m in ("errvel", "errvel_occupied") for h in shown_h}
    best = {m: min((r[m]["mean"] for r in report["rows"] if r.get(m) and r[m]["mean"] is not None), default=None)
            for m in flows}

    def mark(text, v, b):
        return f"[bold]{text}[/]" if v is not None and v == b else text

    for r in report["rows"]:
        cells = [r["name"], _count(r["n_params"]), str(r["n_input_frames"])]
        for h in shown_h:
            a, o = at(r, "errvel", h), at(r, "errvel_occupied", h)
            cells.append(mark(_fmt(a), a, best_at[("errvel", h)]) + " / "
                         + mark(_fmt(o), o, best_at[("errvel_occupied", h)]))
        for m in flows:
            v = r.get(m)
            if not v:
                cells.append("-")
                continue
            text = _fmt(v["mean"]) if not r["stochastic"] else f"{_fmt(v['mean'])} / {_fmt(v['best'])}"
            cells.append(mark(text, v["mean"], best[m]))
        cost = r["s_per_predicted_s"]
        cells.append("-" if cost is None else f"{cost:.2g}" if cost >= 0.01 else f"{cost:.0e}")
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
        positive = False
        for r in report["rows"]:
            c = r["curves"].get(m)
            if not c:
                continue
            mean = [np.nan if v is None else v for v in c["mean"]]
            positive |= bool(np.nanmax(np.asarray(mean, dtype=float), initial=0.0) > 0)
            line, = ax.plot(h, mean, label=r["name"])
            if r["stochastic"]:
                ax.plot(h, [np.nan if v is None else v for v in c["best"]], ls="--", color=line.get_color(), lw=0.8)
        unit = report["units"]["errflow" if m.startswith("errflow") else "errvel"]
        ax.set_xlabel("horizon (s)")
        ax.set_ylabel(f"{METRIC_LABELS[m]} {unit}")
        if positive:  # rows differ by orders of magnitude (constant acceleration diverges); all-zero curves stay linear
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"error against horizon, {report['n_starts']} start frames", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
