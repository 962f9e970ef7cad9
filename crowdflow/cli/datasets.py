"""`crowdflow datasets [NAME]`: the datasets crowdflow knows, and whether their files are here."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

ORDER = 85


def datasets(
    name: Annotated[Optional[str], typer.Argument(help="Show one dataset's settings and files.",
                                                  show_default=False)] = None,
) -> None:
    """List the datasets (configs/datasets/*.toml, built in or your own) with their settings and whether their
    files are present."""
    from rich.table import Table

    from crowdflow import resources
    from crowdflow.datasets import data_roots, list_datasets, load_dataset
    from crowdflow.ui import console

    if name is not None:
        ds = load_dataset(name)
        console.print(f"[bold]{ds.name}[/]: {ds.description}")
        for label, value in (("source", ds.source), ("url", ds.url), ("licence", ds.licence),
                             ("px per m", ds.px_per_m or "uncalibrated (px)"),
                             ("particle radius", f"{ds.particle_radius:g} px"),
                             ("fps", ds.fps or "the video's"), ("horizon", f"{ds.horizon:g} s"),
                             ("splits", ds.splits.describe()), ("body force", ds.body_force),
                             ("config", f"{ds.path} ({ds.origin})")):
            if value:
                console.print(f"  {label:<16}{value}")
        for f in ds.files:
            p = ds.file_path(f)
            mark = "[green]present[/]" if p.is_file() else "[red]missing[/]"
            console.print(f"  {mark}  {f}  ({p})")
        return
    table = Table(title="datasets", title_justify="left")
    table.add_column("name", no_wrap=True)
    for col in ("kind", "files", "px/m", "radius px", "fps", "horizon", "splits", "force", "config"):
        table.add_column(col, overflow="fold")
    for st in list_datasets():
        ds = st.dataset
        files = f"[green]{st.present}/{st.total}[/]" if st.present == st.total else f"[red]{st.present}/{st.total}[/]"
        table.add_row(ds.name, ds.kind, files, f"{ds.px_per_m:g}" if ds.px_per_m else "-",
                      f"{ds.particle_radius:g}", f"{ds.fps:g}" if ds.fps else "video", f"{ds.horizon:g} s",
                      ds.splits.describe(), ds.body_force, _origin(ds.origin))
    console.print(table)
    console.print(resources.describe_folders())
    console.print("files are looked for in " + ", ".join(str(r) for r in data_roots())
                  + "; see data/README.md for where to get them")


def _origin(origin: str) -> str:
    """`built-in`, or the user folder a config came from (relative to the working directory where inside it)."""
    from crowdflow import resources

    if origin == resources.BUILTIN:
        return origin
    try:
        return str(Path(origin).relative_to(Path.cwd()))
    except ValueError:
        return origin


def register(app: typer.Typer) -> None:
    app.command()(datasets)
