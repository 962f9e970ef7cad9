"""`crowdflow bench`: measure and report (speed, memory); never asserted in tests.

This module owns the group and its `engine` subcommand; the evaluation side's
`crowdflow/cli/_bench_parts.py` adds `bench models` / `bench extract` into it, and a bare
`crowdflow bench` runs them all into one report (engine rows from `bench_rows`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from crowdflow.cli import _bench_parts
from crowdflow.cli._group import CrowdflowGroup
from crowdflow.cli.options import CacheDir, output_path

ORDER = 95

bench_app = typer.Typer(cls=CrowdflowGroup,
                        help="Measure speed, memory and error: engine, extract, models (reported, never asserted).",
                        no_args_is_help=False, invoke_without_command=True)

# measured on the shared 2-core machine: bare --quick 19 s of work (engine 7, extract 5, models 8) plus start-up
Quick = Annotated[bool, typer.Option("--quick", help="A small configuration of each benchmark: about 20-30 s "
                                     "(the full bench: about 20 min).")]
EngineQuick = Annotated[bool, typer.Option("--quick", help="Small sizes only: about 10 s.")]
JsonOut = Annotated[Optional[Path], typer.Option("--json", help="Also write the results as JSON here.",
                                                 show_default=False)]


def engine_table(results) -> None:
    from rich.table import Table

    from crowdflow.ui import console

    t = Table(title="CrowdMPM engine: stress + repulsion + goal + walls")
    for col in ("device", "N", "per cell", "pairs", "ms/step fwd", "best", "cpu ms", "x APIC floor", "steps/s",
                "ms/step fwd+bwd", "peak MiB", "top phases"):
        t.add_column(col, justify="right" if col not in ("device", "top phases") else "left")
    for r in results:
        top = sorted(r.shares.items(), key=lambda kv: -kv[1])[:4]
        t.add_row(f"{r.device} x{r.threads}", f"{r.n:,}", f"{r.per_cell:g}", f"{r.pairs:,}", f"{r.ms_fwd:.3f}",
                  f"{r.ms_fwd_best:.3f}", f"{r.cpu_ms_fwd:.3f}", _floor_cell(r),
                  f"{r.steps_per_s:.1f}", "-" if r.ms_fwd_bwd is None else f"{r.ms_fwd_bwd:.2f}",
                  f"{r.peak_mib:.0f} ({r.base_mib:.0f} idle)" + (f", cuda {r.cuda_peak_mib:.0f}" if r.cuda_peak_mib else ""),
                  ", ".join(f"{k} {100 * v:.0f}%" for k, v in top))
    console.print(t)


def _floor_cell(r) -> str:
    """The step as a ratio to the bare APIC step of the same N (wall; CPU), '-' where not measured."""
    if r.floor_ratio is None:
        return "-"
    return f"{r.floor_ratio:.2f} (cpu {r.floor_cpu_ratio:.2f})"


def run_engine(quick: bool = False, json_path: Optional[Path] = None, device: Optional[str] = None,
               threads: int = 1) -> None:
    from crowdflow.bench.engine import check_devices, run_engine_bench
    from crowdflow.cache.stage import check_outside_cache, check_writable_output
    from crowdflow.cache.store import default_root
    from crowdflow.limits import check_threads
    from crowdflow.stages import NAMES
    from crowdflow.ui import say

    check_threads(threads)  # 100000 failed each size's subprocess with "(no output)"
    check_devices(None if device is None else (device,))  # before the header line: one line, not two
    if json_path is not None:  # before the minutes of measuring, not after; a missing folder is refused, as by
        check_writable_output(json_path, "--json")  # every other output option (it was created)
        check_outside_cache(json_path, default_root(None), "--json", stages=NAMES)  # not among its entries
    say(f"bench engine  {'quick' if quick else 'full'}: one subprocess per size, {threads} threads")
    results = run_engine_bench(quick=quick, json_path=json_path, threads=threads,
                               devices=None if device is None else (device,),
                               report=lambda r: say(f"  N={r.n:>7,} per cell {r.per_cell:g}: {r.ms_fwd:.3f} ms/step "
                                                    f"(best {r.ms_fwd_best:.3f}, cpu {r.cpu_ms_fwd:.3f}; "
                                                    f"{r.steps_per_s:.1f} steps/s), fwd+bwd {r.ms_fwd_bwd:.2f} ms/step, "
                                                    f"peak {r.peak_mib:.0f} MiB"))
    engine_table(results)
    if json_path is not None:
        say(f"bench engine  wrote {json_path}")


@bench_app.command("engine")
def engine(quick: EngineQuick = False, json_path: JsonOut = None,
           device: Annotated[Optional[str], typer.Option(help="cpu or cuda (default: cpu, and cuda when present).",
                                                         show_default=False)] = None,
           threads: Annotated[int, typer.Option(help="CPU threads (torch.set_num_threads; 1: the step is many "
                                                "small ops, and on a loaded machine a second thread stalls it).")] = 1
           ) -> None:
    """Steps/s forward and forward+backward, peak memory and phase shares of the CrowdMPM step."""
    run_engine(quick=quick, json_path=json_path, device=device, threads=threads)


@bench_app.callback()
def bench(ctx: typer.Context, quick: Quick = False,
          output: Annotated[Optional[Path], typer.Option("-o", "--output", help="Folder for bench.json, bench.csv, "
                                                         "bench.png (default: .crowdflow/bench).",
                                                         show_default=False, parser=output_path)] = None,
          json_path: JsonOut = None, cache_dir: CacheDir = None) -> None:
    """Run every benchmark (engine, extract, models) into one report when no subcommand is given."""
    if ctx.invoked_subcommand is not None:
        _refuse_group_options(ctx)
        return
    _bench_parts.aggregate(quick=quick, output=output, json_out=json_path, cache_dir=cache_dir)


def _refuse_group_options(ctx: typer.Context) -> None:
    """Options written before a subcommand belong to the bare `crowdflow bench`: refused, not ignored."""
    from crowdflow.errors import BadInput

    given = [p.opts[0] if p.name != "output" else "-o" for p in ctx.command.params  # typer's click or click's
             if getattr(ctx.get_parameter_source(p.name), "name", "") == "COMMANDLINE"]
    if not given:
        return
    sub = ctx.invoked_subcommand
    command = ctx.command.get_command(ctx, sub)
    takes = {o for p in getattr(command, "params", []) for o in p.opts}
    movable, other = [g for g in given if g in takes], [g for g in given if g not in takes]
    hint = [f"put {' '.join(movable)} after the subcommand (crowdflow bench {sub} {' '.join(movable)} ...)"] \
        if movable else []
    if other:
        hint.append(f"`bench {sub}` takes no {', '.join(other)} (see crowdflow bench {sub} --help)")
    raise BadInput(f"{', '.join(given)} before `{sub}` would be ignored: options of the bare `crowdflow bench`, "
                   "which runs every benchmark into one report", "; ".join(hint))


def register(app: typer.Typer) -> None:
    _bench_parts.register_into(bench_app)  # bench models, bench extract
    app.add_typer(bench_app, name="bench")
