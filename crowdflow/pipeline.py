"""Pipelines: a chain of stages from a TOML file, each fed by the one before, through the cache.

    [[stage]]
    name = "extract"        # the verb
    preset = "medium"       # that stage's parameters, as its Params dataclass names them
    video = "clip.mp4"      # an input, as a path relative to this file (else the earlier stage's)

Every table is read the same way: keys that name one of the stage's inputs (its `Slot`s) are
paths, the other keys build its `Params`. An input not given comes from the latest earlier
stage that produces it (extract reads synth's video, grid reads extract's flow, ...). Every stage
runs through the cache, so a second run is all cache hits and a changed parameter reruns only
that stage and those after it. A stage with a `prefetch` may start work in a background process
before its turn (eval fits its baselines while train runs; `crowdflow.stages.prefetch`).
"""

from __future__ import annotations

import time
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from crowdflow import resources
from crowdflow.cache import StageResult, Store
from crowdflow.errors import BadInput
from crowdflow.stages import NAMES, make_params, run, spec
from crowdflow.stages.prefetch import Prefetcher, Step
from crowdflow.stages.prefetch import enabled as prefetch_enabled

def pipeline_path(name_or_path: str | Path) -> Path:
    """A pipeline file, or the name of a built-in or user pipeline (`demo`: pipelines/demo.toml)."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    entry = resources.find(resources.PIPELINES, str(name_or_path)) if path.suffix != ".toml" else None
    if entry is None:
        known = ", ".join(resources.names(resources.PIPELINES))
        raise BadInput(f"pipeline file not found: {path}", f"pass a pipeline .toml or one of: {known}")
    return Path(str(entry.path))


def load_pipeline(path: Path) -> list[tuple[str, dict[str, Any]]]:
    """Read a pipeline TOML (or a named pipeline, see `pipeline_path`): a list of (stage name, table)."""
    path = pipeline_path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise BadInput(f"{path} is not valid TOML ({exc})", "fix the file") from exc
    unknown = sorted(set(doc) - {"stage", "description"})
    if unknown:
        raise BadInput(f"{path}: unknown top-level key(s) {', '.join(unknown)}", "valid: description, [[stage]]")
    stages = doc.get("stage", [])
    if not stages:
        raise BadInput(f"{path} has no [[stage]] tables", "add at least one [[stage]] with a name")
    if not isinstance(stages, list) or not all(isinstance(t, dict) for t in stages):
        raise BadInput(f"{path}: 'stage' is not a list of tables", 'write each stage as [[stage]] with name = "..."')
    out = []
    for i, table in enumerate(stages):
        table = dict(table)
        name = table.pop("name", None)
        if name not in NAMES:
            raise BadInput(f"{path}: stage {i + 1} has name {name!r}", f"valid stage names: {', '.join(NAMES)}")
        out.append((name, table))
    return out


def _as_path(value: Any, base: Path) -> Any:
    """A table's input value: a path relative to the pipeline file where such a file exists, else as written."""
    if isinstance(value, list):
        return [_as_path(v, base) for v in value]
    if not isinstance(value, str):
        raise BadInput(f"input {value!r} is not a path", "write inputs as paths in quotes")
    q = Path(value)
    if q.is_absolute():
        return q
    return base / q if (base / q).exists() else value


def split_table(name: str, table: dict[str, Any], base: Path) -> tuple[dict[str, Any], Any]:
    """A stage table -> (inputs by slot name, the stage's Params)."""
    sp = spec(name)
    slots = {s.name for s in sp.slots}
    for s in sp.slots:
        if isinstance(table.get(s.name), list) and not s.many:
            raise BadInput(f"stage {name}: {s.name} takes one path, not a list", f'write {s.name} = "PATH"')
    inputs = {k: _as_path(v, base) for k, v in table.items() if k in slots}
    params = make_params(sp.params, {k: v for k, v in table.items() if k not in slots}, stage=name)
    return inputs, params


def run_pipeline(path: Path, *, store: Store, force: bool = False,
                 report: Callable[[str], None] = lambda s: None, prefetch: bool | None = None) -> dict[str, StageResult]:
    """Run every stage of a pipeline file in order; returns the results by stage name.

    prefetch: let stages with a `prefetch` start work in the background before their turn (eval's
    baseline fits beside train; `crowdflow.stages.prefetch`); None: unless `$CROWDFLOW_PREFETCH` is 0.
    """
    path = pipeline_path(path)
    tables = load_pipeline(path)
    steps = [(name, *split_table(name, table, path.parent)) for name, table in tables]  # all checked first
    results: dict[str, StageResult] = {}
    t0 = time.perf_counter()
    profile = []
    ahead = (Prefetcher({n: spec(n) for n, _, _ in steps}, [Step(*s) for s in steps], store=store, report=report,
                        force=force) if prefetch_enabled(prefetch) else None)
    try:
        for k, (name, inputs, params) in enumerate(steps):
            sp = spec(name)
            if ahead is not None:
                ahead.before(k, results)
            w0, c0 = time.perf_counter(), time.process_time()
            results[name] = run(sp, inputs, params, store=store, force=force, report=report, earlier=results)
            if ahead is not None:
                ahead.after(k, results)
            profile.append(f"{name} {time.perf_counter() - w0:.1f}/{time.process_time() - c0:.1f}")
            if sp.show is not None:
                sp.show(results[name])
    finally:
        if ahead is not None:
            ahead.close()
    profile += ahead.profile if ahead is not None else []
    n_cached = sum(r.cached for r in results.values())
    report(f"[bold]pipeline[/] {path.name}: {len(steps)} stage(s), {n_cached} cached, "
           f"{len(steps) - n_cached} computed, {time.perf_counter() - t0:.1f} s")
    # wall / CPU seconds of this process per stage: on a loaded machine the CPU time is the stage's cost
    report(f"[bold]pipeline[/] wall/cpu s: {', '.join(profile)}")
    return results
