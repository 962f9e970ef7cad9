"""`crowdflow run PIPELINE.toml` and `crowdflow demo`: chains of stages through the cache."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from crowdflow.cli.options import CacheDir, Force
from crowdflow.ui import say

ORDER = 80


def run(pipeline: Annotated[Path, typer.Argument(help="Pipeline TOML file, or the name of a built-in one (demo).")],
        force: Force = False, cache_dir: CacheDir = None) -> None:
    """Run a pipeline of stages; each reruns only where its inputs or parameters changed."""
    from crowdflow.cache import default_store
    from crowdflow.pipeline import run_pipeline

    run_pipeline(pipeline, store=default_store(cache_dir), force=force, report=say)


def demo(force: Force = False, cache_dir: CacheDir = None) -> None:
    """Run the embedded demo end to end (the built-in pipelines/demo.toml): no data of yours needed."""
    from crowdflow.cache import default_store
    from crowdflow.pipeline import run_pipeline

    run_pipeline("demo", store=default_store(cache_dir), force=force, report=say)  # a user's demo.toml first


def register(app: typer.Typer) -> None:
    app.command()(run)
    app.command()(demo)
