"""Pipelines on a dask.distributed LocalCluster: the same artifacts, faults, two clients, no dask without it."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from crowdflow.cache import Store
from crowdflow.cluster.plan import plan
from tests.conftest import write_translation_video

distributed = pytest.importorskip("distributed", reason="the cluster extra (dask.distributed) is not installed")


def _pipeline(folder: Path, k: int, *, video: Path | None = None) -> Path:
    """extract + grid of a short clip (12 frames, 96 x 128) in `folder`."""
    folder.mkdir(parents=True, exist_ok=True)
    if video is None:
        video = folder / f"clip{k}.avi"
        write_translation_video(video, shift=(0.6 + 0.2 * k, -0.3))
    path = folder / f"p{k}.toml"
    path.write_text(f'[[stage]]\nname = "extract"\nvideo = "{video}"\n\n[[stage]]\nname = "grid"\ndx = 16\n')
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
    from crowdflow.cluster.submit import run_on_cluster
    from crowdflow.pipeline import run_pipeline

    pipes = [_pipeline(tmp_path / "in", k) for k in range(2)]
    local, remote = Store(tmp_path / "local"), Store(tmp_path / "remote")
    for p in pipes:
        run_pipeline(p, store=local)
    done = run_on_cluster(pipes, store=remote, scheduler=cluster)
    assert len(done) == 4 and not any(d.cached for d in done.values())
    assert _outputs(remote) == _outputs(local) and len(_outputs(local)) == 4
    again = run_on_cluster(pipes, store=remote, scheduler=cluster)
    assert all(d.cached for d in again.values())  # an entry in the cache is never recomputed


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
    """Makes grid's first run, on whichever worker gets it, write half a file and kill its process."""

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

    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    marker = tmp_path / "killed"
    p = _pipeline(tmp_path / "in", 0)
    store = Store(tmp_path / "cache")
    with distributed.Client(cluster) as client:
        client.register_plugin(DieOnce(str(marker)))
        try:
            done = run_on_cluster([p], store=store, scheduler=cluster)
        finally:
            client.unregister_worker_plugin(DieOnce.name)
    killed = int(marker.read_text())
    grid = next(d for d in done.values() if d.stage == "grid")
    assert not grid.cached and not grid.worker.endswith(f":{killed}")
    entry = store.load("grid", grid.key, deep=True)  # complete, every hash as written
    assert entry is not None and entry.output("fields.nc").read_bytes()[:4] != b"half"
    assert not list(store.root.glob("grid/*/.tmp-*"))  # the dead worker's folder was swept


@pytest.mark.slow
def test_two_clients_compute_each_entry_once(tmp_path, cluster):
    from crowdflow.cluster.submit import run_on_cluster

    a = _pipeline(tmp_path / "a", 0)
    copy = tmp_path / "b" / "same.avi"  # the same bytes by another path: another task, the same cache key
    copy.parent.mkdir()
    shutil.copy(tmp_path / "a" / "clip0.avi", copy)
    b = _pipeline(tmp_path / "b", 0, video=copy)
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
    assert len(store.entries()) == 2
