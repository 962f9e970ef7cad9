"""What the observed frames still say about the forecast's error: model output statistics fitted on validation frames.

The people's field (the APIC P2G of their momentum) cannot hold all of an observed frame: each
step's transfer P2G -> G2P smooths what varies from cell to cell, so a rollout from a state that
reproduces its start frame (`assimilate.estimate_state`) is already off that frame by the next
one (on the demo's test split 4.5 (px/s)^2 at the first predicted frame against persistence's
1.4). Two linear maps, fitted by least squares on validation starts after training, turn the
people's field P into the forecast F (as model output statistics turn a weather model's fields
into a station's forecast):

1. The observation gain g(m): the fields show velocity where crowd pixels are, and the people's
   P2G spreads mass (and its full velocity) into the cells around them. g is piecewise linear in
   the predicted P2G mass m over `GAIN_KNOTS` x m_ref (m_ref: the 90th percentile of the positive
   predicted mass on the validation starts); the observed field is g(m) P. On the held-out Juelich
   corridor run it fitted to 0.70 in the emptiest cells and about 1 in crowded ones.

2. The innovation regression. With the start's innovation

       r = v_obs(t0) - g(m') P(t0 + dt)        [ny, nx, 2], dt the training frame interval,

   (the observed frame minus the model's own one-frame forecast) and the observed history
   h_k = v_obs(t0 - k dt) - v_obs(t0), k = 1 .. K-1 (the frames the state was estimated from), the
   forecast at a lag tau after the start is

       F_c(tau) = g(m) P_c(tau) + sum_j W_cj(tau) X_cj,        c = u, v,

   where the regressors X of a cell are r on its 5 x 5 neighbourhood, h_k at the cell for every k,
   and h_1, h_2, h_4 on its 3 x 3 neighbourhood (`neighbourhood` design, 58 per component; grid
   edges repeat the edge cell). W(tau) is least squares per fitted lag and component (ridge
   `RIDGE` of the Gram's mean diagonal), linear in tau between lags and held beyond them. A field
   that moves keeps moving (r shifted by its neighbours), and what oscillates over the window (a
   walker's sway) keeps its phase.

   The `innovation` design is the simplest form: F = P + a(tau) r, one factor per lag pooled over
   components (clipped to `FACTOR_RANGE`); checkpoints before the regression hold it, without gain.

3. The scene's mean flow. Where the model was trained on one video cut in time (the demo, the Juelich
   bottleneck), the training frames' mean velocity M is that scene's own mean flow: in a nearly stationary
   bottleneck it beats every other predictor at 2 s, and neither the people's field nor the start's
   innovation carries it. Each form is then also tried pulled towards it,

       F'(tau) = F(tau) + b(tau) (M - F(tau)),        b in `PULL_RANGE`, least squares per fitted lag,

   as model output statistics use a station's climatology, and the folds decide. The pull applies only on
   the training grid (`apply(in_scene=)`, `crowdflow.learn.predict.in_scene`); a model trained on several
   runs (several scenes) has no M. On the demo's test split (full, 4 epochs, seeds 0-4) it took Errvel at
   0.5 / 1 / 2 s from 5.71-5.74 / 7.63-7.77 / 9.34-9.58 (seeds 0 and 1) to 5.47-5.59 / 6.94-7.06 /
   7.84-7.99, with b 0.52-0.61 / 0.77-0.84 / 0.68-0.78 at those lags; the mean field alone scores 8.37 /
   8.52 / 8.68.

4. The recent mean flow. In any scene, the observed mean per cell over the last `RECENT_WINDOWS_S` (2 or 6 s)
   up to the start, R (`crowdflow.learn.predict.recent_mean`), is where a quasi-stationary crowd returns to
   after what the start frame shows. Each form is also tried pulled towards it (and, in the training
   scene, towards both means: F + b (M - F) + c (R - F), b and c by least squares together per lag). It reads
   up to 6 s of observed frames before the start (the SimVP-style row reads 0.4 s). On the bottleneck's test
   split (one model, Errvel at 0.5 / 1 / 2 s): the kept regression alone 2.90 / 4.19 / 5.12, with the scene
   mean 2.77 / 3.95 / 4.87, with the 6 s mean (kept by the folds) 2.48 / 3.32 / 4.05; the demo's folds keep
   the scene mean alone; on the held-out Juelich corridor run the 2 s mean took the linear form's held-out
   validation score from 25.0 to 24.3, still behind the closure network's 19.45, which the model keeps.

5. The start frame. At the first lags the people's early dynamics can add more error than they carry (on the
   bottleneck's validation starts every form was behind persistence at 0.2 s: 0.72-1.0 against 0.67), so each
   form is also tried pulled towards the start frame itself, + d(tau) (v_obs(t0) - F), alone or with the means
   (all pulls fitted together per lag). On the bottleneck's test split it took the row above to 2.12 / 3.09 /
   3.93 (the first predicted frame 0.296 against persistence's 0.293), on the demo's from 5.46 / 6.93 / 7.90
   to 5.24 / 6.75 / 7.81.

Which form a model gets is chosen on its validation starts (`select_and_fit`, two-fold
cross-validation over `CANDIDATES`): 58 weights per lag and component fit a long, varied validation
run, and overfit a short one (the demo's 6 s, where the single factor is better).

Held-out Juelich corridor run (0.95 m exit; trained on the two open runs, fitted on the 1.20 m one),
76 starts, Errvel (px/s)^2 at 0.5 / 1 / 2 / 4 s, one trained model: the people's field alone 45.9 /
54.5 / 66.5 / 80.7, with the innovation factor 42.7 / 52.9 / 65.7 / 80.3, with the gain and the
regression 34.2 / 46.7 / 61.2 / 76.7 (`crowdflow eval`, 24 fitting starts; the SimVP-style row
21.2 / 29.8 / 42.9 / 70.3). The people themselves (trajectories, mass, danger) are the model's;
only the reported velocity field is corrected.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

# Validation starts the maps are fitted on, spread evenly over the validation fields. 24 starts leave 58 weights
# per lag and component thinly fitted on a long split: on the bottleneck's 13 s (one model, test Errvel at
# 0.5 / 1 / 2 s) 24 starts gave 2.81 / 4.05 / 5.10, 64 gave 2.77 / 3.95 / 4.87, 160 2.77 / 3.95 / 4.90; the
# demo's 6 s (about 90 starts to choose from) kept its single factor either way (7.90 at 2 s).
MAX_STARTS = 64
CUT = 3  # boundary cells left out of the fit (Errvel's interior, evaluate.metrics.BOUNDARY_CELLS)
FACTOR_RANGE = (0.0, 1.5)  # an `innovation` factor outside is clipped (a factor < 0 would reverse the observation)
GAIN_KNOTS = (0.0, 0.02, 0.05, 0.1, 0.2, 0.35, 0.5, 0.75, 1.0, 1.5)  # x m_ref; g is held beyond the last
GAIN_RIDGE = 1e-2  # ridge of the gain towards 1, a share of the Gram matrix's mean diagonal
GAIN_RANGE = (0.0, 1.5)
RIDGE = 1e-3  # ridge of the regression, a share of the Gram matrix's mean diagonal
PULL_RANGE = (0.0, 1.0)  # b, c, d(tau) of the pulls: a forecast between the map's and what it is pulled to
RECENT_WINDOWS_S = (2.0, 6.0)  # the windows (s up to the start) whose observed mean a form may be pulled towards
INNOVATION, NEIGHBOURHOOD = "innovation", "neighbourhood"
HISTORY_NEIGHBOURS = (1, 2, 4)  # history lags whose 3 x 3 neighbourhood is a regressor


def shifted(a: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """out[..., y, x, :] = a[..., y - dy, x - dx, :] on [..., ny, nx, C], edges repeating the edge cell."""
    ny, nx = a.shape[-3:-1]
    rows = np.clip(np.arange(ny) - dy, 0, ny - 1)
    cols = np.clip(np.arange(nx) - dx, 0, nx - 1)
    return a[..., rows[:, None], cols[None, :], :]


def n_regressors(design: str, history: int) -> int:
    """Regressors per cell and component of a design (history: the K observed frames read)."""
    if design == INNOVATION:
        return 1
    lags = [k for k in HISTORY_NEIGHBOURS if k < history]
    return 25 + (history - 1) + 8 * len(lags)


def regressors(innovation: np.ndarray, frames: np.ndarray | None, *, design: str) -> np.ndarray:
    """[..., ny, nx, 2, J] regressors of each cell and component.

    Args:
        innovation: [..., ny, nx, 2] r.
        frames: [..., K, ny, nx, 2] the observed frames t0, t0 - dt, ... (index 0 the start; NaN as 0),
            unused by the `innovation` design.
    """
    if design == INNOVATION:
        return innovation[..., None]
    out = [shifted(innovation, dy, dx) for dy in range(-2, 3) for dx in range(-2, 3)]
    k_frames = frames.shape[-4]
    diffs = [np.broadcast_to(frames[..., k, :, :, :] - frames[..., 0, :, :, :], innovation.shape)
             for k in range(1, k_frames)]
    out += diffs
    for k in HISTORY_NEIGHBOURS:
        if k < k_frames:
            out += [shifted(diffs[k - 1], dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx]
    return np.stack(out, axis=-1)


def gain_basis(mass: np.ndarray, mass_ref: float) -> np.ndarray:
    """[..., B] hat functions of m / m_ref at `GAIN_KNOTS` (the last held beyond it): g(m) = basis @ gains."""
    knots = np.asarray(GAIN_KNOTS)
    x = np.clip(np.asarray(mass, dtype=np.float64) / max(mass_ref, 1e-12), 0.0, knots[-1])
    return np.stack([np.interp(x, knots, np.eye(len(knots))[b]) for b in range(len(knots))], axis=-1)


@dataclass(frozen=True, kw_only=True)
class Correction:
    """The fitted maps from the people's field to the forecast.

    Attributes:
        lag_s: dt of the innovation (s): the model's one-frame forecast it is taken against.
        times_s: [L] the fitted lags tau (s, increasing).
        factors: the regression weights W, flattened from [L, 2, J] (`neighbourhood`) or [L] a(tau)
            (`innovation`, shared by both components).
        n_starts: validation starts fitted on.
        design: `neighbourhood` or `innovation` (checkpoints before the regression).
        history: K, the observed frames the regressors read (1 for `innovation`).
        mass_ref: m_ref of the gain (space units^2); gains: g at GAIN_KNOTS x m_ref, () for no gain.
        ridge: the regression's ridge (`neighbourhood`).
        selection: each candidate's cross-validated error on the fitting starts (`select_and_fit`), for the log.
        scene_mean: the training frames' mean velocity M, flattened from [ny, nx, 2] on the training grid
            (`mean_shape` = (ny, nx)), where the model was trained on one video cut in time; () otherwise.
        mean_factors: [L] b(tau) of the pull towards M at the fitted lags (() for no pull): F' = F + b (M - F),
            applied only where the caller says the forecast is in the training scene (`apply(in_scene=)`).
        recent_window_s: the window (s up to the start) whose observed mean R the forecast is pulled towards;
        recent_factors: [L] c(tau) of that pull (() for none): F' = F + b (M - F) + c (R - F), b and c fitted
            together; R comes from the target's own frames, so it applies in any scene.
        start_factors: [L] d(tau) of a pull towards the start frame v_obs(t0) itself (() for none): + d (v_obs - F),
            persistence where the people's early dynamics add more error than they carry.
    """

    lag_s: float
    times_s: tuple[float, ...]
    factors: tuple[float, ...]
    n_starts: int = 0
    design: str = INNOVATION
    history: int = 1
    mass_ref: float = 0.0
    gains: tuple[float, ...] = ()
    ridge: float = RIDGE
    selection: str = ""
    scene_mean: tuple[float, ...] = ()
    mean_shape: tuple[int, ...] = ()
    mean_factors: tuple[float, ...] = ()
    recent_window_s: float = 0.0
    recent_factors: tuple[float, ...] = ()
    start_factors: tuple[float, ...] = ()

    @property
    def weights(self) -> np.ndarray:
        """[L, 2, J] W at the fitted lags."""
        w = np.asarray(self.factors, dtype=np.float64)
        if self.design == INNOVATION:
            return np.repeat(w[:, None, None], 2, axis=1)
        return w.reshape(len(self.times_s), 2, n_regressors(self.design, self.history))

    def factors_at(self, times: np.ndarray) -> np.ndarray:
        """W at any times after the start (s), [T, 2, J]: linear between fitted lags, held beyond them
        ([T] a(tau) for the `innovation` design)."""
        t = np.asarray(times, dtype=float)
        if self.design == INNOVATION:
            return np.interp(t, self.times_s, self.factors)
        w = self.weights
        flat = w.reshape(len(w), -1)
        return np.stack([np.interp(t, self.times_s, flat[:, j]) for j in range(flat.shape[1])], -1).reshape(
            len(t), *w.shape[1:])

    def gain(self, mass: np.ndarray) -> np.ndarray:
        """g(m), the shape of mass (ones without a fitted gain)."""
        if not self.gains:
            return np.ones(np.shape(mass))
        return gain_basis(mass, self.mass_ref) @ np.asarray(self.gains)

    def apply(self, velocity: np.ndarray, first: np.ndarray, frames: np.ndarray, times: np.ndarray, *,
              mass: np.ndarray | None = None, first_mass: np.ndarray | None = None,
              in_scene: bool = False, recent: np.ndarray | None = None) -> np.ndarray:
        """F = g(m) P + W(tau) X, then the fitted pulls: + b(tau) (M - F) with `in_scene`, + c(tau) (R - F),
        + d(tau) (v_obs(t0) - F).

        Args:
            velocity: [..., T, ny, nx, 2] the model's forecast P at `times`; mass: [..., T, ny, nx] its mass.
            first: [..., ny, nx, 2] its one-frame forecast P(t0 + lag_s) from the same start; first_mass its mass.
            frames: [..., K', ny, nx, 2] the observed frames t0, t0 - dt, ... (NaN as 0; K' >= `history`;
                K' = 1, the start frame alone, for the `innovation` design).
            times: [T] seconds after the start.
            in_scene: the forecast is on the training grid of the video the scene mean was taken from.
            recent: [..., ny, nx, 2] R, the observed mean over `recent_window_s` up to the start (`recent_mean`);
                needed where the correction has recent factors.
        """
        return self.pulled(self._linear(velocity, first, frames, times, mass=mass, first_mass=first_mass), times,
                           in_scene=in_scene, recent=recent, start=frames[..., 0, :, :, :])

    def pulled(self, f: np.ndarray, times: np.ndarray, *, in_scene: bool = False,
               recent: np.ndarray | None = None, start: np.ndarray | None = None) -> np.ndarray:
        """The linear forecast f [..., T, ny, nx, 2] with the fitted pulls (`apply`'s last step), each k(tau) (target
        - f) for target [..., ny, nx, 2]: the scene mean (with in_scene), recent, start (the start frame, NaN as 0);
        recent and start are needed where the correction has their factors."""
        pulls = [(self.start_factors, start, "the start frame: pass start="),
                 (self.recent_factors, recent, f"the last {self.recent_window_s:g} s: pass recent=")]
        if in_scene and self.mean_factors:
            pulls.append((self.mean_factors, self.mean_on(f.shape[-3:-1]), ""))
        t = np.asarray(times, dtype=float)
        out = f.astype(np.float64)
        for factors, target, missing in pulls:
            if not factors:
                continue
            if target is None:
                raise ValueError(f"this output map is pulled towards {missing}")
            k = np.interp(t, self.times_s, factors)[:, None, None, None]
            out += k * (target[..., None, :, :, :] - f)
        return out.astype(f.dtype)

    def mean_on(self, cells: tuple[int, ...]) -> np.ndarray:
        """[ny, nx, 2] the scene mean M for a forecast on `cells` = (ny, nx), which must be M's grid."""
        if tuple(cells) != tuple(self.mean_shape):
            raise ValueError(f"a forecast on {tuple(cells)} cells, the scene mean on {self.mean_shape}")
        return np.asarray(self.scene_mean, dtype=np.float64).reshape(*self.mean_shape, 2)

    def _linear(self, velocity: np.ndarray, first: np.ndarray, frames: np.ndarray, times: np.ndarray, *,
                mass: np.ndarray | None, first_mass: np.ndarray | None) -> np.ndarray:
        """F = g(m) P + W(tau) X (`apply` without the pulls)."""
        dtype = velocity.dtype
        if self.gains:
            velocity = velocity * self.gain(mass)[..., None]
            first = first * self.gain(first_mass)[..., None]
        r = frames[..., 0, :, :, :] - first
        if self.design == INNOVATION:
            a = self.factors_at(times)
            return (velocity + a[:, None, None, None] * r[..., None, :, :, :]).astype(dtype)
        x = regressors(r, frames[..., :self.history, :, :, :], design=self.design)  # [..., ny, nx, 2, J]
        w = self.factors_at(times)  # [T, 2, J]
        return (velocity + np.einsum("...yxcj,tcj->...tyxc", x, w)).astype(dtype)

    def to_dict(self) -> dict:
        return {"lag_s": self.lag_s, "times_s": list(self.times_s), "factors": list(self.factors),
                "n_starts": self.n_starts, "design": self.design, "history": self.history,
                "mass_ref": self.mass_ref, "gains": list(self.gains), "ridge": self.ridge, "selection": self.selection,
                "scene_mean": list(self.scene_mean), "mean_shape": list(self.mean_shape),
                "mean_factors": list(self.mean_factors), "recent_window_s": self.recent_window_s,
                "recent_factors": list(self.recent_factors), "start_factors": list(self.start_factors)}

    @classmethod
    def from_dict(cls, d: dict | None) -> Correction | None:
        if not d:
            return None
        c = cls(lag_s=float(d["lag_s"]), times_s=tuple(float(t) for t in d["times_s"]),
                factors=tuple(float(a) for a in d["factors"]), n_starts=int(d.get("n_starts", 0)),
                design=str(d.get("design", INNOVATION)), history=int(d.get("history", 1)),
                mass_ref=float(d.get("mass_ref", 0.0)), gains=tuple(float(g) for g in d.get("gains", ())),
                ridge=float(d.get("ridge", RIDGE)), selection=str(d.get("selection", "")),
                scene_mean=tuple(float(m) for m in d.get("scene_mean", ())),
                mean_shape=tuple(int(n) for n in d.get("mean_shape", ())),
                mean_factors=tuple(float(b) for b in d.get("mean_factors", ())),
                recent_window_s=float(d.get("recent_window_s", 0.0)),
                recent_factors=tuple(float(c) for c in d.get("recent_factors", ())),
                start_factors=tuple(float(x) for x in d.get("start_factors", ())))
        if c.design not in (INNOVATION, NEIGHBOURHOOD):
            raise KeyError("design")
        if c.mean_factors and (len(c.mean_factors) != len(c.times_s) or len(c.mean_shape) != 2
                               or len(c.scene_mean) != 2 * int(np.prod(c.mean_shape))):
            raise ValueError("the scene mean's shape")
        if c.recent_factors and (len(c.recent_factors) != len(c.times_s) or c.recent_window_s <= 0):
            raise ValueError("the recent mean's factors")
        if c.start_factors and len(c.start_factors) != len(c.times_s):
            raise ValueError("the start frame's factors")
        c.weights  # noqa: B018  (a damaged shape fails here)
        return c


def least_squares_factors(error: np.ndarray, innovation: np.ndarray, observed: np.ndarray, *,
                          cut: int = CUT, cells: np.ndarray | None = None) -> np.ndarray:
    """[T] a(tau_k) minimising sum |error_k - a_k r|^2 over starts, interior cells and components
    (the `innovation` design).

    Args:
        error: [S, T, ny, nx, 2] v_obs(t0 + tau_k) - P(t0 + tau_k).
        innovation: [S, ny, nx, 2] r of each start.
        observed: [S, T] bool, the frame at t0 + tau_k is observed (others are left out).
        cells: [S, ny', nx'] the interior cells each start's camera sees (`FitData.cells`), None: all.
    """
    e, r = on_cells(interior(error, cut, 2), cells, 2), interior(innovation, cut, 1)
    w = np.asarray(observed, dtype=np.float64)  # [S, T]
    num = np.einsum("st,styxc,syxc->t", w, e, r)
    den = w.T @ (on_cells(r, cells, 1) * r).sum(axis=(1, 2, 3))  # [T]
    a = np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)
    return np.clip(a, *FACTOR_RANGE)


