"""Options shared by the stage commands, as `Annotated` types."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Optional

import typer

from crowdflow.errors import BadInput

def cache_dir_path(text: str | Path) -> Path:
    """The value of `--cache-dir`: an empty one is refused (Path("") would make the working folder the cache)."""
    if isinstance(text, Path):
        return text
    if not str(text).strip():
        raise BadInput("--cache-dir is empty", "give the cache folder, or leave --cache-dir out for .crowdflow/cache")
    return Path(text)


CacheDir = Annotated[Optional[Path], typer.Option(
    "--cache-dir", help="Cache root (default: $CROWDFLOW_CACHE or .crowdflow/cache here).",
    show_default=False, parser=cache_dir_path)]
Force = Annotated[bool, typer.Option("--force", help="Recompute even where the cache has the result.")]


def output_path(text: str | Path) -> Path:
    """The value of an `-o` option: an empty one is refused (Path("") would be the working directory)."""
    if isinstance(text, Path):
        return text
    if not str(text).strip():
        raise BadInput("-o/--output is empty", "give the file or folder to write, e.g. -o out/, or leave -o out")
    return Path(text)


Output = Annotated[Optional[Path], typer.Option("-o", "--output", help="Also place the artifact here.",
                                               show_default=False, parser=output_path)]


def parse_floats(text: str, n: int, *, option: str, meaning: str, example: str) -> tuple[float, ...]:
    """`a,b,c` -> n floats; anything else is one BadInput line naming the option and an example."""
    try:
        vals = tuple(float(x) for x in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise BadInput(f"{option} {text!r} is not {meaning}", f"e.g. {option} {example}")
    return vals
