"""The stage cache: hits, misses, incomplete and corrupt entries, concurrent runs."""

from __future__ import annotations

import json
import os
import multiprocessing as mp
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from crowdflow.cache import Stage, Store, run_stage
from crowdflow.cache.stage import FileInput, StageContext, stage_key, upstream
from crowdflow.cache.store import MANIFEST
from crowdflow.errors import BadInput
from crowdflow.stages.contract import Prepared, Slot, StageSpec
from crowdflow.stages.contract import run as run_spec

CALLS: list[dict] = []


def _double(ctx: StageContext) -> dict:
    text = Path(ctx.inputs["src"]).read_text()
    CALLS.append(dict(ctx.params))
    (ctx.out_dir / "out.txt").write_text(text * ctx.params["times"])
    return {"chars": len(text)}


DOUBLE = Stage(name="double", version=1, fn=_double, outputs=("out.txt",), ignore=("workers",))


def run(store, src, **params):
    return run_stage(DOUBLE, inputs={"src": FileInput(src)}, params={"times": 2, "workers": 1, **params},
                     store=store, label=src.name)


@pytest.fixture
def src(tmp_path):
    p = tmp_path / "in.txt"
    p.write_text("abc")
    return p


def test_second_run_is_a_hit_and_ignored_params_stay_out_of_the_key(tmp_path, src):
    store = Store(tmp_path / "cache")
    CALLS.clear()
    a = run(store, src)
    b = run(store, src, workers=8)
    assert not a.cached and b.cached and a.entry.key == b.entry.key
    assert len(CALLS) == 1
    assert a.primary.read_text() == "abcabc"
    assert a.entry.path == store.entry_path("double", a.entry.key)
    assert a.entry.path.parent.name == a.entry.key[:2]


def test_a_cache_hits_line_says_how_long_it_took_as_a_computed_one_does(tmp_path, src):
    """`double   cached    KEY  in.txt` gave no time, where the README says every stage line says how long it took."""
    import re

    store = Store(tmp_path / "cache")
    lines: list[str] = []
    for _ in range(2):
        run_stage(DOUBLE, inputs={"src": FileInput(src)}, params={"times": 2, "workers": 1}, store=store,
                  label=src.name, report=lines.append)
    key = lines[0].split()[-2]
    assert re.fullmatch(rf"double   \[cyan\]computed\[/\]  \d+\.\d s  {key}  in\.txt", lines[0]), lines
    assert re.fullmatch(rf"double   \[green\]cached\[/\]    \d+\.\d s  {key}  in\.txt", lines[1]), lines


def test_changed_parameter_misses(tmp_path, src):
    store = Store(tmp_path / "cache")
    a = run(store, src)
    b = run(store, src, times=3)
    assert not b.cached and a.entry.key != b.entry.key
    assert b.primary.read_text() == "abcabcabc"


def test_negative_zero_is_the_same_parameter_as_zero():
    """`--roi=-0,-0,100,100` keyed an entry of its own beside `--roi 0,0,100,100`: the same grid computed twice."""
    from crowdflow.cache.hashing import canonical_json

    assert canonical_json({"roi": [-0.0, -0.0, 100.0]}) == canonical_json({"roi": [0.0, 0.0, 100.0]})
    assert canonical_json(-1e-300) != canonical_json(0.0)


def test_changed_content_at_the_same_path_misses(tmp_path, src):
    store = Store(tmp_path / "cache")
    a = run(store, src)
    src.write_text("xyz")
    b = run(store, src)
    assert not b.cached and b.primary.read_text() == "xyzxyz" and a.entry.key != b.entry.key


def test_entry_without_manifest_is_recomputed(tmp_path, src):
    store = Store(tmp_path / "cache")
    a = run(store, src)
    (a.entry.path / MANIFEST).unlink()
    CALLS.clear()
    b = run(store, src)
    assert not b.cached and len(CALLS) == 1 and (b.entry.path / MANIFEST).is_file()


