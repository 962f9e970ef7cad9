"""One cache entry computed as segment tasks and a join, on many processes (a cluster's workers).

A stage that declares `Stage.segments` (extract, grid) can be run in three steps, each a plain
function of picklable values that any process reaching the cache folder may run:

    open_entry   under the key's lock: the entry if it is in the cache, else an `Opened` record
                 (the key, the inputs' keys, how many segments) after `segments.open` has left
                 the shared plan in the key's work folder
    run_segment  under the segment's own lock (`<key>.work/.lock-segment-<i>`): segment i's file
                 into the work folder with the atomic protocol; one finished already is kept
    join_entry   under the key's lock: the outputs from the finished segments into a temporary
                 folder, the manifest, one `os.replace`; the work folder removed

The cache stays the one source of truth: a segment that exists is finished (renamed into place
once complete), an entry exists only once joined, and a process killed mid-segment leaves only
a temporary file, which the next task of that segment sweeps under the segment's lock. Two
runs of one key (two clients, a rerun) share the work folder: each segment is computed once,
and the second join finds the entry. The entry is the same bytes `run_stage` writes in one
process (the same segment and join code).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from crowdflow.cache.stage import (InputValue, Stage, StageContext, StageResult, failed, input_keys, make_manifest,
                                   resolve)
from crowdflow.cache.store import MANIFEST, CorruptEntry, Store, locked
from crowdflow.errors import CrowdflowError


@dataclass(frozen=True)
class Opened:
    """An entry to be computed in segments: what its segment and join tasks need (picklable).

    Attributes:
        stage: the stage's name; key: the entry's cache key; root: the cache folder.
        inputs: name -> FileInput | Artifact; params: the stage's parameters (of the key and not).
        keys, described: the inputs' hashes and their manifest descriptions (hashed once, here).
        label: the manifest's label; force: recompute where the entry exists.
        count: how many segment tasks (the last goes on to the input's end).
        seconds: the time `open` took.
    """

    stage: str
    key: str
    root: str
    inputs: dict[str, InputValue]
    params: dict[str, Any]
    keys: dict[str, Any]
    described: dict[str, Any]
    label: str
    force: bool
    count: int
    seconds: float = 0.0

    @property
    def short(self) -> str:
        return self.key[:8]


@dataclass(frozen=True)
class SegmentDone:
    """A finished segment task.

    Attributes:
        index: the segment; record: what the stage's `segment` returned (None: the input has no
            such segment; also where the entry was already in the cache).
        seconds: the task's time; worker: `host:pid` of the process that ran it.
        entry_found: the entry was in the cache already, so nothing was computed.
        work_gone: the key's work folder was gone (a failed task of the key removed it): nothing was computed,
            and a join refuses to go on from it.
        error: the bad input the segment met (a `CrowdflowError`): returned, not raised, so a runner that
            retries failed tasks does not run it again (it would fail again); a join raises it.
    """

    index: int
    record: Any
    seconds: float
    worker: str = field(default_factory=lambda: f"{socket.gethostname()}:{os.getpid()}")
    entry_found: bool = False
    work_gone: bool = False
    error: CrowdflowError | None = None


def _context(opened: Opened, store: Store, out_dir: Path, report=None) -> StageContext:
    work = store.work_path(opened.stage, opened.key)
    return StageContext(inputs={k: resolve(v) for k, v in opened.inputs.items()}, params=dict(opened.params),
                        out_dir=out_dir, keys=opened.keys, report=report or (lambda line: None), store=store,
                        work_dir=work)


def _found(store: Store, stage: str, key: str) -> StageResult | None:
    """The key's entry where it is in the cache and whole (a corrupt one is removed: computed again)."""
    try:
        entry = store.load(stage, key)
    except CorruptEntry:
        store.remove(stage, key)
        return None
    return None if entry is None else StageResult(entry=entry, cached=True, seconds=0.0)


def open_entry(stage: Stage, *, inputs: Mapping[str, InputValue], params: Mapping[str, Any], store: Store,
               force: bool = False, label: str = "", report=None) -> StageResult | Opened:
    """The entry of (stage, inputs, params) where the cache has it, else the Opened record of its segments."""
    if stage.segments is None:
        raise TypeError(f"stage {stage.name} is not computed in segments")
    from crowdflow.cache.stage import stage_key

    t0 = time.perf_counter()
    keys, described = input_keys(inputs)
    params = dict(params)
    key = stage_key(stage, params, keys)
    opened = Opened(stage=stage.name, key=key, root=str(store.root), inputs=dict(inputs), params=params, keys=keys,
                    described=described, label=label, force=force, count=0)
    with store.lock(stage.name, key):
        store.sweep_temporaries(stage.name, key)
        found = None if force else _found(store, stage.name, key)
        if found is not None:
            return found
        work = store.work_path(stage.name, key)
        if force:
            shutil.rmtree(work, ignore_errors=True)
        ctx = _context(opened, store, work, report)
        try:
            adopted = dict(stage.segments.adopt(ctx)) if stage.segments.adopt is not None else {}
            if adopted:  # another client's plan: its segment tasks, shared by their dask keys
                if set(adopted) - set(stage.ignore):
                    raise TypeError(f"stage {stage.name} adopted result-changing parameters {sorted(adopted)}")
                opened = Opened(**{**opened.__dict__, "params": {**params, **adopted}})
                ctx = _context(opened, store, work, report)
            count = int(stage.segments.open(ctx))
        except BaseException as exc:
            failed(exc, stage.name, tmp=None, work=work, store=store)
            raise
    return Opened(**{**opened.__dict__, "count": max(1, count), "seconds": time.perf_counter() - t0})


