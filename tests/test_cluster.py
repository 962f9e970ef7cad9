"""Pipelines on a dask.distributed LocalCluster: the same artifacts, faults, two clients, no dask without it."""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import xarray as xr

from crowdflow.cache import Store
from crowdflow.cluster.plan import plan
from tests.conftest import write_translation_video

distributed = pytest.importorskip("distributed", reason="the cluster extra (dask.distributed) is not installed")


def _pipeline(folder: Path, k: int, *, video: Path | None = None, frames: int = 12, segment: float | None = None) -> Path:
    """extract + grid of a short clip (`frames` frames at 25 fps, 96 x 128) in `folder`; `segment` s
    per segment of both stages (None: the default, one segment)."""
    folder.mkdir(parents=True, exist_ok=True)
    if video is None:
        video = folder / f"clip{k}.avi"
        write_translation_video(video, n=frames, shift=(0.6 + 0.2 * k, -0.3))
    seg = "" if segment is None else f"segment = {segment}\n"
    path = folder / f"p{k}.toml"
    path.write_text(f'[[stage]]\nname = "extract"\nvideo = "{video}"\n{seg}\n[[stage]]\nname = "grid"\ndx = 16\n{seg}')
    return path


def _outputs(store: Store) -> dict[str, bytes]:
    """Every artifact file of a cache by `<stage>/<key>/<name>` (the manifests aside)."""
    return {f"{e.stage}/{e.key}/{f.name}": f.read_bytes() for e in store.entries()
            for f in e.path.iterdir() if f.name != "manifest.json"}


@pytest.fixture(scope="module")
def cluster():
    """A LocalCluster of 2 single-threaded worker processes; its scheduler address."""
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=":0", silence_logs=40) as lc:
        yield lc.scheduler_address


def test_plan_reads_upstream_as_the_pipeline_does():
    tasks = {t.stage: t for t in plan(["demo"])}
    ids = {name: t.id for name, t in tasks.items()}
    assert tasks["synth"].deps == {}
    assert tasks["extract"].deps == {"synth": ids["synth"]}
    assert tasks["grid"].deps == {"extract": ids["extract"]}
    assert tasks["predict"].deps == {"grid": ids["grid"], "train": ids["train"]}
    assert "train" in tasks["eval"].deps and "predict" not in tasks["analyze"].deps
    assert [t.id for t in plan(["demo", "demo"])] == list(ids.values())  # one task per recipe


