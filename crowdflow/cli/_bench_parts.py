"""The `bench` subcommands of the evaluation side: `bench models`, `bench extract`, and bare `bench`.

`crowdflow/cli/bench.py` owns the `bench` group; it calls `register_into(group)` to add these
subcommands and `aggregate(...)` from its callback when no subcommand is given.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from crowdflow.cli.options import CacheDir, output_path
from crowdflow.ui import say

Quick = Annotated[bool, typer.Option("--quick", help="A small configuration of each row: "
                                     "about 10-15 s.")]
OutDir = Annotated[Optional[Path], typer.Option("-o", "--output", help="Folder for bench.json, bench.csv, "
                                                "bench.png (default: .crowdflow/bench).", show_default=False,
                                                parser=output_path)]
JsonOut = Annotated[Optional[Path], typer.Option("--json", help="Also write bench.json here.", show_default=False)]
Models = Annotated[Optional[list[Path]], typer.Option("--model", help="Trained model.pt to add as a row "
                                                      "(repeatable).", show_default=False)]


def aggregate(*, quick: bool, output: Path | None, json_out: Path | None, cache_dir: Path | None,
              groups: tuple[str, ...] = ("engine", "extract", "models"), models: list[Path] | None = None) -> None:
    """Run bench groups, print the table, write the report files (one library call)."""
    from crowdflow.bench.aggregate import render_bench, run_bench
    from crowdflow.cache import default_store
    from crowdflow.cache.stage import check_outside_cache, check_writable_output, place_output
    from crowdflow.stages import NAMES
    from crowdflow.ui import console

    if json_out is not None:
        check_writable_output(json_out, "--json")
    if models is not None:  # the user's --model files, each checked before minutes of benchmarking
        from crowdflow.bench.models import check_models

        check_models(models)
    store = default_store(cache_dir)
    for path, option in ((output, "-o"), (json_out, "--json")):  # bench.* among the entries, exit 0
        if path is not None:
            check_outside_cache(path, store.root, option, stages=NAMES)
    out_dir = output or store.root.parent / "bench"
    if output is None:  # the default beside the cache, whose folder a fresh project has not made yet
        out_dir.parent.mkdir(parents=True, exist_ok=True)
    cached = models is None
    if cached:  # every trained model in the cache; each is a row on the scene whose grid it matches
        models = [e.output("model.pt") for e in store.entries("train") if e.output("model.pt").is_file()]
        if models:
            say(f"{'bench':<9}<- {len(models)} trained model(s) from the cache")
    report = run_bench(quick=quick, out_dir=out_dir, store=store, groups=groups, models=models,
                       models_cached=cached, report=say)
    for table in render_bench(report):
        console.print(table)
    say(f"{'bench':<9}{len(report['rows'])} rows in {report['seconds']:g} s "
        f"({', '.join(f'{g} {t:g} s' for g, t in report['group_seconds'].items())})")
    say(f"{'bench':<9}-> {out_dir}/bench.json, bench.csv, bench.png")
    if json_out is not None:
        place_output(Path(out_dir) / "bench.json", json_out, "--json")
        say(f"{'':<9}-> {json_out}")


def bench_models_cmd(quick: Quick = False, output: OutDir = None, json_out: JsonOut = None, model: Models = None,
                     cache_dir: CacheDir = None) -> None:
    """Predictors: time per predicted second against Errvel on the demo and the Juelich bottleneck."""
    aggregate(quick=quick, output=output, json_out=json_out, cache_dir=cache_dir, groups=("models",), models=model)


def bench_extract_cmd(quick: Quick = False, output: OutDir = None, json_out: JsonOut = None,
                      cache_dir: CacheDir = None) -> None:
    """Flow extraction: seconds per frame pair against end-point error on rendered scenes."""
    aggregate(quick=quick, output=output, json_out=json_out, cache_dir=cache_dir, groups=("extract",))


def register_into(group: typer.Typer) -> None:
    """Add `models` and `extract` to an existing `bench` group."""
    group.command("models")(bench_models_cmd)
    group.command("extract")(bench_extract_cmd)