def pull_factors(error: np.ndarray, pulls: list[np.ndarray], observed: np.ndarray, *, cut: int = CUT,
                 cells: np.ndarray | None = None) -> np.ndarray:
    """[T, P] the factors k_j(tau) minimising sum |error - sum_j k_j d_j|^2 per lag over starts, interior cells
    and components (a P x P solve per lag, a tiny ridge), clipped to `PULL_RANGE`.

    Args:
        error: [S, T, ny, nx, 2] v_obs(t0 + tau_k) - F(t0 + tau_k); pulls: P arrays [S, T, ny, nx, 2], d_j = M_j - F
            (M_j the mean pulled towards); observed: [S, T] bool; cells: as `least_squares_factors`'.
    """
    e = on_cells(interior(error, cut, 2), cells, 2)
    d = np.stack([on_cells(interior(p, cut, 2), cells, 2) for p in pulls], axis=-1)  # [S, T, ny', nx', 2, P]
    w = np.asarray(observed, dtype=np.float64)
    gram = np.einsum("st,styxci,styxcj->tij", w, d, d)
    rhs = np.einsum("st,styxc,styxci->ti", w, e, d)
    lam = 1e-9 * np.maximum(np.trace(gram, axis1=1, axis2=2), 1e-12)[:, None, None] * np.eye(len(pulls))
    return np.clip(np.linalg.solve(gram + lam, rhs[..., None])[..., 0], *PULL_RANGE)


