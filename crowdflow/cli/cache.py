"""`crowdflow cache list | show KEY | clear | verify`: look into and tidy the stage cache."""

from __future__ import annotations

import datetime as dt
import json
from typing import Annotated, Optional

import typer
from rich.markup import escape
from rich.table import Table

from crowdflow.cli._group import CrowdflowGroup
from crowdflow.cli.options import CacheDir
from crowdflow.cache.store import DEFAULT_ROOT
from crowdflow.errors import BadInput
from crowdflow.ui import console, say

ORDER = 90

cache_app = typer.Typer(cls=CrowdflowGroup, help="Look into and tidy the stage cache.", no_args_is_help=True)


def _store(cache_dir):
    from crowdflow.cache import default_store

    store = default_store(cache_dir)
    if store.root.exists() and not store.root.is_dir():
        raise BadInput(f"the cache {store.root} is a file, not a folder",
                       "pass the cache folder to --cache-dir (or CROWDFLOW_CACHE)")
    return store


def _stage_names(store) -> list[str]:
    """The stages the cache can hold, then the other folders in it."""
    from crowdflow.evaluate.fitted import FIT
    from crowdflow.stages import NAMES

    here = {p.name for p in store.root.iterdir() if p.is_dir()} if store.root.is_dir() else set()
    return [*NAMES, FIT.name, *sorted(here - {*NAMES, FIT.name})]


def _check_stage(store, stage: str, *, also: str = "") -> None:
    """Refuse a stage name the cache cannot hold, listing those it can."""
    known = _stage_names(store)
    if stage not in known:
        raise BadInput(f"unknown stage '{stage}'", f"give one of: {', '.join(known)}{also}")


def _damaged(d) -> BadInput:
    """The error for a damaged entry, saying how to get rid of it."""
    return BadInput(f"{d.stage} {d.short} is damaged: {d.reason}",
                    f"remove it with `crowdflow cache clear {d.short}`, or rerun the {d.stage} stage with --force")


def _size(entry) -> int:
    return sum(o["size"] for o in entry.manifest.get("outputs", {}).values())


@cache_app.command("list")
def list_(stage: Annotated[Optional[str], typer.Argument(help="Only this stage.", show_default=False)] = None,
          cache_dir: CacheDir = None) -> None:
    """List cached artifacts, oldest first."""
    store = _store(cache_dir)
    if stage is not None:
        _check_stage(store, stage)
    entries, damaged = store.scan(stage)
    table = Table(title=f"cache {store.root}", show_lines=False)
    for col in ("stage", "key", "label", "created", "took", "size"):
        table.add_column(col, justify="right" if col in ("took", "size") else "left")
    for e in entries:
        m = e.manifest
        created = dt.datetime.fromtimestamp(m.get("created", 0)).strftime("%Y-%m-%d %H:%M:%S")
        table.add_row(e.stage, e.short, escape(str(m.get("label", ""))), created, f"{m.get('duration_s', 0):.1f} s",
                      f"{_size(e) / 1e6:.1f} MB")
    for d in damaged:
        table.add_row(d.stage, d.short, f"[red]damaged:[/] {escape(d.reason)}", "", "", "")
    unfinished = store.unfinished(stage)
    for u in unfinished:  # a killed extract or grid: its finished segments hold disk until the run is resumed
        changed = dt.datetime.fromtimestamp(u.modified).strftime("%Y-%m-%d %H:%M:%S")
        table.add_row(u.stage, u.short, f"[yellow]unfinished:[/] {u.segments} segment{'s' * (u.segments != 1)} done",
                      changed, "", f"{u.size / 1e6:.1f} MB")
    _require_cache(store)
    console.print(table)
    say(f"{len(entries)} artifact(s)"
        + (f", {len(damaged)} damaged (`crowdflow cache clear KEY` or `crowdflow cache verify` removes them)"
           if damaged else "")
        + (f", {len(unfinished)} unfinished run(s) holding {sum(u.size for u in unfinished) / 1e6:.1f} MB (the same "
           "command resumes after their segments; `crowdflow cache clear KEY` removes one)" if unfinished else ""))


def _require_cache(store) -> None:
    """BadInput where a cache folder given (not the default) does not exist: a mistyped one was listed or verified
    as an empty cache, exit 0."""
    if not store.root.exists() and store.root != DEFAULT_ROOT:
        raise BadInput(f"there is no cache at {store.root}", "check --cache-dir (or CROWDFLOW_CACHE); a stage run "
                       "with it makes the folder")


