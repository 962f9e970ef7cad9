"""`crowdflow datasets [NAME]`: the datasets crowdflow knows, and whether their files are here."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

ORDER = 85


def datasets(
    name: Annotated[Optional[str], typer.Argument(help="Show one dataset's settings and files; or `add`.",
                                                  show_default=False)] = None,
    new_name: Annotated[Optional[str], typer.Argument(help="With `add`: the new dataset's name.",
                                                      show_default=False)] = None,
    video: Annotated[Optional[list[Path]], typer.Option("--video", help="add: a video of the dataset "
                                                        "(repeat for several).", show_default=False)] = None,
    fps: Annotated[Optional[float], typer.Option("--fps", help="add: the videos' frame rate, checked against "
                                                 "their headers (extract times frames by the video's own "
                                                 "clock).", show_default=False)] = None,
    px_per_m: Annotated[Optional[float], typer.Option("--px-per-m", help="add: pixels per metre of a top-down "
                                                      "camera.", show_default=False)] = None,
    scene: Annotated[Optional[Path], typer.Option("--scene", help="add: the scene's walls and exits, `name: WKT` "
                                                  "lines in metres (x right, y up, origin at the video's "
                                                  "bottom-left corner); needs --px-per-m.", show_default=False)] = None,
    radius: Annotated[Optional[float], typer.Option("--radius", help="add: particle radius in px (default: "
                                                    "0.2 m at --px-per-m, else 10 px).", show_default=False)] = None,
    dx: Annotated[Optional[float], typer.Option("--dx", help="add: the grid's cell size in px, as train and eval "
                                                "grid the videos (default: 0.5 m at --px-per-m, else 20 px).",
                                                show_default=False)] = None,
    horizon: Annotated[Optional[float], typer.Option("--horizon", help="add: prediction horizon (s; default 2).",
                                                     show_default=False)] = None,
    body_force: Annotated[Optional[str], typer.Option("--body-force", help="add: goal | centripetal | none "
                                                      "(default none).", show_default=False)] = None,
    description: Annotated[Optional[str], typer.Option("--description", help="add: one line about the footage.",
                                                       show_default=False)] = None,
    replace: Annotated[bool, typer.Option("--replace", help="add: overwrite your dataset of that name.")] = False,
) -> None:
    """List the datasets (configs/datasets/*.toml, built in or your own) with their settings and whether their
    files are present. `crowdflow datasets add NAME --video clip.mp4 [--fps F] [--px-per-m S] [--dx PX]
    [--scene scene.wkt]` makes your own video a dataset (in your config folder), so `crowdflow train --dataset NAME`
    and `crowdflow eval --dataset NAME` work on it like on the built-in ones."""
    from crowdflow.errors import BadInput

    add_only = {"--video": video, "--fps": fps, "--px-per-m": px_per_m, "--scene": scene, "--radius": radius,
                "--dx": dx, "--horizon": horizon is not None, "--body-force": body_force is not None,
                "--description": description is not None, "--replace": replace}  # None: left out
    if name == "add":
        if not new_name:
            raise BadInput("`crowdflow datasets add` needs the new dataset's name", "e.g. crowdflow datasets add "
                                                                                   "mine --video clip.mp4")
        from crowdflow.cli._dataset_add import add_video_dataset

        add_video_dataset(new_name, videos=video or [], fps=fps, px_per_m=px_per_m, scene=scene, radius=radius,
                          dx=dx, horizon=2.0 if horizon is None else horizon,
                          body_force="none" if body_force is None else body_force,
                          description=description or "", replace=replace)
        return
    given = [k for k, v in add_only.items() if v] + (["a second name"] if new_name else [])
    if given:
        verb = "belongs" if len(given) == 1 else "belong"
        raise BadInput(f"{', '.join(given)} {verb} to `crowdflow datasets add NAME`",
                       "write crowdflow datasets add NAME --video clip.mp4 ...")
    from rich.markup import escape
    from rich.table import Table

    from crowdflow import resources
    from crowdflow.datasets import BrokenDataset, data_roots, list_datasets, load_dataset
    from crowdflow.ui import console

    if name is not None:
        ds = load_dataset(name)
        console.print(f"[bold]{ds.name}[/]: {ds.description}")
        for label, value in (("source", ds.source), ("url", ds.url), ("licence", ds.licence),
                             ("px per m", ds.px_per_m or "uncalibrated (px)"),
                             ("particle radius", f"{ds.particle_radius:g} px"),
                             ("grid cell", _cell_text(ds)),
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
    listed = list_datasets()
    broken = [st for st in listed if isinstance(st, BrokenDataset)]
    for st in listed:
        if isinstance(st, BrokenDataset):
            table.add_row(st.name, "[red]broken[/]", *[""] * 7, _origin(st.origin))
            continue
        ds = st.dataset
        files = f"[green]{st.present}/{st.total}[/]" if st.present == st.total else f"[red]{st.present}/{st.total}[/]"
        table.add_row(ds.name, ds.kind, files, f"{ds.px_per_m:g}" if ds.px_per_m else "-",
                      f"{ds.particle_radius:g}", f"{ds.fps:g}" if ds.fps else "video", f"{ds.horizon:g} s",
                      ds.splits.describe(), ds.body_force, _origin(ds.origin))
    console.print(table)
    for st in broken:
        console.print(f"[red]broken[/] {st.name}: {escape(st.problem)}")
    console.print(resources.describe_folders())
    console.print("files are looked for in " + ", ".join(str(r) for r in data_roots())
                  + "; data/README.md of the crowdflow source says where to get them")


def _origin(origin: str) -> str:
    """`built-in`, or the user folder a config came from (relative to the working directory where inside it)."""
    from crowdflow import resources

    if origin == resources.BUILTIN:
        return origin
    try:
        return str(Path(origin).relative_to(Path.cwd()))
    except ValueError:
        return origin


def _cell_text(ds) -> str:
    """The grid cell train and eval grid a dataset at, in px and (where its scale is known) metres."""
    from crowdflow.datasets import DEFAULT_CELL_PX

    dx = ds.grid_dx
    text = f"{dx if dx is not None else DEFAULT_CELL_PX:g} px" + ("" if dx is not None else " (grid's default)")
    return text + (f", {(dx or DEFAULT_CELL_PX) / ds.px_per_m:g} m" if ds.px_per_m else "")


def register(app: typer.Typer) -> None:
    app.command()(datasets)