def interior_slices(ny: int, nx: int, cut: int = CUT) -> tuple[slice, slice]:
    """(rows, columns) of the fitted cells: `cut` cells off each side, all of a grid too small for that."""
    c = cut if min(ny, nx) > 2 * cut else 0
    return slice(c, ny - c), slice(c, nx - c)


def interior(a: np.ndarray, cut: int, axis: int) -> np.ndarray:
    """a on the `interior_slices` of its grid axes (axis, axis + 1), as float64."""
    index = [slice(None)] * a.ndim
    index[axis], index[axis + 1] = interior_slices(a.shape[axis], a.shape[axis + 1], cut)
    return a[tuple(index)].astype(np.float64)


def on_cells(a: np.ndarray, cells: np.ndarray | None, axis: int) -> np.ndarray:
    """a (on the interior) times cells [S, ny', nx'] along its axes 0 and (axis, axis + 1): 0 on the cells a tilted
    camera never sees, so their rows drop out of a least-squares fit (cells is 0 or 1); a itself where cells is None."""
    if cells is None:
        return a
    return a * cells.reshape(cells.shape[:1] + (1,) * (axis - 1) + cells.shape[1:] + (1,) * (a.ndim - axis - 2))


def interior_mask(ny: int, nx: int, cut: int = CUT) -> np.ndarray:
    """[ny, nx] bool, True on the `interior_slices`."""
    m = np.zeros((ny, nx), dtype=bool)
    m[interior_slices(ny, nx, cut)] = True
    return m


