"""The start's innovation, carried into the forecast with a factor per horizon fitted on validation frames.

The people's field (the APIC P2G of their momentum) cannot hold all of an observed frame: each
step's transfer P2G -> G2P smooths what varies from cell to cell, so a rollout from a state that
reproduces its start frame (`assimilate.estimate_state`) is already off that frame by the next
one (on the demo's test split 4.5 (px/s)^2 at the first predicted frame against persistence's
1.4). What the people cannot carry is the innovation of the start,

    r = v_obs(t0) - P(t0 + dt)        [ny, nx, 2], dt the training frame interval,

the observed frame minus the model's own one-frame forecast from the start state. The forecast
at a time tau after the start is then

    F(tau) = P(t0 + tau) + a(tau) r,

with a(tau) the least-squares factor over the validation starts of every fitted lag,
a(tau) = sum <v_obs(t0 + tau) - P(t0 + tau), r> / sum <r, r> (interior cells, components pooled),
linear in tau between fitted lags and held beyond them. As in model output statistics of weather
forecasts, a(tau) is what the observation still says about the resolved forecast's error; where
the model's transport carries everything, it fits to 0. At tau = dt, F = v_obs(t0) + (1 - a) (P - v_obs):
between persistence and the model. The people themselves (trajectories, mass, danger) are the
model's; only the reported velocity field carries the innovation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MAX_STARTS = 24  # validation starts the factors are fitted on, spread evenly over the validation fields
CUT = 3  # boundary cells left out of the fit (Errvel's interior, evaluate.metrics.BOUNDARY_CELLS)
FACTOR_RANGE = (0.0, 1.5)  # a fitted factor outside is clipped (a factor < 0 would reverse the observation)


@dataclass(frozen=True, kw_only=True)
class Correction:
    """The fitted innovation factors of a model.

    Attributes:
        lag_s: dt of the innovation (s): the model's one-frame forecast it is taken against.
        times_s: [L] the fitted lags tau (s, increasing).
        factors: [L] a(tau) at those lags (dimensionless).
        n_starts: validation starts fitted on.
    """

    lag_s: float
    times_s: tuple[float, ...]
    factors: tuple[float, ...]
    n_starts: int = 0

    def factors_at(self, times: np.ndarray) -> np.ndarray:
        """a(tau) at any times after the start (s): linear between fitted lags, held beyond them."""
        return np.interp(np.asarray(times, dtype=float), self.times_s, self.factors)

    def apply(self, velocity: np.ndarray, first: np.ndarray, observed: np.ndarray, times: np.ndarray) -> np.ndarray:
        """F = P + a(tau) r.

        Args:
            velocity: [..., T, ny, nx, 2] the model's forecast P at `times`.
            first: [..., ny, nx, 2] its one-frame forecast P(t0 + lag_s) from the same start.
            observed: [ny, nx, 2] or [..., ny, nx, 2] the observed start frame (NaN as 0).
            times: [T] seconds after the start.
        """
        a = self.factors_at(times).astype(velocity.dtype)
        r = (observed - first).astype(velocity.dtype)
        return velocity + a[:, None, None, None] * r[..., None, :, :, :]

    def to_dict(self) -> dict:
        return {"lag_s": self.lag_s, "times_s": list(self.times_s), "factors": list(self.factors),
                "n_starts": self.n_starts}

    @classmethod
    def from_dict(cls, d: dict | None) -> Correction | None:
        if not d:
            return None
        return cls(lag_s=float(d["lag_s"]), times_s=tuple(float(t) for t in d["times_s"]),
                   factors=tuple(float(a) for a in d["factors"]), n_starts=int(d.get("n_starts", 0)))


def least_squares_factors(error: np.ndarray, innovation: np.ndarray, observed: np.ndarray, *,
                          cut: int = CUT) -> np.ndarray:
    """[T] a(tau_k) minimising sum |error_k - a_k r|^2 over starts, interior cells and components.

    Args:
        error: [S, T, ny, nx, 2] v_obs(t0 + tau_k) - P(t0 + tau_k).
        innovation: [S, ny, nx, 2] r of each start.
        observed: [S, T] bool, the frame at t0 + tau_k is observed (others are left out).
    """
    ny, nx = innovation.shape[1:3]
    c = cut if min(ny, nx) > 2 * cut else 0
    e = error[:, :, c:ny - c, c:nx - c].astype(np.float64)
    r = innovation[:, c:ny - c, c:nx - c].astype(np.float64)
    w = np.asarray(observed, dtype=np.float64)  # [S, T]
    num = np.einsum("st,styxc,syxc->t", w, e, r)
    den = w.T @ (r * r).sum(axis=(1, 2, 3))  # [T]
    a = np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)
    return np.clip(a, *FACTOR_RANGE)


def spread_starts(n_frames: int, *, first: int, steps: int, count: int) -> np.ndarray:
    """Up to `count` start frames spread evenly over first .. n_frames - 1 - steps (none where that is empty)."""
    last = n_frames - 1 - steps
    if last < first:
        return np.zeros(0, dtype=int)
    return np.unique(np.linspace(first, last, min(count, last - first + 1)).round().astype(int))
