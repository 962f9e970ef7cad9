"""Stage declarations and the one function that runs a stage through the cache.

A stage author declares a `Stage` (name, version, output files, which parameters do not change
the result) and writes a pure function `fn(ctx) -> dict` that reads `ctx.inputs`, uses
`ctx.params` and writes its output files into `ctx.out_dir`. `run_stage` does the rest: the
key, the lock, the cache hit, the temporary folder, the manifest, the status line and `-o`.
No stage builds a cache path by hand.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import platform
import shutil
import stat
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Union

from crowdflow.cache.hashing import canonical_json, hash_file, hash_text
from crowdflow.cache.store import MANIFEST, WORK_KEEP, CorruptEntry, Entry, Store
from crowdflow.errors import BadInput, CrowdflowError, require_file


@dataclass(frozen=True)
class FileInput:
    """A user file (video, trajectories, PNG mask), keyed by its content hash."""

    path: Path

    def key(self) -> str:
        return hash_file(require_file(self.path, "file", "check the path"))

    def describe(self) -> dict:
        return {"kind": "file", "path": str(self.path), "name": Path(self.path).name}


@dataclass(frozen=True)
class Artifact:
    """The output of an upstream stage, keyed by its cache key."""

    entry: Entry

    def key(self) -> str:
        return self.entry.key

    def describe(self) -> dict:
        return {"kind": "artifact", "stage": self.entry.stage, "key": self.entry.key,
                "label": self.entry.manifest.get("label", "")}


InputValue = Union[FileInput, Artifact, "list[FileInput | Artifact]"]


@dataclass
class StageContext:
    """What a stage function gets.

    Attributes:
        inputs: name -> Path (file inputs) or Entry (artifacts), or a list of them.
        params: the stage parameters (result-changing and not).
        out_dir: the (temporary) folder to write the outputs into.
        keys: name -> content hash or cache key of each input.
        report: the status-line printer of the run (lines a long stage says while it works).
        store: the cache the stage runs in (for artifacts of its own, e.g. eval's fitted baselines).
        work_dir: a folder of this key that survives a killed or failed run (extract's finished
            segments), removed once the entry is committed; never an entry itself.
    """

    inputs: dict[str, Any]
    params: dict[str, Any]
    out_dir: Path
    keys: dict[str, Any] = field(default_factory=dict)
    report: Callable[[str], None] = lambda line: None
    store: Any = None
    work_dir: Path | None = None

    def output(self, name: str) -> Path:
        return self.out_dir / name


@dataclass(frozen=True)
class Segmented:
    """A stage's work as independent segments and a join: the tasks of a distributed runner
    (crowdflow.cache.segmented). `fn` stays the one-process way to the same outputs.

    Attributes:
        open: ctx -> how many segment tasks; checks the inputs and the disk space and leaves in
            ctx.work_dir what every segment shares (the plan, extract's crowd mask). Runs under the
            key's lock.
        segment: (ctx, i, last) -> a picklable record of segment i (None: the input has no such
            segment), its file finished in ctx.work_dir with the atomic protocol (a temporary
            name, one os.replace); a segment already finished there is kept, not recomputed.
            `last`: the last task, which goes on to the input's end (a container's frame count
            may be short). Runs under the segment's lock, not the key's.
        join: (ctx, records by index) -> the manifest's meta; writes the outputs into ctx.out_dir
            from the finished segments. Runs under the key's lock.
        adopt: ctx -> the parameters (of `Stage.ignore`: the segment length) of the plan already in
            ctx.work_dir, which another client's tasks may be working to now ({}: none there). A
            second client with another segment length takes them instead of emptying the folder
            under the first one's tasks: the segment length changes no result. Runs under the key's lock.
    """

    open: Callable[[StageContext], int]
    segment: Callable[[StageContext, int, bool], Any]
    join: Callable[[StageContext, list], Mapping[str, Any]]
    adopt: Callable[[StageContext], Mapping[str, Any]] | None = None


@dataclass(frozen=True)
class Stage:
    """A cached stage.

    Attributes:
        name: the CLI verb (`extract`, `grid`, ...), also the cache folder.
        version: bumped when the stage's result changes for the same inputs and parameters.
        fn: the pure function `fn(ctx: StageContext) -> dict | None` (extra manifest fields).
        outputs: the files fn writes into ctx.out_dir; the first is the primary artifact.
        ignore: parameters that do not change the result (device, workers, verbosity).
        segments: the same work as segment tasks and a join (extract, grid), for a cluster.
    """

    name: str
    version: int
    fn: Callable[[StageContext], Mapping[str, Any] | None]
    outputs: tuple[str, ...]
    ignore: tuple[str, ...] = ()
    segments: Segmented | None = None

    @property
    def primary(self) -> str:
        return self.outputs[0]


@dataclass(frozen=True)
class StageResult:
    """The entry a stage produced or found, and how."""

    entry: Entry
    cached: bool
    seconds: float
    out_dir: Path | None = None  # the -o folder a folder output's files were copied into, else None

    @property
    def primary(self) -> Path:
        return self.entry.path / self.entry.manifest["primary"]

    def output(self, name: str) -> Path:
        return self.entry.path / name

    def shown(self, name: str) -> Path:
        """The output `name` where the user asked for it: in the -o folder it was copied into, else in the cache
        (`analyze -o OUT` pointed its `summary:` line into the cache entry, not at OUT/summary.png)."""
        return self.out_dir / name if self.out_dir is not None else self.output(name)


Reporter = Callable[[str], None]


def _versions() -> dict[str, str]:
    from crowdflow import __version__

    out = {"crowdflow": __version__, "python": platform.python_version()}
    for mod in ("numpy", "torch", "cv2", "h5py", "xarray"):
        m = sys.modules.get(mod)
        if m is not None:
            out[mod] = getattr(m, "__version__", "?")
    return out


def _input_keys(inputs: Mapping[str, InputValue]) -> tuple[dict, dict]:
    keys: dict[str, Any] = {}
    described: dict[str, Any] = {}
    for name, value in sorted(inputs.items()):
        if isinstance(value, list):
            keys[name] = [v.key() for v in value]
            described[name] = [{**v.describe(), "key": k} for v, k in zip(value, keys[name])]
        else:
            keys[name] = value.key()
            described[name] = {**value.describe(), "key": keys[name]}
    return keys, described


def stage_key(stage: Stage, params: Mapping[str, Any], input_keys: Mapping[str, Any]) -> str:
    """Key = hash(stage name, stage version, result-changing parameters, input keys)."""
    kept = {k: v for k, v in params.items() if k not in stage.ignore}
    return hash_text(canonical_json({"stage": stage.name, "version": stage.version, "params": kept,
                                     "inputs": input_keys}))


def _resolve(value: InputValue) -> Any:
    if isinstance(value, list):
        return [_resolve(v) for v in value]
    return Path(value.path) if isinstance(value, FileInput) else value.entry


def _writable_folder(folder: Path, what: str, option: str = "-o") -> None:
    if folder.exists() and not folder.is_dir():  # -o flow.h5/x.nc said "folder flow.h5 does not exist"
        raise BadInput(f"cannot write {what}: {folder} is a file, not a folder", f"choose another {option}")
    if not folder.is_dir():
        raise BadInput(f"cannot write {what}: folder {folder} does not exist", f"create it or choose another {option}")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise BadInput(f"cannot write {what}: folder {folder} is not writable", f"choose another {option}")
    _probe_folder(folder, what, option)


def _probe_folder(folder: Path, what: str, option: str) -> None:
    """Create and remove an empty file in `folder`: os.access passes for root on a read-only mount or a
    pseudo-filesystem (/proc, /sys), where the result would fail only after the computation."""
    probe = folder / f"{_OUT_TMP}{os.getpid()}-probe"
    try:
        probe.touch(exist_ok=True)
    except OSError as e:
        reason = {errno.EROFS: "is on a read-only file system", errno.ENOSPC: "is on a full disk (no space left on device)",
                  errno.EDQUOT: "is over its disk quota"}.get(e.errno, f"accepts no new files ({e.strerror})")
        raise BadInput(f"cannot write {what}: folder {folder} {reason}", f"choose another {option}") from None
    try:
        probe.unlink(missing_ok=True)
    except OSError:  # a folder that takes files but lets none go (append-only): the result can still be written
        pass


def check_writable_output(out: Path, option: str = "-o") -> Path:
    """Fail before computing where `-o FILE` (or the file of another option, e.g. `--json`) cannot be written."""
    out = Path(out)
    parent = out.parent if str(out.parent) else Path(".")
    if out.is_dir():
        raise BadInput(f"{option} {out} is a folder", f"give a file path for {option}")
    check_not_special(out, option)
    if out.exists() and not os.access(out, os.W_OK):
        raise BadInput(f"cannot write {option} {out}: the file is read-only", f"choose another {option}")
    _writable_folder(parent, f"{option} {out}", option)
    return out


def check_not_special(out: Path, option: str = "-o") -> None:
    """BadInput where `out` exists and is neither a regular file nor a folder: the atomic replace of an artifact
    turned a device (-o /dev/null, as root) or a named pipe into a regular file, exit 0."""
    out = Path(out)
    if out.exists() and not out.is_file() and not out.is_dir():
        what = "a named pipe" if stat.S_ISFIFO(out.stat().st_mode) else "a device or special file"
        raise BadInput(f"{option} {out} is {what}, not a file", f"give a file path for {option}, or leave {option} out")


def check_outside_cache(out: Path, root: Path, option: str = "-o", *, stages: tuple[str, ...] = ()) -> None:
    """BadInput where `out` is the cache or lies in one of its stage folders (`stages`, or any folder of the root
    that holds entries): an -o there wrote over another artifact's files (`synth -o` an entry's folder) or left
    files the cache does not own, exit 0. The rest of the root is the user's (`--cache-dir .`)."""
    try:
        target, cache = Path(out).resolve(), Path(root).resolve()
    except (OSError, RuntimeError):  # a symlink loop: the placement says what it is
        return
    if target == cache:
        raise BadInput(f"{option} {out} is the cache, whose folders hold its entries",
                       f"choose an {option} outside {root}")
    if cache not in target.parents:
        return
    top = cache / target.relative_to(cache).parts[0]
    if top == target and not top.is_dir():
        return
    if top.name in stages or (top.is_dir() and any(len(d.name) == 2 and d.is_dir() for d in top.iterdir())):
        raise BadInput(f"{option} {out} lies in the cache's {top.name} folder, which holds its entries",
                       f"choose an {option} outside {top}; `crowdflow cache list` shows where entries are")


