"""The one shape of every stage: declared inputs, a frozen parameter dataclass, the store.

A stage module declares a `StageSpec`: the cache `Stage` (name, version, outputs, the pure
function that computes them), its parameter dataclass, its input slots (each naming the
upstream stages whose artifact it takes when none is given), whether `-o` receives one file
or a folder, and `prepare`, which validates inputs and parameters before anything is hashed.
`run(spec, inputs, params, store=...)` is how every stage runs: from its CLI verb, from a
pipeline file and from a `--dataset` chain alike. The two chores every stage shares live here
once: `resolve_inputs` (a given path, the pipeline's earlier result, or the cache's latest
upstream artifact, named on a status line) and the placement of the outputs at `-o`.
"""

from __future__ import annotations

import dataclasses
import re
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from crowdflow.cache.stage import (Artifact, FileInput, Stage, StageResult, check_beside, check_not_an_input,
                                   check_output_dir, check_outside_cache, check_writable_output, entry_files,
                                   find_entry, place_beside, place_output, place_output_folder, run_stage, upstream)
from crowdflow.cache.stage import beside as beside_path
from crowdflow.cache.store import Entry, Store
from crowdflow.errors import BadInput

Reporter = Callable[[str], None]
Value = Path | Entry  # a user's file or an upstream cache entry


@dataclass(frozen=True)
class Slot:
    """One input of a stage.

    Attributes:
        name: the input's name (a pipeline table key, the cache key's input name).
        upstream: stages whose artifact this input takes where none is given, the preferred first.
        many: a list of values (train's fields).
        required: a missing value is an error (else the input is left out).
        hint: how to give it, for the error where it is missing.
    """

    name: str
    upstream: tuple[str, ...] = ()
    many: bool = False
    required: bool = True
    hint: str = ""


@dataclass(frozen=True)
class Prepared:
    """What `prepare` hands the cache: inputs to hash, parameters of the key, a label, and the
    outputs where a parameter decides them (predict's optional flow; None: the stage's)."""

    inputs: dict[str, Any]
    params: dict[str, Any]
    label: str = ""
    outputs: tuple[str, ...] | None = None


@dataclass(frozen=True)
class StageSpec:
    """A stage: the cache declaration, its parameter dataclass, its input slots and `prepare`.

    Attributes:
        stage: the cache declaration (name, version, outputs, compute function).
        params: the frozen parameter dataclass (validated in its __post_init__).
        slots: the inputs.
        prepare: (resolved inputs, params) -> Prepared; raises BadInput before anything is hashed.
        folder_output: `-o` is a folder that receives every output (else the primary output file).
        route: params -> {slot name: upstream stages} where a parameter picks another upstream
            (analyze's `prediction` takes predict's fields instead of grid's); route_conflict: the
            (problem, fix) line where such a slot is given too.
        show: prints what a user reads of a result (eval's table, analyze's peaks), from the CLI
            and the pipeline alike.
        prefetch: `Lookahead -> Job | None`: work a pipeline may start in the background before the
            stage's turn, once the inputs it needs are known (eval fits its baselines beside train;
            `crowdflow.stages.prefetch`). None: not yet known, or nothing to do.
        overlap_prefetch: the stage starts while its prefetch still runs, and calls
            `crowdflow.stages.prefetch.await_own_job()` where it needs the job's results (else the pipeline
            waits for the job before the stage).
    """

    stage: Stage
    params: type
    slots: tuple[Slot, ...]
    prepare: Callable[[dict[str, Any], Any], Prepared]
    folder_output: bool = False
    route: Callable[[Any], dict[str, tuple[str, ...]]] | None = None
    route_conflict: tuple[str, str] = ("an input was given where the parameters pick the latest upstream artifact",
                                       "give the input or the parameter, not both")
    show: Callable[[StageResult], Any] | None = None
    prefetch: Callable[[Any], Any] | None = None
    overlap_prefetch: bool = False

    @property
    def name(self) -> str:
        return self.stage.name

    def slot(self, name: str) -> Slot:
        return next(s for s in self.slots if s.name == name)


