"""The cluster client: submit a plan to `dask.distributed`, show progress, turn faults into one line.

`run_on_cluster` connects to a scheduler (`--scheduler ADDRESS`) or starts a LocalCluster of N
single-threaded worker processes on this machine (`--workers N`), prints the dashboard link,
submits each stage of every pipeline once the entries it reads are in the cache: a plain stage
as one task, a segmented one (extract, grid, analyze) as an open task, one task per segment (so one
long video spreads over the workers) and a join; a bar counts the segments done across the cluster.
Faults: a task that raises is retried `retries` times, but a segment's bad input comes back as its
result (`SegmentDone.error`, raised here) and is not retried: it would fail again; a task whose worker dies is
rescheduled on another worker by the scheduler (up to `distributed.scheduler.allowed-failures`);
what a dead worker left is only a temporary folder. A lost scheduler is one line: the entries
finished so far are in the cache, and the same command run again finds them. Ctrl-C stops the
local cluster's workers with it (they ignore the terminal's SIGINT: the client closes the cluster).
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from crowdflow.cache import StageResult, Store
from crowdflow.cluster.plan import Task, plan
from crowdflow.cache.segmented import Opened
from crowdflow.cluster.task import Done, compute_entry, join_task, open_stage, segment_task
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
    """A lost scheduler is our one error line, not distributed's tracebacks on the client's log.

    distributed sets levels on its own loggers (`distributed.client`, ...), so each is quietened.
    After a lost scheduler they stay quiet: the client's reconnect task logs its cancellation
    while the process exits, after this block.
    """
    names = ["distributed"] + [n for n in logging.root.manager.loggerDict if n.startswith("distributed.")]
    levels = {n: logging.getLogger(n).level for n in names}
    for n in names:
        logging.getLogger(n).setLevel(logging.CRITICAL)
    try:
        yield
    except ClusterLost:
        raise
    except BaseException:
        _restore(levels)
        raise
    _restore(levels)


def _restore(levels: dict[str, int]) -> None:
    for n, level in levels.items():
        logging.getLogger(n).setLevel(level)


# dask's nannies give workers MALLOC_TRIM_THRESHOLD_=65536; on a worker, extract's segments then took
# 1.6x the CPU time of the same segments in a plain process (19.4 s against 12.0 s, one 8 s clip of
# vtest.avi), so the local cluster's workers start without it (None unsets it; the thread caps stay)
WORKER_ENV = {"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}


@contextlib.contextmanager
def connect(scheduler: str | None, workers: int | None) -> Iterator[object]:
    """A dask Client of the scheduler at `scheduler`, or of a LocalCluster of `workers` processes here.

    Not made dask's default scheduler: tasks go by `client.submit` alone, and a process that runs
    pipelines on a cluster and then on its own (two clients in threads, the tests) keeps dask's
    own configuration (a default left behind made xarray's dask reads ask for a closed client)."""
    distributed = _need_distributed()
    if (scheduler is None) == (workers is None):
        raise BadInput("give one of --scheduler ADDRESS or --workers N", "e.g. --workers 2 for this machine")
    if workers is not None:
        check_workers(workers)
        import dask

        with dask.config.set(WORKER_ENV):
            with _children_ignore_sigint():
                cluster = distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                                   silence_logs=logging.ERROR)
            with cluster, distributed.Client(cluster, set_as_default=False) as client:
                yield client
        return
    check_address(scheduler)
    try:
        client = distributed.Client(scheduler, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise BadInput(f"cannot reach the dask scheduler at {scheduler} ({_first_line(exc)})",
                       "start it (`dask scheduler`) or check --scheduler") from None
    try:
        yield client
    finally:
        with contextlib.suppress(Exception):
            client.close(timeout=2)


WORKERS_PER_CPU = 2  # local worker processes per CPU at most: more only contend (12 on 2 CPUs missed heartbeats)


def check_workers(workers: int) -> None:
    """Refuse a local cluster of fewer than one or more than WORKERS_PER_CPU x this machine's CPUs processes
    (each is a Python with torch, about 70 MB; 1000 of them would not fit in memory)."""
    from crowdflow.limits import usable_cpus

    most = WORKERS_PER_CPU * usable_cpus()
    if workers < 1:
        raise BadInput(f"--workers {workers} must be >= 1", "e.g. --workers 2")
    if workers > most:
        raise BadInput(f"--workers {workers} is more than {most} ({WORKERS_PER_CPU} per CPU of this machine's "
                       f"{usable_cpus()})",
                       f"give --workers {usable_cpus()}, or --scheduler ADDRESS of a larger cluster")


SOCKET_SCHEMES = ("tcp", "tls", "ws", "wss")


def check_address(scheduler: str) -> None:
    """Refuse a malformed --scheduler address, or a host:port that refuses a connection, at once.

    dask's Client, given either, waits out its timeout and then, half made, prints a traceback
    from its __del__ at exit; a socket probe answers a refused port or an unknown host at once."""
    from distributed.comm import parse_address
    from distributed.comm.addressing import parse_host_port
    from distributed.comm.registry import backends

    hint = "give tcp://HOST:PORT of a running `dask scheduler`, e.g. --scheduler tcp://127.0.0.1:8786"
    try:
        scheme, loc = parse_address(scheduler)
        host, port = parse_host_port(loc) if scheme in SOCKET_SCHEMES else (None, None)
    except (ValueError, TypeError) as exc:
        raise BadInput(f"--scheduler {scheduler!r} is not a scheduler address ({_first_line(exc)})", hint) from None
    if scheme not in backends:
        raise BadInput(f"--scheduler {scheduler!r} has an unknown protocol {scheme}://", hint)
    if scheme in SOCKET_SCHEMES:
        if not host or not 0 < int(port) < 65536:
            raise BadInput(f"--scheduler {scheduler!r} needs a host and a port from 1 to 65535", hint)
        _probe(scheduler, host, int(port))


def _probe(scheduler: str, host: str, port: int) -> None:
    import socket

    try:
        socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as exc:
        raise BadInput(f"cannot reach the dask scheduler at {scheduler} ({exc.strerror or _first_line(exc)})",
                       "start it (`dask scheduler`) or check --scheduler") from None


@contextlib.contextmanager
def _children_ignore_sigint() -> Iterator[None]:
    """Processes started inside the block (the local cluster's nannies, and the workers they start)
    ignore SIGINT, a disposition they inherit. A terminal's Ctrl-C goes to its whole foreground
    process group: without this every worker printed its own KeyboardInterrupt traceback, while the
    client alone decides (it cancels the run and closes the cluster, which stops the workers)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, before)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def segment_key(opened: Opened, i: int) -> str:
    """The dask key of segment i of an entry: by its cache key, so two clients (two pipelines, two
    paths to one video) on one scheduler share the task."""
    return f"{opened.stage}-{opened.key[:16]}-segment-{i:06d}" + ("-force" if opened.force else "")


class Driver:
    """Submits each task once the entries it reads are done: a plain stage as one task, a segmented
    stage as an open task, then (its segment count known) one task per segment and a join.

    The bar counts segments across the cluster (a stage run as one task, or found in the cache,
    counts one); its total grows as open tasks say how many segments there are.
    """

    def __init__(self, client, tasks: list[Task], root: Path, *, force: bool, retries: int, bar, job) -> None:
        from distributed import as_completed

        self.client, self.root, self.force, self.retries = client, str(root), force, retries
        self.bar, self.job = bar, job
        self.waiting = list(tasks)
        self.done: dict[str, Done] = {}
        self.role: dict[str, tuple[str, Task]] = {}  # dask key -> (what, task)
        self.futures: list = []  # held, so the scheduler keeps every result until the run ends
        self.ac = as_completed(loop=client.loop)  # not the default client: none is made default

    def _submit(self, what: str, t: Task, fn, *args, key: str):
        fut = self.client.submit(fn, *args, key=key, retries=self.retries, pure=False)
        self.role[fut.key] = (what, t)
        self.futures.append(fut)
        self.ac.add(fut)
        return fut

    def submit_ready(self) -> None:
        """Submit every waiting task whose upstream entries are done."""
        for t in list(self.waiting):
            if not all(tid in self.done for tid in t.deps.values()):
                continue
            deps = {name: self.done[tid] for name, tid in t.deps.items()}
            fn = open_stage if t.segmented else compute_entry
            self._submit("open" if t.segmented else "entry", t, fn, t.stage, t.inputs, t.params, self.root,
                         self.force, deps, key=f"{t.id}-open" if t.segmented else t.id)
            self.waiting.remove(t)

    def handle(self, fut) -> None:
        """One finished future: its stage done, or its segments and join submitted."""
        what, t = self.role[fut.key]
        result = fut.result()
        if what == "segment":
            if result.error is not None:  # a bad input, returned so that it is not retried
                self.client.cancel(self.futures)
                raise result.error
            self.bar.advance(self.job)
            return
        if what == "open" and isinstance(result, Opened):
            n = result.count
            self.bar.update(self.job, total=self.bar.tasks[0].total + n - 1)
            parts = [self._submit("segment", t, segment_task, t.stage, result, i, i == n - 1,
                                  key=segment_key(result, i)) for i in range(n)]
            self._submit("join", t, join_task, t.stage, result, *parts, key=f"{t.id}-join")
            return
        self.done[t.id] = result
        for line in result.lines:
            self.bar.console.print(f"{line}  [dim]({result.worker})[/]")
        if what != "join":
            self.bar.advance(self.job)
        self.submit_ready()

    def run(self) -> dict[str, Done]:
        self.submit_ready()
        for fut in self.ac:
            if fut.status == "error":
                exc = fut.exception()
                self.client.cancel(self.futures)
                raise _failed(exc, self.role[fut.key][1])
            if fut.status == "cancelled":
                raise ClusterLost("cancelled")
            self.handle(fut)
        return self.done


def _lost(client, scheduler: str, n_done: int, n_all: int) -> ClusterLost:
    where = scheduler or "the local cluster"
    return ClusterLost(f"lost the dask scheduler at {where} after {n_done} of {n_all} stage(s); "
                       "the finished entries and segments are in the cache",
                       "rerun the same command: it picks up from the cache")


def _failed(exc: BaseException, task: Task) -> CrowdflowError:
    if isinstance(exc, CrowdflowError):
        return exc
    if type(exc).__name__ == "KilledWorker":
        return CrowdflowError(f"{task.stage} of {task.pipeline}: its workers died each time it ran ({_first_line(exc)})",
                              "check the workers' memory and logs; finished entries are in the cache", exit_code=1)
    return from_unexpected(exc, task.stage)


def gather(client, tasks: list[Task], root: Path, *, force: bool, retries: int = RETRIES,
           scheduler: str | None) -> dict[str, Done]:
    """Run every task on the cluster, printing each stage's status lines as it ends, under a bar of
    segments done across the cluster."""
    from crowdflow.ui import progress

    with progress("segments") as bar:
        job = bar.add_task("cluster", total=len(tasks))
        driver = Driver(client, tasks, root, force=force, retries=retries, bar=bar, job=job)
        try:
            return driver.run()
        except ClusterLost:
            raise _lost(client, scheduler, len(driver.done), len(tasks)) from None
        except CrowdflowError:
            raise
        except Exception as exc:  # noqa: BLE001 - comm errors, cancelled futures: the scheduler is gone
            if client.status in ("running", "connecting") and not _is_comm_error(exc):
                raise
            raise _lost(client, scheduler, len(driver.done), len(tasks)) from None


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
    _need_distributed()  # importing it configures its loggers: before they are quietened
    with _quiet_client_logs(), connect(scheduler, workers) as client:
        n = len(client.scheduler_info().get("workers", {}))
        report(f"cluster  {client.dashboard_link}  ({n} worker(s); cache {root})")
        t1 = time.perf_counter()
        done = gather(client, tasks, root, force=force, retries=retries, scheduler=scheduler)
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
    segments = sum(len(d.segment_workers) for d in done.values())
    report(f"[bold]cluster[/]  {len(tasks)} stage(s), {segments} segment task(s) in {seconds:.1f} s "
           f"({busy:.1f} s of stage time; {started:.1f} s to start or reach the cluster)")
