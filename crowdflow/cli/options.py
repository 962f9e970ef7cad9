"""Options shared by the stage commands, as `Annotated` types."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Annotated, Optional

import typer

from crowdflow.errors import BadInput


def nonempty_path(option: str, fix: str):
    """A typer parser of a path option that refuses an empty value (Path("") is the working folder: as a cache it
    filled it with stage folders, as an output it named it)."""
    def parse(text: str | Path) -> Path:
        if isinstance(text, Path):
            return text
        if not str(text).strip():
            raise BadInput(f"{option} is empty", fix)
        return Path(text)
    return parse


cache_dir_path = nonempty_path("--cache-dir", "give the cache folder, or leave --cache-dir out for .crowdflow/cache")
CacheDir = Annotated[Optional[Path], typer.Option(
    "--cache-dir", help="Cache root (default: $CROWDFLOW_CACHE or .crowdflow/cache here).",
    show_default=False, parser=cache_dir_path)]
Force = Annotated[bool, typer.Option("--force", help="Recompute even where the cache has the result.")]
output_path = nonempty_path("-o/--output", "give the file or folder to write, e.g. -o out/, or leave -o out")


def file_output_path(text: str | Path) -> Path:
    """-o of a command whose artifact is one file: `-o out/` (a folder, by its slash) wrote a file named `out`."""
    if isinstance(text, str) and text.strip() and text.rstrip().endswith(("/", os.sep)):
        raise BadInput(f"-o {text} names a folder (it ends in /); this command's -o is the artifact's file path",
                       f"give a file path, e.g. -o {text.rstrip().rstrip('/' + os.sep)}/result")
    return output_path(text)


Output = Annotated[Optional[Path], typer.Option("-o", "--output", help="Also place the artifact here (a file path).",
                                               show_default=False, parser=file_output_path)]


def parse_floats(text: str, n: int, *, option: str, meaning: str, example: str) -> tuple[float, ...]:
    """`a,b,c` -> n floats; anything else is one BadInput line naming the option and an example."""
    try:
        vals = tuple(float(x) for x in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise BadInput(f"{option} {text!r} is not {meaning}", f"e.g. {option} {example}")
    return vals