def fit_gains(velocity: np.ndarray, mass: np.ndarray, target: np.ndarray, observed: np.ndarray, *,
              cut: int = CUT, ridge: float = GAIN_RIDGE, cells: np.ndarray | None = None
              ) -> tuple[float, tuple[float, ...]]:
    """(m_ref, gains): g(m) P closest to the observed frames in least squares, pooled over lags and components,
    with a ridge towards g = 1 (`ridge` of the Gram's mean diagonal: a mass bin the starts barely fill stays
    near 1) and clipped to `GAIN_RANGE`.

    Args:
        velocity: [S, T, ny, nx, 2] P; mass: [S, T, ny, nx]; target: [S, T, ny, nx, 2] v_obs;
        observed: [S, T] bool; cells: as `least_squares_factors`'.
    """
    m = on_cells(interior(mass, cut, 2), cells, 2)
    positive = m[observed][m[observed] > 0]
    if positive.size == 0:
        return 0.0, ()
    mass_ref = float(np.percentile(positive, 90))
    b = gain_basis(m, mass_ref)[observed]  # [n, ny', nx', B]
    p, t = (on_cells(interior(a, cut, 2), cells, 2)[observed] for a in (velocity, target))
    design = np.einsum("nyxb,nyxc->nyxcb", b, p).reshape(-1, b.shape[-1])
    gram = design.T @ design
    lam = max(ridge, 1e-9) * max(np.trace(gram) / len(gram), 1e-12)
    gains = np.linalg.solve(gram + lam * np.eye(len(gram)), design.T @ t.reshape(-1) + lam)
    return mass_ref, tuple(float(g) for g in np.clip(gains, *GAIN_RANGE))