def test_only_the_cluster_client_imports_dask():
    """No crowdflow module but crowdflow.cluster.submit imports dask or distributed (an AST check)."""
    import ast

    import crowdflow

    found = []
    for f in Path(crowdflow.__file__).parent.rglob("*.py"):
        for node in ast.walk(ast.parse(f.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            if any(n.split(".")[0] in ("dask", "distributed") for n in names):
                found.append(f.relative_to(Path(crowdflow.__file__).parents[1]).as_posix())
    assert set(found) == {"crowdflow/cluster/submit.py"}


def test_run_without_cluster_needs_no_dask(tmp_path):
    """`crowdflow run` without --scheduler / --workers works where dask cannot be imported (the core
    install) and loads nothing of crowdflow.cluster. (With dask installed, xarray imports it itself.)"""
    p = _pipeline(tmp_path, 0)
    code = ("import sys\nsys.modules['dask'] = sys.modules['distributed'] = None  # ImportError on import\n"
            "from typer.testing import CliRunner\nfrom crowdflow.cli.main import app\n"
            f"r = CliRunner().invoke(app, ['run', {str(p)!r}, '--cache-dir', {str(tmp_path / 'c')!r}])\n"
            "assert r.exit_code == 0, r.output\n"
            "print(sorted(m for m in sys.modules if m.startswith('crowdflow.cluster')))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path,
                         env={**os.environ, "OMP_NUM_THREADS": "1"}, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "[]"
    assert len(Store(tmp_path / "c").entries()) == 2


def test_cluster_gives_the_local_artifacts(tmp_path, cluster):
    """Two clips of several segments each: a task per segment, the local run's bytes."""
    from crowdflow.cluster.submit import run_on_cluster
    from crowdflow.pipeline import run_pipeline

    pipes = [_pipeline(tmp_path / "in", k, frames=40, segment=0.2) for k in range(2)]
    local, remote = Store(tmp_path / "local"), Store(tmp_path / "remote")
    for p in pipes:
        run_pipeline(p, store=local)
    done = run_on_cluster(pipes, store=remote, scheduler=cluster)
    assert len(done) == 4 and not any(d.cached for d in done.values())
    assert {d.stage: len(d.segment_workers) for d in done.values()} == {"extract": 8, "grid": 3}
    assert _outputs(remote) == _outputs(local) and len(_outputs(local)) == 4
    again = run_on_cluster(pipes, store=remote, scheduler=cluster)
    assert all(d.cached for d in again.values()) and not any(d.segment_workers for d in again.values())


def test_analyze_draws_its_maps_in_segment_tasks(tmp_path, cluster):
    """extract + grid + analyze with maps of one clip: analyze's maps are segment tasks over the workers, and
    every file (analysis.nc, the PNGs, the MP4, the summary) is the local run's."""
    from crowdflow.cluster.submit import run_on_cluster
    from crowdflow.pipeline import run_pipeline

    p = _pipeline(tmp_path / "in", 0, frames=40, segment=0.4)
    p.write_text(p.read_text() + '\n[[stage]]\nname = "analyze"\nquantity = "divergence"\npng = true\n'
                 'video = true\nsegment = 0.2\n')
    local, remote = Store(tmp_path / "local"), Store(tmp_path / "remote")
    run_pipeline(p, store=local)
    done = run_on_cluster([p], store=remote, scheduler=cluster)
    analyze = next(d for d in done.values() if d.stage == "analyze")
    files = _outputs(remote)
    assert files == _outputs(local)
    with xr.open_dataset(next(remote.root.glob("analyze/*/*/analysis.nc"))) as ds:
        steps = ds.sizes["time"]
    assert not analyze.cached and len(analyze.segment_workers) == -(-steps // 5) > 1  # 5 frames per 0.2 s segment
    assert sum(k.startswith("analyze/") and k.endswith(".png") for k in files) == steps + 1  # the maps, the summary
    assert any(k.endswith("/analysis.mp4") for k in files)
    assert not list((tmp_path / "remote").glob("analyze/*/*.work"))  # the work folder went with the join


@pytest.mark.slow
def test_cli_workers_runs_a_local_cluster(tmp_path):
    p = _pipeline(tmp_path, 0)
    out = subprocess.run([sys.executable, "-m", "crowdflow.cli.main", "run", str(p), "--workers", "1",
                          "--cache-dir", str(tmp_path / "c")], capture_output=True, text=True,
                         cwd=tmp_path, env={**os.environ, "OMP_NUM_THREADS": "1"}, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "/status" in out.stdout and "2 stage(s), 2 segment task(s)" in out.stdout
    assert len(Store(tmp_path / "c").entries()) == 2


def test_a_bad_input_on_a_worker_is_the_local_line(tmp_path, cluster):
    from crowdflow.cluster.submit import run_on_cluster
    from crowdflow.errors import BadInput

    bad = tmp_path / "notes.avi"
    bad.write_text("not a video")
    p = _pipeline(tmp_path, 0, video=bad)
    with pytest.raises(BadInput, match="notes.avi"):
        run_on_cluster([p], store=Store(tmp_path / "cache"), scheduler=cluster)
    assert not Store(tmp_path / "cache").entries()


def test_a_bad_input_in_the_last_segment_leaves_no_work_folder(tmp_path, cluster):
    # grid's last 0.2 s segment meets NaN flow: the run fails with the local line, and the segments
    # finished before it are not kept for a rerun that would fail again (as on one machine)
    import numpy as np

    from crowdflow.cluster.submit import run_on_cluster
    from crowdflow.errors import BadInput
    from crowdflow.io.flowfile import write_flow

    flow = np.random.default_rng(0).normal(size=(30, 48, 64, 2)).astype(np.float32)
    flow[27, :5, :5] = np.nan
    write_flow(tmp_path / "f.h5", flow, time=np.arange(30) / 25.0, fps=25.0)
    p = tmp_path / "p.toml"
    p.write_text(f'[[stage]]\nname = "grid"\nflow = "{tmp_path / "f.h5"}"\ndx = 16\nmask = "none"\nsegment = 0.2\n')
    cache = tmp_path / "cache"
    with pytest.raises(BadInput, match="NaN flow"):
        run_on_cluster([p], store=Store(cache), scheduler=cluster)
    assert not Store(cache).entries()
    assert not list(cache.glob("grid/*/*.work")), list(cache.rglob("*"))


def test_a_second_client_with_another_segment_length_takes_the_first_ones_plan(tmp_path, monkeypatch):
    # client A opens extract and grid (0.2 s segments) and finishes its first segment of each; client B
    # opens the same keys asking 0.7 s: it takes A's plan (the same tasks, the same dask keys) instead
    # of emptying the work folder under A's running tasks, and the entries are the local run's bytes
    from crowdflow import ui
    from crowdflow.cluster.task import join_task, open_stage, segment_task
    from crowdflow.pipeline import run_pipeline

    monkeypatch.setattr(ui.console, "quiet", ui.console.quiet)  # the tasks quieten the console, as on a worker

    a = _pipeline(tmp_path / "a", 0, frames=40, segment=0.2)
    b = _pipeline(tmp_path / "b", 0, video=tmp_path / "a" / "clip0.avi", segment=0.7)
    root = str(tmp_path / "cache")
    tasks = {name: {t.stage: t for t in plan([path])} for name, path in (("a", a), ("b", b))}
    deps: dict[str, dict] = {"a": {}, "b": {}}
    for stage in ("extract", "grid"):
        ta, tb = tasks["a"][stage], tasks["b"][stage]
        opened_a = open_stage(stage, ta.inputs, ta.params, root, False, deps["a"])
        assert opened_a.count >= 3
        first = segment_task(stage, opened_a, 0, False)
        opened_b = open_stage(stage, tb.inputs, tb.params, root, False, deps["b"])
        assert opened_b.key == opened_a.key and opened_b.count == opened_a.count
        assert opened_b.params["segment"] != tb.params.segment  # A's length, not its own
        finished = sorted(Store(tmp_path / "cache").work_path(stage, opened_a.key).glob("segment-000000.*"))
        assert len(finished) == 1, stage  # A's finished segment, not emptied
        stamp = finished[0].stat().st_mtime_ns
        kept = segment_task(stage, opened_b, 0, False)
        assert finished[0].stat().st_mtime_ns == stamp  # kept, not computed again
        done_b = [kept] + [segment_task(stage, opened_b, i, i == opened_b.count - 1)
                           for i in range(1, opened_b.count)]
        b_done = join_task(stage, opened_b, *done_b)
        a_done = join_task(stage, opened_a, first, *[segment_task(stage, opened_a, i, i == opened_a.count - 1)
                                                     for i in range(1, opened_a.count)])
        assert not b_done.cached and a_done.cached and a_done.key == b_done.key  # computed once
        deps["a"][stage], deps["b"][stage] = a_done, b_done
    local = Store(tmp_path / "local")
    run_pipeline(a, store=local)
    assert _outputs(Store(tmp_path / "cache")) == _outputs(local)


def test_unreachable_scheduler_is_one_line(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from crowdflow.cli.main import app
    from crowdflow.cluster import submit

    monkeypatch.setattr(submit, "CONNECT_TIMEOUT_S", 1)
    p = _pipeline(tmp_path, 0)
    r = CliRunner().invoke(app, ["run", str(p), "--scheduler", "tcp://127.0.0.1:9", "--cache-dir", str(tmp_path)])
    assert r.exit_code == 2
    assert "cannot reach the dask scheduler at tcp://127.0.0.1:9" in r.output and "Traceback" not in r.output


class DieOnce(distributed.WorkerPlugin):
    """Makes grid's first segment task, on whichever worker gets it, write half a file and kill its process."""

    name = "die-once"

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def setup(self, worker) -> None:
        import crowdflow.stages.grid as g

        self.orig = g.grid_flow
        marker, orig = self.marker, g.grid_flow

        def dying(flow, out, params, **kw):
            try:
                fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                return orig(flow, out, params, **kw)
            os.write(fd, str(os.getpid()).encode())
            os.close(fd)
            Path(out).write_bytes(b"half a netCDF file")
            os._exit(1)

        g.grid_flow = dying

    def teardown(self, worker) -> None:
        import crowdflow.stages.grid as g

        g.grid_flow = self.orig


@pytest.mark.slow
def test_worker_killed_mid_task_is_retried(tmp_path, cluster):
    import cloudpickle

    from crowdflow.cluster.submit import run_on_cluster
    from crowdflow.pipeline import run_pipeline

    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    marker = tmp_path / "killed"
    p = _pipeline(tmp_path / "in", 0, frames=40, segment=0.2)
    store = Store(tmp_path / "cache")
    with distributed.Client(cluster) as client:
        client.register_plugin(DieOnce(str(marker)))
        try:
            done = run_on_cluster([p], store=store, scheduler=cluster)
        finally:
            client.unregister_worker_plugin(DieOnce.name)
    killed = int(marker.read_text())
    grid = next(d for d in done.values() if d.stage == "grid")
    assert not grid.cached and len(grid.segment_workers) == 3  # the dead worker's segment ran again elsewhere
    assert not any(w.endswith(f":{killed}") for w in (grid.worker, *grid.segment_workers))
    entry = store.load("grid", grid.key, deep=True)  # complete, every hash as written
    assert entry is not None and entry.output("fields.nc").read_bytes()[:4] != b"half"
    local = Store(tmp_path / "local")
    run_pipeline(p, store=local)
    assert _outputs(store) == _outputs(local)  # the half file of the dead worker is in no entry
    assert not list(store.root.glob("grid/*/.tmp-*")) and not list(store.root.glob("grid/*/*.work"))


@pytest.mark.slow
def test_two_clients_compute_each_entry_once(tmp_path, cluster):
    from crowdflow.cluster.submit import run_on_cluster

    a = _pipeline(tmp_path / "a", 0, frames=40, segment=0.2)
    copy = tmp_path / "b" / "same.avi"  # the same bytes by another path: another task, the same cache key
    copy.parent.mkdir()
    shutil.copy(tmp_path / "a" / "clip0.avi", copy)
    b = _pipeline(tmp_path / "b", 0, video=copy, frames=40, segment=0.2)
    store = Store(tmp_path / "cache")
    results: dict[str, dict] = {}

    def client(name: str, path: Path) -> None:
        results[name] = run_on_cluster([path], store=store, scheduler=cluster)

    threads = [threading.Thread(target=client, args=(n, p)) for n, p in (("a", a), ("b", b))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(300)
    done = [d for r in results.values() for d in r.values()]
    assert len(done) == 4
    for stage in ("extract", "grid"):
        mine = [d for d in done if d.stage == stage]
        assert len({d.key for d in mine}) == 1
        assert sorted(d.cached for d in mine) == [False, True]  # computed once, found once
    assert len(store.entries()) == 2 and not list(store.root.glob("*/*/*.work"))
    from crowdflow.pipeline import run_pipeline

    locals_ = []  # flow.h5 names its video's file, which is not in the key: either client's run may be the entry
    for name, path in (("a", a), ("b", b)):
        run_pipeline(path, store=Store(tmp_path / f"local-{name}"))
        locals_.append(_outputs(Store(tmp_path / f"local-{name}")))
    assert _outputs(store) in locals_


GATE = '''"""dask worker --preload: grid's segments after the first wait until the gate file exists."""
import os, time
import crowdflow.flow.grid_segments as gs

_orig = gs.grid_segment


def _gated(flow_path, p, i, out, **kw):
    while i > 0 and not os.path.exists({gate!r}):
        time.sleep(0.1)
    return _orig(flow_path, p, i, out, **kw)


def dask_setup(worker):
    gs.grid_segment = _gated
'''


def _wait_for(cond, what: str, proc: subprocess.Popen, limit_s: float = 240.0) -> None:
    """Poll until cond() holds (a generous limit against a hang, not a timing check)."""
    import time

    t0 = time.monotonic()
    while not cond():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"{what}: the run ended first (rc {proc.returncode})\n{out}\n{err}")
        if time.monotonic() - t0 > limit_s:
            pytest.fail(f"{what}: not seen within {limit_s:g} s")
        time.sleep(0.2)


@pytest.mark.slow
def test_lost_scheduler_is_one_line_and_a_rerun_resumes(tmp_path):
    """A scheduler in a process of its own killed while grid's second segment runs: one `error:`
    line, exit 1, no traceback; extract's entry and grid's first segment are in the cache, and a
    rerun on a new cluster finds the one and goes on from the other (the local run's bytes).
    (A local rerun's resume from kept segments: tests/test_segments_codecs.py.)"""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(tmp_path)}
    (tmp_path / "gate_preload.py").write_text(GATE.format(gate=str(tmp_path / "gate")))
    p = _pipeline(tmp_path / "in", 0, frames=40, segment=0.2)
    cache = tmp_path / "cache"
    sched_file = tmp_path / "scheduler.json"
    dask = [sys.executable, "-m", "dask"]
    scheduler = subprocess.Popen(dask + ["scheduler", "--scheduler-file", str(sched_file), "--port", "0",
                                         "--dashboard-address", ":0"], env=env, cwd=tmp_path,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    worker = client = None
    try:
        _wait_for(sched_file.is_file, "the scheduler file", scheduler)
        import json

        address = json.loads(sched_file.read_text())["address"]
        worker = subprocess.Popen(dask + ["worker", address, "--nthreads", "1", "--nworkers", "1",
                                          "--preload", "gate_preload", "--no-dashboard"], env=env, cwd=tmp_path,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        client = subprocess.Popen([sys.executable, "-m", "crowdflow.cli.main", "run", str(p), "--scheduler", address,
                                   "--cache-dir", str(cache)], env=env, cwd=tmp_path, text=True,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        _wait_for(lambda: any(cache.glob("grid/*/*.work/segment-000000.nc")), "grid's first segment", client)
        scheduler.kill()
        out, err = client.communicate(timeout=240)
    finally:
        for proc in (client, worker, scheduler):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()
    text = out + err
    assert client.returncode == 1, text
    errors = [line for line in text.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "lost the dask scheduler" in errors[0], text
    assert "Traceback" not in text
    store = Store(cache)
    assert [e.stage for e in store.entries()] == ["extract"]
    rerun = subprocess.run([sys.executable, "-m", "crowdflow.cli.main", "run", str(p), "--cache-dir", str(cache),
                            "--workers", "1"], env=env, cwd=tmp_path, text=True, capture_output=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    assert "extract  cached" in rerun.stdout and "(3 segment(s), 1 kept, on 1 worker(s))" in rerun.stdout, rerun.stdout
    local = Store(tmp_path / "local")
    from crowdflow.pipeline import run_pipeline

    run_pipeline(p, store=local)
    assert _outputs(store) == _outputs(local)


@pytest.mark.slow
def test_local_workers_start_without_the_malloc_trim_threshold(monkeypatch):
    """dask's default MALLOC_TRIM_THRESHOLD_ made extract's segments cost 1.6x the CPU on a worker."""
    from crowdflow.cluster.submit import connect

    # a nanny sets it in its own process too, so an earlier cluster of this test process left it here
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)

    with connect(None, 1) as client:
        env = next(iter(client.run(lambda: {k: os.environ.get(k) for k in ("MALLOC_TRIM_THRESHOLD_",
                                                                          "OMP_NUM_THREADS")}).values()))
    assert env == {"MALLOC_TRIM_THRESHOLD_": None, "OMP_NUM_THREADS": "1"}


SITE_GATE = '''"""sitecustomize of the test's processes: grid's segments after the first wait for a gate that never opens."""
import os, time


def _gate():
    import crowdflow.flow.grid_segments as gs

    orig = gs.grid_segment

    def gated(flow_path, p, i, out, **kw):
        while i > 0 and not os.path.exists({gate!r}):
            time.sleep(0.1)
        return orig(flow_path, p, i, out, **kw)
    gs.grid_segment = gated


_gate()
'''


def _session_processes(sid: int) -> list[int]:
    """The live processes of session sid (from /proc: field 6 of each process's stat)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # ended meanwhile
        if int(fields[3]) == sid and fields[0] != "Z":
            out.append(int(stat.parent.name))
    return out


@pytest.mark.slow  # alone it passes in 22-25 s; in a full-suite session it timed out twice (cause not found)
@pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="needs /proc (Linux) to see the run's processes")
def test_ctrl_c_stops_a_local_cluster_run_at_once_with_one_line(tmp_path):
    """A terminal's Ctrl-C (SIGINT to the whole foreground group) while a worker is stuck in a grid
    segment: exit 130 with one `interrupted` line and no traceback (before, every worker printed its
    KeyboardInterrupt), no process of the run left behind, extract's entry and grid's finished
    segment kept for the rerun."""
    import signal
    import time

    (tmp_path / "site").mkdir()
    (tmp_path / "site" / "sitecustomize.py").write_text(SITE_GATE.format(gate=str(tmp_path / "gate")))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(tmp_path / "site")}
    p = _pipeline(tmp_path / "in", 0, frames=40, segment=0.2)
    cache = tmp_path / "cache"
    # output to files, not pipes: a pipe stays open while any process of the run holds it
    with open(tmp_path / "out.txt", "w") as fo, open(tmp_path / "err.txt", "w") as fe:
        run = subprocess.Popen([sys.executable, "-m", "crowdflow.cli.main", "run", str(p), "--workers", "2",
                                "--cache-dir", str(cache)], env=env, cwd=tmp_path, text=True, start_new_session=True,
                               stdout=fo, stderr=fe)
    try:
        _wait_for(lambda: any(cache.glob("grid/*/*.work/segment-000000.nc")), "grid's first segment", run)
        time.sleep(1.0)  # the second segment's task is on a worker, waiting at the gate
        os.killpg(run.pid, signal.SIGINT)
        run.wait(timeout=120)  # a hang, not a timing check
    finally:
        if run.poll() is None:
            os.killpg(run.pid, signal.SIGKILL)
            run.wait()
    out, err = (tmp_path / "out.txt").read_text(), (tmp_path / "err.txt").read_text()
    text = out + err
    assert run.returncode == 130, text
    assert "Traceback" not in text and "KeyboardInterrupt" not in text, text
    assert [line for line in err.splitlines() if line.strip()][-1].startswith("interrupted: the stages finished")
    deadline = time.monotonic() + 30.0
    try:
        while left := _session_processes(run.pid):
            assert time.monotonic() < deadline, f"processes of the run still alive: {left}"
            time.sleep(0.2)
    finally:
        for pid in _session_processes(run.pid):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
    assert [e.stage for e in Store(cache).entries()] == ["extract"]
    assert list(cache.glob("grid/*/*.work/segment-000000.nc"))
