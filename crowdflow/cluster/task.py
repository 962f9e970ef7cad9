"""What a worker runs: one stage through the stage contract, its entry written into the shared cache.

`compute_entry` is a plain function of picklable values (no dask in it): the stage's inputs and
Params, the cache root, and the `Done` records of the tasks it reads (dask hands them over when
those tasks are finished). It runs `crowdflow.stages.run` with those entries as the pipeline's
earlier results, so the cache lock, the hit, the temporary folder and the one `os.replace` are
those of a run on one machine: an entry already in the cache is found, not recomputed; a worker
killed mid-task leaves only a temporary folder, swept by the next run of that stage.
"""

from __future__ import annotations

import os
import socket
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from crowdflow.cache import StageResult, Store
from crowdflow.errors import CrowdflowError
from crowdflow.stages import run, spec


@dataclass(frozen=True)
class Done:
    """A finished task: the entry it computed or found, and where.

    Attributes:
        stage, key: the cache entry (`Store.load(stage, key)`).
        cached: it was in the cache already.
        seconds: the stage's time (lookup or compute).
        worker: `host:pid` of the worker process that ran it.
        lines: the stage's status lines, for the client to print.
    """

    stage: str
    key: str
    cached: bool
    seconds: float
    worker: str
    lines: tuple[str, ...] = field(default=())


def compute_entry(stage: str, inputs: dict[str, Any], params: Any, root: str, force: bool,
                  deps: dict[str, Done]) -> Done:
    """Compute (or find) one cache entry of `stage` in the cache at `root`.

    Args:
        inputs: slot name -> Path (the pipeline's given inputs).
        params: the stage's Params.
        root: the cache root, a folder every worker reaches (a shared filesystem).
        deps: stage name -> the Done of the earlier task feeding that stage's slot.
    """
    from crowdflow import ui

    ui.console.quiet = True  # progress bars of a worker's stage would go to the worker's log
    store = Store(Path(root))
    earlier = {}
    for name, done in deps.items():
        entry = store.load(done.stage, done.key)
        if entry is None:
            raise CrowdflowError(f"{name} entry {done.key[:8]} is gone from the cache {root}",
                                 "rerun the same command: it is computed again", exit_code=1)
        earlier[name] = StageResult(entry=entry, cached=True, seconds=0.0)
    lines: list[str] = []
    sp = spec(stage)
    result = run(sp, inputs, params, store=store, force=force, report=lines.append, earlier=earlier)
    return Done(stage=stage, key=result.entry.key, cached=result.cached, seconds=result.seconds,
                worker=f"{socket.gethostname()}:{os.getpid()}", lines=tuple(lines))