@contextlib.contextmanager
def segment_lock(work: Path, i: int) -> Iterator[None]:
    """An exclusive lock on segment i of a work folder, across processes and machines sharing it."""
    with locked(Path(work) / f".lock-segment-{i:06d}"):
        yield


def _committed(store: Store, opened: Opened) -> bool:
    return not opened.force and (store.entry_path(opened.stage, opened.key) / MANIFEST).is_file()


def run_segment(stage: Stage, opened: Opened, i: int, *, last: bool) -> SegmentDone:
    """Segment i of an opened entry, finished in its work folder (kept where it is there already).

    Nothing is computed where the entry has been committed meanwhile (another client's join), or where the
    work folder is gone (a failed task of the key removed it: `work_gone`). A bad input the segment meets is
    returned as `error`, the work folder removed as on one machine; `join_entry` raises it.
    """
    t0 = time.perf_counter()
    store = Store(Path(opened.root))
    if _committed(store, opened):
        return SegmentDone(index=i, record=None, seconds=0.0, entry_found=True)
    work = store.work_path(opened.stage, opened.key)
    if not work.is_dir():  # a failed task of this key removed its work folder: its lock must not make it again
        return SegmentDone(index=i, record=None, seconds=0.0, work_gone=True)  # the failure is that task's to say
    try:
        with segment_lock(work, i):
            if _committed(store, opened):  # joined while this task waited for the lock
                return SegmentDone(index=i, record=None, seconds=0.0, entry_found=True)
            record = stage.segments.segment(_context(opened, store, work), i, last)
    except CrowdflowError as exc:  # a bad input fails again: the work folder goes, as on one machine
        try:
            failed(exc, stage.name, tmp=None, work=work, store=store)
        except CrowdflowError as full:  # a full disk says so
            exc = full
        return SegmentDone(index=i, record=None, seconds=time.perf_counter() - t0, error=exc)
    return SegmentDone(index=i, record=record, seconds=time.perf_counter() - t0)


def join_entry(stage: Stage, opened: Opened, done: list[SegmentDone], report=None) -> StageResult:
    """The entry of an opened key, joined from its finished segments (or found, where another join was first).

    done: every segment task's SegmentDone, in any order.
    """
    t0 = time.perf_counter()
    store = Store(Path(opened.root))
    with store.lock(opened.stage, opened.key):
        found = None if opened.force else _found(store, opened.stage, opened.key)
        if found is not None:
            return found
        errors = [d.error for d in sorted(done, key=lambda d: d.index) if d.error is not None]
        if errors:  # a segment's bad input is the run's error
            raise errors[0]
        gone = [d.index for d in done if d.work_gone]
        if gone:
            raise CrowdflowError(f"{opened.stage} {opened.short}: its work folder was removed while segment(s) "
                                 f"{', '.join(map(str, gone))} ran (another of its tasks failed)",
                                 "run the pipeline again", exit_code=1)
        tmp = store.tempdir(opened.stage, opened.key)
        ctx = _context(opened, store, tmp, report)
        records = [d.record for d in sorted(done, key=lambda d: d.index)]
        try:
            meta = stage.segments.join(ctx, records) or {}
            missing = [name for name in stage.outputs if not (tmp / name).is_file()]
            if missing:
                raise RuntimeError(f"stage {stage.name} did not write {', '.join(missing)}")
            busy = opened.seconds + sum(d.seconds for d in done) + time.perf_counter() - t0
            manifest = make_manifest(stage, opened.key, label=opened.label, params=opened.params,
                                     described=opened.described, seconds=busy, meta=meta)
            entry = store.commit(tmp, stage.name, opened.key, manifest)
            shutil.rmtree(ctx.work_dir, ignore_errors=True)
        except BaseException as exc:
            failed(exc, stage.name, tmp=tmp, work=ctx.work_dir, store=store)
            raise
    return StageResult(entry=entry, cached=False, seconds=busy)


__all__ = ["Opened", "SegmentDone", "join_entry", "open_entry", "run_segment", "segment_lock"]
