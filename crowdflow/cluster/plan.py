"""Pipelines as tasks: one per stage of each pipeline, each naming the earlier tasks it reads.

A segmented stage's task (extract, grid, analyze) becomes, on the cluster, an open task, a task per
segment and a join (crowdflow.cluster.submit): how many segments is known only once its input is.

A task's upstream artifacts are chosen as `run_pipeline` chooses them (`resolve_inputs` with the
pipeline's earlier stages), so a stage runs on the cluster with the same inputs as on one machine.
A task's id is a hash of its recipe (stage, parameters, inputs, upstream ids): the same stage of
the same pipeline, given twice or by two clients, is one dask task, and the cache's lock makes
two recipes that reach the same cache key compute it once.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from crowdflow.cache.hashing import canonical_json, hash_text
from crowdflow.pipeline import Later, LaterResult, is_bare_name, load_steps
from crowdflow.stages import resolve_inputs, spec


@dataclass(frozen=True)
class Task:
    """One stage of one pipeline, to be computed (or found) as one cache entry.

    Attributes:
        id: the dask key, a hash of the recipe (`<stage>-<16 hex>`).
        stage: the stage's verb.
        inputs: slot name -> absolute Path (or a list of them): the inputs the pipeline gives.
        params: the stage's Params.
        deps: stage name -> id of the earlier task whose entry feeds that stage's slot.
        pipeline: the pipeline file's name (for the summary line).
    """

    id: str
    stage: str
    inputs: dict[str, Any]
    params: Any
    deps: dict[str, str]
    pipeline: str

    @property
    def segmented(self) -> bool:
        """Computed as segment tasks and a join (extract, grid, analyze), not as one task."""
        return spec(self.stage).stage.segments is not None


def _absolute(slot: str, value: Any) -> Any:
    """Inputs as absolute paths: workers may run in another folder. A string that names no file or
    folder stays as written, and so does a scene's bare word: a name (`scene = "none"`, a dataset)."""
    if isinstance(value, list):
        return [_absolute(slot, v) for v in value]
    if isinstance(value, str) and (not Path(value).exists() or slot == "scene" and is_bare_name(value)):
        return value
    return Path(value).absolute()


def _deps(stage: str, inputs: dict[str, Any], params: Any, earlier: dict[str, str]) -> dict[str, str]:
    """The earlier tasks this stage reads, as `resolve_inputs` picks them (its errors included)."""
    pending = {name: LaterResult(Later(name)) for name in earlier}
    resolved = resolve_inputs(spec(stage), inputs, params, store=None, earlier=pending)
    picked = set()
    for value in resolved.values():
        for v in value if isinstance(value, list) else [value]:
            if isinstance(v, Later):
                picked.add(v.stage)
    return {name: earlier[name] for name in sorted(picked)}


def task_id(stage: str, inputs: dict[str, Any], params: Any, deps: dict[str, str], force: bool) -> str:
    """`<stage>-<hash>` of the recipe: the same recipe is the same dask task."""
    recipe = {"stage": stage, "version": spec(stage).stage.version, "params": dataclasses.asdict(params),
              "inputs": {k: [str(x) for x in v] if isinstance(v, list) else str(v) for k, v in inputs.items()},
              "deps": deps, "force": force}
    return f"{stage}-{hash_text(canonical_json(recipe))[:16]}"


def plan(pipelines: list[Path | str], *, force: bool = False) -> list[Task]:
    """Every stage of every pipeline as a Task, in an order where a task follows its deps.

    Every file is read and checked (names, keys, values, which earlier stage feeds which) before
    anything is submitted; a bad one is the same BadInput line as on one machine.
    """
    tasks: dict[str, Task] = {}
    for name in pipelines:
        path, steps = load_steps(name)  # every table and given input file checked
        earlier: dict[str, str] = {}
        for stage, inputs, params in steps:
            inputs = {k: _absolute(k, v) for k, v in inputs.items()}
            deps = _deps(stage, inputs, params, earlier)
            tid = task_id(stage, inputs, params, deps, force)
            tasks.setdefault(tid, Task(tid, stage, inputs, params, deps, path.name))
            earlier[stage] = tid
    return list(tasks.values())
