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

import dataclasses
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from crowdflow import resources
from crowdflow.cache import StageResult, Store
from crowdflow.errors import BadInput, require_file
from crowdflow.io.tomlfile import read_toml
from crowdflow.stages import NAMES, make_params, resolve_inputs, run, spec
from crowdflow.stages.prefetch import Prefetcher, Step
from crowdflow.stages.prefetch import enabled as prefetch_enabled

def pipeline_path(name_or_path: str | Path) -> Path:
    """A pipeline file, or the name of a built-in or user pipeline (`demo`: pipelines/demo.toml)."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    entry = resources.find(resources.PIPELINES, str(name_or_path)) if path.suffix != ".toml" else None
    if entry is None:  # not a file: require_file says whether it is missing or a folder
        known = ", ".join(resources.names(resources.PIPELINES))
        require_file(path, "pipeline file", f"pass a pipeline .toml or one of: {known}")
    return Path(str(entry.path))


def load_pipeline(path: Path) -> list[tuple[str, dict[str, Any]]]:
    """Read a pipeline TOML (or a named pipeline, see `pipeline_path`): a list of (stage name, table)."""
    path = pipeline_path(path)
    doc = read_toml(path, what=str(path), hint="fix the file")
    unknown = sorted(set(doc) - {"stage", "description"})
    if unknown:
        raise BadInput(f"{path}: unknown top-level key(s) {', '.join(unknown)}", "valid: description, [[stage]]")
    if not isinstance(doc.get("description", ""), str):
        raise BadInput(f"{path}: description = {doc['description']!r} is not a string",
                       'write description = "..." in quotes')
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


def _slot_value(slot: str, value: Any, base: Path) -> Any:
    """`_as_path`, except that a `scene` (predict's and simulate's, a name or a file) keeps a bare word (no
    folder, no suffix) as a name, as the command line does: `scene = "none"` or `"demo"` beside a file or
    folder of that name (`synth -o demo`) was read as that path; a file is written `./demo`."""
    if isinstance(value, str) and not value.strip():
        raise BadInput(f"input {value!r} is empty", "write a path in quotes, or leave the key out")
    if slot == "scene" and isinstance(value, str) and is_bare_name(value):
        return value
    return _as_path(value, base)


def is_bare_name(value: str) -> bool:
    """A word with no folder and no suffix (`demo`, `none`): a name, not a path."""
    return "/" not in value and "\\" not in value and not Path(value).suffix and value not in (".", "..")


def split_table(name: str, table: dict[str, Any], base: Path, *,
                file: Path | None = None) -> tuple[dict[str, Any], Any]:
    """A stage table -> (inputs by slot name, the stage's Params); file: the pipeline, for the error lines."""
    sp = spec(name)
    slots = {s.name for s in sp.slots}
    for s in sp.slots:
        if isinstance(table.get(s.name), list) and not s.many:
            raise BadInput(f"stage {name}: {s.name} takes one path, not a list", f'write {s.name} = "PATH"')
    where = f"{file}: stage '{name}'" if file else f"stage '{name}'"
    inputs = {}
    for k, v in table.items():
        if k in slots:
            try:
                inputs[k] = _slot_value(k, v, base)
            except BadInput as exc:  # `fields = 5` said "input 5 is not a path", naming neither key nor stage
                raise BadInput(f"{where}: {k} = {v!r}: {exc.message}", exc.hint) from None
    values = {k: v for k, v in table.items() if k not in slots}
    check_value_types(sp.params, values, where=where)
    try:
        params = make_params(sp.params, values, stage=name, inputs=[s.name for s in sp.slots])
    except BadInput as exc:  # the parameters' own checks speak of the CLI's flags: say the file's keys
        raise in_file_words(exc, sp, where=where) from None
    return inputs, params


def in_file_words(exc: BadInput, sp, *, where: str) -> BadInput:
    """A stage's BadInput said in a pipeline file's words: its flags that are the stage's keys as keys (`as_keys`),
    after the file and stage; exit code and kept work as they were."""
    keys = {f.name: str(f.type) for f in dataclasses.fields(sp.params)}
    return BadInput(f"{where}: {as_keys(exc.message, keys)}", exc.hint and as_keys(exc.hint, keys),
                    exit_code=exc.exit_code, keep_work=exc.keep_work)


_FLAG = re.compile(r"--([a-z][a-z0-9-]*)(?: (-?[0-9.][^\s;:)]*|'[^']*'))?")


def as_keys(text: str, keys: dict[str, str]) -> str:
    """A parameter check's words for a pipeline file, as TOML: `--dx -5` as `dx = -5`, `--horizon 2s` as
    `horizon = "2s"`, `--png` as `png = true` (a flag), `--every` as `every`; for the stage's keys only (keys:
    name -> type; other flags stay as they are)."""
    def one(m: re.Match) -> str:
        key = m[1].replace("-", "_")
        if key not in keys:
            return m[0]
        if not m[2]:
            return f"{key} = true" if keys[key].startswith("bool") else key
        value, trail = (m[2][:-1], ",") if m[2].endswith(",") else (m[2], "")  # the sentence's comma stays
        value = value.strip("'")
        try:
            float(value)
            number = "float" in keys[key] or "int" in keys[key]
        except ValueError:
            number = False
        return f"{key} = {value}{trail}" if number else f'{key} = "{value}"{trail}'  # a string is quoted in TOML
    return _FLAG.sub(one, text)


def check_value_types(cls: type, values: dict[str, Any], *, where: str) -> None:
    """Refuse, naming the key, a string where the parameter takes no string, and a non-table where it takes one."""
    types = {f.name: str(f.type) for f in dataclasses.fields(cls)}
    for key, value in values.items():
        kind = types.get(key)
        if kind is None:
            continue  # an unknown key: make_params lists the valid ones
        if kind.startswith("dict") and not isinstance(value, dict):
            raise BadInput(f"{where}: {key} = {value!r} is not a table",
                           f"write {key} = {{ name = value, ... }}, e.g. {key} = {{ eps = 1.0 }}")
        sequence = "tuple" in kind or "list" in kind
        if isinstance(value, list) and not sequence:  # dx = [20]: "must be real number, not tuple", key unnamed
            raise BadInput(f"{where}: {key} = {value!r} is a list, not a {_kind_word(kind)}",
                           f"write one value, e.g. {key} = {_example(str(value[0]) if value else '', kind)}")
        if isinstance(value, dict) and not kind.startswith("dict"):  # roi = { x = 1 }: "not enough values to unpack"
            raise BadInput(f"{where}: {key} = {{...}} is a table, not a {'list' if sequence else _kind_word(kind)}",
                           f"write {key} = [x0, y0, x1, y1]" if key == "roi" else
                           f"write {key} = [...]" if sequence else f"write {key} = {_example('', kind)}")
        check_flag_type(key, value, kind, where=where)
        if isinstance(value, str) and "str" not in kind and not kind.startswith("dict"):
            raise BadInput(f"{where}: {key} = {value!r} is a string, not a {_kind_word(kind)}",
                           f"write it without quotes, e.g. {key} = {_example(value, kind)}")


def check_flag_type(key: str, value: Any, kind: str, *, where: str) -> None:
    """Refuse true/false where a parameter takes a number or text, and a number where it takes true/false.

    Python counts True as 1: `every = true` thinned to every frame and `png = 1` drew maps."""
    if isinstance(value, bool) and not kind.startswith("bool"):
        if kind.startswith(("int", "float")):
            raise BadInput(f"{where}: {key} = {str(value).lower()} is true/false, not a {_kind_word(kind)}",
                           f"write e.g. {key} = {_example('', kind)}")
        if kind.startswith("tuple"):
            raise BadInput(f"{where}: {key} = {str(value).lower()} is true/false, not a list", f"write {key} = [...]")
        raise BadInput(f"{where}: {key} = {str(value).lower()} is true/false, not text",
                       f'write it in quotes, e.g. {key} = "..."')
    if kind.startswith("bool") and isinstance(value, (int, float)) and not isinstance(value, bool):
        raise BadInput(f"{where}: {key} = {value!r} is a number, not true/false", f"write {key} = true or false")


def _kind_word(kind: str) -> str:
    return "true/false" if kind.startswith("bool") else "whole number" if kind.startswith("int") else "number"


def _example(value: str, kind: str) -> str:
    if kind.startswith("bool"):
        return "true"
    try:
        number = float(value)
    except ValueError:
        return "1" if kind.startswith("int") else "1.0"
    return f"{int(number)}" if kind.startswith("int") and number.is_integer() else f"{number:g}"


def load_steps(path: Path | str) -> tuple[Path, list[tuple[str, dict[str, Any], Any]]]:
    """A pipeline's file and its (stage, inputs, Params) steps, every table and given input file checked."""
    path = pipeline_path(path)
    steps = [(name, *split_table(name, table, path.parent, file=path)) for name, table in load_pipeline(path)]
    check_given_inputs(steps, file=path)
    return path, steps


NAMED_SLOTS = {"scene", "trajectories", "geometry"}  # slots that also take a name (a built-in scene), not only files
# slots whose files are of one kind, checked from their first bytes before any stage runs
SLOT_KINDS = {"fields": "fields", "train_fields": "fields", "val_fields": "fields", "flow": "flow",
              "model": "model", "models": "model", "resume": "model"}


def check_input_file(stage: str, slot: str, value: Any) -> None:
    """A given input path that does not exist, or whose first bytes are not of the slot's kind: a BadInput."""
    if not isinstance(value, (str, Path)):
        return
    path = Path(value)
    if isinstance(value, str) and not path.exists():  # found neither beside the pipeline file nor from here
        if slot in NAMED_SLOTS:
            return  # a name (a built-in scene): the stage's prepare decides
        raise BadInput(f"stage '{stage}': {slot} file not found: {value} (neither beside the pipeline file nor "
                       "from the working folder)", f"fix the path of {slot} in the pipeline")
    if not path.exists():
        raise BadInput(f"stage '{stage}': {slot} file not found: {path}", f"fix the path of {slot} in the pipeline")
    if slot not in SLOT_KINDS or path.is_dir():
        return
    from crowdflow.io.kinds import check_fields_file, require_kind

    check_fields_file(path) if SLOT_KINDS[slot] == "fields" else require_kind(path, SLOT_KINDS[slot])


@dataclass(frozen=True)
class Later:
    """Stands for an earlier stage's entry before it exists (the given inputs checked, a cluster's plan made)."""

    stage: str


@dataclass(frozen=True)
class LaterResult:
    """What `resolve_inputs` reads an earlier stage's entry from: a `Later` in place of the entry."""

    entry: Later


def check_given_inputs(steps: list[tuple[str, dict[str, Any], Any]], *, file: Path | None = None) -> None:
    """`prepare` every stage whose inputs are all given files (none from an earlier stage), before any runs.

    A bad input file of the pipeline's last stage is then found before its first stage commits an entry; a
    check of a parameter there is said in the file's words (`in_file_words`).
    """
    earlier: dict[str, LaterResult] = {}
    for name, inputs, params in steps:
        sp = spec(name)
        for slot, value in inputs.items():
            for v in value if isinstance(value, list) else [value]:
                check_input_file(name, slot, v)
        resolved = resolve_inputs(sp, inputs, params, store=None, earlier=earlier)  # type: ignore[arg-type]
        if not any(isinstance(v, Later) for value in resolved.values()
                   for v in (value if isinstance(value, list) else [value])):
            try:
                sp.prepare(resolved, params)
            except BadInput as exc:  # exit_width = "0m" was said as --exit-width 0.0, a flag the file has not
                raise in_file_words(exc, sp, where=f"{file}: stage '{name}'" if file else
                                    f"stage '{name}'") from None
        earlier[name] = LaterResult(Later(name))


def run_pipelines(paths: list[Path | str], *, store: Store, force: bool = False,
                  report: Callable[[str], None] = lambda s: None, prefetch: bool | None = None) -> None:
    """Run pipeline files one after the other, every one of them checked before the first stage runs."""
    checked = [load_steps(p) for p in paths]
    for path, steps in checked:
        run_pipeline(path, store=store, force=force, report=report, prefetch=prefetch, steps=steps)


def run_pipeline(path: Path, *, store: Store, force: bool = False,
                 report: Callable[[str], None] = lambda s: None, prefetch: bool | None = None,
                 steps: list | None = None) -> dict[str, StageResult]:
    """Run every stage of a pipeline file in order; returns the results by stage name.

    steps: the pipeline's `load_steps`, where the caller checked it already (with other pipelines).

    prefetch: let stages with a `prefetch` start work in the background before their turn (eval's
    baseline fits beside train; `crowdflow.stages.prefetch`); None: unless `$CROWDFLOW_PREFETCH` is 0.
    """
    path, steps = load_steps(path) if steps is None else (pipeline_path(path), steps)  # all checked first
    results: dict[str, StageResult] = {}
    t0, n_cached = time.perf_counter(), 0
    profile = []
    ahead = (Prefetcher({n: spec(n) for n, _, _ in steps}, [Step(*s) for s in steps], store=store, report=report,
                        force=force) if prefetch_enabled(prefetch) else None)
    try:
        for k, (name, inputs, params) in enumerate(steps):
            sp = spec(name)
            if ahead is not None:
                ahead.before(k, results)
            w0, c0 = time.perf_counter(), time.process_time()
            try:
                results[name] = run(sp, inputs, params, store=store, force=force, report=report, earlier=results)
                n_cached += results[name].cached  # per step: a stage named twice keeps its last result by name
            except BadInput as exc:  # a check made as the stage runs speaks of the CLI's flags (--exit-width 0.0)
                raise in_file_words(exc, sp, where=f"{path}: stage '{name}'") from None
            if ahead is not None:
                ahead.after(k, results)
            profile.append(f"{name} {time.perf_counter() - w0:.1f}/{time.process_time() - c0:.1f}")
            if sp.show is not None:
                sp.show(results[name])
    finally:
        if ahead is not None:
            ahead.close()
    profile += ahead.profile if ahead is not None else []
    report(f"[bold]pipeline[/] {path.name}: {len(steps)} stage(s), {n_cached} cached, "
           f"{len(steps) - n_cached} computed, {time.perf_counter() - t0:.1f} s")
    # wall / CPU seconds of this process per stage: on a loaded machine the CPU time is the stage's cost
    report(f"[bold]pipeline[/] wall/cpu s: {', '.join(profile)}")
    return results
