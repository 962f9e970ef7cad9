"""`crowdflow bench`: speed against error in one report, for the engine, extract and the models.

Every group gives rows of one shape: {group, scene, name, config, cost, cost_unit, error,
error_unit, ...}; lower is better for both. A row is on the Pareto front of its (group, scene)
when no other row there is at least as fast and at least as accurate, and strictly better in
one. The report is bench.json (schema `crowdflow.bench`, versioned), bench.csv and bench.png
(error against cost per group and scene, log scales, the front joined). `--quick` runs a small
configuration of each group (under a minute on 2 cores) and is what the test suite runs.
"""

from __future__ import annotations

import csv
import json
import math
import platform
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from crowdflow.errors import BadInput
from crowdflow.cache.stage import check_output_dir, place_outputs

BENCH_SCHEMA = "crowdflow.bench"
BENCH_VERSION = 1
ROW_KEYS = ("group", "scene", "name", "config", "cost", "cost_unit", "error", "error_unit")


def mark_pareto(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Set row['pareto'] per (group, scene): not dominated in (cost, error), both lower-better."""
    def ok(r):
        return all(isinstance(r.get(k), (int, float)) and math.isfinite(r[k]) for k in ("cost", "error"))

    for r in rows:
        r["pareto"] = False
    for r in rows:
        if not ok(r):
            continue
        peers = [q for q in rows if q is not r and ok(q) and (q["group"], q["scene"]) == (r["group"], r["scene"])]
        r["pareto"] = not any(q["cost"] <= r["cost"] and q["error"] <= r["error"]
                              and (q["cost"] < r["cost"] or q["error"] < r["error"]) for q in peers)
    return rows


def _engine_rows(quick: bool, report) -> tuple[list[dict], str | None]:
    """Rows of the engine benchmark where its module offers them (owned by the engine's bench)."""
    try:
        from crowdflow.bench import engine
    except ImportError:
        return [], "engine bench not available in this build"
    fn = getattr(engine, "bench_rows", None)
    if fn is None:
        return [], "crowdflow.bench.engine has no bench_rows(quick=, report=)"
    return list(fn(quick=quick, report=report)), None


def run_bench(*, quick: bool, out_dir: Path, store, groups: Sequence[str] = ("engine", "extract", "models"),
              models: Sequence[Path] = (), models_cached: bool = False,
              report: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the groups, mark the fronts, write bench.json / bench.csv / bench.png into out_dir; `models_cached`:
    `models` are the cache's trained models, not the user's --model (they are named apart where skipped)."""
    from crowdflow.bench.extract import ExtractBenchOptions, bench_extract
    from crowdflow.bench.models import ModelBenchOptions, bench_models

    unknown = sorted(set(groups) - {"engine", "extract", "models"})
    if unknown:
        raise BadInput(f"unknown bench group(s) {', '.join(unknown)}", "choose from engine, extract, models")
    out_dir = check_output_dir(Path(out_dir))  # a file there was "File exists" after the run; made at the end
    say = report or (lambda line: None)
    t0 = time.perf_counter()
    rows: list[dict[str, Any]] = []
    notes: list[str] = []
    timings = {}
    for g in groups:
        tg = time.perf_counter()
        if g == "engine":
            got, note = _engine_rows(quick, say)
            if note:
                notes.append(note)
                say(f"{'bench':<9}[yellow]skipped[/] engine: {note}")
        elif g == "extract":
            got = bench_extract(ExtractBenchOptions(quick=quick), store=store, report=say)
        else:
            got = bench_models(ModelBenchOptions(quick=quick, models=tuple(models),
                                                   models_cached=models_cached), report=say)
        rows.extend(got)
        timings[g] = round(time.perf_counter() - tg, 2)
    mark_pareto(rows)
    report_ = {"schema": BENCH_SCHEMA, "schema_version": BENCH_VERSION, "quick": quick,
               "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine()},
               "seconds": round(time.perf_counter() - t0, 2), "group_seconds": timings, "notes": notes, "rows": rows}
    write_bench(report_, out_dir)
    return report_


def write_bench(report: dict[str, Any], out_dir: Path) -> dict[str, Path]:
    """bench.json, bench.csv (one line per row) and bench.png in out_dir, all or none (a Ctrl-C while the plot was
    drawn left the other two, and one before the end an empty folder)."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix="crowdflow-bench-") as tmp:
        made = _write_bench_files(report, Path(tmp))
        place_outputs(list(made.values()), out_dir, by="bench")
    return {k: out_dir / p.name for k, p in made.items()}


def _write_bench_files(report: dict[str, Any], out_dir: Path) -> dict[str, Path]:
    paths = {"json": out_dir / "bench.json", "csv": out_dir / "bench.csv", "png": out_dir / "bench.png"}
    paths["json"].write_text(json.dumps(report, indent=2) + "\n")
    with open(paths["csv"], "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["group", "scene", "name", "cost", "cost_unit", "error", "error_unit", "pareto", "config"])
        for r in report["rows"]:
            w.writerow([r["group"], r["scene"], r["name"], _num(r.get("cost")), r["cost_unit"], _num(r.get("error")),
                        r["error_unit"], r["pareto"], json.dumps(r.get("config", {}), sort_keys=True)])
    plot_bench(report, paths["png"])
    return paths


def _num(x) -> str:
    return "" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.6g}"


def plot_bench(report: dict[str, Any], path: Path) -> None:
    """Error against cost, one panel per (group, scene); Pareto rows joined and labelled."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = sorted({(r["group"], r["scene"]) for r in report["rows"]})
    n = max(1, len(panels))
    cols = min(n, 4)  # wrapped into rows of four: the full bench has a dozen panels
    rows_ = math.ceil(n / cols)
    fig, axes = plt.subplots(rows_, cols, figsize=(4.4 * cols, 3.8 * rows_), squeeze=False)
    for ax in axes.flat[n:]:
        ax.axis("off")
    for ax, (g, s) in zip(axes.flat, panels):
        rs = [r for r in report["rows"] if (r["group"], r["scene"]) == (g, s) and r["cost"] and r["error"] is not None
              and r["cost"] > 0 and r["error"] > 0]
        for r in rs:
            ax.scatter(r["cost"], r["error"], color="C3" if r["pareto"] else "C0", s=22, zorder=3)
            ax.annotate(r["name"], (r["cost"], r["error"]), fontsize=6, xytext=(3, 3), textcoords="offset points")
        if not rs:  # rows measured for speed only (no error against ground truth): cost per row
            only = [r for r in report["rows"] if (r["group"], r["scene"]) == (g, s) and r.get("cost")]
            ax.barh([r["name"] for r in only], [r["cost"] for r in only], color="C0")
            ax.set_xlabel(only[0]["cost_unit"] if only else "", fontsize=8)
            ax.tick_params(labelsize=7)
            ax.set_title(f"{g} on {s}", fontsize=9)
            continue
        front = sorted((r for r in rs if r["pareto"]), key=lambda r: r["cost"])
        if front:
            ax.plot([r["cost"] for r in front], [r["error"] for r in front], color="C3", lw=1, label="Pareto front")
            ax.legend(fontsize=7)
        if rs:
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel(rs[0]["cost_unit"], fontsize=8)
            ax.set_ylabel(rs[0]["error_unit"], fontsize=8)
        ax.set_title(f"{g} on {s}", fontsize=9)
        ax.grid(alpha=0.3, which="both")
    if not panels:
        axes.flat[0].text(0.5, 0.5, "no rows", ha="center")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def render_bench(report: dict[str, Any]) -> list:
    """One rich Table per (group, scene), its units in the title, Pareto rows marked."""
    from rich.table import Table

    tables = []
    panels = list(dict.fromkeys((r["group"], r["scene"]) for r in report["rows"]))
    for g, s in panels:
        rows = [r for r in report["rows"] if (r["group"], r["scene"]) == (g, s)]
        t = Table(title=f"{g} on {s}: cost in {rows[0]['cost_unit']}, error {rows[0]['error_unit']}",
                  title_justify="left")
        t.add_column("row", no_wrap=True)
        t.add_column("cost", justify="right")
        t.add_column("error", justify="right")
        t.add_column("Pareto")
        for r in rows:
            t.add_row(r["name"], _short(r.get("cost")), _short(r.get("error")), "[bold red]*[/]" if r["pareto"] else "")
        tables.append(t)
    return tables


def _short(x) -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.3g}"