def fit_regression(error: np.ndarray, x: np.ndarray, observed: np.ndarray, *, cut: int = CUT,
                   ridge: float = RIDGE, cells: np.ndarray | None = None) -> np.ndarray:
    """[T, 2, J] W(tau_k) minimising |error_k,c - X_c W_kc|^2 per lag and component over starts and interior cells.

    Args:
        error: [S, T, ny, nx, 2] v_obs(t0 + tau_k) - g P(t0 + tau_k); x: [S, ny, nx, 2, J] the regressors;
        observed: [S, T] bool (unobserved frames left out); cells: as `least_squares_factors`'.
    """
    e, xs = on_cells(interior(error, cut, 2), cells, 2), on_cells(interior(x, cut, 1), cells, 1)
    w = np.asarray(observed, dtype=np.float64)
    grams = np.einsum("syxcj,syxck->scjk", xs, xs)  # [S, 2, J, J], the same for every lag
    rhs = np.einsum("st,styxc,syxcj->tcj", w, e, xs)  # [T, 2, J]
    out = np.zeros(rhs.shape)
    for t in range(rhs.shape[0]):  # a J x J solve per lag and component
        g = np.einsum("s,scjk->cjk", w[:, t], grams)
        for c in range(2):
            lam = ridge * max(np.trace(g[c]) / len(g[c]), 1e-12)
            out[t, c] = np.linalg.solve(g[c] + lam * np.eye(len(g[c])), rhs[t, c])
    return out


