"""Train / validation / test splits of a dataset's frames or videos."""

from __future__ import annotations

import numpy as np

from crowdflow.errors import BadInput


def split_frames(n: int, fractions: tuple[float, float, float]) -> tuple[slice, slice, slice]:
    """Split n frames in time into contiguous train, validation and test parts.

    Args:
        n: number of frames.
        fractions: (train, val, test) shares, summing to 1 (e.g. (0.6, 0.2, 0.2)).

    Returns:
        three slices along time, in order, covering 0..n.
    """
    f = np.asarray(fractions, dtype=float)
    if f.shape != (3,) or (f < 0).any() or abs(f.sum() - 1.0) > 1e-6:
        raise BadInput(f"split fractions {tuple(fractions)} must be three non-negative shares summing to 1")
    a = int(round(n * f[0]))
    b = int(round(n * (f[0] + f[1])))
    return slice(0, a), slice(a, b), slice(b, n)
