"""Prefetch: eval's baselines fitted in a background process before eval's turn, found in the cache by eval."""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from pathlib import Path

import pytest

from crowdflow.cache import Store
from crowdflow.cache.stage import Stage, run_stage
from crowdflow.pipeline import run_pipeline
from crowdflow.stages import eval as eval_stage
from crowdflow.stages import spec
from crowdflow.stages.prefetch import Job, Prefetcher, Step, enabled, lookahead, start

# a 3 s clip of the demo scene, a one-epoch fluid model, three cacheable baselines (simvp among them)
TINY = """
[[stage]]
name = "synth"
scene = "demo"
start = 10.0
duration = 3.0
quiet = true

[[stage]]
name = "extract"

[[stage]]
name = "grid"

[[stage]]
name = "train"
model = "fluid"
epochs = 1
radius = 8

[[stage]]
name = "eval"
horizon = "0.4s"
trials = 1
baselines = "persistence,damped,mean-field,simvp"
"""
FITTED = ("damped", "mean-field", "simvp")
TIMES = ("fit_s", "predict_s", "s_per_predicted_s", "seconds", "duration_s", "source")  # and the cache paths


def _without_times(x):
    """A report without its timings and input paths (they differ run to run; nothing else may)."""
    if isinstance(x, dict):
        return {k: _without_times(v) for k, v in x.items() if k not in TIMES}
    if isinstance(x, list):
        return [_without_times(v) for v in x]
    return x


def _metrics(result) -> dict:
    return _without_times(json.loads(result.primary.read_text()))


def _tmp_folders(store: Store) -> list[Path]:
    return sorted(store.root.glob("*/*/.tmp-*"))


@pytest.fixture(scope="module")
def upstream(tmp_path_factory) -> tuple[Path, Path, dict, list[str]]:
    """The tiny pipeline run once without prefetch: (pipeline file, its cache, eval's metrics, what it said)."""
    d = tmp_path_factory.mktemp("tiny")
    (d / "tiny.toml").write_text(TINY)
    said: list[str] = []
    got = run_pipeline(d / "tiny.toml", store=Store(d / "cache"), prefetch=False, report=said.append)
    return d / "tiny.toml", d / "cache", _metrics(got["eval"]), said


def _again(upstream, tmp_path) -> tuple[Path, Store]:
    """A copy of that cache without train, the fits and eval: train runs again, a prefetch beside it."""
    path, cache, _, _ = upstream
    store = Store(tmp_path / "cache")
    shutil.copytree(cache, store.root)
    for stage in ("train", "fit", "eval"):
        store.clear(stage)
    return path, store


def test_eval_finds_every_fit_of_the_prefetch_and_reports_the_same_metrics(upstream, tmp_path):
    _, _, plain, plain_said = upstream
    assert not any("prefetch" in line for line in plain_said)
    assert any(line.startswith("eval     fitted simvp in") for line in plain_said)
    path, store = _again(upstream, tmp_path)
    said: list[str] = []
    ahead = run_pipeline(path, store=store, prefetch=True, report=said.append)
    text = "\n".join(said)
    assert f"eval     prefetch: fitting {', '.join(FITTED)} beside train" in text
    for n in FITTED:
        assert f"eval     found fitted {n} in" in text, text
    assert "eval     prefetch: fitted " in text and "simvp" in text.split("eval     prefetch: fitted ")[1]
    assert not ahead["eval"].cached and not ahead["train"].cached
    assert _metrics(ahead["eval"]) == plain
    assert any(line.startswith("[bold]pipeline[/] wall/cpu s:") and "eval-prefetch" in line for line in said)
    assert _tmp_folders(store) == []


def _with_prefetch(prefetch, upstream, tmp_path, monkeypatch):
    """The tiny pipeline again (train, the fits and eval cleared) with eval's prefetch replaced:
    (results, store, the lines it said, those lines joined)."""
    monkeypatch.setattr(eval_stage, "SPEC", dataclasses.replace(eval_stage.SPEC, prefetch=prefetch))
    path, store = _again(upstream, tmp_path)
    said: list[str] = []
    got = run_pipeline(path, store=store, prefetch=True, report=said.append)
    return got, store, said, "\n".join(said)


def _slow_fits(store: Store, *args) -> str:
    """Eval's own prefetch, 3 s late: eval's turn comes while it still runs."""
    time.sleep(3.0)
    return eval_stage.fit_ahead_job(store, *args)


