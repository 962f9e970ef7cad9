"""The cluster client: submit a plan to `dask.distributed`, show progress, turn faults into one line.

`run_on_cluster` connects to a scheduler (`--scheduler ADDRESS`) or starts a LocalCluster of N
single-threaded worker processes on this machine (`--workers N`), prints the dashboard link,
submits one task per stage of every pipeline (its upstream tasks as dask futures, so a stage
starts once its inputs are in the cache), and shows a progress bar of the tasks done across the
cluster. Faults: a task that raises is retried `retries` times; a task whose worker dies is
rescheduled on another worker by the scheduler (up to `distributed.scheduler.allowed-failures`);
what a dead worker left is only a temporary folder. A lost scheduler is one line: the entries
finished so far are in the cache, and the same command run again finds them.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from crowdflow.cache import StageResult, Store
from crowdflow.cluster.plan import Task, plan
from crowdflow.cluster.task import Done, compute_entry
from crowdflow.errors import BadInput, CrowdflowError, from_unexpected
from crowdflow.stages import spec

CONNECT_TIMEOUT_S = 10
RETRIES = 2


class ClusterLost(CrowdflowError):
    """The scheduler went away mid-run (exit code 1)."""

    def __init__(self, message: str, hint: str | None = None) -> None:
        super().__init__(message, hint, exit_code=1)


def _need_distributed():
    try:
        import distributed
    except ImportError:
        raise BadInput("--scheduler / --workers need dask.distributed, which is not installed",
                       "pip install 'crowdflow[cluster]'") from None
    return distributed


@contextlib.contextmanager
def _quiet_client_logs() -> Iterator[None]:
    """A lost scheduler is our one error line, not distributed's tracebacks on the client's log."""
    log = logging.getLogger("distributed")
    level = log.level
    log.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        log.setLevel(level)


@contextlib.contextmanager
def connect(scheduler: str | None, workers: int | None) -> Iterator[object]:
    """A dask Client of the scheduler at `scheduler`, or of a LocalCluster of `workers` processes here."""
    distributed = _need_distributed()
    if (scheduler is None) == (workers is None):
        raise BadInput("give one of --scheduler ADDRESS or --workers N", "e.g. --workers 2 for this machine")
    if workers is not None:
        if workers < 1:
            raise BadInput(f"--workers {workers} must be >= 1", "e.g. --workers 2")
        with distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                      silence_logs=logging.ERROR) as cluster, distributed.Client(cluster) as client:
            yield client
        return
    try:
        client = distributed.Client(scheduler, timeout=CONNECT_TIMEOUT_S)
    except (OSError, TimeoutError, ValueError) as exc:
        raise BadInput(f"cannot reach the dask scheduler at {scheduler} ({_first_line(exc)})",
                       "start it (`dask scheduler`) or check --scheduler") from None
    try:
        yield client
    finally:
        with contextlib.suppress(Exception):
            client.close(timeout=2)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def submit(client, tasks: list[Task], root: Path, *, force: bool, retries: int = RETRIES) -> dict[str, object]:
    """One future per task, each given its upstream tasks' futures (dask passes their Done)."""
    futures: dict[str, object] = {}
    for t in tasks:
        deps = {name: futures[tid] for name, tid in t.deps.items()}
        futures[t.id] = client.submit(compute_entry, t.stage, t.inputs, t.params, str(root), force, deps,
                                      key=t.id, retries=retries)
    return futures


def _lost(client, scheduler: str, n_done: int, n_all: int) -> ClusterLost:
    where = scheduler or "the local cluster"
    return ClusterLost(f"lost the dask scheduler at {where} after {n_done} of {n_all} task(s); "
                       "the finished entries are in the cache",
                       "rerun the same command: it picks up from the cache")


def _failed(exc: BaseException, task: Task) -> CrowdflowError:
    if isinstance(exc, CrowdflowError):
        return exc
    if type(exc).__name__ == "KilledWorker":
        return CrowdflowError(f"{task.stage} of {task.pipeline}: its workers died each time it ran ({_first_line(exc)})",
                              "check the workers' memory and logs; finished entries are in the cache", exit_code=1)
    return from_unexpected(exc, task.stage)


