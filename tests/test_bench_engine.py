"""`crowdflow bench engine --quick` runs through the real CLI and writes its figures (never timed here)."""

import json

import pytest
from typer.testing import CliRunner

from crowdflow.cli.main import app


def test_bench_engine_quick_writes_json_with_every_figure(tmp_path):
    out = tmp_path / "bench" / "engine.json"
    res = CliRunner().invoke(app, ["bench", "engine", "--quick", "--json", str(out), "--device", "cpu"])
    assert res.exit_code == 2 and "does not exist" in res.output  # a missing folder, as every output option says
    out.parent.mkdir()
    res = CliRunner().invoke(app, ["bench", "engine", "--quick", "--json", str(out), "--device", "cpu"])
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    assert data["bench"] == "engine" and data["quick"] is True
    sizes = [r["n"] for r in data["results"]]
    assert sizes == [75, 1000]
    for r in data["results"]:
        assert r["ms_fwd"] >= r["ms_fwd_best"] > 0 and r["cpu_ms_fwd"] > 0 and r["steps_per_s"] > 0 and r["ms_fwd_bwd"] > 0
        assert r["peak_mib"] >= r["base_mib"] > 0
        assert r["pairs"] > 0  # the repulsion had neighbours to work on
        assert abs(sum(r["shares"].values()) - 1.0) < 0.01
        assert {"stencil", "stress", "repulsion", "goal", "p2g", "grid", "g2p"} <= set(r["shares"])
        assert r["floor_ms"] > 0 and r["floor_ratio"] > 0 and r["floor_cpu_ratio"] > 0  # against the bare APIC step
    assert "steps/s" in res.output and "wrote" in res.output


def test_bench_is_a_group_listing_engine():
    res = CliRunner().invoke(app, ["bench", "--help"])
    assert res.exit_code == 0 and "engine" in res.output


def test_bench_engine_rejects_an_unknown_device_in_one_line():
    res = CliRunner().invoke(app, ["bench", "engine", "--quick", "--device", "tpu"])
    assert res.exit_code == 2
    assert "unknown device 'tpu'; use --device cpu or --device cuda" in res.output
    assert len(res.output.strip().splitlines()) == 1, res.output  # the header line came first


def test_bench_engine_refuses_more_threads_than_the_machine_could_start():
    res = CliRunner().invoke(app, ["bench", "engine", "--quick", "--threads", "100000"])  # "failed: (no output)"
    assert res.exit_code == 2 and "--threads 100000 must be from 1 to" in res.output, res.output


def test_bench_files_land_all_or_none_and_a_file_at_o_is_refused_first(tmp_path, monkeypatch):
    """A Ctrl-C while the plot was drawn left bench.json and bench.csv; -o a file said 'File exists' after the
    run."""
    import crowdflow.bench.aggregate as agg

    def interrupted(report, path):
        raise KeyboardInterrupt

    monkeypatch.setattr(agg, "plot_bench", interrupted)
    with pytest.raises(KeyboardInterrupt):
        agg.write_bench({"rows": []}, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    monkeypatch.undo()
    (tmp_path / "afile").write_text("x")
    res = CliRunner().invoke(app, ["bench", "extract", "--quick", "-o", str(tmp_path / "afile"), "--cache-dir",
                                   str(tmp_path / "c")])
    assert res.exit_code == 2 and f"-o {tmp_path / 'afile'} is a file" in " ".join(res.output.split()), res.output
    assert "rows in" not in res.output  # refused before the rows were measured
    res = CliRunner().invoke(app, ["bench", "extract", "--quick", "--cache-dir", str(tmp_path / "fresh" / "c")])
    assert res.exit_code == 0 and (tmp_path / "fresh" / "bench" / "bench.csv").is_file(), res.output  # no -o given


def test_phase_timing_wraps_the_step_from_outside_and_changes_nothing():
    import torch

    from crowdflow.bench.engine import PhaseTimer, timed_phases
    from crowdflow.mpm import step
    from crowdflow.mpm.testing import bench_case
    state, scene, params = bench_case(60, per_cell=2.0)
    real = step.p2g_with_forces
    plain, _ = step.step_full(state, scene, params, 0.01)
    with timed_phases(PhaseTimer()) as timer:
        timed, _ = step.step_full(state, scene, params, 0.01)
    assert torch.equal(plain.x, timed.x) and torch.equal(plain.v, timed.v)
    assert {"stencil", "p2g", "grid", "g2p", "stress", "repulsion", "goal"} <= set(timer.seconds)
    assert step.p2g_with_forces is real  # the step's functions are restored


def test_step_settings_converge_to_the_reference_run():
    from crowdflow.bench.engine_error import error_rows

    rows = error_rows(quick=True)
    errors = [r["error"] for r in rows]
    assert [r["config"]["substeps"] for r in rows] == [1, 2, 4]
    assert all(e > 0 for e in errors) and errors[-1] < errors[0]  # a smaller step is nearer the tiny-dt run
    assert rows[0]["cost_ratio"] == 1.0 and all(r["cost"] > 0 for r in rows)
    assert len({r["scene"] for r in rows}) == 1  # one Pareto front per scene


@pytest.mark.parametrize("args", [
    ["bench", "--quick", "-o", "{cache}/grid"],
    ["bench", "extract", "--quick", "--json", "{cache}/grid/b.json"],
    ["bench", "engine", "--quick", "--json", "{cache}/grid/b.json"],
])
def test_bench_writes_nothing_among_the_caches_entries(tmp_path, monkeypatch, args):
    """bench.json and .crowdflow-placed went among the cache's entries (exit 0), where every other command's -o
    is refused; before any measuring."""
    cache = tmp_path / "cache"
    (cache / "grid" / "4f").mkdir(parents=True)
    monkeypatch.setenv("CROWDFLOW_CACHE", str(cache))
    res = CliRunner().invoke(app, [a.format(cache=cache) for a in args])
    assert res.exit_code == 2 and "lies in the cache's grid folder" in res.output, res.output
    assert sorted(p.name for p in (cache / "grid").iterdir()) == ["4f"] and not any((cache / "grid" / "4f").iterdir())