def test_eval_rolls_its_models_out_beside_a_late_prefetch_then_waits_for_the_fits(upstream, tmp_path, monkeypatch):
    own = eval_stage.SPEC.prefetch

    def late(look):
        job = own(look)
        return None if job is None else dataclasses.replace(job, fn=_slow_fits)

    got, store, said, text = _with_prefetch(late, upstream, tmp_path, monkeypatch)
    assert "eval     starts beside its prefetch (fitting " in text
    passes = [i for i, line in enumerate(said) if " predictors x " in line]
    found = next(i for i, line in enumerate(said) if line.startswith("eval     found fitted simvp in"))
    assert len(passes) == 2 and said[passes[0]].startswith("eval     1 predictors x")  # the model, before the fits
    assert passes[0] < found < passes[1] and said[passes[1]].startswith("eval     4 predictors x")  # the baselines
    assert _metrics(got["eval"]) == upstream[2]  # the same report as one pass without prefetch
    assert _tmp_folders(store) == []


def _boom(store: Store) -> str:
    """A prefetch that fails inside a cache stage (its temporary folder exists when it raises)."""
    def fail(ctx):
        (ctx.out_dir / "half.txt").write_text("half")
        raise RuntimeError("prefetch broke on purpose")

    run_stage(Stage(name="fit", version=99, fn=fail, outputs=("x",)), inputs={}, params={}, store=store)
    return "never"


def _failing_prefetch(look) -> Job | None:
    return Job(what="failing on purpose", fn=_boom) if "fields" in look.inputs else None


def test_a_failing_prefetch_leaves_the_pipeline_successful_and_eval_fits_itself(upstream, tmp_path, monkeypatch):
    got, store, _, text = _with_prefetch(_failing_prefetch, upstream, tmp_path, monkeypatch)
    assert "eval     prefetch: failing on purpose beside train" in text
    assert "prefetch broke on purpose" in text and "the stage computes what it needs itself" in text
    assert not any(f"found fitted {n}" in text for n in FITTED)
    assert not got["eval"].cached and _metrics(got["eval"]) == upstream[2]
    assert _tmp_folders(store) == []


def _hang(store: Store, marker: str) -> str:
    """A prefetch that computes a cache entry forever (it says so in `marker` first)."""
    def forever(ctx):
        (ctx.out_dir / "half.txt").write_text("half")
        Path(marker).write_text("started")
        while True:
            time.sleep(0.05)

    run_stage(Stage(name="fit", version=98, fn=forever, outputs=("x",)), inputs={}, params={}, store=store)
    return "never"


def test_a_stopped_prefetch_removes_its_temporary_folder_and_lock(tmp_path):
    store = Store(tmp_path / "cache")
    marker = tmp_path / "started"
    run = start("eval", Job(what="hanging", fn=_hang, args=(str(marker),)), root=store.root)
    deadline = time.monotonic() + 120
    while not marker.exists() and run.alive() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert marker.exists(), "the job never started its stage"
    assert len(list(store.root.glob("fit/*/.tmp-*"))) == 1
    line = run.finish(wait=False)  # what the pipeline does on an error or Ctrl-C
    assert not run.alive() and line.startswith("stopped after")
    assert list(store.root.glob("fit/*/.tmp-*")) == [] and list(store.root.glob("fit/*/*.lock")) == []


class _Done:
    def __init__(self, stage: str) -> None:
        self.entry = f"<{stage} entry>"


def test_lookahead_knows_finished_inputs_and_the_steps_still_to_run():
    names = ("synth", "extract", "grid", "train", "eval")
    specs = {n: spec(n) for n in names}
    steps = [Step(n, {}, None) for n in names]
    results = {n: _Done(n) for n in names[:3]}
    look = lookahead(specs, steps, 4, 3, results)  # before train runs
    assert look.inputs == {"fields": ["<grid entry>"], "flow": "<extract entry>"}
    assert set(look.pending) == {"models"} and look.pending["models"].name == "train"
    assert look.pending["models"].inputs == {"fields": ["<grid entry>"]} and look.before == "train"
    early = lookahead(specs, steps, 4, 2, {n: _Done(n) for n in names[:2]})  # before grid: fields not final
    assert "fields" not in early.inputs and early.pending["fields"].name == "grid"
    assert eval_stage._prefetch(dataclasses.replace(early, params=eval_stage.Params())) is None


def test_prefetch_can_be_turned_off(monkeypatch):
    monkeypatch.setenv("CROWDFLOW_PREFETCH", "0")
    assert not enabled() and enabled(True)
    monkeypatch.delenv("CROWDFLOW_PREFETCH")
    assert enabled() and not enabled(False)
    assert Prefetcher({"synth": spec("synth")}, [Step("synth", {}, None)], store=None, report=print).waiting == []
