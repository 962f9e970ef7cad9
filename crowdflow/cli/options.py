"""Options shared by the stage commands, as `Annotated` types."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

CacheDir = Annotated[Optional[Path], typer.Option(
    "--cache-dir", help="Cache root (default: $CROWDFLOW_CACHE or .crowdflow/cache here).",
    show_default=False)]
Force = Annotated[bool, typer.Option("--force", help="Recompute even where the cache has the result.")]
Output = Annotated[Optional[Path], typer.Option("-o", "--output", help="Also place the artifact here.",
                                               show_default=False)]