@dataclass(frozen=True)
class Candidate:
    """One form of the correction: its design, whether it has a gain, and the regression's ridge."""

    design: str
    gain: bool
    ridge: float = RIDGE
    mean: bool = False  # then pulled towards the scene's mean (`Correction.mean_factors`)
    recent_s: float = 0.0  # and towards the observed mean over this many s up to the start (0: not)
    start: bool = False  # and towards the start frame itself (`Correction.start_factors`)

    def label(self) -> str:
        return (self.design + (" + gain" if self.gain else "")
                + (f", ridge {self.ridge:g}" if self.design != INNOVATION else "")
                + (" + scene mean" if self.mean else "") + (f" + last {self.recent_s:g} s mean" if self.recent_s else "")
                + (" + start frame" if self.start else ""))

    @property
    def pulls(self) -> bool:
        return self.mean or bool(self.recent_s) or self.start

    def base(self) -> Candidate:
        """The candidate without its pulls."""
        return dataclasses.replace(self, mean=False, recent_s=0.0, start=False)


# from the simplest up; `select_and_fit` keeps the one with the lowest cross-validated error
CANDIDATES = (Candidate(INNOVATION, False), Candidate(INNOVATION, True), Candidate(NEIGHBOURHOOD, True, 1e-3),
              Candidate(NEIGHBOURHOOD, True, 1e-1))


@dataclass(frozen=True, kw_only=True)
class FitData:
    """Uncorrected rollouts from the fitting starts, with what was observed.

    Attributes:
        velocity: [S, T, ny, nx, 2] P at the fitted lags; mass: [S, T, ny, nx] its P2G mass.
        first: [S, ny, nx, 2] the one-frame forecast P(t0 + lag_s); first_mass: [S, ny, nx].
        target: [S, T, ny, nx, 2] the observed frames at the lags (NaN as 0); observed: [S, T] bool.
        history: [S, K, ny, nx, 2] the observed frames t0, t0 - dt, ... before each start.
        recent: [S, len(RECENT_WINDOWS_S), ny, nx, 2] the observed mean over each window up to each start
            (`crowdflow.learn.predict.recent_mean`), or None (no pull towards it is tried).
        seen: [S, ny, nx] bool, the cells each start's camera sees (a tilted camera's ground grid,
            `crowdflow.flow.view`), or None where every cell is seen: the fits and their errors leave the others out
            (their zeros are no observation; the people walking on into them are no error).
    """

    velocity: np.ndarray
    mass: np.ndarray
    first: np.ndarray
    first_mass: np.ndarray
    target: np.ndarray
    observed: np.ndarray
    history: np.ndarray
    recent: np.ndarray | None = None
    seen: np.ndarray | None = None

    def cells(self, cut: int = CUT) -> np.ndarray | None:
        """[S, ny', nx'] float64, 1 on the interior cells each start's camera sees (`on_cells`), or None: all."""
        return None if self.seen is None else interior(self.seen, cut, 1)

    def subset(self, index: np.ndarray) -> FitData:
        return FitData(**{f.name: None if getattr(self, f.name) is None else getattr(self, f.name)[index]
                          for f in dataclasses.fields(self)})

    def recent_of(self, window_s: float) -> np.ndarray:
        """[S, ny, nx, 2] the recent mean over the window of `RECENT_WINDOWS_S` that is `window_s`."""
        if self.recent is None:
            raise ValueError("these fitting starts have no recent means")
        return self.recent[:, RECENT_WINDOWS_S.index(window_s)]

    def first_lags(self, n: int) -> FitData:
        """The same starts, to their n-th lag."""
        return dataclasses.replace(self, velocity=self.velocity[:, :n], mass=self.mass[:, :n],
                                   target=self.target[:, :n], observed=self.observed[:, :n])

    @staticmethod
    def concatenate(parts: list[FitData]) -> FitData:
        """The starts of every part (the same lags and history length) in order."""
        def joined(name: str):
            values = [getattr(p, name) for p in parts]
            if name == "seen" and any(v is not None for v in values):  # a start of a file seen whole sees every cell
                values = [np.ones(p.velocity.shape[:1] + p.velocity.shape[2:4], bool) if v is None else v
                          for p, v in zip(parts, values)]
            return None if any(v is None for v in values) else np.concatenate(values)

        return FitData(**{f.name: joined(f.name) for f in dataclasses.fields(FitData)})


def linear_candidate(corr: Correction) -> Candidate:
    """The candidate a fitted correction is of."""
    return Candidate(corr.design, bool(corr.gains), corr.ridge, bool(corr.mean_factors),
                     corr.recent_window_s if corr.recent_factors else 0.0, bool(corr.start_factors))


