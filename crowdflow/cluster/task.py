"""What a worker runs: one stage through the stage contract, or one segment of it, into the shared cache.

`compute_entry` is a plain function of picklable values (no dask in it): the stage's inputs and
Params, the cache root, and the `Done` records of the tasks it reads (dask hands them over when
those tasks are finished). It runs `crowdflow.stages.run` with those entries as the pipeline's
earlier results, so the cache lock, the hit, the temporary folder and the one `os.replace` are
those of a run on one machine: an entry already in the cache is found, not recomputed; a worker
killed mid-task leaves only a temporary folder, swept by the next run of that stage.

A segmented stage (extract, grid: `Stage.segments`) runs as `open_stage` (the entry found, or
its segments planned), one `segment_task` per segment and one `join_task`
(crowdflow.cache.segmented): the segments of one entry spread over the workers.
"""

from __future__ import annotations

import os
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from crowdflow.cache import StageResult, Store
from crowdflow.cache.segmented import Opened, SegmentDone, join_entry, open_entry, run_segment
from crowdflow.cache.stage import cached_line
from crowdflow.errors import CrowdflowError
from crowdflow.stages import run, spec
from crowdflow.stages.contract import prepared


@dataclass(frozen=True)
class Done:
    """A finished task: the entry it computed or found, and where.

    Attributes:
        stage, key: the cache entry (`Store.load(stage, key)`).
        cached: it was in the cache already.
        seconds: the stage's time (lookup or compute).
        worker: `host:pid` of the worker process that ran it.
        lines: the stage's status lines, for the client to print.
        segment_workers: a segmented stage's segments, by index: the worker that ran each (the
            worker above ran the join); empty for a stage run as one task.
    """

    stage: str
    key: str
    cached: bool
    seconds: float
    worker: str
    lines: tuple[str, ...] = field(default=())
    segment_workers: tuple[str, ...] = field(default=())


def _worker() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def _earlier(store: Store, root: str, deps: dict[str, Done]) -> dict[str, StageResult]:
    """The entries of the tasks a stage reads, as a pipeline's earlier results."""
    earlier = {}
    for name, done in deps.items():
        entry = store.load(done.stage, done.key)
        if entry is None:
            raise CrowdflowError(f"{name} entry {done.key[:8]} is gone from the cache {root}",
                                 "rerun the same command: it is computed again", exit_code=1)
        earlier[name] = StageResult(entry=entry, cached=True, seconds=0.0)
    return earlier


def _quiet() -> None:
    from crowdflow import ui

    ui.console.quiet = True  # progress bars of a worker's stage would go to the worker's log


def compute_entry(stage: str, inputs: dict[str, Any], params: Any, root: str, force: bool,
                  deps: dict[str, Done]) -> Done:
    """Compute (or find) one cache entry of `stage` in the cache at `root`.

    Args:
        inputs: slot name -> Path (the pipeline's given inputs).
        params: the stage's Params.
        root: the cache root, a folder every worker reaches (a shared filesystem).
        deps: stage name -> the Done of the earlier task feeding that stage's slot.
    """
    _quiet()
    store = Store(Path(root))
    earlier = _earlier(store, root, deps)
    lines: list[str] = []
    sp = spec(stage)
    result = run(sp, inputs, params, store=store, force=force, report=lines.append, earlier=earlier)
    return Done(stage=stage, key=result.entry.key, cached=result.cached, seconds=result.seconds,
                worker=_worker(), lines=tuple(lines))


def open_stage(stage: str, inputs: dict[str, Any], params: Any, root: str, force: bool,
               deps: dict[str, Done]) -> Done | Opened:
    """A segmented stage's entry found in the cache (its Done), or its segments planned (Opened)."""
    _quiet()
    store = Store(Path(root))
    lines: list[str] = []
    st, prep = prepared(spec(stage), inputs, params, store=store, report=lines.append,
                        earlier=_earlier(store, root, deps))
    t0 = time.perf_counter()
    found = open_entry(st, inputs=prep.inputs, params=prep.params, store=store, force=force, label=prep.label,
                       report=lines.append)
    if isinstance(found, Opened):
        return found
    seconds = time.perf_counter() - t0
    lines.append(cached_line(stage, seconds, found.entry.short, prep.label))
    return Done(stage=stage, key=found.entry.key, cached=True, seconds=seconds, worker=_worker(), lines=tuple(lines))


def segment_task(stage: str, opened: Opened, i: int, last: bool) -> SegmentDone:
    """Segment i of an opened entry into its work folder (crowdflow.cache.segmented.run_segment)."""
    _quiet()
    return run_segment(spec(stage).stage, opened, i, last=last)


def join_task(stage: str, opened: Opened, *segments: SegmentDone) -> Done:
    """The entry of an opened key joined from its finished segments (or found, where another join was first)."""
    _quiet()
    lines: list[str] = []
    t0 = time.perf_counter()
    result = join_entry(spec(stage).stage, opened, list(segments), report=lines.append)
    made = [d for d in segments if not d.entry_found and d.record is not None]
    workers = sorted({d.worker for d in made})
    if result.cached:
        lines.append(cached_line(stage, time.perf_counter() - t0, result.entry.short, opened.label))
    else:
        kept = result.entry.manifest["meta"].get("resumed_segments", 0)
        lines.append(f"{stage:<9}[cyan]computed[/]  {result.seconds:.1f} s  {result.entry.short}  {opened.label}  "
                     f"[dim]({len(segments)} segment(s), {kept} kept, on {len(workers)} worker(s))[/]")
    return Done(stage=stage, key=result.entry.key, cached=result.cached, seconds=result.seconds, worker=_worker(),
                lines=tuple(lines), segment_workers=tuple(d.worker for d in sorted(segments, key=lambda d: d.index)))