def as_input(value: Value) -> FileInput | Artifact:
    """A cache entry as an Artifact (keyed by its key), a path as a FileInput (keyed by its content)."""
    return Artifact(value) if isinstance(value, Entry) else FileInput(Path(value))


def as_path(value: Value, file: str | None = None) -> Path:
    """The file a stage reads: a path as is, an entry's `file` (default: its primary output)."""
    if isinstance(value, Entry):
        return value.path / (file or value.manifest["primary"])
    return Path(value)


def label_of(value: Value) -> str:
    """A short description of an input for the status line: the entry's label or the file's name."""
    return value.manifest.get("label", "") if isinstance(value, Entry) else Path(value).name


def _from_earlier(slot: Slot, earlier: Mapping[str, StageResult], for_stage: str) -> Entry | None:
    for name in slot.upstream:
        if name in earlier:
            return earlier[name].entry
    if slot.required:
        need = " or ".join(f"'{n}'" for n in slot.upstream)
        others = [f"'{n}'" for n in earlier]  # a simulate before analyze: its fields are not chained, say so
        chained = f" ({' and '.join(others)} before it {'is' if len(others) == 1 else 'are'} not chained into it)" \
            if others else ""
        raise BadInput(f"stage '{for_stage}' takes its {slot.name} from a {need} stage before it in the pipeline"
                       f"{chained}", f"add that [[stage]] earlier, or give its input `{slot.name}` as a path")
    return None


def resolve_inputs(spec: StageSpec, given: Mapping[str, Any], params: Any, *, store: Store,
                   report: Reporter | None = None, earlier: Mapping[str, StageResult] | None = None) -> dict[str, Any]:
    """Every slot's value: the given one, else the pipeline's earlier result, else the cache's latest.

    Args:
        given: slot name -> Path | Entry (a list for `many` slots); None or absent = not given.
        earlier: a pipeline's results so far, by stage name (None outside a pipeline: the cache's
            latest upstream artifact is taken and named on a status line).
    """
    unknown = sorted(set(given) - {s.name for s in spec.slots})
    if unknown:
        raise BadInput(f"unknown input(s) {', '.join(unknown)} for stage '{spec.name}'",
                       f"valid inputs: {', '.join(s.name for s in spec.slots)}")
    routes = spec.route(params) if spec.route is not None else {}
    out: dict[str, Any] = {}
    for slot in spec.slots:
        if slot.name in routes:
            if given.get(slot.name) is not None:
                raise BadInput(*spec.route_conflict)
            slot = dataclasses.replace(slot, upstream=routes[slot.name], hint="")  # its hint was the default's
        value = given.get(slot.name)
        if slot.many and value is not None and not isinstance(value, (list, tuple)):
            value = [value]
        if value is None or (slot.many and not value):
            value = None
            if slot.upstream and earlier is not None:
                value = _from_earlier(slot, earlier, spec.name)
            elif slot.upstream and slot.required:
                value = upstream(store, slot.upstream[0], for_stage=spec.name, report=report, hint=slot.hint or None)
            elif slot.required:
                raise BadInput(f"stage '{spec.name}' needs its input `{slot.name}`", slot.hint or "give its path")
            if value is None:
                continue
            if slot.many:
                value = [value]
        out[slot.name] = list(value) if slot.many else value
    return out


def make_params(cls: type, table: Mapping[str, Any], *, stage: str, inputs: Sequence[str] = ()) -> Any:
    """A parameter dataclass from a table of values (TOML, CLI); unknown keys list the valid ones (the stage's
    `inputs` too, its slots' names, where the table is a pipeline's) and the nearest of them."""
    import difflib

    valid = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(table) - set(valid))
    if unknown:
        keys = list(inputs) + valid
        near = difflib.get_close_matches(unknown[0], keys, n=1, cutoff=0.6)
        hint = (f"did you mean {near[0]}? " if near else "") + "valid keys: " + (
            f"inputs {', '.join(inputs)}; options " if inputs else "") + ", ".join(valid)
        raise BadInput(f"unknown key(s) {', '.join(unknown)} for stage '{stage}'", hint)
    kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in table.items()}
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name in kw:
            kw[f.name] = as_declared(_typed(kw[f.name], f.default, f"{f.name} of stage '{stage}'"), hints[f.name])
    try:
        return cls(**kw)
    except (TypeError, ValueError) as exc:  # e.g. dx = "twenty": a word where a number goes
        bad = ", ".join(f"{k} = {v!r}" for k, v in kw.items() if isinstance(v, str))
        raise BadInput(f"stage '{stage}' cannot use its values ({bad or exc})",
                       "give numbers as numbers in the pipeline file, e.g. dx = 20") from None


