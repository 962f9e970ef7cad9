"""The on-disk store: `<root>/<stage>/<key[:2]>/<key>/` with outputs and a `manifest.json`.

An entry becomes visible in one `os.replace` of a finished temporary folder that already holds
its manifest, so a folder without a manifest is never a valid entry (a run killed mid-stage
leaves only a temporary folder `.tmp-<key8>-<pid>-h<host>-*`, which is ignored and swept by the
next run of any key of its stage once its process is gone). On a filesystem shared by several
machines (cluster workers) the host tag keeps one machine from sweeping a folder another machine
is still writing: a process id means something only on its own host, so another host's folder is
swept only once nothing in it has changed for REMOTE_STALE_S. A lock file per key serialises two
processes computing the same key: the second waits, then finds the first one's entry; the lock
file is removed on release (under the lock, so a waiter that opened it retries on a fresh one).
Only names the store gives are its own (`crowdflow.cache.layout`): a folder with a manifest that
cannot be used is listed as `Damaged`, and `clear` (`crowdflow.cache.tidy`) never removes a file
or folder the store did not write, nor the root.
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import json
import os
import shutil
import socket
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from crowdflow.cache import tidy
from crowdflow.cache.layout import MANIFEST, TMP_PREFIX, WORK_SUFFIX, is_key, is_temporary
from crowdflow.errors import BadInput

ENV_CACHE = "CROWDFLOW_CACHE"
DEFAULT_ROOT = Path(".crowdflow") / "cache"
REMOTE_STALE_S = 6 * 3600.0  # another host's temporary folder untouched this long is left by a dead run
WORK_STALE_S = 7 * 24 * 3600.0  # a work folder unchanged this long belongs to a run nobody resumed
WORK_KEEP = "segment-*"  # a failed run's work folder is kept only where it holds such a finished file


@functools.cache
def host_tag() -> str:
    """`h` + 8 hex digits naming this machine in temporary folder names."""
    from crowdflow.cache.hashing import hash_text

    return "h" + hash_text(socket.gethostname())[:8]


def default_root(cache_dir: Path | None = None) -> Path:
    """`--cache-dir`, else `$CROWDFLOW_CACHE`, else `.crowdflow/cache` in the working directory."""
    if cache_dir is not None:  # ~ expanded: `--cache-dir=~/x` reaches us unexpanded by the shell
        return _expand(Path(cache_dir), "--cache-dir")
    env = os.environ.get(ENV_CACHE, "")
    return _expand(Path(env), ENV_CACHE) if env.strip() else DEFAULT_ROOT  # " " made a folder named " " here


def _expand(path: Path, what: str) -> Path:
    try:
        return path.expanduser()
    except RuntimeError:  # ~nosuchuser/x
        from crowdflow.errors import BadInput

        raise BadInput(f"{what} {path}: no such user's home folder", "give an existing folder's path") from None


def default_store(cache_dir: Path | None = None) -> Store:
    """The store at `default_root`; a root that is a file is refused (every lookup in it would say "nothing
    cached, run the stage first")."""
    root = default_root(cache_dir)
    if root.exists() and not root.is_dir():
        from crowdflow.errors import BadInput

        raise BadInput(f"the cache {root} is a file, not a folder", "pass the cache folder to --cache-dir (or "
                       "CROWDFLOW_CACHE)")
    blocked = next((p for p in root.absolute().parents if p.exists() and not p.is_dir()), None)
    if blocked is not None:  # "no cache there; a stage run makes it", and the run named the deepest folder
        from crowdflow.errors import BadInput

        raise BadInput(f"the cache {root} cannot be made: {blocked} is a file, not a folder",
                       "pass another --cache-dir (or CROWDFLOW_CACHE)")
    return Store(root)


@dataclass(frozen=True)
class Entry:
    """One cache entry: its folder and its manifest."""

    stage: str
    key: str
    path: Path
    manifest: dict

    @property
    def short(self) -> str:
        return self.key[:8]

    def output(self, name: str) -> Path:
        return self.path / name


class CorruptEntry(Exception):
    """An entry whose manifest is unreadable or whose outputs are missing or changed; `reason` says
    what in plain words (`manifest.json is not valid JSON`, `output fields.nc is missing`)."""

    def __init__(self, stage: str, key: str, reason: str) -> None:
        self.stage, self.key, self.reason = stage, key, reason
        super().__init__(f"{stage} {key[:8]}: {reason}")


@dataclass(frozen=True)
class Damaged:
    """A folder named as an entry, with a manifest, that cannot be used, and why (plain words)."""

    stage: str
    key: str
    path: Path
    reason: str

    @property
    def short(self) -> str:
        return self.key[:8]


@dataclass(frozen=True)
class Unfinished:
    """The work folder of a run cut short (killed, failed, interrupted), with the segments it finished: the next run
    of the same command resumes after them (`WORK_KEEP`); `cache list` shows them beside the entries."""

    stage: str
    key: str
    path: Path
    segments: int
    size: int  # bytes
    modified: float  # the newest file's mtime

    @property
    def short(self) -> str:
        return self.key[:8]


class Store:
    """A cache root."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def entry_path(self, stage: str, key: str) -> Path:
        return self.root / stage / key[:2] / key

    # --- reading ---------------------------------------------------------------------------

    def load(self, stage: str, key: str, *, deep: bool = False, fast: bool = True) -> Entry | None:
        """The entry for (stage, key), None where there is none or it is incomplete.

        Raises CorruptEntry where the manifest is unreadable or an output is missing or has
        another size, or another fast hash (fast=True, see `hashing.fast_hash`), or with deep=True
        another content hash.
        """
        path = self.entry_path(stage, key)
        mpath = path / MANIFEST
        if mpath.exists() and not mpath.is_file():  # a folder there hid the entry from list, verify and clear
            raise CorruptEntry(stage, key, f"{MANIFEST} is a folder, not a file")
        if not mpath.is_file():
            return None
        try:
            manifest = _read_manifest(mpath)
        except ValueError as exc:
            raise CorruptEntry(stage, key, str(exc)) from None
        for name, info in manifest["outputs"].items():
            problem = _output_problem(path / name, info, fast=fast and not deep, deep=deep)
            if problem:
                raise CorruptEntry(stage, key, f"output {name} {problem}")
        return Entry(stage=stage, key=key, path=path, manifest=manifest)

    def keys(self, stage: str | None = None) -> list[tuple[str, str]]:
        """(stage, key) of every folder filed as an entry (`<stage>/<key[:2]>/<key>/` with a manifest file),
        whole or damaged."""
        if not self.root.is_dir():
            return []
        pattern = f"{stage}/*/*/{MANIFEST}" if stage else f"*/*/*/{MANIFEST}"
        return sorted((m.parent.parent.parent.name, m.parent.name) for m in self.root.glob(pattern)
                      if is_key(m.parent.name, m.parent.parent.name))  # a manifest that is no file is damage

    def scan(self, stage: str | None = None) -> tuple[list[Entry], list[Damaged]]:
        """The readable complete entries (optionally of one stage), oldest first, and the damaged ones
        (checking sizes only: listing stays cheap)."""
        found: list[Entry] = []
        damaged: list[Damaged] = []
        for st, key in self.keys(stage):
            try:
                e = self.load(st, key, fast=False)
            except CorruptEntry as exc:
                damaged.append(Damaged(stage=st, key=key, path=self.entry_path(st, key), reason=exc.reason))
                continue
            if e is not None:
                found.append(e)
        found.sort(key=lambda e: e.manifest.get("created", 0.0))
        return found, damaged

    def entries(self, stage: str | None = None) -> list[Entry]:
        """All readable complete entries (optionally of one stage), oldest first."""
        return self.scan(stage)[0]

    def damaged(self, stage: str | None = None) -> list[Damaged]:
        """The entries (optionally of one stage) whose manifest is unreadable or whose outputs are missing."""
        return self.scan(stage)[1]

    def latest(self, stage: str) -> Entry | None:
        """The most recently created entry of a stage (None where the stage has none).

        Raises BadInput where an entry made after it is damaged, or every one is: the command would take an older
        artifact, maybe of another video, or none, without a word (a truncated fields.nc of the latest grid handed
        analyze the grid before it; a damaged only model made eval score the baselines alone)."""
        found, damaged = self.scan(stage)
        for e in reversed(found):
            try:
                if self.load(stage, e.key) is not None:  # the one handed over: its fast hash too
                    break
            except CorruptEntry as exc:
                damaged.append(Damaged(stage=stage, key=e.key, path=e.path, reason=exc.reason))
        else:
            if damaged:
                d = max(damaged, key=_made)
                raise BadInput(f"no {stage} artifact in the cache {self.root} (only {len(damaged)} damaged: {d.short}, "
                               f"{d.reason}; `crowdflow cache clear {d.short}` removes it)",
                               f"rerun the {stage} that made it (a damaged entry is computed again)")
            return None
        made = e.manifest.get("created", 0.0)
        newer = [d for d in damaged if _made(d) > made]
        if newer:
            d = max(newer, key=_made)
            label = e.manifest.get("label", "")
            raise BadInput(f"the latest {stage} artifact in the cache, {d.short}, is damaged ({d.reason})",
                           f"rerun the {stage} that made it (a damaged entry is computed again), or `crowdflow "
                           f"cache clear {d.short}` to take the one before it, {e.short}"
                           + (f" ({label})" if label else ""))
        return e

    def find(self, prefix: str) -> list[Entry]:
        """Entries whose key starts with prefix (any stage)."""
        return [e for e in self.entries() if e.key.startswith(prefix)]

    # --- writing ---------------------------------------------------------------------------

    @contextlib.contextmanager
    def lock(self, stage: str, key: str) -> Iterator[None]:
        """An exclusive lock on one key, across processes (flock on `<key>.lock`, removed on release)."""
        path = self.entry_path(stage, key)
        with locked(path.parent / f"{key}.lock"):
            try:
                self.sweep_stage_temporaries(stage)
                yield
            finally:
                with contextlib.suppress(OSError):
                    os.unlink(path.parent / f"{key}.lock")
                for folder in (path.parent, path.parent.parent):  # <stage>/<ab>/, then <stage>/
                    with contextlib.suppress(OSError):
                        folder.rmdir()  # only where empty: a failed run leaves no folder either

    def work_path(self, stage: str, key: str) -> Path:
        """`<key>.work/` beside the entry: a stage's partial results that outlive a killed run
        (never an entry: it holds no manifest); created by the stage, removed when the entry is
        committed, and by `cache verify` once idle (`idle_work`)."""
        path = self.entry_path(stage, key)
        return path.with_name(f"{key}{WORK_SUFFIX}")

    def tempdir(self, stage: str, key: str) -> Path:
        """A fresh temporary folder next to the entry's destination, named with this process id."""
        parent = self.entry_path(stage, key).parent
        parent.mkdir(parents=True, exist_ok=True)
        return Path(tempfile.mkdtemp(prefix=f"{TMP_PREFIX}{key[:8]}-{os.getpid()}-{host_tag()}-", dir=parent))

    def temporaries(self, stage: str | None = None) -> list[Path]:
        """Temporary folders whose process is gone (left by a killed run), of one stage or all."""
        if not self.root.is_dir():
            return []
        pattern = f"{stage}/*/{TMP_PREFIX}*" if stage else f"*/*/{TMP_PREFIX}*"
        return sorted(p for p in self.root.glob(pattern) if p.is_dir() and is_temporary(p) and _abandoned(p))

    def idle_work(self) -> list[Path]:
        """Work folders no run will resume: of a key whose entry exists, or unchanged for WORK_STALE_S
        (a killed run whose parameters were then changed), and not in use (the key's lock free)."""
        if not self.root.is_dir():
            return []
        found = []
        for p in self.root.glob(f"*/*/*{WORK_SUFFIX}"):
            key = p.name[:-len(WORK_SUFFIX)]
            if not p.is_dir() or not is_key(key, p.parent.name) or _held(p.parent / f"{key}.lock"):
                continue
            try:
                newest = max([p.stat().st_mtime] + [f.stat().st_mtime for f in p.iterdir()])
            except OSError:
                continue
            if (p.parent / key / MANIFEST).is_file() or time.time() - newest > WORK_STALE_S:
                found.append(p)
        return sorted(found)

    def unfinished(self, stage: str | None = None) -> list[Unfinished]:
        """Work folders (optionally of one stage) holding finished segments of a run whose entry does not exist yet:
        the disk a resumable run holds, oldest first."""
        if not self.root.is_dir():
            return []
        found = []
        for p in self.root.glob(f"{stage or '*'}/*/*{WORK_SUFFIX}"):
            key = p.name[:-len(WORK_SUFFIX)]
            if not p.is_dir() or not is_key(key, p.parent.name) or (p.parent / key / MANIFEST).is_file():
                continue
            try:
                done = [(f.stat().st_size, f.stat().st_mtime) for f in p.glob(WORK_KEEP) if f.is_file()]
            except OSError:
                continue
            if done:
                found.append(Unfinished(stage=p.parent.parent.name, key=key, path=p, segments=len(done),
                                        size=sum(n for n, _ in done), modified=max(t for _, t in done)))
        return sorted(found, key=lambda u: u.modified)

    def stale_locks(self) -> list[Path]:
        """Lock files no process holds (left by older versions, which kept them)."""
        found = []
        if self.root.is_dir():
            for p in self.root.glob("*/*/*.lock"):
                if not (p.is_file() and is_key(p.stem, p.parent.name)):
                    continue
                try:
                    with open(p, "a+") as fh:
                        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
                        fcntl.flock(fh, fcntl.LOCK_UN)
                    found.append(p)
                except OSError:
                    continue
        return sorted(found)

    def sweep_stage_temporaries(self, stage: str) -> list[Path]:
        """Remove the temporary folders of killed runs of any key of a stage; returns them."""
        gone = self.temporaries(stage)
        for p in gone:
            shutil.rmtree(p, ignore_errors=True)
        return gone

    def commit(self, tmp: Path, stage: str, key: str, manifest: dict) -> Entry:
        """Write the manifest into tmp, then move tmp into place in one os.replace."""
        from crowdflow.cache.hashing import fast_hash, hash_file

        outputs = {}
        for f in sorted(tmp.iterdir()):
            if f.is_file() and f.name != MANIFEST:
                outputs[f.name] = {"size": f.stat().st_size, "hash": hash_file(f), "fast": fast_hash(f)}
        manifest = {**manifest, "outputs": outputs, "created": time.time()}
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True))
        dest = self.entry_path(stage, key)
        if dest.exists():
            shutil.rmtree(dest)
        os.replace(tmp, dest)
        return Entry(stage=stage, key=key, path=dest, manifest=manifest)

    def remove(self, stage: str, key: str) -> None:
        path = self.entry_path(stage, key)
        if path.exists():
            shutil.rmtree(path, ignore_errors=True)

    def clear(self, stage: str | None = None, key: str | None = None) -> tidy.Cleared:
        """Remove the entries (all, of one stage, or of one key) and their leftovers, never anything the
        store did not write, nor the root (see `crowdflow.cache.tidy`)."""
        return tidy.clear(self, stage=stage, key=key)

    def sweep_temporaries(self, stage: str, key: str) -> None:
        """Remove temporary folders of a key left by a killed run (called under its lock)."""
        parent = self.entry_path(stage, key).parent
        if parent.is_dir():
            for p in parent.glob(f"{TMP_PREFIX}{key[:8]}-*"):
                shutil.rmtree(p, ignore_errors=True)


