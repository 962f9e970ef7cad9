"""`cache clear`: remove the cache's own entries, never a file it did not write.

The store writes only items named after a key in `<root>/<stage>/<key[:2]>/`: `<key>/` (an entry,
with its manifest), `<key>.lock`, `<key>.work/` and `.tmp-<key8>-...` folders. Anything else under
the root (a README, a project folder put there by mistake, a `--cache-dir` that is no cache at all)
is the user's: it is kept and named. Only the `<key[:2]>/` and stage folders that clearing emptied
are removed afterwards, never the root. A folder holding nothing the store wrote, yet not empty, is
refused with nothing removed: `--cache-dir ~` must not wipe a home folder.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from crowdflow.cache.layout import MANIFEST, TMP_PREFIX, WORK_SUFFIX, is_key, is_prefix, is_temporary
from crowdflow.errors import BadInput

ENTRY, LOCK, WORK, TMP, FOREIGN = "entry", "lock", "work", "tmp", "foreign"


class Cache(Protocol):
    """What clearing needs of a `Store` (which calls `clear` itself: this module does not import it)."""

    root: Path

    def stale_locks(self) -> list[Path]: ...

    def temporaries(self, stage: str | None = None) -> list[Path]: ...


@dataclass(frozen=True)
class Item:
    """One thing under the cache root: its kind, its stage folder (None: in the root itself) and the
    key (or, for a temporary folder, the key's first 8 characters) it belongs to."""

    path: Path
    kind: str
    stage: str | None = None
    key: str | None = None


@dataclass
class Cleared:
    """What `clear` did: entries and leftovers removed, items in use or not removable left, files not the
    cache's kept."""

    entries: int = 0
    leftovers: int = 0
    busy: list[Path] = field(default_factory=list)
    failed: list[Path] = field(default_factory=list)  # could not be removed (permissions)
    kept: list[str] = field(default_factory=list)
    empty: str | None = None  # why there was nothing to clear


def scan(root: Path) -> list[Item]:
    """Everything directly under the root's stage and `<key[:2]>/` folders, classified."""
    tops = _children(root, links=True)  # a linked cache folder is the cache (its stage folders must be real)
    if tops is None:
        raise BadInput(f"cannot read the cache folder {root}", "check its permissions")
    items: list[Item] = []
    for top in tops:
        subs = _children(top)
        if subs is None:
            items.append(Item(top, FOREIGN))
            continue
        for sub in subs:
            inside = _children(sub) if is_prefix(sub.name) else None
            if inside is None:
                items.append(Item(sub, FOREIGN, top.name))
            else:
                items.extend(_classify(p, top.name) for p in inside)
    return items


def _children(path: Path, *, links: bool = False) -> list[Path] | None:
    """A real folder's items, sorted; None for a file, a link (unless `links`) or a folder that cannot be read."""
    if (path.is_symlink() and not links) or not path.is_dir():
        return None
    try:
        return sorted(path.iterdir())
    except OSError:
        return None


def _classify(p: Path, stage: str) -> Item:
    """One item of a `<key[:2]>/` folder: what the store files there, or foreign."""
    prefix, name = p.parent.name, p.name
    if p.is_symlink():
        return Item(p, FOREIGN, stage)
    if p.is_dir() and is_key(name, prefix) and (p / MANIFEST).exists():  # a manifest folder: a damaged entry
        return Item(p, ENTRY, stage, name)
    if p.is_dir() and name.endswith(WORK_SUFFIX) and is_key(name[:-len(WORK_SUFFIX)], prefix):
        return Item(p, WORK, stage, name[:-len(WORK_SUFFIX)])
    if p.is_dir() and is_temporary(p):
        return Item(p, TMP, stage, name[len(TMP_PREFIX):][:8])
    if p.is_file() and p.suffix == ".lock" and is_key(p.stem, prefix):
        return Item(p, LOCK, stage, p.stem)
    return Item(p, FOREIGN, stage)


def clear(store: Cache, *, stage: str | None = None, key: str | None = None) -> Cleared:
    """Remove the entries of the cache (of one stage, or one key) and their leftover locks, work and
    temporary folders; keep and name everything else. Raises BadInput, removing nothing, where the
    root holds files but nothing the store wrote."""
    root = store.root
    done = Cleared()
    if not root.is_dir():
        done.empty = f"there is no cache at {root}"
        return done
    items = scan(root)
    if all(i.kind == FOREIGN for i in items):
        if any(_holds_file(i.path) for i in items):
            raise BadInput(f"{root} is not a crowdflow cache (no artifacts in it): nothing was removed",
                           "check --cache-dir (or $CROWDFLOW_CACHE)")
        done.empty = f"the cache {root} is empty"
        return done
    chosen = [i for i in items if _in_scope(i, stage, key)]
    emptied = _remove(store, [i for i in chosen if i.kind != FOREIGN], done)
    if key is None:
        done.kept = [f for i in chosen if i.kind == FOREIGN for f in _files(i.path, root)]
    _remove_empty_folders(emptied, root)
    return done


def _in_scope(item: Item, stage: str | None, key: str | None) -> bool:
    """Whether an item is of the stage (None: any) and of the key (None: any; a temporary folder by its key8)."""
    if stage is not None and item.stage != stage:
        return False
    return key is None or (item.key is not None and key.startswith(item.key))


def _remove(store: Cache, items: list[Item], done: Cleared) -> set[Path]:
    """Remove the store's own items (those a live run uses stay, in done.busy); returns their folders."""
    free_locks = set(store.stale_locks())
    dead_tmp = set(store.temporaries())
    folders: set[Path] = set()
    for i in items:
        if _busy(i, free_locks, dead_tmp):
            done.busy.append(i.path.relative_to(store.root))
            continue
        if i.kind == LOCK:
            with contextlib.suppress(OSError):
                i.path.unlink()
        else:
            shutil.rmtree(i.path, ignore_errors=True)
        if i.path.exists():
            done.failed.append(i.path.relative_to(store.root))
            continue
        done.entries += i.kind == ENTRY
        done.leftovers += i.kind != ENTRY
        folders.add(i.path.parent)
    return folders


def _busy(item: Item, free_locks: set[Path], dead_tmp: set[Path]) -> bool:
    """Whether a live run uses an item: a temporary folder of a live process, or a lock or work folder
    whose key's lock is held (an entry is removed even so, as `Store.remove` does)."""
    if item.kind == TMP:
        return item.path not in dead_tmp
    lock = item.path.parent / f"{item.key}.lock"
    return item.kind in (LOCK, WORK) and lock.exists() and lock not in free_locks


def _remove_empty_folders(emptied: set[Path], root: Path) -> None:
    """The `<key[:2]>/` folders clearing emptied, then their stage folders where empty too (never the root)."""
    for folder in sorted(emptied | {f.parent for f in emptied}, key=lambda f: -len(f.parts)):
        if folder != root:
            with contextlib.suppress(OSError):
                folder.rmdir()  # only where empty


def _files(path: Path, root: Path) -> list[str]:
    """The files at or under a kept path, relative to the root (a folder without any: itself, with `/`)."""
    if path.is_symlink() or not path.is_dir():
        return [str(path.relative_to(root))]
    found = [str(Path(d, f).relative_to(root)) for d, _, files in os.walk(path) for f in sorted(files)]
    return sorted(found) or [f"{path.relative_to(root)}/"]


def _holds_file(path: Path) -> bool:
    """Whether a path is a file (or a link), or a folder with a file somewhere under it."""
    if path.is_symlink() or not path.is_dir():
        return True
    return any(files for _, _, files in os.walk(path))
