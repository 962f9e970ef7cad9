"""`crowdflow bench --quick`: speed against error for extract and the models, Pareto front, files."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from crowdflow.bench.aggregate import BENCH_SCHEMA, BENCH_VERSION, ROW_KEYS, mark_pareto
from crowdflow.cli.main import app

runner = CliRunner()


def row(name, cost, error, group="models", scene="demo"):
    return {"group": group, "scene": scene, "name": name, "cost": cost, "error": error}


def test_pareto_front_per_group_and_scene():
    rows = mark_pareto([row("fast-bad", 1, 10), row("slow-good", 10, 1), row("dominated", 10, 10),
                        row("tie", 1, 10), row("other scene", 100, 100, scene="bottleneck"),
                        row("no error", 1, None)])
    front = {r["name"] for r in rows if r["pareto"]}
    assert front == {"fast-bad", "slow-good", "tie", "other scene"}


def test_bench_quick_runs_extract_and_models(tmp_path):
    out = tmp_path / "bench"
    res = runner.invoke(app, ["bench", "--quick", "-o", str(out), "--json", str(tmp_path / "b.json"),
                              "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    rep = json.loads((tmp_path / "b.json").read_text())
    assert rep["schema"] == BENCH_SCHEMA and rep["schema_version"] == BENCH_VERSION and rep["quick"]
    groups = {r["group"] for r in rep["rows"]}
    assert {"extract", "models"} <= groups
    for r in rep["rows"]:
        assert set(ROW_KEYS) <= set(r) and isinstance(r["pareto"], bool)
    models = {r["name"]: r for r in rep["rows"] if r["group"] == "models"}
    assert {"persistence", "mean-field", "fluid", "simvp"} <= set(models)
    assert all(r["error"] > 0 and r["cost"] > 0 for r in models.values())
    assert any(r["pareto"] for r in models.values())
    extract = [r for r in rep["rows"] if r["group"] == "extract"]
    assert len(extract) == 3 and all(0 < r["error"] < 5 for r in extract)  # EPE in px/frame
    assert (out / "bench.csv").read_text().startswith("group,scene,name")
    assert (out / "bench.png").read_bytes()[:4] == b"\x89PNG"


def test_bench_group_lists_models_and_extract():
    res = runner.invoke(app, ["bench", "--help"])
    assert res.exit_code == 0
    assert "models" in res.output and "extract" in res.output and "engine" in res.output


def test_trained_variants_get_rows_named_by_variant(tmp_path, monkeypatch):
    """The full bench's variant rows: each ladder variant trained (here: two, one epoch) and scored."""
    from crowdflow.bench import models as bm
    from crowdflow.evaluate import select
    from crowdflow.evaluate.baselines import Persistence

    monkeypatch.setattr(select, "LADDER", ("fluid", "crowd"))
    monkeypatch.setattr(bm, "VARIANT_TRAIN_S", 1.0)
    monkeypatch.setattr(bm, "VARIANT_EPOCHS", 1)
    monkeypatch.setattr(bm, "quick_baselines", lambda: [Persistence()])
    rows = bm.bench_scene("demo", bm.ModelBenchOptions(quick=True, variants=True, variant_dir=tmp_path))
    got = {r["name"]: r for r in rows}
    assert {"persistence", "CrowdMPM fluid", "CrowdMPM crowd"} <= set(got)
    assert sorted(p.name for p in tmp_path.glob("*.pt")) == ["demo-crowd.pt", "demo-fluid.pt"]
    for name in ("CrowdMPM fluid", "CrowdMPM crowd"):
        assert got[name]["cost"] > 0 and got[name]["error"] > 0 and got[name]["fit_s"] > 0
        assert got[name]["config"]["trials"] <= bm.VARIANT_TRIALS


def test_a_users_model_row_is_named_apart_from_the_untrained_fluid_baseline():
    from pathlib import Path

    from crowdflow.bench.models import model_row_name

    assert model_row_name("fluid", Path("/x/model_m.pt")) == "CrowdMPM fluid (model_m)"
    assert model_row_name("full", Path("/c/train/c5/c592bb8415dd66ec5684b848b3c93b9b/model.pt")) == \
        "CrowdMPM full (c592bb84)"