LOCK_RETRIES = 1000  # folder-removal races in a row before a missing folder is taken for one that cannot be made


@contextlib.contextmanager
def locked(lock_path: Path) -> Iterator[None]:
    """An exclusive flock on `lock_path` across processes (its folder created); the file is removed on
    release, under the lock, so a waiter that opened the removed file retries on a fresh one.

    A caller that removes the folder too does so inside the block (Store.lock)."""
    lock_path = Path(lock_path)
    races = 0
    while True:
        try:
            lock_path.parent.mkdir(parents=True, exist_ok=True)
            fh = open(lock_path, "a+")
        except OSError as exc:
            # FileNotFoundError: another process removed the empty folder between the two calls (retry), or a
            # filesystem that refuses the folder altogether (/proc): the same error every time
            races += 1
            if isinstance(exc, FileNotFoundError) and races < LOCK_RETRIES:
                continue
            raise BadInput(f"cannot create the cache folder {lock_path.parent} ({exc.strerror})",
                           "pass a writable --cache-dir or set CROWDFLOW_CACHE") from exc
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            same = os.fstat(fh.fileno()).st_ino == os.stat(lock_path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        fh.close()  # the holder removed this file on release: lock the fresh one
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            os.unlink(lock_path)
        fcntl.flock(fh, fcntl.LOCK_UN)
        fh.close()


def _made(d: Damaged) -> float:
    """When a damaged entry was made: its manifest's `created`, else the time its manifest was last written."""
    mpath = d.path / MANIFEST
    try:
        return float(_read_manifest(mpath).get("created", 0.0))
    except (ValueError, TypeError):
        try:
            return mpath.stat().st_mtime
        except OSError:
            return 0.0


def _read_manifest(mpath: Path) -> dict:
    """An entry's manifest; raises ValueError saying in plain words what is wrong with it."""
    try:
        text = mpath.read_text()
    except UnicodeDecodeError:
        raise ValueError(f"{MANIFEST} is not text") from None
    except OSError as exc:
        raise ValueError(f"{MANIFEST} cannot be read ({exc.strerror or exc})") from None
    if not text.strip():
        raise ValueError(f"{MANIFEST} is empty")
    try:
        manifest = json.loads(text)
    except json.JSONDecodeError:
        raise ValueError(f"{MANIFEST} is not valid JSON") from None
    if not isinstance(manifest, dict):
        raise ValueError(f"{MANIFEST} is not a JSON object")
    if "outputs" not in manifest:
        raise ValueError(f"{MANIFEST} has no 'outputs'")
    if not isinstance(manifest["outputs"], dict):
        raise ValueError(f"'outputs' in {MANIFEST} is not a table of files")
    for name, info in manifest["outputs"].items():
        if not (isinstance(info, dict) and isinstance(info.get("size"), int)):
            raise ValueError(f"{MANIFEST} gives no size for output {name}")
    for field in ("created", "duration_s"):
        if not isinstance(manifest.get(field, 0.0), (int, float)):
            raise ValueError(f"'{field}' in {MANIFEST} is not a number")
    return manifest


def _output_problem(f: Path, info: dict, *, fast: bool, deep: bool) -> str | None:
    """What is wrong with one output file of an entry (plain words), None where it is whole."""
    from crowdflow.cache.hashing import fast_hash, hash_file

    try:
        if not f.is_file():
            return "is missing"
        size = f.stat().st_size
        if size != info["size"]:
            return f"is {size} bytes, not the {info['size']} written (truncated or overwritten)"
        if fast and "fast" in info and fast_hash(f) != info["fast"]:
            return "has changed since it was written"
        if deep and "hash" not in info:
            return f"has no content hash in {MANIFEST}"
        if deep and hash_file(f) != info["hash"]:
            return "has changed since it was written"
    except OSError as exc:
        return f"cannot be read ({exc.strerror or exc})"
    return None


def _abandoned(path: Path) -> bool:
    """Whether a temporary folder's writer is gone: its process on this host, or (another host's)
    nothing in it changed for REMOTE_STALE_S."""
    parts = path.name[len(TMP_PREFIX):].split("-")
    tag = parts[2] if len(parts) >= 4 and len(parts[2]) == 9 and parts[2].startswith("h") else None
    if tag is None or tag == host_tag():
        return not _alive(_tmp_pid(path))
    try:
        newest = max([path.stat().st_mtime] + [f.stat().st_mtime for f in path.iterdir()])
    except OSError:
        return False
    return time.time() - newest > REMOTE_STALE_S


def _held(lock: Path) -> bool:
    """Whether a process holds this key lock now (a missing lock file: nobody)."""
    if not lock.exists():
        return False
    try:
        with open(lock, "a") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            fcntl.flock(fh, fcntl.LOCK_UN)
        return False
    except OSError:
        return True


def _tmp_pid(path: Path) -> int | None:
    """The process id in a temporary folder's name (`.tmp-<key8>-<pid>-<random>`), None for older names."""
    parts = path.name[len(TMP_PREFIX):].split("-")
    return int(parts[1]) if len(parts) >= 3 and parts[1].isdigit() else None


def _alive(pid: int | None) -> bool:
    """Whether a process with this id runs on this machine (None: unknown, taken as gone)."""
    if pid is None or pid <= 0:
        return False
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