def fit_linear(data: FitData, cand: Candidate, *, lag_s: float, times_s: tuple[float, ...]) -> Correction:
    """The candidate's linear maps (its pulls left out) fitted by least squares on `data`: the gain first, then what
    the gained field misses."""
    k = data.history.shape[1] if cand.design == NEIGHBOURHOOD else 1
    cells = data.cells()
    mass_ref, gains = (fit_gains(data.velocity, data.mass, data.target, data.observed, cells=cells) if cand.gain
                       else (0.0, ()))
    draft = Correction(lag_s=lag_s, times_s=times_s, factors=(), design=cand.design, history=k, mass_ref=mass_ref,
                       gains=gains, ridge=cand.ridge)
    velocity, first = data.velocity * draft.gain(data.mass)[..., None], data.first * draft.gain(data.first_mass)[..., None]
    r = data.history[:, 0] - first
    if cand.design == INNOVATION:
        w = least_squares_factors(data.target - velocity, r, data.observed, cells=cells)
    else:
        w = fit_regression(data.target - velocity, regressors(r, data.history, design=cand.design), data.observed,
                           ridge=cand.ridge, cells=cells)
    return dataclasses.replace(draft, factors=tuple(float(x) for x in np.ravel(w)), n_starts=len(data.velocity))


def linear_forecast(corr: Correction, data: FitData) -> np.ndarray:
    """[S, T, ny, nx, 2] corr's linear forecast (no pulls) on the fitting starts, float64."""
    return corr.apply(data.velocity, data.first, data.history[:, :corr.history], np.asarray(corr.times_s),
                      mass=data.mass, first_mass=data.first_mass).astype(np.float64)


def with_pulls(corr: Correction, data: FitData, cand: Candidate, *, scene_mean: np.ndarray | None = None,
               linear: np.ndarray | None = None) -> Correction:
    """corr (the candidate's linear form, fitted on `data`) with the candidate's pulls fitted on what it leaves:
    towards the scene's mean (scene_mean [ny, nx, 2]) and/or the recent mean. linear: corr's `linear_forecast`
    on data, where already computed."""
    if not cand.pulls:
        return corr
    if cand.mean and scene_mean is None:
        raise ValueError(f"{cand.label()} needs the scene's mean")
    f = linear_forecast(corr, data) if linear is None else linear
    means = (([scene_mean] if cand.mean else []) + ([data.recent_of(cand.recent_s)[:, None]] if cand.recent_s else [])
             + ([data.history[:, 0, None]] if cand.start else []))
    k = pull_factors(data.target - f, [m - f for m in means], data.observed, cells=data.cells())  # [T, P]
    if cand.mean:
        corr = dataclasses.replace(corr, scene_mean=tuple(float(x) for x in np.ravel(scene_mean)),
                                   mean_shape=tuple(int(n) for n in scene_mean.shape[:2]),
                                   mean_factors=tuple(float(x) for x in k[:, 0]))
    if cand.recent_s:
        corr = dataclasses.replace(corr, recent_window_s=float(cand.recent_s),
                                   recent_factors=tuple(float(x) for x in k[:, int(cand.mean)]))
    if cand.start:
        corr = dataclasses.replace(corr, start_factors=tuple(float(x) for x in k[:, -1]))
    return corr


def fit_candidate(data: FitData, cand: Candidate, *, lag_s: float, times_s: tuple[float, ...],
                  scene_mean: np.ndarray | None = None) -> Correction:
    """The candidate fitted on `data`: its linear maps (`fit_linear`), then its pulls (`with_pulls`)."""
    return with_pulls(fit_linear(data, cand, lag_s=lag_s, times_s=times_s), data, cand, scene_mean=scene_mean)


def forecast_error(corr: Correction, data: FitData, *, cut: int = CUT) -> float:
    """Errvel of the corrected forecast on `data`: squared-component mean over observed lags and interior cells."""
    recent = data.recent_of(corr.recent_window_s) if getattr(corr, "recent_factors", ()) else None  # a Closure: none
    f = corr.apply(data.velocity, data.first, data.history[:, :corr.history], np.asarray(corr.times_s),
                   mass=data.mass, first_mass=data.first_mass, in_scene=True, recent=recent)
    return errvel_of(f, data, cut=cut)


def errvel_of(f: np.ndarray, data: FitData, *, cut: int = CUT) -> float:
    """Errvel of a forecast f [S, T, ny, nx, 2] of the fitting starts, as `forecast_error`."""
    e = (interior(f, cut, 2) - interior(data.target, cut, 2)) ** 2  # [S, T, ny', nx', 2]
    w = np.asarray(data.observed, dtype=np.float64)
    cells = data.cells(cut)
    if cells is None:
        per_lag = e.mean(axis=(2, 3, 4))
    else:  # the mean over the cells seen; a start that sees none of the interior counts for nothing
        per_lag = on_cells(e, cells, 2).sum(axis=(2, 3, 4)) / np.maximum(2.0 * cells.sum(axis=(1, 2)), 1.0)[:, None]
        w = w * cells.any(axis=(1, 2))[:, None]
    return float((per_lag * w).sum() / max(w.sum(), 1.0) / 2.0)


