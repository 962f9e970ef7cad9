"""Background work a later stage starts while earlier stages run (eval fits its baselines beside train).

A stage may declare `StageSpec.prefetch`: given a `Lookahead` (the inputs of its that are final
already, the steps that will produce the others, its parameters), it returns a `Job` or None
(not yet, or nothing to do). A pipeline asks before each of its stages runs; a job goes to a
process of its own (`python -m crowdflow.stages.prefetch`: a fresh interpreter, one torch thread) that
writes cache entries only through the cache's own protocol (`run_stage`: a lock per key, a
temporary folder, one os.replace), so the stage that needs the same key later waits for it or
finds it done, and never gets anything but what it would have computed itself. A job that
fails only says so: the stage then computes what is missing. At its stage's turn the pipeline
waits for the job (or stops it where the stage finds its own entry in the cache); a stage with
`StageSpec.overlap_prefetch` starts beside its still-running job instead and calls
`await_own_job()` where it needs the job's entries (eval rolls its models out first, then waits
for its baselines' fits), and the pipeline reaps the job after the stage at the latest; where the
pipeline fails or is interrupted it stops it (SIGTERM: the job's temporary folders go, its locks
are released). `CROWDFLOW_PREFETCH=0` (or `--no-prefetch`) turns every prefetch off.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ENV_PREFETCH = "CROWDFLOW_PREFETCH"
CHILD_MODULE = "crowdflow.stages.prefetch"  # run as `python -m` for a job's process
STOP_WAIT_S = 30.0  # how long a stopped job may take to clean up before it is killed


def enabled(flag: bool | None = None) -> bool:
    """Whether pipelines prefetch: the flag where given, else `$CROWDFLOW_PREFETCH` (default on; 0/no/off: off)."""
    if flag is not None:
        return flag
    return os.environ.get(ENV_PREFETCH, "1").strip().lower() not in ("0", "no", "off", "false")


@dataclass(frozen=True)
class Step:
    """A pipeline step as a prefetch sees it: its stage, the inputs known now, its Params."""

    name: str
    inputs: dict[str, Any]
    params: Any


@dataclass(frozen=True)
class Lookahead:
    """What a stage's prefetch knows before its turn.

    Attributes:
        inputs: slot -> value (Path or Entry, a list for `many` slots) of the slots whose value is final
            now: given, or the artifact of a finished stage that no stage before this one replaces.
        pending: slot -> the step that will produce it (not run yet), its own known inputs filled in.
        params: the stage's Params.
        before: the name of the stage that runs next (the one the job would run beside).
    """

    inputs: dict[str, Any]
    pending: dict[str, Step]
    params: Any
    before: str = ""


@dataclass(frozen=True)
class Job:
    """Work for a background process.

    Attributes:
        what: a short description for the status line (`fitting simvp, damped`).
        fn: a module-level function `fn(store, *args) -> str` (picklable, so a spawned process can import
            it); returns a one-line summary of what it did.
        args: its arguments (picklable: paths, entries, frozen dataclasses).
    """

    what: str
    fn: Callable[..., str]
    args: tuple = ()


def _exit_on_term(signum, frame) -> None:
    raise SystemExit(128 + signum)


def _child_main() -> None:
    """A job's process (`python -m crowdflow.stages.prefetch`): the job pickled on stdin, the outcome
    ("ok" | "stopped" | "error", line, cpu s) pickled on stdout. One torch thread; SIGTERM raises
    SystemExit, so `run_stage` removes its temporary folder and releases its lock on the way out."""
    signal.signal(signal.SIGTERM, _exit_on_term)
    result = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # whatever the job prints goes where stderr goes, not into the result
    c0 = time.process_time()
    try:
        paths, job, root = pickle.load(sys.stdin.buffer)
        sys.path[:0] = [p for p in paths if p not in sys.path]  # the job's module, where the parent found it
        fn, args = pickle.loads(job)
        import torch

        torch.set_num_threads(1)
        from crowdflow.cache.store import Store

        out = ("ok", str(fn(Store(Path(root)), *args)))
    except (SystemExit, KeyboardInterrupt):  # stopped, or Ctrl-C: the cache cleaned up on the way out
        out = ("stopped", "")
    except BaseException as exc:  # noqa: BLE001 - a failed prefetch only says so; the stage computes itself
        out = ("error", (f"{type(exc).__name__}: {exc}".strip().splitlines() or ["?"])[0][:200])
    with contextlib.suppress(OSError):
        pickle.dump((*out, time.process_time() - c0), result)
        result.close()


@dataclass
class Running:
    """A started job: its process (whose stdout carries the outcome) and when it started."""

    stage: str
    job: Job
    process: subprocess.Popen
    t0: float = field(default_factory=time.perf_counter)
    cpu_s: float = 0.0
    wall_s: float = 0.0

    def alive(self) -> bool:
        return self.process.poll() is None

    def _outcome(self) -> tuple[str, str, float] | None:
        try:
            got = pickle.loads(self.process.stdout.read())
        except Exception:  # noqa: BLE001 - nothing (or half) written: the process died
            return None
        finally:
            self.process.stdout.close()
        return got if isinstance(got, tuple) and len(got) == 3 else None

    def finish(self, *, wait: bool) -> str:
        """Wait for the job (wait=True) or stop it (SIGTERM, then SIGKILL after STOP_WAIT_S); reap the
        process; returns what the status line says of it."""
        if not wait and self.alive():
            self.process.terminate()
            try:
                self.process.wait(STOP_WAIT_S)
            except subprocess.TimeoutExpired:
                self.process.kill()
        self.process.wait()
        got = self._outcome()
        wall = self.wall_s = time.perf_counter() - self.t0
        kind, line, self.cpu_s = got if got is not None else ("", "", 0.0)
        if not wait and kind in ("", "stopped"):
            return f"stopped after {wall:.1f} s"
        if kind in ("", "stopped"):
            return (f"[yellow]ended without a result (exit code {self.process.returncode}); the stage computes "
                    "what it needs itself[/]")
        if kind == "error":
            return f"[yellow]failed ({line}); the stage computes what it needs itself[/]"
        return f"{line} ({wall:.1f}/{self.cpu_s:.1f} s wall/cpu)"


def start(stage: str, job: Job, *, root: Path) -> Running:
    """Start a job in a process of its own: a fresh interpreter (`sys.executable -m`), so nothing of this
    one (threads, locks, a script's unguarded main) comes along; its stderr is dropped (it only says how
    it ended)."""
    payload = pickle.dumps((list(sys.path), pickle.dumps((job.fn, job.args)), str(root)))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", CHILD_MODULE],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env)
    try:
        proc.stdin.write(payload)
    except BrokenPipeError:
        pass  # it died at once: finish() says so
    finally:
        with contextlib.suppress(OSError):
            proc.stdin.close()
    return Running(stage=stage, job=job, process=proc)


# --- which inputs of a later step are final now ----------------------------------------------

def _slot_source(steps: Sequence[Step], target: int, upstream: tuple[str, ...]) -> int | None:
    """The step whose artifact a slot of step `target` takes (as `_from_earlier` picks it: the first
    upstream name that ran before, its latest run), or None."""
    for name in upstream:
        found = [i for i in range(target) if steps[i].name == name]
        if found:
            return found[-1]
    return None


def lookahead(specs: Mapping[str, Any], steps: Sequence[Step], target: int, done: int,
              results: Mapping[str, Any]) -> Lookahead:
    """What step `target` knows once steps 0..done-1 have run (`results` by stage name, as the pipeline
    keeps them): its given inputs, the artifacts of finished steps, and the steps still to run for the rest.

    specs: stage name -> StageSpec (its slots and route).
    """
    spec, step = specs[steps[target].name], steps[target]
    routes = spec.route(step.params) if spec.route is not None else {}
    known: dict[str, Any] = {}
    pending: dict[str, Step] = {}
    for slot in spec.slots:
        given = step.inputs.get(slot.name)
        if given is not None and not (slot.many and not given):
            known[slot.name] = list(given) if slot.many and isinstance(given, (list, tuple)) else (
                [given] if slot.many else given)
            continue
        src = _slot_source(steps, target, routes.get(slot.name, slot.upstream))
        if src is None:
            continue
        if src < done:
            entry = results[steps[src].name].entry
            known[slot.name] = [entry] if slot.many else entry
        else:
            inner = lookahead(specs, steps, src, done, results)
            pending[slot.name] = Step(name=steps[src].name, inputs=inner.inputs, params=steps[src].params)
    return Lookahead(inputs=known, pending=pending, params=step.params,
                     before=steps[done].name if done < len(steps) else "")


# --- a pipeline's prefetches ------------------------------------------------------------------

MAX_RUNNING = 1  # jobs at once: on 2 cores, one stage and one job

# the running stage's job, where it started beside it (overlap_prefetch): (wait for it, whether it still runs)
_OWN_JOB: list[tuple[Callable[[], None], Callable[[], bool]]] = []


def await_own_job() -> None:
    """Wait for the prefetch of the stage that runs now, where the pipeline left it running beside the
    stage (`StageSpec.overlap_prefetch`); at once otherwise (no pipeline, no prefetch, or done already)."""
    while _OWN_JOB:
        _OWN_JOB.pop()[0]()


def own_job_running() -> bool:
    """Whether the prefetch of the stage that runs now still runs beside it (`await_own_job` would wait)."""
    return any(alive() for _, alive in _OWN_JOB)


class Prefetcher:
    """The prefetches of one pipeline run.

    `before(k, results)` is called before step k runs: step k's own job is waited for (stopped
    instead where step k finds its entry in the cache: nothing of the job is needed), then each
    later step's `prefetch` is asked, and a job it returns starts beside step k, unless step k is
    a cache hit (nothing to run beside: the job would only delay its stage by its start, so it is
    asked again before the next step). `close()` stops what still runs (an error, Ctrl-C).
    """

    def __init__(self, specs: Mapping[str, Any], steps: Sequence[Step], *, store, report: Callable[[str], None],
                 force: bool = False) -> None:
        self.specs, self.steps, self.store, self.report, self.force = specs, list(steps), store, report, force
        self.waiting = [i for i, st in enumerate(self.steps) if specs[st.name].prefetch is not None]
        self.running: dict[int, Running] = {}
        self.profile: list[str] = []  # `eval-prefetch wall/cpu` of each job, for the pipeline's profile line

    def before(self, k: int, results: Mapping[str, Any]) -> None:
        if k in self.running:
            name = self.steps[k].name
            if self.specs[name].overlap_prefetch and (self.force or not self._cached(k, results)):
                self.report(f"{name:<9}starts beside its prefetch ({self.running[k].job.what})")
                _OWN_JOB[:] = [(lambda: self._settle(k, results) if k in self.running else None,
                                lambda: k in self.running and self.running[k].alive())]
            else:
                self._settle(k, results)
        self.waiting = [t for t in self.waiting if t > k]
        beside: bool | None = None  # whether step k computes (a job beside a cache hit only delays its stage)
        for t in list(self.waiting):
            if len([r for r in self.running.values() if r.alive()]) >= MAX_RUNNING:
                break
            name = self.steps[t].name
            try:
                job = self.specs[name].prefetch(lookahead(self.specs, self.steps, t, k, results))
            except Exception as exc:  # noqa: BLE001 - the stage itself says what is wrong at its turn
                self.report(f"{name:<9}[yellow]no prefetch ({type(exc).__name__}: {exc})[/]")
                self.waiting.remove(t)
                continue
            if job is None:
                continue
            if beside is None:
                beside = self.force or not self._cached(k, results)
            if not beside:
                break  # asked again before the next step
            self.waiting.remove(t)
            try:
                self.running[t] = start(name, job, root=self.store.root)
            except OSError as exc:
                self.report(f"{name:<9}[yellow]no prefetch (cannot start a process: {exc})[/]")
                continue
            self.report(f"{name:<9}prefetch: {job.what} beside {self.steps[k].name}")

    def after(self, k: int, results: Mapping[str, Any]) -> None:
        """Step k has run: its job, where it ran beside the step and the step never waited for it, is reaped
        (stopped where it still runs: the step has its cache entry now, nothing of the job is needed)."""
        _OWN_JOB.clear()
        if k in self.running:
            self._settle(k, results)

    def _cached(self, k: int, results: Mapping[str, Any]) -> bool:
        """Whether step k will find its entry in the cache (True where it cannot run: it fails at once)."""
        from crowdflow.stages.contract import is_cached

        step = self.steps[k]
        try:
            return is_cached(self.specs[step.name], step.inputs, step.params, store=self.store, earlier=results)
        except Exception:  # noqa: BLE001 - the stage fails with its own message when it runs
            return True

    def _settle(self, k: int, results: Mapping[str, Any]) -> None:
        """Step k's turn: wait for its job, or stop it where step k is a cache hit (or cannot run)."""
        run = self.running[k]  # kept there until reaped: Ctrl-C while waiting still stops it in close()
        step = self.steps[k]
        wait = self.force or not self._cached(k, results)
        if wait and run.alive():
            self.report(f"{step.name:<9}waiting for its prefetch ({run.job.what})")
        w0 = time.perf_counter()
        line = run.finish(wait=wait)
        del self.running[k]
        self.report(f"{step.name:<9}prefetch: {line}")
        # the job's own wall/cpu, and how long its stage waited for it (in the pipeline's time, in no stage's)
        self.profile.append(f"{step.name}-prefetch {run.wall_s:.1f}/{run.cpu_s:.1f} "
                            f"(waited {time.perf_counter() - w0:.1f})")

    def close(self) -> None:
        """Stop and reap every job still running (a step that never came, the pipeline failed)."""
        _OWN_JOB.clear()
        while self.running:
            _, run = self.running.popitem()
            run.finish(wait=False)


if __name__ == "__main__":
    _child_main()