def _takes_float_not_int(hint: Any) -> bool:
    """Whether a field's type admits a float and no int (`float`, `float | None`, `float | str | None`)."""
    args = typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
    return float in args and int not in args


def as_declared(value: Any, hint: Any) -> Any:
    """A TOML int as a float where the field is declared a float (also inside tuples, of fixed length or `X, ...`,
    nested); bool stays.

    The command line hands typer's floats (`--fps 6` is 6.0) and a pipeline TOML's `fps = 6` an int: the cache
    keyed them apart (6 and 6.0 are different JSON), so the same synth rendered twice."""
    if isinstance(value, int) and not isinstance(value, bool):
        return float(value) if _takes_float_not_int(hint) else value
    if isinstance(value, (tuple, list)):
        args = typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
        seq = [a for a in args if typing.get_origin(a) is tuple]
        if len(seq) == 1:
            items = typing.get_args(seq[0])
            if items[-1:] == (...,):  # tuple[X, ...]: each item an X
                return tuple(as_declared(v, items[0]) for v in value)
            if len(items) == len(value):  # tuple[X, Y, ...] of fixed length: item by item (--roi, nested pairs)
                return tuple(as_declared(v, h) for v, h in zip(value, items))
    return value


def _typed(value: Any, default: Any, what: str) -> Any:
    """value checked against the type of the field's default (an int is a float; bool is not a number)."""
    if default is None or default is dataclasses.MISSING or value is None or isinstance(value, tuple):
        return value  # a list (eval's baselines, noise terms) is the parameter class's to check
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, (int, float)):
        if isinstance(value, str):
            return value  # durations ("10s") are parsed by the parameter class
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        if ok and isinstance(default, float):
            value = float(value)
        ok = ok and (isinstance(default, float) or float(value).is_integer())
        if ok and not isinstance(default, float):
            value = int(value)
    elif isinstance(default, str):
        ok = isinstance(value, str)
    else:
        return value
    if not ok:
        raise BadInput(f"{what} = {value!r} must be {type(default).__name__} like the default {default!r}",
                       "fix the value in the pipeline file")
    return value


def is_cached(spec: StageSpec, inputs: Mapping[str, Any], params: Any, *, store: Store,
              earlier: Mapping[str, StageResult] | None = None) -> bool:
    """Whether `run` would find the stage's entry in the cache (nothing computed, nothing said)."""
    resolved = resolve_inputs(spec, inputs, params, store=store, earlier=earlier)
    prep = spec.prepare(resolved, params)
    stage = spec.stage if prep.outputs is None else dataclasses.replace(spec.stage, outputs=prep.outputs)
    return find_entry(stage, inputs=prep.inputs, params=prep.params, store=store) is not None


def prepared(spec: StageSpec, inputs: Mapping[str, Any], params: Any, *, store: Store, report: Reporter | None = None,
             earlier: Mapping[str, StageResult] | None = None) -> tuple[Stage, Prepared]:
    """The cache Stage (with the outputs `prepare` picks) and the Prepared inputs and parameters of a run."""
    resolved = resolve_inputs(spec, inputs, params, store=store, report=report, earlier=earlier)
    prep = spec.prepare(resolved, params)
    stage = spec.stage if prep.outputs is None else dataclasses.replace(spec.stage, outputs=prep.outputs)
    return stage, prep


# the file kinds a reader tells apart by name: an -o of one of them for an artifact of another misleads every reader
KNOWN_SUFFIXES = (".nc", ".h5", ".hdf5", ".pt", ".png", ".csv", ".json", ".mp4", ".txt", ".toml", ".avi")