def check_not_an_input(out: Path, inputs, option: str = "-o", *, names: tuple[str, ...] | None = None) -> None:
    """Fail before computing where an output would overwrite one of the command's own input files: `out` itself,
    or with `names` (a folder output) any of the files it would get. inputs: paths (str or Path), lists of them,
    or anything else (cache entries, None: not a user's file)."""
    targets = [Path(out)] if names is None else [Path(out) / n for n in names]
    files = []
    for value in inputs:
        for v in value if isinstance(value, (list, tuple)) else (value,):
            if isinstance(v, (str, os.PathLike)) and str(v) and Path(v).is_file():
                files.append(Path(v))
    for target in targets:
        if not target.exists():
            continue
        for f in files:
            if os.path.samefile(target, f):
                raise BadInput(f"{option} {out} would overwrite the input {f}" +
                               (f" ({target.name} goes there)" if names is not None else ""),
                               f"choose another {option}: the command reads that file")


def check_output_dir(out: Path) -> Path:
    """Fail before computing where `-o FOLDER` cannot be created or written into."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise BadInput(f"-o {out} is a file", "give a folder for -o")
    if out.is_dir():
        _writable_folder(out, f"into -o {out}")
    else:
        _writable_folder(out.parent if str(out.parent) else Path("."), f"-o {out}")
    return out


_OUT_TMP = ".tmp-crowdflow-"


def _tmp_beside(out: Path) -> Path:
    return out.with_name(f"{_OUT_TMP}{os.getpid()}-{out.name}")


def sweep_beside(out: Path) -> None:
    """Remove what a killed copy to `out` left beside it (`.tmp-crowdflow-<pid>-<name>`, process gone)."""
    from crowdflow.cache.store import _alive

    parent = out.parent if str(out.parent) else Path(".")
    for p in parent.glob(f"{_OUT_TMP}*-{out.name}"):
        pid = p.name[len(_OUT_TMP):].split("-", 1)[0]
        if pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)


_LOW_SPACE = 1 << 20


def disk_full(path: Path) -> bool:
    """Whether the filesystem holding path (or its nearest existing parent) has under 1 MiB free."""
    p = Path(path)
    while not p.exists() and p != p.parent:
        p = p.parent
    try:
        st = os.statvfs(p)
    except OSError:
        return False
    if st.f_blocks == 0:  # a pseudo filesystem (/proc, /sys): no blocks to run out of, only not writable
        return False
    return st.f_bavail * st.f_frsize < _LOW_SPACE


def _write_failed(exc: OSError, out: Path, option: str = "-o", *, name: str | None = None) -> BadInput:
    if exc.errno in (errno.ENOSPC, errno.EDQUOT) or disk_full(out):
        return BadInput(f"no space left on device writing {option} {out}", f"free space or choose another {option}")
    what = f" ({name}: {exc.strerror})" if name else f" ({exc.strerror})"
    return BadInput(f"cannot write {option} {out}{what}", f"choose another {option}")


def place_output(src: Path, out: Path, option: str = "-o") -> None:
    """Copy an artifact to where the user asked (`option`: the option that named it), atomically (a
    temporary file, then os.replace).

    The temporary name carries the process id; one left by a killed copy is swept by the next.
    """
    out = Path(out)
    check_not_special(out, option)
    sweep_beside(out)
    tmp = _tmp_beside(out)
    try:
        shutil.copyfile(src, tmp)
        os.replace(tmp, out)
    except OSError as exc:
        err = _write_failed(exc, out, option)  # before the cleanup frees the space
        tmp.unlink(missing_ok=True)
        raise err from exc


PLACED = ".crowdflow-placed"  # in a folder output: JSON, each file a command placed there (name: by, size, mtime)
PLACED_MAX_BYTES = 1 << 24  # a record larger than this is no record of ours (100 bytes a file: 160,000 files)


def read_placed(out_dir: Path) -> dict[str, dict]:
    """The files earlier runs placed in out_dir: name -> {"by": command, "size": bytes, "mtime_ns": ...} (PLACED;
    empty without one, or where it cannot be read)."""
    path = out_dir / PLACED
    try:
        if path.stat().st_size > PLACED_MAX_BYTES:  # no run writes that much: not a record (186 MB took 68 s, 1.9 GB)
            return {}
        record = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, UnicodeDecodeError, RecursionError):  # RecursionError: JSON nested 1e5 deep
        return {}
    if not isinstance(record, dict):
        return {}
    return {n: r for n, r in record.items() if isinstance(n, str) and isinstance(r, dict) and n
            and "/" not in n and "\\" not in n and "\0" not in n and not n.startswith(".")}


def _placed_as(path: Path, by: str) -> dict:
    st = path.stat()
    return {"by": by, "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def _still_as_placed(path: Path, rec: dict) -> bool:
    """Whether the file is the one a run placed: a regular file of the recorded size and time (one a user wrote
    or replaced since has another)."""
    try:
        st = path.lstat()
    except OSError:
        return False
    return (path.is_file() and not path.is_symlink() and st.st_size == rec.get("size")
            and st.st_mtime_ns == rec.get("mtime_ns"))


def place_outputs(files: list[Path], out_dir: Path, *, by: str) -> int:
    """Copy files into the folder out_dir, all or nothing; returns how many files of `by`'s last run there it
    removed.

    A new folder is filled under a temporary name and renamed into place; into an existing one,
    every file is first copied to a temporary name, then all are renamed. A failure (full disk)
    removes what was copied, so no partial folder or file is left. The folder records what each command
    (`by`: a stage's name, `bench`) placed in it (PLACED): the files the same command placed before and does
    not write now (the maps past a new --every) are removed, where they are still as it placed them, so that
    the folder holds its last run. Other commands' outputs and a user's own files stay.
    """
    out_dir = check_output_dir(out_dir)
    sweep_beside(out_dir)
    names = {f.name for f in files}
    if not out_dir.exists():
        tmp = _tmp_beside(out_dir)
        try:
            tmp.mkdir()
            for f in files:
                shutil.copyfile(f, tmp / f.name)
            os.replace(tmp, out_dir)
        except OSError as exc:
            err = _write_failed(exc, out_dir)
            shutil.rmtree(tmp, ignore_errors=True)
            raise err from exc
        _write_placed(out_dir, {n: _placed_as(out_dir / n, by) for n in names})
        return 0
    before = read_placed(out_dir)
    for f in files:  # before anything is copied: a rename onto a folder failed halfway through the renames
        if (out_dir / f.name).is_dir() and not (out_dir / f.name).is_symlink():
            raise BadInput(f"cannot write -o {out_dir}: {out_dir / f.name} is a folder, where this command writes "
                           f"its {f.name}", "move or remove that folder, or choose another -o")
    replace_all([(f, out_dir / f.name) for f in files], out_dir)
    removed = 0
    for name, rec in sorted(before.items()):
        if rec.get("by") == by and name not in names and _still_as_placed(out_dir / name, rec):
            (out_dir / name).unlink(missing_ok=True)
            removed += 1
    kept = {n: r for n, r in before.items() if n not in names and _still_as_placed(out_dir / n, r)}
    _write_placed(out_dir, {**kept, **{n: _placed_as(out_dir / n, by) for n in names}})
    return removed


def beside(out: Path, name: str) -> Path:
    """Where an output goes beside a file -o: PRED.nc's trajectories.csv is PRED.trajectories.csv."""
    return Path(out).with_name(f"{Path(out).stem}.{name}")


def check_beside(out: Path, names, option: str = "-o") -> None:
    """Fail before computing where a file placed beside -o (`beside`) cannot be written: a folder in its way, a
    special or a read-only file (the main output and the files before it were placed, then it failed)."""
    for name in names:
        path = beside(out, name)
        if path.is_dir():
            raise BadInput(f"cannot write {option} {out}: {path} is a folder, where this command writes its {name}",
                           f"move or remove that folder, or choose another {option}")
        check_writable_output(path, option)


def place_beside(primary: Path, out: Path, files: Mapping[str, Path], *, by: str,
                 family: tuple[str, ...]) -> list[str]:
    """Place `primary` at the file `out` and `files` (name -> source) beside it, all or nothing (`replace_all`);
    returns the files of `family` (every name `by` may place beside `out`) it removed: those an earlier run
    placed there that this one does not write (a stale alarm map beside a prediction without one), where still
    as placed, so that the folder holds one run's files. The folder's PLACED records what was placed."""
    out = Path(out)
    folder = out.parent
    before = read_placed(folder)
    pairs = [(Path(primary), out)] + [(Path(src), beside(out, name)) for name, src in files.items()]
    replace_all(pairs, out)
    names = {dest.name for _, dest in pairs}
    removed = []
    for name in family:
        path, rec = beside(out, name), before.get(beside(out, name).name)
        if name not in files and rec is not None and rec.get("by") == by and _still_as_placed(path, rec):
            path.unlink(missing_ok=True)
            removed.append(path.name)
    kept = {n: r for n, r in before.items() if n not in names and _still_as_placed(folder / n, r)}
    _write_placed(folder, {**kept, **{n: _placed_as(folder / n, by) for n in names}})
    return removed


def replace_all(pairs: list[tuple[Path, Path]], out: Path) -> None:
    """Copy each (source, destination) pair, all or nothing: every file is first copied to a temporary name, then
    each old file is moved aside and the new one renamed into its place; a failure (full disk, an immutable file)
    puts the old ones back and removes the copies (`out`: what the message names)."""
    staged: list[tuple[Path, Path]] = []
    moved: list[tuple[Path, Path | None, bool]] = []  # (dest, the file it held moved aside, the new one in place)
    current = None  # the name being copied or placed, for the message
    try:
        for src, dest in pairs:
            current = dest.name
            sweep_beside(dest)
            t = _tmp_beside(dest)
            staged.append((t, dest))
            shutil.copyfile(src, t)
        for t, dest in staged:  # each old file moved aside first, so that a failed rename can be undone
            current = dest.name
            aside = dest.with_name(f"{_OUT_TMP}{os.getpid()}-old-{dest.name}") if os.path.lexists(dest) else None
            if aside is not None:
                os.replace(dest, aside)
            moved.append((dest, aside, False))
            os.replace(t, dest)
            moved[-1] = (dest, aside, True)
    except OSError as exc:
        err = _write_failed(exc, out, name=current)
        for dest, aside, placed in reversed(moved):  # the folder as it was (an immutable file stopped it halfway)
            with contextlib.suppress(OSError):
                if placed:
                    dest.unlink()
                if aside is not None:
                    os.replace(aside, dest)
        for t, _ in staged:
            t.unlink(missing_ok=True)
        raise err from exc
    for _, aside, _ in moved:
        if aside is not None:
            aside.unlink(missing_ok=True)


def _write_placed(out_dir: Path, record: dict[str, dict]) -> None:
    """PLACED, atomically; a folder it cannot be written into keeps the outputs without it."""
    t = _tmp_beside(out_dir / PLACED)
    try:
        t.write_text(json.dumps(record, sort_keys=True), encoding="utf-8")
        os.replace(t, out_dir / PLACED)
    except OSError:
        t.unlink(missing_ok=True)


def place_output_folder(entry: Entry, out: Path) -> int:
    """Copy every output of an entry into the folder `out`, all or nothing (see place_outputs); returns how many
    files of its stage's last run there it removed."""
    return place_outputs(entry_files(entry), Path(out), by=entry.stage)


def entry_files(entry: Entry) -> list[Path]:
    """An entry's output files (all but the manifest), for place_outputs."""
    return sorted(f for f in entry.path.iterdir() if f.is_file() and f.name != MANIFEST)


def run_stage(
    stage: Stage,
    *,
    inputs: Mapping[str, InputValue],
    params: Mapping[str, Any],
    store: Store,
    force: bool = False,
    label: str = "",
    report: Reporter | None = None,
) -> StageResult:
    """Run a stage through the cache: find its entry, or compute it into a new one.

    Args:
        stage: the declared stage.
        inputs: name -> FileInput | Artifact (or a list of them).
        params: stage parameters; those in stage.ignore stay out of the key.
        store: the cache.
        force: recompute even where an entry exists.
        label: a short human description kept in the manifest (e.g. the video's name).
        report: called with the one status line (`extract  cached  ab12cd34`).
    """
    say = report or (lambda line: None)
    input_keys, described = _input_keys(inputs)
    params = dict(params)
    key = stage_key(stage, params, input_keys)
    t0 = time.perf_counter()
    with store.lock(stage.name, key):
        store.sweep_temporaries(stage.name, key)
        entry = None
        if not force:
            try:
                entry = store.load(stage.name, key)
            except CorruptEntry as exc:
                say(f"[yellow]{stage.name:<9}corrupt entry {key[:8]}: {exc.reason}; recomputing[/]")
                store.remove(stage.name, key)
        if entry is not None:
            result = StageResult(entry=entry, cached=True, seconds=time.perf_counter() - t0)
            say(cached_line(stage.name, result.seconds, entry.short, label))
        else:
            tmp = store.tempdir(stage.name, key)
            work = store.work_path(stage.name, key)
            if force:
                shutil.rmtree(work, ignore_errors=True)
            try:
                ctx = StageContext(inputs={k: _resolve(v) for k, v in inputs.items()}, params=params, out_dir=tmp,
                                   keys=input_keys, report=say, store=store, work_dir=work)
                meta = stage.fn(ctx) or {}
                missing = [name for name in stage.outputs if not (tmp / name).is_file()]
                if missing:
                    raise RuntimeError(f"stage {stage.name} did not write {', '.join(missing)}")
                seconds = time.perf_counter() - t0
                manifest = make_manifest(stage, key, label=label, params=params, described=described,
                                         seconds=seconds, meta=meta)
                entry = store.commit(tmp, stage.name, key, manifest)
                shutil.rmtree(work, ignore_errors=True)
            except BaseException as exc:
                failed(exc, stage.name, tmp=tmp, work=work, store=store)
                raise
            result = StageResult(entry=entry, cached=False, seconds=seconds)
            say(f"{stage.name:<9}[cyan]computed[/]  {seconds:.1f} s  {entry.short}  {label}".rstrip())
    return result


def cached_line(name: str, seconds: float, short: str, label: str) -> str:
    """A cache hit's status line, timed as a computed one is (`train    cached    0.0 s  KEY  label`): the README
    promises every stage line says whether it was cached or computed and how long it took."""
    return f"{name:<9}[green]cached[/]    {seconds:.1f} s  {short}  {label}".rstrip()


def make_manifest(stage: Stage, key: str, *, label: str, params: Mapping[str, Any], described: Mapping[str, Any],
                  seconds: float, meta: Mapping[str, Any]) -> dict:
    """The manifest of a computed entry (`Store.commit` adds its outputs and time)."""
    manifest = {
        "stage": stage.name, "version": stage.version, "key": key, "label": label,
        "primary": stage.primary,
        "params": {k: v for k, v in params.items() if k not in stage.ignore},
        "ignored_params": {k: v for k, v in params.items() if k in stage.ignore},
        "inputs": described, "versions": _versions(), "duration_s": round(seconds, 3),
        "meta": dict(meta),
    }
    return json.loads(canonical_json(manifest))


def failed(exc: BaseException, stage: str, *, tmp: Path | None, work: Path, store: Store) -> None:
    """Clean up after a stage's computation raised: its temporary folder goes (None: none yet), and
    its work folder too unless it holds finished segments a rerun goes on from; raises BadInput for
    a full disk."""
    full = not isinstance(exc, CrowdflowError) and isinstance(exc, Exception) and disk_full(tmp or work)
    if tmp is not None:
        shutil.rmtree(tmp, ignore_errors=True)
    # a bad input fails again, so its partial work is no use (unless it says a rerun goes on
    # from it); else only finished segments are kept
    dropped = isinstance(exc, CrowdflowError) and not exc.keep_work
    if full or dropped or not any(work.glob(WORK_KEEP)):
        shutil.rmtree(work, ignore_errors=True)
    if full:  # libraries (netCDF4, torch) often lose the errno of a full disk
        raise BadInput(f"{stage}: no space left on device writing into the cache {store.root}",
                       "free space or choose another --cache-dir") from exc


def input_keys(inputs: Mapping[str, InputValue]) -> tuple[dict, dict]:
    """(input name -> content hash or cache key, input name -> its description for the manifest)."""
    return _input_keys(inputs)


def resolve(value: InputValue) -> Any:
    """An input as a stage function gets it: a Path for a file, an Entry for an artifact."""
    return _resolve(value)


def find_entry(stage: Stage, *, inputs: Mapping[str, InputValue], params: Mapping[str, Any],
               store: Store) -> Entry | None:
    """The entry `run_stage` would find for these inputs and parameters, or None (none, or a corrupt one)."""
    key = stage_key(stage, dict(params), _input_keys(inputs)[0])
    try:
        return store.load(stage.name, key)
    except CorruptEntry:
        return None


def upstream(store: Store, stage_name: str, *, for_stage: str, report: Reporter | None = None,
             hint: str | None = None) -> Entry:
    """The latest artifact of an upstream stage in this cache, named on a status line.

    Raises BadInput where there is none.
    """
    entry = store.latest(stage_name)
    if entry is None:
        raise BadInput(f"no {stage_name} artifact in the cache {store.root}",  # (all damaged: `Store.latest` says)
                       hint or f"run `crowdflow {stage_name}` first, or pass the input file")
    if report:
        label = entry.manifest.get("label", "")
        report(f"{for_stage:<9}<- {stage_name} {entry.short}" + (f" ({label})" if label else ""))
    return entry