def test_corrupt_entry_is_reported_removed_and_recomputed(tmp_path, src):
    store = Store(tmp_path / "cache")
    a = run(store, src)
    a.primary.write_text("truncated-and-longer")  # another size than the manifest says
    lines: list[str] = []
    b = run_stage(DOUBLE, inputs={"src": FileInput(src)}, params={"times": 2, "workers": 1}, store=store,
                  report=lines.append)
    assert not b.cached and b.primary.read_text() == "abcabc"
    assert any("corrupt" in line for line in lines)


def test_failed_stage_leaves_nothing(tmp_path, src):
    def boom(ctx):
        (ctx.out_dir / "out.txt").write_text("half")
        raise RuntimeError("killed")

    st = Stage(name="boom", version=1, fn=boom, outputs=("out.txt",))
    store = Store(tmp_path / "cache")
    with pytest.raises(RuntimeError):
        run_stage(st, inputs={"src": FileInput(src)}, params={}, store=store)
    assert store.entries("boom") == []
    assert not any(p.is_dir() for p in (tmp_path / "cache" / "boom").glob("*/*"))


@dataclass(frozen=True, kw_only=True)
class DoubleParams:
    times: int = 2


DOUBLE_SPEC = StageSpec(stage=DOUBLE, params=DoubleParams, slots=(Slot("src"),),
                        prepare=lambda inputs, p: Prepared(inputs={"src": FileInput(inputs["src"])},
                                                           params={"times": p.times}))


def test_output_placed_with_o_and_unwritable_o_fails_before_computing(tmp_path, src):
    store = Store(tmp_path / "cache")
    out = tmp_path / "copy.txt"
    run_spec(DOUBLE_SPEC, {"src": src}, DoubleParams(times=2), store=store, out=out)
    assert out.read_text() == "abcabc"
    CALLS.clear()
    with pytest.raises(BadInput, match="does not exist"):
        run_spec(DOUBLE_SPEC, {"src": src}, DoubleParams(times=5), store=store, out=tmp_path / "no" / "such" / "x.txt")
    assert CALLS == []


def test_a_stage_input_not_given_is_the_latest_upstream_artifact_and_a_missing_one_says_what_to_run(tmp_path, src):
    store = Store(tmp_path / "cache")
    after = StageSpec(stage=Stage(name="after", version=1, fn=_double, outputs=("out.txt",)), params=DoubleParams,
                      slots=(Slot("src", upstream=("double",), hint="run double first"),),
                      prepare=lambda inputs, p: Prepared(inputs={"src": FileInput(inputs["src"].output("out.txt"))},
                                                         params={"times": p.times}))
    with pytest.raises(BadInput, match="no double artifact.*run double first"):
        run_spec(after, {}, DoubleParams(), store=store)
    first = run_spec(DOUBLE_SPEC, {"src": src}, DoubleParams(times=2), store=store)
    lines: list[str] = []
    res = run_spec(after, {}, DoubleParams(times=2), store=store, report=lines.append)
    assert res.output("out.txt").read_text() == "abcabc" * 2
    assert any(f"<- double {first.entry.short}" in line for line in lines)
    with pytest.raises(BadInput, match="takes its .* from a 'double' stage before it"):
        run_spec(after, {}, DoubleParams(), store=store, earlier={})


def test_manifest_records_stage_params_inputs_and_versions(tmp_path, src):
    store = Store(tmp_path / "cache")
    a = run(store, src)
    m = json.loads((a.entry.path / MANIFEST).read_text())
    assert m["stage"] == "double" and m["params"] == {"times": 2} and m["ignored_params"] == {"workers": 1}
    assert m["inputs"]["src"]["key"] == FileInput(src).key()
    assert "crowdflow" in m["versions"] and m["outputs"]["out.txt"]["size"] == 6
    assert m["key"] == stage_key(DOUBLE, {"times": 2, "workers": 1}, {"src": FileInput(src).key()})