def gather(client, tasks: list[Task], futures: dict[str, object], *, scheduler: str | None,
           report: Callable[[str], None]) -> dict[str, Done]:
    """Wait for every task, printing each one's status lines as it ends, under a bar of tasks done."""
    from distributed import as_completed

    from crowdflow.ui import progress

    by_id = {t.id: t for t in tasks}
    done: dict[str, Done] = {}
    with progress("tasks") as bar:
        job = bar.add_task("cluster", total=len(tasks))
        try:
            for fut in as_completed(list(futures.values())):
                t = by_id[fut.key]
                if fut.status == "error":
                    exc = fut.exception()
                    client.cancel(list(futures.values()))
                    raise _failed(exc, t)
                if fut.status == "cancelled":
                    raise _lost(client, scheduler, len(done), len(tasks))
                result: Done = fut.result()
                done[t.id] = result
                for line in result.lines:
                    bar.console.print(f"{line}  [dim]({result.worker})[/]")
                bar.advance(job)
        except CrowdflowError:
            raise
        except Exception as exc:  # noqa: BLE001 - comm errors, cancelled futures: the scheduler is gone
            if client.status in ("running", "connecting") and not _is_comm_error(exc):
                raise
            raise _lost(client, scheduler, len(done), len(tasks)) from None
    return done


def _is_comm_error(exc: BaseException) -> bool:
    import asyncio

    from distributed.comm.core import CommClosedError

    return isinstance(exc, (CommClosedError, OSError, TimeoutError, asyncio.CancelledError)) or \
        type(exc).__name__ in ("FutureCancelledError", "CancelledError")


def run_on_cluster(pipelines: list[Path | str], *, store: Store, scheduler: str | None = None,
                   workers: int | None = None, force: bool = False, retries: int = RETRIES,
                   report: Callable[[str], None] = lambda s: None) -> dict[str, Done]:
    """Run pipelines on a dask cluster; returns the Done of every task by id.

    Every pipeline is read and checked before a cluster is started or reached.
    """
    tasks = plan(pipelines, force=force)
    root = store.root.absolute()
    t0 = time.perf_counter()
    with _quiet_client_logs(), connect(scheduler, workers) as client:
        n = len(client.scheduler_info().get("workers", {}))
        report(f"cluster  {client.dashboard_link}  ({n} worker(s); cache {root})")
        t1 = time.perf_counter()
        futures = submit(client, tasks, root, force=force, retries=retries)
        done = gather(client, tasks, futures, scheduler=scheduler, report=report)
        t2 = time.perf_counter()
    _summary(tasks, done, Store(root), seconds=t2 - t1, started=t1 - t0, report=report)
    return done


def _summary(tasks: list[Task], done: dict[str, Done], store: Store, *, seconds: float, started: float,
             report: Callable[[str], None]) -> None:
    """Each stage's `show` (eval's table, ...) in pipeline order, then one line per pipeline."""
    by_pipeline: dict[str, list[Task]] = {}
    for t in tasks:
        by_pipeline.setdefault(t.pipeline, []).append(t)
    for name, ts in by_pipeline.items():
        for t in ts:
            sp = spec(t.stage)
            if sp.show is not None:
                d = done[t.id]
                sp.show(StageResult(entry=store.load(d.stage, d.key), cached=d.cached, seconds=d.seconds))
        n_cached = sum(done[t.id].cached for t in ts)
        report(f"[bold]pipeline[/] {name}: {len(ts)} stage(s), {n_cached} cached, {len(ts) - n_cached} computed")
    busy = sum(d.seconds for d in done.values())
    report(f"[bold]cluster[/]  {len(tasks)} task(s) in {seconds:.1f} s ({busy:.1f} s of stage time; "
           f"{started:.1f} s to start or reach the cluster)")