def check_output_kind(spec: StageSpec, out: Path, option: str = "-o") -> None:
    """BadInput where -o names a known kind of file other than the artifact's: `predict -o p.txt` wrote netCDF
    under .txt, `analyze -o x.nc` made a folder of that name. An unknown or no suffix is the user's choice."""
    suffix = out.suffix.lower()
    if suffix not in KNOWN_SUFFIXES:
        return
    if spec.folder_output:
        raise BadInput(f"{option} {out} names a {suffix} file; {spec.name}'s {option} is a folder (it writes "
                       f"{', '.join(spec.stage.outputs)})", f"give a folder, e.g. {option} {out.with_suffix('')}/")
    want = Path(spec.stage.primary).suffix.lower()
    if want and suffix != want and not {suffix, want} <= {".h5", ".hdf5"}:
        raise BadInput(f"{option} {out} names a {suffix} file; {spec.name} writes {spec.stage.primary} (a {want} "
                       "file)", f"give a path ending in {want}, e.g. {option} {out.with_suffix(want)}")


def placed_names(files: list[Path], *, listed: int = 6) -> str:
    """The files an -o folder received, as a line: each name, or where there are many of one kind (a map per
    frame) the first and a count (`analyze -o` named its declared three, not its video and maps)."""
    by_pattern: dict[str, list[str]] = {}
    for f in files:  # divergence_00025.png and divergence_00050.png are one pattern, summary.png another
        by_pattern.setdefault(re.sub(r"\d+", "#", f.name), []).append(f.name)
    parts = []
    for names in by_pattern.values():
        parts += names if len(names) <= listed else [f"{names[0]} .. {names[-1]}: {len(names)} files"]
    return ", ".join(parts)


def run(spec: StageSpec, inputs: Mapping[str, Any], params: Any, *, store: Store, force: bool = False,
        out: Path | None = None, report: Reporter | None = None,
        earlier: Mapping[str, StageResult] | None = None, out_option: str = "-o",
        beside: Mapping[str, bool] | None = None) -> StageResult:
    """Run a stage through the cache: resolve its inputs, prepare, find or compute, place at `-o`
    (out_option: the option that named `out`, as errors say it; a folder output's is always -o). `beside`: the
    entry's files placed beside a file -o (PRED.trajectories.csv), name -> whether this run writes it; those it
    does not are removed where an earlier run placed them (`place_beside`)."""
    if not isinstance(params, spec.params):
        raise TypeError(f"stage {spec.name} takes {spec.params.__name__}, not {type(params).__name__}")
    written = [name for name, on in (beside or {}).items() if on]
    if out is not None:  # an unwritable -o is found out before anything is computed
        out = check_output_dir(out) if spec.folder_output else check_writable_output(out, out_option)
        from crowdflow.stages import NAMES

        check_outside_cache(out, store.root, out_option, stages=NAMES)
        check_beside(out, written, out_option)
    stage, prep = prepared(spec, inputs, params, store=store, report=report, earlier=earlier)
    if out is not None:  # and one that is an input (a folder: any file the entry will hold), still before computing
        check_not_an_input(out, inputs.values(), out_option, names=stage.outputs if spec.folder_output else None)
        for name in written:
            check_not_an_input(beside_path(out, name), inputs.values(), out_option)
        check_output_kind(spec, Path(out), out_option)
    result = run_stage(stage, inputs=prep.inputs, params=prep.params, store=store, force=force,
                       label=prep.label, report=report)
    if out is not None:
        if spec.folder_output:
            removed = place_output_folder(result.entry, out)
            if report:
                gone = (f"; {removed} file{'s' * (removed != 1)} of its last run there removed" if removed
                        else "")
                report(f"{'':<9}-> {out}/ ({placed_names(entry_files(result.entry))}{gone})")
            result = dataclasses.replace(result, out_dir=Path(out))
        elif beside:
            removed = place_beside(result.primary, out, {name: result.output(name) for name in written},
                                   by=spec.name, family=tuple(beside))
            if report:
                report(f"{'':<9}-> {out}" + (f" ({', '.join(removed)} of its last run removed)" if removed else ""))
        else:
            place_output(result.primary, out, out_option)
            if report:
                report(f"{'':<9}-> {out}")
    return result
