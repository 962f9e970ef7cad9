"""A dataset's whole chain: synth (for trajectory scenes), then extract and grid of every video."""

from __future__ import annotations

from collections.abc import Callable

from crowdflow.cache.store import Entry, Store
from crowdflow.stages import extract, grid, synth
from crowdflow.stages.contract import run


def dataset_grids(ds, *, store: Store, report: Callable[[str], None] = lambda s: None, force: bool = False,
                  extract_params: extract.Params | None = None, grid_params: grid.Params | None = None) -> list[Entry]:
    """The `grid` artifacts of every video of a dataset, found in the cache or computed.

    A video dataset runs extract -> grid on each of its videos; a trajectory scene (demo,
    bottleneck) first renders its video with `synth`, one video per run where it has several.
    Returns the grid cache entries in the order of `ds.sources` (its videos or runs), so that
    entry k is the file `ds.splits.role_of(ds.sources[k])` places.

    Args:
        ds: a `crowdflow.datasets.Dataset` whose files are present (see `require_dataset`).
        extract_params, grid_params: the stages' parameters (default: theirs; grid's dx the dataset's
            `grid_dx` where it has one: its `dx`, or its synth settings').
    """
    extract_params = extract_params or extract.Params()
    if grid_params is None:
        grid_params = grid.Params(dx=ds.grid_dx) if ds.grid_dx is not None else grid.Params()
    if ds.kind == "trajectories":
        runs = ds.runs if len(ds.runs) > 1 else (None,)
        videos: list = [run(synth.SPEC, {}, synth.Params(scene=ds.name, run=r, quiet=True), store=store, force=force,
                            report=report).entry for r in runs]
    else:
        videos = ds.video_paths()
    out = []
    for video in videos:
        e = run(extract.SPEC, {"video": video}, extract_params, store=store, force=force, report=report)
        out.append(run(grid.SPEC, {"flow": e.entry}, grid_params, store=store, force=force, report=report).entry)
    return out