@cache_app.command()
def show(key: Annotated[str, typer.Argument(help="A key or its first characters.")],
         cache_dir: CacheDir = None) -> None:
    """Show one artifact's manifest (stage, parameters, inputs, outputs, versions)."""
    if not key.strip():  # '' is the start of every key: "'' matches 11 artifacts"
        raise BadInput("cache show needs a key or its first characters, not an empty one", "see `crowdflow cache list`")
    store = _store(cache_dir)
    _require_cache(store)
    entries, damaged = store.scan()
    found = [e for e in entries if e.key.startswith(key)]
    broken = [d for d in damaged if d.key.startswith(key)]
    if not found and not broken:
        raise BadInput(f"no cached artifact has a key starting with '{key}'", "see `crowdflow cache list`")
    if len(found) + len(broken) > 1:
        raise BadInput(f"'{key}' matches {len(found) + len(broken)} artifacts", "give more characters of the key")
    if broken:
        raise _damaged(broken[0])
    e = found[0]
    say(f"[bold]{e.stage}[/] {e.key}\n{e.path}")
    console.print_json(json.dumps(e.manifest))


@cache_app.command()
def clear(target: Annotated[Optional[str], typer.Argument(
              help="Only this stage, or only the artifact with this key (or its first characters).",
              metavar="STAGE|KEY", show_default=False)] = None,
          cache_dir: CacheDir = None) -> None:
    """Remove cached artifacts (all, one stage's, or one) and leftovers of unfinished runs.

    Files and folders the cache did not write stay where they are and are named.
    """
    store = _store(cache_dir)
    stage, key = _clear_target(store, target)
    done = store.clear(stage, key)
    for line in _cleared_lines(done):
        say(line)
    if done.failed:
        raise typer.Exit(1)


def _clear_target(store, target: str | None) -> tuple[str | None, str | None]:
    """(stage, key) to clear: (None, None) for all, (stage, None) for a stage, both for one artifact."""
    if target is None or target in _stage_names(store):
        return target, None
    if target and set(target) <= set("0123456789abcdef"):
        keys = [(st, k) for st, k in store.keys() if k.startswith(target)]
        keys += [(u.stage, u.key) for u in store.unfinished() if u.key.startswith(target) and (u.stage, u.key)
                 not in keys]  # an unfinished run's segments, which `cache list` shows by key
        if len(keys) > 1:
            raise BadInput(f"'{target}' matches {len(keys)} artifacts", "give more characters of the key")
        if not keys:
            raise BadInput(f"no cached artifact has a key starting with '{target}'", "see `crowdflow cache list`")
        return keys[0]
    _check_stage(store, target, also=", or an artifact's key")
    return target, None


def _cleared_lines(done) -> list[str]:
    """What `cache clear` says it did."""
    if done.empty:
        return [f"nothing to clear: {escape(done.empty)}"]
    lines = [f"removed {done.entries} artifact(s)"
             + (f" and {done.leftovers} leftover(s) of unfinished runs" if done.leftovers else "")]
    if done.busy:
        lines.append(f"[yellow]left[/] {len(done.busy)} item(s) a running crowdflow is using: {_names(done.busy)}")
    if done.failed:
        lines.append(f"[red]could not remove[/] {len(done.failed)} item(s): {_names(done.failed)}")
    if done.kept:
        lines.append(f"kept {len(done.kept)} file(s) that are not artifacts: {_names(done.kept)}")
    return lines


def _names(paths: list, shown: int = 5) -> str:
    """The first few paths, then how many more."""
    text = ", ".join(escape(str(p)) for p in paths[:shown])
    return text + (f" and {len(paths) - shown} more" if len(paths) > shown else "")


@cache_app.command()
def verify(cache_dir: CacheDir = None) -> None:
    """Re-hash every artifact's outputs; report and remove corrupt ones."""
    from crowdflow.cache.store import CorruptEntry

    store = _store(cache_dir)
    _require_cache(store)
    ok = bad = 0
    for stage, key in store.keys():
        try:
            ok += store.load(stage, key, deep=True) is not None
        except CorruptEntry as exc:
            bad += 1
            say(f"[red]corrupt[/] {stage} {key[:8]}: {escape(exc.reason)}; removed")
            store.remove(stage, key)
    import shutil

    left = store.temporaries()
    for t in left:
        say(f"[yellow]leftover[/] temporary folder of a killed run {t.relative_to(store.root)}; removed")
        shutil.rmtree(t, ignore_errors=True)
    idle = store.idle_work()
    for w in idle:
        say(f"[yellow]leftover[/] work folder no run will resume {w.relative_to(store.root)}; removed")
        shutil.rmtree(w, ignore_errors=True)
    for lock in store.stale_locks():
        lock.unlink(missing_ok=True)
    say(f"{ok} artifact(s) verified, {bad} corrupt removed, {len(left)} leftover temporary folder(s) removed"
        + (f", {len(idle)} idle work folder(s) removed" if idle else ""))
    if bad:
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    app.add_typer(cache_app, name="cache")