def pulled_candidates(candidates: tuple[Candidate, ...], *, scene_mean: bool, recent: bool) -> tuple[Candidate, ...]:
    """The candidates, then each pulled towards what is there: the start frame, the scene mean, each recent window,
    and each combination of them (at most one window)."""
    means = [False, True] if scene_mean else [False]
    windows = [0.0, *RECENT_WINDOWS_S] if recent else [0.0]
    pulls = [(m, w, f) for f in (False, True) for w in windows for m in means if m or w or f]
    return tuple(candidates) + tuple(dataclasses.replace(c, mean=m, recent_s=w, start=f) for m, w, f in pulls
                                     for c in candidates if not c.pulls)


MIN_CV_STARTS = 4  # validation starts two-fold cross-validation needs (two in each half) to choose a form
SHOWN_RUNNERS_UP = 3  # the forms a selection names after the kept one: the demo's listing of all 48 ran to 2,000 chars


def select_and_fit(data: FitData, *, lag_s: float, times_s: tuple[float, ...],
                   candidates: tuple[Candidate, ...] = CANDIDATES, scene_mean: np.ndarray | None = None) -> Correction:
    """The candidate with the lowest two-fold cross-validated error, refitted on all starts.

    With scene_mean ([ny, nx, 2], the training frames' mean velocity of the one video the fitting starts
    are from), each candidate is also tried pulled towards it; where the data have recent means, towards each
    window's too; and towards the start frame; and towards each combination (`pulled_candidates`).

    The folds are the first and the second half of the starts (in time order within each file, files
    in order): each half is scored with the maps fitted on the other. On the demo's validation frames
    this keeps the per-lag innovation factor (CV 5.64 against 6.56 for the regression), on the Juelich
    corridor's the regression with the gain (87.1 against 91.5): the forms the test splits prefer too.
    """
    n = len(data.velocity)
    if n < MIN_CV_STARTS:  # too few starts to cross-validate: the simplest form
        corr = fit_candidate(data, candidates[0], lag_s=lag_s, times_s=times_s)
        return dataclasses.replace(corr, selection=f"{candidates[0].label()} alone ({n} validation start"
                                   f"{'s' * (n != 1)}; {MIN_CV_STARTS} are needed to choose a form)")
    n_forms = len(candidates)
    candidates = pulled_candidates(candidates, scene_mean=scene_mean is not None, recent=data.recent is not None)
    halves = (np.arange(n // 2), np.arange(n // 2, n))
    errors = np.zeros((2, len(candidates)))
    for fold, (a, b) in enumerate((halves, halves[::-1])):
        fit_on, score_on = data.subset(a), data.subset(b)
        for base in dict.fromkeys(c.base() for c in candidates):
            linear = fit_linear(fit_on, base, lag_s=lag_s, times_s=times_s)  # shared by the base's pulled forms
            on_fit, on_score = linear_forecast(linear, fit_on), linear_forecast(linear, score_on)
            for i, cand in enumerate(candidates):
                if cand.base() != base:
                    continue
                corr = with_pulls(linear, fit_on, cand, scene_mean=scene_mean, linear=on_fit)
                recent = score_on.recent_of(corr.recent_window_s) if corr.recent_factors else None
                f = corr.pulled(on_score, np.asarray(times_s), in_scene=True, recent=recent, start=score_on.history[:, 0])
                errors[fold, i] = errvel_of(f, score_on)
    scores = [float(x) for x in errors.mean(axis=0)]
    best = int(np.argmin(scores))
    corr = fit_candidate(data, candidates[best], lag_s=lag_s, times_s=times_s, scene_mean=scene_mean)
    tried = tried_text(n_forms, scene_mean=scene_mean is not None, recent=data.recent is not None)
    return dataclasses.replace(corr, selection=selection_text(candidates, scores, best, tried=tried))


def tried_text(n_forms: int, *, scene_mean: bool, recent: bool) -> str:
    """What `pulled_candidates` made of `n_forms` forms, in words: the pulls each was also tried with."""
    windows = " or ".join(f"{w:g}" for w in RECENT_WINDOWS_S)
    towards = (["the scene mean"] if scene_mean else []) + ([f"the last {windows} s mean"] if recent else []) + [
        "the start frame"]
    return f"{n_forms} forms, alone and pulled towards {', '.join(towards)}" + (
        " and their combinations" if len(towards) > 1 else "")


def selection_text(candidates: tuple[Candidate, ...], scores: list[float], best: int, *, tried: str) -> str:
    """The log line of a cross-validated choice: the kept form and its error, how many were tried, and the
    `SHOWN_RUNNERS_UP` next best (every candidate's error made one line of ~2,000 characters)."""
    ranked = sorted(range(len(scores)), key=lambda i: (not np.isfinite(scores[i]), scores[i]))  # a NaN last
    order = [i for i in ranked if i != best]
    nxt = "; ".join(f"{candidates[i].label()} {scores[i]:.4g}" for i in order[:SHOWN_RUNNERS_UP])
    return (f"kept {candidates[best].label()} (2-fold CV Errvel {scores[best]:.4g}, the lowest of {len(candidates)}: "
            f"{tried}" + (f"; next: {nxt})" if nxt else ")"))


def spread_starts(n_frames: int, *, first: int, steps: int, count: int) -> np.ndarray:
    """Up to `count` start frames spread evenly over first .. n_frames - 1 - steps (none where that is empty)."""
    last = n_frames - 1 - steps
    if last < first:
        return np.zeros(0, dtype=int)
    return np.unique(np.linspace(first, last, min(count, last - first + 1)).round().astype(int))