def test_upstream_takes_the_latest_and_says_which(tmp_path, src):
    store = Store(tmp_path / "cache")
    with pytest.raises(BadInput, match="no double artifact"):
        upstream(store, "double", for_stage="next")
    run(store, src)
    time.sleep(0.01)
    b = run(store, src, times=4)
    lines: list[str] = []
    assert upstream(store, "double", for_stage="next", report=lines.append).key == b.entry.key
    assert lines == [f"next     <- double {b.entry.short} (in.txt)"]


def _slow(ctx: StageContext) -> dict:
    marker = Path(ctx.params["marker"])
    with open(marker, "a") as f:
        f.write("x")
    time.sleep(0.5)
    (ctx.out_dir / "out.txt").write_text("done")
    return {}


SLOW = Stage(name="slow", version=1, fn=_slow, outputs=("out.txt",))


def _run_slow(root: str, src: str, marker: str, q) -> None:
    r = run_stage(SLOW, inputs={"src": FileInput(Path(src))}, params={"marker": marker}, store=Store(Path(root)))
    q.put((r.cached, r.primary.read_text()))


def test_two_concurrent_runs_of_one_key_compute_once(tmp_path, src):
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    marker = tmp_path / "calls"
    procs = [ctx.Process(target=_run_slow, args=(str(tmp_path / "cache"), str(src), str(marker), q)) for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(30)
    results = sorted(q.get(timeout=5) for _ in procs)
    assert results == [(False, "done"), (True, "done")]
    assert marker.read_text() == "x"


def _marking(ctx: StageContext) -> None:
    with open(ctx.params["marker"], "a") as f:
        f.write(f"{ctx.params['i']}\n")
    time.sleep(0.01)
    (ctx.out_dir / "o.txt").write_text("x")


MARKING = Stage(name="marking", version=1, fn=_marking, outputs=("o.txt",))


def _run_keys(root, src, marker):
    for i in range(10):
        run_stage(MARKING, inputs={"src": FileInput(Path(src))}, params={"i": i, "marker": marker},
                  store=Store(Path(root)))


def test_lock_files_go_on_release_and_racing_processes_still_compute_each_key_once(tmp_path, src):
    ctx = mp.get_context("fork")
    marker = tmp_path / "calls"
    procs = [ctx.Process(target=_run_keys, args=(str(tmp_path / "cache"), str(src), str(marker))) for _ in range(3)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
    assert [p.exitcode for p in procs] == [0, 0, 0]
    assert sorted(marker.read_text().split(), key=int) == [str(i) for i in range(10)]
    assert not list((tmp_path / "cache").rglob("*.lock"))


def test_verify_removes_work_folders_no_run_will_resume(tmp_path):
    """A key's work folder stays while a rerun may resume from it; once its entry exists, or nothing
    in it changed for a week (its parameters were changed), `cache verify` removes it; a held key keeps it."""
    import fcntl
    import os

    from typer.testing import CliRunner

    from crowdflow.cache.store import WORK_STALE_S
    from crowdflow.cli.main import app

    store = Store(tmp_path / "c")

    def work(key: str, age: float = 0.0) -> Path:
        w = store.work_path("extract", key)
        w.mkdir(parents=True)
        (w / "segment-000000.h5").write_bytes(b"x")
        old = time.time() - age
        for p in (w / "segment-000000.h5", w):
            os.utime(p, (old, old))
        return w

    fresh, old, held = work("a" * 32), work("b" * 32, WORK_STALE_S + 60), work("c" * 32, WORK_STALE_S + 60)
    done = work("d" * 32)
    tmp = store.tempdir("extract", "d" * 32)
    (tmp / "flow.h5").write_bytes(b"flow")
    store.commit(tmp, "extract", "d" * 32, {"stage": "extract", "key": "d" * 32, "primary": "flow.h5"})
    assert store.idle_work() == sorted([old, held, done])
    with open(held.parent / f"{'c' * 32}.lock", "a+") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        assert store.idle_work() == sorted([old, done])
        r = CliRunner().invoke(app, ["cache", "verify", "--cache-dir", str(tmp_path / "c")])
        assert "2 idle work folder(s) removed" in r.output
    assert fresh.is_dir() and held.is_dir() and not old.exists() and not done.exists()


def test_an_entry_whose_manifest_is_a_folder_is_damaged_and_cleared(tmp_path, src):
    """`cache list` and `verify` skipped such an entry, and `cache clear` kept its files as not the cache's."""
    from typer.testing import CliRunner

    from crowdflow.cli.main import app

    store = Store(tmp_path / "cache")
    entry = run(store, src).entry.path
    (entry / MANIFEST).unlink()
    (entry / MANIFEST).mkdir()
    res = CliRunner().invoke(app, ["cache", "list", "--cache-dir", str(store.root)])
    assert "damaged: manifest.json is a folder" in " ".join(res.output.split()), res.output
    res = CliRunner().invoke(app, ["cache", "clear", "--cache-dir", str(store.root)])
    assert res.exit_code == 0 and not entry.exists(), res.output


def test_cache_list_shows_an_unfinished_runs_segments_and_clear_removes_them_by_key(tmp_path, src):
    """A killed segmented grid's finished segments held disk that `cache list` never showed, and `cache clear KEY`
    said no artifact had that key."""
    from typer.testing import CliRunner

    from crowdflow.cli.main import app

    store = Store(tmp_path / "cache")
    run(store, src)
    key = "ab" + "c" * 30
    work = store.work_path("grid", key)
    work.mkdir(parents=True)
    for i in range(3):
        (work / f"segment-{i:06d}.nc").write_bytes(b"x" * 500_000)
    res = CliRunner().invoke(app, ["cache", "list", "--cache-dir", str(store.root)], terminal_width=200)
    said = " ".join(res.output.split())
    assert res.exit_code == 0 and "unfinished: 3 segments done" in said and key[:8] in said, res.output
    assert "1 artifact(s), 1 unfinished run(s) holding 1.5 MB" in said, res.output
    res = CliRunner().invoke(app, ["cache", "clear", key[:8], "--cache-dir", str(store.root)])
    assert res.exit_code == 0 and not work.exists(), res.output
    assert "unfinished" not in CliRunner().invoke(app, ["cache", "list", "--cache-dir", str(store.root)]).output


def _files(tmp_path, names, text="new"):
    made = tmp_path / "made"
    made.mkdir(exist_ok=True)
    for n in names:
        (made / n).write_text(text)
    return [made / n for n in names]


@pytest.mark.parametrize("record", [
    "[" * 100_000 + "]" * 100_000,  # nested past Python's recursion limit: RecursionError, exit 1
    '{"a\\u0000b": {"by": "synth", "size": 1, "mtime_ns": 1}}',  # a NUL in a name: ValueError from lstat, exit 1
    "not json", '{"x.png": "text"}', "[]",
])
def test_a_damaged_folder_record_is_no_record(tmp_path, record):
    """`.crowdflow-placed` is the user's folder's file: a damaged one is ignored (the rerun removes nothing and
    writes a sound record), never a crash."""
    from crowdflow.cache.stage import PLACED, place_outputs, read_placed

    out = tmp_path / "out"
    out.mkdir()
    (out / PLACED).write_text(record)
    assert place_outputs(_files(tmp_path, ["a.png"]), out, by="synth") == 0
    assert set(read_placed(out)) == {"a.png"} and (out / "a.png").read_text() == "new"


def test_a_folder_in_the_way_leaves_the_output_folder_as_it_was(tmp_path):
    """A folder where the command writes one of its files failed at its rename, after the files before it were
    replaced: half the folder was the new run, half the old. It is named before anything is copied."""
    from crowdflow.cache.stage import place_outputs
    from crowdflow.errors import BadInput

    out = tmp_path / "out"
    place_outputs(_files(tmp_path, ["a.h5", "b.nc", "c.txt"], "old"), out, by="synth")
    (out / "b.nc").unlink()
    (out / "b.nc").mkdir()
    with pytest.raises(BadInput, match=r"b\.nc is a folder, where this command writes its b\.nc"):
        place_outputs(_files(tmp_path, ["a.h5", "b.nc", "c.txt"], "new"), out, by="synth")
    assert (out / "a.h5").read_text() == (out / "c.txt").read_text() == "old" and (out / "b.nc").is_dir()
    assert sorted(p.name for p in out.iterdir()) == [".crowdflow-placed", "a.h5", "b.nc", "c.txt"]  # no temporaries


def test_a_file_that_cannot_be_replaced_leaves_the_output_folder_as_it_was(tmp_path, monkeypatch):
    """An immutable file (`chattr +i`) among a folder's outputs failed its rename after the files before it were
    replaced: half the folder the new run. Each old file is moved aside first and put back on a failure."""
    import os

    from crowdflow.cache.stage import place_outputs

    out = tmp_path / "out"
    place_outputs(_files(tmp_path, ["a.h5", "b.nc", "c.txt"], "old"), out, by="synth")
    real = os.replace

    def immutable(src, dst):
        if Path(src) == out / "b.nc":  # the rename an immutable file refuses
            raise PermissionError(1, "Operation not permitted")
        return real(src, dst)

    monkeypatch.setattr(os, "replace", immutable)
    with pytest.raises(BadInput, match=r"cannot write -o .*out \(b\.nc: Operation not permitted\)"):
        place_outputs(_files(tmp_path, ["a.h5", "b.nc", "c.txt"], "new"), out, by="synth")
    monkeypatch.setattr(os, "replace", real)
    assert [(out / n).read_text() for n in ("a.h5", "b.nc", "c.txt")] == ["old"] * 3
    assert sorted(p.name for p in out.iterdir()) == [".crowdflow-placed", "a.h5", "b.nc", "c.txt"]  # no temporaries
    assert place_outputs(_files(tmp_path, ["a.h5", "b.nc", "c.txt"], "new"), out, by="synth") == 0
    assert [(out / n).read_text() for n in ("a.h5", "b.nc", "c.txt")] == ["new"] * 3
    assert sorted(p.name for p in out.iterdir()) == [".crowdflow-placed", "a.h5", "b.nc", "c.txt"]


@pytest.mark.parametrize("damage", ["truncated output", "manifest not JSON"])
def test_a_damaged_latest_artifact_is_named_not_passed_over_for_an_older_one(tmp_path, src, damage):
    """A truncated output of the latest grid handed analyze the grid before it, of another video, with exit 0."""
    store = Store(tmp_path / "cache")
    older = run(store, src)
    time.sleep(0.01)
    newer = run(store, src, times=4)
    if damage == "truncated output":
        (newer.entry.path / "out.txt").write_text("x")
    else:
        (newer.entry.path / MANIFEST).write_text("{")
        os.utime(newer.entry.path / MANIFEST)
    says = f"the latest double artifact in the cache, {newer.entry.short}, is damaged"
    with pytest.raises(BadInput, match=says) as e:
        upstream(store, "double", for_stage="next")
    assert f"cache clear {newer.entry.short}` to take the one before it, {older.entry.short}" in str(e.value.hint)
    store.remove("double", newer.entry.key)
    assert upstream(store, "double", for_stage="next").key == older.entry.key


def test_a_damaged_artifact_older_than_the_latest_is_no_obstacle(tmp_path, src):
    store = Store(tmp_path / "cache")
    older = run(store, src)
    time.sleep(0.01)
    newer = run(store, src, times=4)
    (older.entry.path / "out.txt").write_text("x")
    assert upstream(store, "double", for_stage="next").key == newer.entry.key


def test_an_only_artifact_damaged_in_place_is_named_not_taken_for_none(tmp_path, src):
    """A same-size corruption (its fast hash alone differs) of the only entry read as 'no double artifact' with no
    word of it, and eval then scored the baselines alone (review, helper-75)."""
    store = Store(tmp_path / "cache")
    only = run(store, src)
    out = only.entry.path / "out.txt"
    out.write_bytes(bytes(b ^ 1 for b in out.read_bytes()))  # the same size, other bytes
    with pytest.raises(BadInput, match=f"no double artifact in the cache .* \\(only 1 damaged: {only.entry.short}, "):
        upstream(store, "double", for_stage="next")
