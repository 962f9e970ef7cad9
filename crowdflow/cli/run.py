"""`crowdflow run PIPELINE.toml [MORE.toml ...]` and `crowdflow demo`: chains of stages through the cache.

With `--scheduler ADDRESS` or `--workers N` the stages go to a dask.distributed cluster
(crowdflow.cluster, the `cluster` extra); without them nothing of dask is imported.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from crowdflow.cli.options import CacheDir, Force
from crowdflow.ui import say

ORDER = 80

NoPrefetch = Annotated[bool, typer.Option(
    "--no-prefetch", help="Run every stage's work in its turn: no background fits of eval's baselines while "
    "train runs (also CROWDFLOW_PREFETCH=0).")]


def run(pipelines: Annotated[list[Path], typer.Argument(
            help="Pipeline TOML file(s), or the name of a built-in one (demo).")],
        force: Force = False, cache_dir: CacheDir = None,
        scheduler: Annotated[Optional[str], typer.Option(
            "--scheduler", help="Run the stages on the dask.distributed scheduler at this address "
            "(tcp://HOST:8786); the cache folder must be one every worker reaches.")] = None,
        workers: Annotated[Optional[int], typer.Option(
            "--workers", help="Run the stages on a local dask cluster of N worker processes.")] = None,
        no_prefetch: NoPrefetch = False) -> None:
    """Run pipelines of stages; each reruns only where its inputs or parameters changed."""
    from crowdflow.cache import default_store

    store = default_store(cache_dir)
    if scheduler is not None or workers is not None:
        from crowdflow.cluster.submit import run_on_cluster

        run_on_cluster(pipelines, store=store, scheduler=scheduler, workers=workers, force=force, report=say)
        return
    from crowdflow.pipeline import run_pipelines

    run_pipelines(pipelines, store=store, force=force, report=say, prefetch=False if no_prefetch else None)


def demo(force: Force = False, cache_dir: CacheDir = None, no_prefetch: NoPrefetch = False) -> None:
    """Run the embedded demo end to end (the built-in pipelines/demo.toml): no data of yours needed."""
    from crowdflow.cache import default_store
    from crowdflow.pipeline import run_pipeline

    run_pipeline("demo", store=default_store(cache_dir), force=force, report=say,  # a user's demo.toml first
                 prefetch=False if no_prefetch else None)


def register(app: typer.Typer) -> None:
    app.command()(run)
    app.command()(demo)
