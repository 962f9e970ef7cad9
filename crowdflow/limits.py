"""Size checks before allocating: an impossible request is refused with its figure, not tried.

`check_memory("grid", nbytes, hint)` refuses where the estimate exceeds the memory this machine
has available (MemAvailable of /proc/meminfo, else os.sysconf), or CROWDFLOW_MAX_MEMORY (bytes,
e.g. `8e9`) where set. `check_count` refuses a step / frame count above a fixed ceiling, saying
how long it would take. `check_seed` keeps seeds in the range numpy and torch accept.
`check_range` refuses a physical figure outside its sensible range (`PX_PER_M_RANGE`, the radii).
`check_disk(folder, nbytes, what=, hint=)` refuses, before anything is written, an output that will
not fit in the free space of the folder's filesystem (the stages that write in proportion to the
input's length: extract, grid, analyze, predict, simulate).
"""

from __future__ import annotations

import math
import os
import shutil
from contextlib import contextmanager
from pathlib import Path

from crowdflow.errors import BadInput

ENV_MAX_MEMORY = "CROWDFLOW_MAX_MEMORY"
MAX_SEED = 2**32 - 1
MAX_STEPS = 10_000_000
MAX_TRIALS = 1000  # stochastic trials of one forecast: the spread of 1,000 is already exact to a few %; 1e5 ran
#   for minutes without a progress bar


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity where the OS tells it, else the machine's count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


@contextmanager
def torch_threads(n: int = 1):
    """Run torch on n threads inside the block (small tensors: more threads only contend)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def available_memory() -> int:
    """Bytes this process may allocate: CROWDFLOW_MAX_MEMORY, else MemAvailable, else free pages."""
    env = os.environ.get(ENV_MAX_MEMORY)
    if env:
        try:
            value = float(env)
        except ValueError:
            value = math.nan
        if not (math.isfinite(value) and value > 0):  # -5 read as "more than the -0.00488 KiB available"
            raise BadInput(f"{ENV_MAX_MEMORY}={env!r} is not a positive number of bytes", "e.g. 8e9, or unset it")
        return int(value)
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (OSError, ValueError, AttributeError):
        return 1 << 62


def gib(nbytes: float) -> str:
    """A byte count as `286 GiB` / `12.5 MiB`."""
    for unit, size in (("TiB", 1 << 40), ("GiB", 1 << 30), ("MiB", 1 << 20)):
        if nbytes >= size:
            return f"{nbytes / size:.3g} {unit}"
    return f"{nbytes / 1024:.3g} KiB"


def check_memory(what: str, nbytes: float, hint: str) -> None:
    """BadInput where `what` would need more than the available memory; nbytes: the estimate."""
    avail = available_memory()
    if not math.isfinite(nbytes) or nbytes > avail:
        size = gib(nbytes) if math.isfinite(nbytes) else "unbounded memory"
        limit = f" ({ENV_MAX_MEMORY})" if os.environ.get(ENV_MAX_MEMORY) else ""
        more = f"; or raise {ENV_MAX_MEMORY}" if limit else ""
        raise BadInput(f"{what} would need about {size}, more than the {gib(avail)} available{limit}", hint + more)


SPACE_MARGIN = 1.05  # free space wanted beyond an output's estimate


def check_disk(folder: Path, nbytes: float, *, what: str, hint: str, keep_work: bool = False) -> None:
    """BadInput where `folder`'s filesystem (its nearest existing parent) has less free space than
    nbytes (x SPACE_MARGIN): `no space left on device for WHAT: it needs about N in DIR, which has F free`."""
    p = Path(folder)
    while not p.exists() and p != p.parent:
        p = p.parent
    free = shutil.disk_usage(p).free
    if nbytes * SPACE_MARGIN > free:
        raise BadInput(f"no space left on device for {what}: it needs about {_gb(nbytes)} in {p}, "
                       f"which has {_gb(free)} free", hint, keep_work=keep_work)


def _gb(n: float) -> str:
    return f"{n / 1e9:.1f} GB" if n >= 1e8 else f"{n / 1e6:.2f} MB"


def check_count(what: str, n: float, *, unit: str = "steps", limit: float = MAX_STEPS, hint: str) -> None:
    """BadInput where a count (steps, frames) is not finite or above limit."""
    if not math.isfinite(n) or n > limit:
        shown = f"{n:.3g}" if math.isfinite(n) else "infinitely many"
        raise BadInput(f"{what} is {shown} {unit}, more than the limit of {limit:.3g}", hint)


# Sensible ranges of a camera's and a person's figures (`check_range`): outside them a value is a typo or
# another unit, not a camera or a crowd.
PX_PER_M_RANGE = (1.0, 1e4)  # video px per metre: a 0.4 m wide body from 0.4 px (far aerial view) to 4000 px wide
SCALE_RANGE = (1e-6, 1e9)  # any image's px per metre (a satellite's 1 px per 1000 km to a microscope's 1 px per nm):
#   what a --px-per-m or a file's px_per_m may be at all; PX_PER_M_RANGE is what a camera that sees people has
RADIUS_PX_RANGE = (0.5, 1e3)  # a person's radius in video px
RADIUS_M_RANGE = (0.05, 1.0)  # a person's radius in metres (0.2 m a typical body)
# a video's frames per second: time-lapse (one frame in 10 s) to high-speed cameras; a container's rate outside it
# is a broken header (1e6, 0.001 fps), and every speed measured from it is off by the same factor
FPS_RANGE = (0.1, 1000.0)


def check_range(what: str, value: float, bounds: tuple[float, float], *, unit: str, hint: str) -> None:
    """BadInput where value lies outside bounds (inclusive): `WHAT V UNIT is outside the sensible range of LO to
    HI UNIT`."""
    lo, hi = bounds
    if not lo <= value <= hi:
        raise BadInput(f"{what} {value:g} {unit} is outside the sensible range of {lo:g} to {hi:g} {unit}", hint)


MAX_THREADS = 256


def check_threads(threads: int) -> None:
    """Refuse a thread count below 1 or beyond what the machine could start (train, simulate, bench)."""
    limit = min(MAX_THREADS, 4 * (os.cpu_count() or 1))
    if not 1 <= int(threads) <= limit:
        raise BadInput(f"--threads {threads} must be from 1 to {limit} ({os.cpu_count()} cores here)",
                       f"e.g. --threads {os.cpu_count() or 1}")


def check_seed(seed: object, option: str = "--seed") -> int:
    """The seed as an int in [0, 2^32 - 1] (numpy's and torch's range), else a BadInput."""
    try:
        value = int(seed)  # type: ignore[arg-type]
        ok = value == seed and 0 <= value <= MAX_SEED
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        raise BadInput(f"{option} {seed!r} must be a whole number from 0 to {MAX_SEED}", f"e.g. {option} 0")
    return value


def is_whole(n: object) -> bool:
    """A whole number (an int, not a bool): counts such as epochs or people."""
    return isinstance(n, int) and not isinstance(n, bool)


def check_trials(trials: int) -> int:
    """--trials as a whole number from 1 to MAX_TRIALS, else a BadInput."""
    if not 1 <= trials <= MAX_TRIALS:
        raise BadInput(f"--trials {trials} must be from 1 to {MAX_TRIALS}", "e.g. --trials 10")
    return trials
