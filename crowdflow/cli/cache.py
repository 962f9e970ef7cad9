"""`crowdflow cache list | show KEY | clear | verify`: look into and tidy the stage cache."""

from __future__ import annotations

import datetime as dt
import json
from typing import Annotated, Optional

import typer
from rich.table import Table

from crowdflow.cli.options import CacheDir
from crowdflow.errors import BadInput
from crowdflow.ui import console, say

ORDER = 90

cache_app = typer.Typer(help="Look into and tidy the stage cache.", no_args_is_help=True)


def _store(cache_dir):
    from crowdflow.cache import default_store

    store = default_store(cache_dir)
    if store.root.exists() and not store.root.is_dir():
        raise BadInput(f"the cache {store.root} is a file, not a folder",
                       "pass the cache folder to --cache-dir (or CROWDFLOW_CACHE)")
    return store


def _check_stage(store, stage: str) -> None:
    """Refuse a stage name the cache cannot hold, listing those it can."""
    from crowdflow.evaluate.fitted import FIT
    from crowdflow.stages import NAMES

    here = {p.name for p in store.root.iterdir() if p.is_dir()} if store.root.is_dir() else set()
    known = [*NAMES, FIT.name, *sorted(here - {*NAMES, FIT.name})]
    if stage not in known:
        raise BadInput(f"unknown stage '{stage}'", f"give one of: {', '.join(known)}")


def _size(entry) -> int:
    return sum(o["size"] for o in entry.manifest.get("outputs", {}).values())


@cache_app.command("list")
def list_(stage: Annotated[Optional[str], typer.Argument(help="Only this stage.", show_default=False)] = None,
          cache_dir: CacheDir = None) -> None:
    """List cached artifacts, oldest first."""
    store = _store(cache_dir)
    if stage is not None:
        _check_stage(store, stage)
    entries = store.entries(stage)
    table = Table(title=f"cache {store.root}", show_lines=False)
    for col in ("stage", "key", "label", "created", "took", "size"):
        table.add_column(col, justify="right" if col in ("took", "size") else "left")
    for e in entries:
        m = e.manifest
        created = dt.datetime.fromtimestamp(m.get("created", 0)).strftime("%Y-%m-%d %H:%M:%S")
        table.add_row(e.stage, e.short, m.get("label", ""), created, f"{m.get('duration_s', 0):.1f} s",
                      f"{_size(e) / 1e6:.1f} MB")
    console.print(table)
    say(f"{len(entries)} artifact(s)")


@cache_app.command()
def show(key: Annotated[str, typer.Argument(help="A key or its first characters.")],
         cache_dir: CacheDir = None) -> None:
    """Show one artifact's manifest (stage, parameters, inputs, outputs, versions)."""
    found = _store(cache_dir).find(key)
    if not found:
        raise BadInput(f"no cached artifact has a key starting with '{key}'", "see `crowdflow cache list`")
    if len(found) > 1:
        raise BadInput(f"'{key}' matches {len(found)} artifacts", "give more characters of the key")
    e = found[0]
    say(f"[bold]{e.stage}[/] {e.key}\n{e.path}")
    console.print_json(json.dumps(e.manifest))


@cache_app.command()
def clear(stage: Annotated[Optional[str], typer.Argument(help="Only this stage.", show_default=False)] = None,
          cache_dir: CacheDir = None) -> None:
    """Remove cached artifacts (all, or one stage's)."""
    store = _store(cache_dir)
    if stage is not None:
        _check_stage(store, stage)
    n = store.clear(stage)
    say(f"removed {n} artifact(s)")


@cache_app.command()
def verify(cache_dir: CacheDir = None) -> None:
    """Re-hash every artifact's outputs; report and remove corrupt ones."""
    from crowdflow.cache.store import MANIFEST, CorruptEntry

    store = _store(cache_dir)
    ok = bad = 0
    if store.root.is_dir():
        for mpath in sorted(store.root.glob(f"*/*/*/{MANIFEST}")):
            stage, key = mpath.parent.parent.parent.name, mpath.parent.name
            try:
                store.load(stage, key, deep=True)
                ok += 1
            except CorruptEntry as exc:
                bad += 1
                say(f"[red]corrupt[/] {stage} {key[:8]}: {exc}; removed")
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
