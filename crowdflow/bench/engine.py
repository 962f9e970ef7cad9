"""`crowdflow bench engine`: speed and memory of the CrowdMPM step.

For each crowd size N and density (people per cell), a fresh subprocess builds the reference
scene (`crowdflow.mpm.testing.bench_case`: a walled room, stress, repulsion, goal attraction) and
measures
- forward: steps per second and ms per step (median and best of repeated blocks of steps), and
  the CPU time per step (process time: what the step costs, less sensitive to other processes
  on the machine than wall time; with several threads it counts them all),
- forward + backward: ms per step of a rollout of T steps and the backward of a loss on its grid
  velocities w.r.t. eps, k, the goal weight and the initial velocities,
- peak memory: the subprocess's peak RSS (resource.getrusage; torch allocations are invisible to
  tracemalloc), with the RSS before the scene was built beside it; on CUDA, torch's peak allocation,
- the share of each phase of the step (stencil, each force term, P2G, grid, G2P), in CPU time
  (wall time with a synchronize on CUDA),
- the floor: a bare APIC step of the same N (`crowdflow.bench.floor`: P2G + G2P with the affine
  term, no forces, no walls), its blocks interleaved with the engine's, and the engine's step as
  a ratio to it (wall and CPU time): a figure that holds across machines and loads.
One subprocess per size keeps each peak its own. The numbers depend on the machine and its load:
they are reported, never asserted.
"""

from __future__ import annotations

import dataclasses
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from collections import defaultdict
from contextlib import ExitStack, contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

from crowdflow.errors import BadInput, NumericalError

FULL_SIZES = (75, 1_000, 2_000, 10_000, 100_000)  # 2e3: where JuPedSim takes 22 ms per step
QUICK_SIZES = (75, 1_000)
PER_CELL = (1.0, 4.0)
# one torch thread: the step is many small ops, and on a loaded 2-core machine a second thread made
# the full bench's steps 10-60x slower (N = 1e3: 124 ms against 2.3 ms at one thread, same load)
THREADS = 1


@dataclass
class EngineResult:
    """One measured configuration (times in ms, memory in MiB)."""

    n: int
    per_cell: float
    device: str
    threads: int
    steps_fwd: int
    ms_fwd: float
    ms_fwd_best: float
    cpu_ms_fwd: float
    steps_per_s: float
    ms_fwd_bwd: float | None
    steps_bwd: int
    peak_mib: float
    base_mib: float
    cuda_peak_mib: float | None
    pairs: int
    shares: dict[str, float] = field(default_factory=dict)
    floor_ms: float | None = None
    floor_cpu_ms: float | None = None
    floor_ratio: float | None = None
    floor_cpu_ratio: float | None = None


class PhaseTimer:
    """Wall time per phase of the step (for the shares); CPU ops are synchronous."""

    def __init__(self, sync: Callable[[], None] | None = None, clock: Callable[[], float] = time.perf_counter) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.sync = sync or (lambda: None)
        self.clock = clock  # time.process_time: CPU time, much less sensitive to a loaded machine

    def wrap(self, name: str, fn: Callable) -> Callable:
        """fn, with its time added to phase `name`."""
        def timed(*args, **kw):
            self.sync()
            t0 = self.clock()
            try:
                return fn(*args, **kw)
            finally:
                self.sync()
                self.seconds[name] += self.clock() - t0
        return timed


STEP_PHASES = {"stencil": "force_context", "p2g": "p2g_with_forces", "grid": "grid_update", "g2p": "g2p_move"}


@contextmanager
def timed_phases(timer: PhaseTimer):
    """While inside, every `crowdflow.mpm.step.step_full` adds the time of its phases (the
    step's functions of STEP_PHASES and each force term) to `timer`; the physics is not touched."""
    from crowdflow.mpm import step

    real_terms = step.terms_in_order

    def timed_terms(names):
        return [dataclasses.replace(t, contribution=timer.wrap(t.name, t.contribution)) for t in real_terms(names)]
    with ExitStack() as stack:
        for phase, name in STEP_PHASES.items():
            real = getattr(step, name)
            setattr(step, name, timer.wrap(phase, real))
            stack.callback(setattr, step, name, real)
        step.terms_in_order = timed_terms
        stack.callback(setattr, step, "terms_in_order", real_terms)
        yield timer


