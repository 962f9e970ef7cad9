"""Observation noise for robustness checks (paper table 3), parsed from `--noise` specs.

Specs (velocities in the fields' units):
- `gaussian:STD`: zero-mean Gaussian noise of standard deviation STD on each component;
- `uniform:P`: with probability P per node, a 2D uniform draw in [-0.7, 0.7] x [-0.8, 0.8]
  (the paper's box) added to the node's velocity;
- a mixture, the weighted sum of terms: `0.3*gaussian:1+0.7*uniform:0.7`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import xarray as xr

from crowdflow.errors import BadInput
from crowdflow.io import names as N

MAX_NOISE = 1e6  # a std or weight beyond this is no noise a velocity field can carry (it overflows the engine)
UNIFORM_BOX = (0.7, 0.8)  # half-widths along x and y of the paper's uniform noise
_HINT = "write gaussian:STD, uniform:P (0 <= P <= 1) or a mixture such as 0.3*gaussian:1+0.7*uniform:0.7"


@dataclass(frozen=True)
class NoiseTerm:
    """One weighted term: kind `gaussian` (value = std) or `uniform` (value = probability)."""

    kind: str
    value: float
    weight: float = 1.0


def _number(text: str, what: str, spec: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise BadInput(f"--noise {spec!r}: {what} {text!r} is not a number", _HINT) from None
    if not np.isfinite(x) or x < 0:
        raise BadInput(f"--noise {spec!r}: {what} {text!r} must be a non-negative number", _HINT)
    if x > MAX_NOISE:
        raise BadInput(f"--noise {spec!r}: {what} {text!r} is above {MAX_NOISE:g} (velocities in the fields' units)",
                       _HINT)
    return x


def parse_noise(spec: str) -> tuple[NoiseTerm, ...]:
    """`gaussian:0.1`, `uniform:0.7` or `0.3*gaussian:1+0.7*uniform:0.7` -> terms."""
    terms = []
    for part in spec.replace(" ", "").split("+"):
        weight = 1.0
        if "*" in part:
            w, part = part.split("*", 1)
            weight = _number(w, "weight", spec)
        kind, sep, value = part.partition(":")
        if not sep or kind not in ("gaussian", "uniform"):
            raise BadInput(f"--noise {spec!r}: unknown noise term {part!r}", _HINT)
        x = _number(value, "std" if kind == "gaussian" else "probability", spec)
        if kind == "uniform" and x > 1:
            raise BadInput(f"--noise {spec!r}: probability {x:g} is above 1", _HINT)
        terms.append(NoiseTerm(kind=kind, value=x, weight=weight))
    if not terms:
        raise BadInput(f"--noise {spec!r} has no term", _HINT)
    return tuple(terms)


def sample_noise(terms: tuple[NoiseTerm, ...], shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    """[..., 2] noise of the given leading shape: the weighted sum of the terms' draws."""
    out = np.zeros((*shape, 2))
    for t in terms:
        if t.kind == "gaussian":
            draw = rng.normal(0.0, t.value, size=(*shape, 2))
        else:
            hit = rng.random(shape) < t.value
            draw = rng.uniform(-1.0, 1.0, size=(*shape, 2)) * np.asarray(UNIFORM_BOX) * hit[..., None]
        out += t.weight * draw
    return out


def add_noise(fields: xr.Dataset, spec: str | None, *, seed: int = 0) -> xr.Dataset:
    """A copy of the fields with noise added to u and v (the observations a predictor sees)."""
    if not spec:
        return fields
    terms = parse_noise(spec)
    n, ny, nx = (fields.sizes[d] for d in (N.DIM_TIME, N.DIM_Y, N.DIM_X))
    noise = sample_noise(terms, (n, ny, nx), np.random.default_rng(seed))
    out = fields.copy()
    out[N.VAR_U] = fields[N.VAR_U] + noise[..., 0].astype("f4")
    out[N.VAR_V] = fields[N.VAR_V] + noise[..., 1].astype("f4")
    return out


def drop_frames(fields: xr.Dataset, fraction: float, *, seed: int = 0) -> xr.Dataset:
    """The fields with a random `fraction` of frames removed (paper table 2), times kept.

    The first and last frames are kept so the span is the same; a continuous-time model sees the
    gaps in `time`, a discrete one has fewer evenly spaced windows to learn from.
    """
    if not 0.0 <= fraction < 1.0:
        raise BadInput(f"--drop-frames {fraction:g} must be in [0, 1)", "e.g. --drop-frames 0.5")
    n = fields.sizes[N.DIM_TIME]
    if fraction == 0 or n <= 2:
        return fields
    rng = np.random.default_rng(seed)
    inner = np.arange(1, n - 1)
    kept = np.sort(rng.choice(inner, size=int(round(len(inner) * (1 - fraction))), replace=False))
    return fields.isel({N.DIM_TIME: np.concatenate(([0], kept, [n - 1]))})