def _rss_mib() -> float:
    """Peak RSS of this process so far, MiB (Linux reports KiB, macOS bytes)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 1024**2 if sys.platform == "darwin" else peak / 1024


def _plan(n: int, quick: bool) -> tuple[int, int, int]:
    """(forward steps per block, blocks, backward steps) sized to take about a second each."""
    if quick:
        return 10, 3, 3
    if n <= 1_000:
        return 50, 5, 10
    if n <= 10_000:
        return 10, 3, 5
    return 4, 2, 3


def measure(n: int, per_cell: float, *, device: str = "cpu", threads: int = THREADS, quick: bool = False) -> EngineResult:
    """Measure one size in this process (call it in a fresh process for a clean peak RSS)."""
    import torch

    from crowdflow.bench.floor import floor_case
    from crowdflow.mpm.forces.base import force_context
    from crowdflow.mpm.forces.repulsion import alive_pairs
    from crowdflow.mpm.params import MaterialParams
    from crowdflow.mpm.step import step_full
    from crowdflow.mpm.testing import bench_case

    torch.set_num_threads(threads)
    base = _rss_mib()
    dev = torch.device(device)
    cuda = dev.type == "cuda"
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    state, scene, params = bench_case(n, per_cell=per_cell)
    state, scene = state.to(dev), scene.to(dev)
    params = MaterialParams(**{k: (v.to(dev) if isinstance(v, torch.Tensor) else v)
                               for k, v in params.__dict__.items()})
    dt = 0.01
    steps, blocks, steps_bwd = _plan(n, quick)

    with torch.no_grad():
        s = state
        for _ in range(3):
            s, _ = step_full(s, scene, params, dt)
        sync()
        if cuda:
            torch.cuda.reset_peak_memory_stats()
        per_step, cpu_step, floor_step, floor_cpu = [], [], [], []
        floor = floor_case(n) if not cuda else None
        for _ in range(blocks):  # engine and floor blocks interleaved: both see the same load
            t0, c0 = time.perf_counter(), time.process_time()
            for _ in range(steps):
                s, _ = step_full(s, scene, params, dt)
            sync()
            per_step.append((time.perf_counter() - t0) / steps)
            cpu_step.append((time.process_time() - c0) / steps)
            if floor is not None:
                step, fx, fv, fC = floor
                t0, c0 = time.perf_counter(), time.process_time()
                for _ in range(steps):
                    step(fx, fv, fC)
                floor_step.append((time.perf_counter() - t0) / steps)
                floor_cpu.append((time.process_time() - c0) / steps)
        with timed_phases(PhaseTimer(sync=sync, clock=time.perf_counter if cuda else time.process_time)) as timer:
            for _ in range(steps):
                s, _ = step_full(s, scene, params, dt)
        pairs = int(alive_pairs(force_context(s, scene, params, dt))[0].numel())
    ms_fwd = 1e3 * statistics.median(per_step)
    floor_ms = 1e3 * statistics.median(floor_step) if floor_step else None
    floor_cpu_ms = 1e3 * statistics.median(floor_cpu) if floor_cpu else None
    ms_fwd_best = 1e3 * min(per_step)
    cpu_ms = 1e3 * statistics.median(cpu_step)
    total = sum(timer.seconds.values())
    shares = {k: round(v / total, 4) for k, v in timer.seconds.items()}

    eps = params.eps.detach().clone().requires_grad_(True)
    k = params.k.detach().clone().requires_grad_(True)
    w = torch.tensor(0.03, dtype=eps.dtype, device=dev, requires_grad=True)
    v0 = state.v.detach().clone().requires_grad_(True)
    p = params.replace(eps=eps, k=k, goal_weight=w)
    sync()
    t0 = time.perf_counter()
    s = state.replace(v=v0)
    loss = 0.0
    for _ in range(steps_bwd):
        s, grid = step_full(s, scene, p, dt)
        loss = loss + (grid.velocity**2).mean()
    loss.backward()
    sync()
    ms_bwd = 1e3 * (time.perf_counter() - t0) / steps_bwd
    if not all(t.grad is not None and bool(torch.isfinite(t.grad).all()) for t in (eps, k, w, v0)):
        raise NumericalError(f"bench engine: gradients at N={n} are missing or non-finite")
    return EngineResult(
        n=n, per_cell=per_cell, device=str(dev), threads=threads, steps_fwd=steps * blocks, ms_fwd=round(ms_fwd, 4),
        ms_fwd_best=round(ms_fwd_best, 4), cpu_ms_fwd=round(cpu_ms, 4),
        steps_per_s=round(1e3 / ms_fwd, 2), ms_fwd_bwd=round(ms_bwd, 3), steps_bwd=steps_bwd,
        peak_mib=round(_rss_mib(), 1), base_mib=round(base, 1),
        cuda_peak_mib=round(torch.cuda.max_memory_allocated() / 2**20, 1) if cuda else None, pairs=pairs,
        shares=shares, floor_ms=None if floor_ms is None else round(floor_ms, 4),
        floor_cpu_ms=None if floor_cpu_ms is None else round(floor_cpu_ms, 4),
        floor_ratio=None if not floor_ms else round(ms_fwd / floor_ms, 3),
        floor_cpu_ratio=None if not floor_cpu_ms else round(cpu_ms / floor_cpu_ms, 3))


def measure_in_subprocess(n: int, per_cell: float, *, device: str, threads: int, quick: bool,
                          timeout: float = 900.0) -> EngineResult:
    """`measure` in a fresh interpreter, so each size's peak memory is its own."""
    cmd = [sys.executable, "-m", "crowdflow.bench.engine", str(n), str(per_cell), device, str(threads),
           "1" if quick else "0"]
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        raise NumericalError(f"bench engine: N={n} took longer than {timeout:.0f} s", "run with --quick") from None
    if out.returncode != 0:
        last = (out.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise NumericalError(f"bench engine: N={n} per_cell={per_cell:g} failed: {last}")
    return EngineResult(**json.loads(out.stdout.strip().splitlines()[-1]))


def check_devices(devices) -> tuple[str, ...]:
    """The devices to measure (default cpu, plus cuda when present); BadInput for one that is not there."""
    import torch

    devices = tuple(devices or (("cpu", "cuda") if torch.cuda.is_available() else ("cpu",)))
    for d in devices:
        if d not in ("cpu", "cuda"):
            raise BadInput(f"unknown device '{d}'", "use --device cpu or --device cuda")
        if d == "cuda" and not torch.cuda.is_available():
            raise BadInput("--device cuda but torch sees no CUDA device", "use --device cpu")
    return devices


def run_engine_bench(*, quick: bool = False, sizes=None, per_cell=None, devices=None, threads: int = THREADS,
                     json_path: Path | None = None, report=None) -> list[EngineResult]:
    """Measure every (device, N, density) and write the results as JSON when asked.

    Args:
        quick: small N only and few steps (a few seconds; what the tests run).
        sizes, per_cell: override the N and people-per-cell lists.
        devices: default cpu, plus cuda when present.
        report: called with each result as it is measured.
    """
    import torch

    sizes = tuple(sizes or (QUICK_SIZES if quick else FULL_SIZES))
    per_cell = tuple(per_cell or ((2.0,) if quick else PER_CELL))
    if any(n < 2 for n in sizes) or any(d <= 0 for d in per_cell):
        raise BadInput("bench sizes must be >= 2 people and densities > 0 people per cell")
    devices = check_devices(devices)
    results = []
    for device in devices:
        for d in per_cell:
            for n in sizes:
                r = measure_in_subprocess(n, d, device=device, threads=threads, quick=quick)
                results.append(r)
                if report is not None:
                    report(r)
    if json_path is not None:
        json_path = Path(json_path)
        json_path.parent.mkdir(parents=True, exist_ok=True)
        payload = {"bench": "engine", "quick": quick, "torch": torch.__version__, "threads": threads,
                   "cpu_count": os.cpu_count(), "load_avg": os.getloadavg(),
                   "results": [asdict(r) for r in results]}
        tmp = json_path.with_suffix(json_path.suffix + ".tmp")
        tmp.write_text(json.dumps(payload, indent=2))
        os.replace(tmp, json_path)
    return results


RESEARCH_STEP_MS = 15.2  # the research code's full learned step at N = 75 (issue 15's reference)


@dataclass
class LearnedStepResult:
    """A full learned step (the variant's networks, then the engine step with its grid forces) at N.

    Attributes:
        ms: CPU ms per step (median of blocks); floor_ms: the bare APIC step's, blocks interleaved;
        ratio: ms / floor_ms; vs_research: RESEARCH_STEP_MS / ms (> 1: faster);
        shares: CPU share of the material networks (NN_eps, NN_k), each grid force and the engine.
    """

    variant: str
    n: int
    ms: float
    floor_ms: float
    ratio: float
    vs_research: float
    shares: dict[str, float] = field(default_factory=dict)


def measure_learned(n: int = 75, *, variant: str = "full", blocks: int = 7, steps: int = 20) -> LearnedStepResult:
    """A full learned step of an untrained `variant` (the cost does not depend on the weights) in
    the benchmark room at 1 person per cell: model.material, then step_full with the variant's grid
    forces (alignment, the CVAE's prior sample), every step (no holding of eps and k over substeps)."""
    import torch

    from crowdflow.bench.floor import floor_case
    from crowdflow.learn.model import CrowdMPM, DataScales
    from crowdflow.learn.variants import load_variant
    from crowdflow.mpm.step import step_full
    from crowdflow.mpm.testing import RADIUS, bench_case

    state, scene, _ = bench_case(n, per_cell=1.0)
    model = CrowdMPM(load_variant(variant), DataScales(radius=RADIUS, velocity_scale=0.5, space_units="m",
                                                       frame_dt=0.04)).eval()
    spent: dict[str, float] = defaultdict(float)

    def timed(name, fn):
        def run(*args):
            t0 = time.process_time()
            try:
                return fn(*args)
            finally:
                spent[name] += time.process_time() - t0
        return run
    names = (["alignment"] if model.alpha_net is not None else []) + (["residual"] if model.cvae is not None else [])
    forces = [timed(nm, f) for nm, f in zip(names, model.grid_forces(residual=True,
                                                                      generator=torch.Generator().manual_seed(0)))]
    material = timed("networks", model.material)

    def one(s):
        t0 = time.process_time()
        s, _ = step_full(s, scene, material(s), 0.01, grid_force=forces or None)
        spent["total"] += time.process_time() - t0
        return s
    step, fx, fv, fC = floor_case(n)
    eng, flo = [], []
    with torch.no_grad():
        s = state
        for _ in range(3):
            s = one(s)
        spent.clear()
        for _ in range(blocks):
            t0 = time.process_time()
            for _ in range(steps):
                s = one(s)
            eng.append((time.process_time() - t0) / steps)
            t0 = time.process_time()
            for _ in range(steps):
                step(fx, fv, fC)
            flo.append((time.process_time() - t0) / steps)
    ms, floor_ms = 1e3 * statistics.median(eng), 1e3 * statistics.median(flo)
    total = spent.pop("total")
    shares = {k: round(v / total, 3) for k, v in spent.items()}
    shares["engine"] = round(1.0 - sum(shares.values()), 3)
    return LearnedStepResult(variant=variant, n=n, ms=round(ms, 3), floor_ms=round(floor_ms, 4),
                             ratio=round(ms / floor_ms, 2), vs_research=round(RESEARCH_STEP_MS / ms, 2), shares=shares)


def bench_rows(*, quick: bool, report=None) -> list[dict]:
    """The engine's rows for `crowdflow bench`'s report (crowdflow.bench.aggregate): speed rows (cost =
    ms per forward step, no error: None; the ratio to the bare APIC step rides along), then the step
    settings' error against a converged reference beside their cost (`crowdflow.bench.engine_error`)."""
    say = report or (lambda line: None)

    def one(r: EngineResult) -> None:
        say(f"{'bench':<9}engine N={r.n:,} {r.per_cell:g}/cell: {r.ms_fwd:.3f} ms/step, peak {r.peak_mib:.0f} MiB")

    rows = []
    for r in run_engine_bench(quick=quick, report=one):
        rows.append({"group": "engine", "scene": f"room {r.per_cell:g}/cell", "name": f"N={r.n:,}",
                     "config": {"n": r.n, "per_cell": r.per_cell, "device": r.device, "threads": r.threads,
                                "terms": "stress+repulsion+goal+walls"},
                     "cost": r.ms_fwd, "cost_unit": "ms/step", "error": None, "error_unit": "-",
                     "steps_per_s": r.steps_per_s, "ms_fwd_bwd": r.ms_fwd_bwd, "peak_mib": r.peak_mib,
                     "shares": r.shares, "floor_ms": r.floor_ms, "floor_ratio": r.floor_ratio,
                     "floor_cpu_ratio": r.floor_cpu_ratio})
    import torch

    with_threads = torch.get_num_threads()
    torch.set_num_threads(THREADS)
    try:
        learned = measure_learned(blocks=3 if quick else 7)
    finally:
        torch.set_num_threads(with_threads)
    say(f"{'bench':<9}engine learned step ({learned.variant}, N={learned.n}): {learned.ms:.2f} ms CPU, "
        f"{learned.ratio:.1f}x the APIC floor, {learned.vs_research:.2f}x faster than the research code's "
        f"{RESEARCH_STEP_MS} ms")
    rows.append({"group": "engine", "scene": "room 1/cell", "name": f"learned {learned.variant} N={learned.n}",
                 "config": {"n": learned.n, "variant": learned.variant, "threads": THREADS,
                            "terms": "networks + stress+repulsion+goal+walls + grid forces"},
                 "cost": learned.ms, "cost_unit": "ms/step", "error": None, "error_unit": "-",
                 "floor_ms": learned.floor_ms, "floor_ratio": learned.ratio, "vs_research": learned.vs_research,
                 "shares": learned.shares})
    from crowdflow.bench.engine_error import error_rows

    return rows + error_rows(quick=quick, report=say)


def _worker(argv: list[str]) -> None:
    n, per_cell, device, threads, quick = int(argv[0]), float(argv[1]), argv[2], int(argv[3]), argv[4] == "1"
    print(json.dumps(asdict(measure(n, per_cell, device=device, threads=threads, quick=quick))))


if __name__ == "__main__":
    _worker(sys.argv[1:])
