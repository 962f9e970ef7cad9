"""The forecast of danger: precision and recall of the cells predicted above a density (and
crowd-pressure) threshold, and the alarm map `predict --alarm` writes.

Density is persons m-2 as `crowdflow.analysis.quantities.compute_density` computes it from the
fields (their `density`, else the bodies' share / a body's area, else occupancy / (pi r^2), else a
masked mass / (pi r^2) per m^2);
crowd pressure is Helbing's rho Var_r(V) (`crowdflow.analysis.pressure`).

Every predictor gets a real density forecast:
- a predictor that predicts mass (a trained CrowdMPM, optional method `predict_mass`) gives its
  own people: persons m-2 = mass / (pi r_p^2) per m^2 with its particle radius r_p
  (`compute_density_from_mass`), the people it rolled out, each weighed by the persons it stands for
  (`crowdflow.learn.sampling.with_persons`: the start frame's bodies, so at t0 the observed density);
- a velocity-only predictor (the rule baselines, SimVP) gets the last observed density carried
  by its own predicted velocity: the continuity equation d rho / dt + div(rho u) = 0 on the grid,
  a flux-limited upwind finite-volume step (minmod slopes: conservative, no new extrema, zero
  flux through the grid's edge; plain first-order upwind smears a dense core: on the demo it took
  the persistence row's recall of cells above 6 m-2 at 2 s from 82 to 78 %),
  in CFL-limited sub-steps, the velocity of each interval the mean of its two ends (`advect_density`).
  Its density error is then its velocity error integrated over the horizon;
- the baseline row `density persistence` holds the observed density (and pressure) of the start
  frame. It is not the `persistence` row, whose density is the start density carried by the
  start velocity.

Counts pool interior cells (the Errvel boundary cut), start frames and trials, at each reported
horizon: precision = TP / (TP + FP), recall = TP / (TP + FN); None (`n/a`) where its denominator
is zero (nothing predicted, or nothing observed, above the threshold).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from crowdflow.analysis.density import DANGER_DENSITY, compute_density_from_mass
from crowdflow.analysis.pressure import DANGER_PRESSURE, PRESSURE_RADIUS_M, compute_crowd_pressure
from crowdflow.datasets import DEFAULT_RADIUS_M
from crowdflow.errors import BadInput
from crowdflow.io import names as N

DEFAULT_DANGER = (DANGER_DENSITY, 6.0)  # persons m-2
PERSON_RADIUS_M = DEFAULT_RADIUS_M  # m, a body's radius (the datasets' particle_radius: 8 px at 40 px/m)
DENSITY_PERSISTENCE = "density persistence"
CFL = 0.5  # largest |u| dt / dx of one upwind sub-step
ALARM_FILE = "alarm.nc"
ALARM_PNG = "alarm.png"


def parse_thresholds(value: str | float | Sequence[float] | None, *, option: str = "--danger",
                     allow_none: bool = True) -> tuple[float, ...]:
    """`5,6` (or numbers) -> (5.0, 6.0); `none` or empty -> (); anything not a positive number is one BadInput."""
    if value is None:
        return ()
    if isinstance(value, (int, float)):
        parts: list[Any] = [value]
    elif isinstance(value, str):
        if value.strip().lower() in ("none", "") and allow_none:
            return ()
        parts = [p.strip() for p in value.split(",")]
    else:
        parts = list(value)
    hint = f"e.g. {option} 5,6" + (" (or none)" if allow_none else "")
    out = {_positive(p, f"{option} {p!r} must be a positive number of persons per m^2", hint,
                     most=MAX_DENSITY_THRESHOLD, name=f"{option} {p!r}") for p in parts}
    return tuple(sorted(out))


def check_alarm(value: Any) -> float:
    """The one density (persons m-2) of predict's `--alarm`: a finite number > 0."""
    hint = f"e.g. --alarm {DANGER_DENSITY:g} (the density from which a crowd is in danger)"
    if isinstance(value, str) and "," in value:
        raise BadInput(f"--alarm {value!r} lists several densities; it takes one", hint)
    return _positive(value, f"--alarm {value!r} must be a density > 0 in persons per m^2", hint,
                     most=MAX_DENSITY_THRESHOLD, name=f"--alarm {value!r}")


def check_pressure_threshold(value: float) -> float:
    return _positive(value, f"--danger-pressure {value!r} must be a positive crowd pressure in s-2",
                     f"e.g. --danger-pressure {DANGER_PRESSURE:g} (Helbing et al. 2007)")


MAX_DENSITY_THRESHOLD = 20.0  # persons m-2: above the densest crowds measured (10-12), a threshold never crossed


def _positive(value: Any, message: str, hint: str, *, most: float = math.inf, name: str = "") -> float:
    """float(value), or BadInput(message, hint) unless it is a finite number > 0; above `most` a BadInput that
    says the option and value `name` no crowd reaches."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        x = math.nan
    if not (math.isfinite(x) and x > 0):
        raise BadInput(message, hint)
    if x > most:
        raise BadInput(f"{name} is above {most:g} persons per m^2, denser than any crowd "
                       "stands (10-12 at the most): no cell would ever cross it", hint)
    return x


# --- scale: persons per m^2 needs metres -------------------------------------------------------


@dataclass(frozen=True)
class DensityScale:
    """How the fields' cells become persons m-2.

    Attributes:
        m_per_unit: metres per space unit; radius: person radius (space units); px_per_m: the
            pixel scale used (None for fields in metres); source: where the scale came from.
    """

    m_per_unit: float
    radius: float
    px_per_m: float | None
    source: str


def density_scale(fields: xr.Dataset, *, px_per_m: float | None = None,
                  radius_px: float | None = None) -> tuple[DensityScale | None, str]:
    """The scale of the fields, or (None, why not).

    px_per_m: the dataset's pixel scale (else the fields' `px_per_m`, else their `world_to_px`);
    radius_px: the dataset's person (particle) radius in px (default `PERSON_RADIUS_M`).
    """
    units = str(fields.attrs.get(N.ATTR_SPACE_UNITS, "px"))
    if units == "m":
        r = radius_px / px_per_m if radius_px and px_per_m else PERSON_RADIUS_M
        return DensityScale(1.0, r, None, "fields in metres"), ""
    ppm, source = px_per_m, "the dataset"
    if not ppm:
        from crowdflow.io.geometry import own_px_per_m

        ppm, source = own_px_per_m(fields.attrs)
    if not ppm or not math.isfinite(float(ppm)) or float(ppm) <= 0:
        return None, (f"the fields are in {units} with no pixel scale ({N.ATTR_PX_PER_M} or {N.ATTR_WORLD_TO_PX}), "
                      "so their density in persons per m^2 is unknown")
    ppm = float(ppm)
    return DensityScale(1.0 / ppm, radius_px or PERSON_RADIUS_M * ppm, ppm, source), ""


def observed_density(fields: xr.Dataset, scale: DensityScale) -> np.ndarray:
    """[time, ny, nx] persons m-2 of the fields (`quantities.compute_density`; NaN -> 0)."""
    from crowdflow.analysis.quantities import AnalysisOptions, compute_density

    opts = AnalysisOptions(radius=scale.radius, px_per_m=scale.px_per_m, voronoi=False)  # counts, as predicted
    return np.nan_to_num(compute_density(fields, opts))


def mass_to_density(mass: np.ndarray, *, dx: float, radius: float, scale: DensityScale) -> np.ndarray:
    """Persons m-2 of a predicted mass (crowd area per cell, particles of radius `radius`)."""
    return compute_density_from_mass(mass=np.nan_to_num(mass), dx=dx, radius=radius, m_per_unit=scale.m_per_unit)


def pressure_of(density: np.ndarray, velocity: np.ndarray, *, dx: float, scale: DensityScale) -> np.ndarray:
    """[..., ny, nx] crowd pressure (s-2) of density [..., ny, nx] and velocity [..., ny, nx, 2]."""
    vel = np.nan_to_num(velocity)
    return compute_crowd_pressure(u=vel[..., 0], v=vel[..., 1], density=density, dx=dx,
                                  radius=PRESSURE_RADIUS_M / scale.m_per_unit, m_per_unit=scale.m_per_unit)


# --- a density forecast from a velocity forecast ---------------------------------------------


def _minmod(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.where(a * b > 0, np.sign(a) * np.minimum(np.abs(a), np.abs(b)), 0.0)


def _limited_slopes(rho: np.ndarray, axis: int) -> np.ndarray:
    """Minmod slopes of rho along axis (per cell; zero at the grid's edge)."""
    d = np.diff(rho, axis=axis)
    n = rho.shape[axis]
    s = np.zeros_like(rho)
    inner = [slice(None)] * rho.ndim
    inner[axis] = slice(1, n - 1)
    lo, hi = [slice(None)] * rho.ndim, [slice(None)] * rho.ndim
    lo[axis], hi[axis] = slice(0, n - 2), slice(1, n - 1)
    s[tuple(inner)] = _minmod(d[tuple(lo)], d[tuple(hi)])
    return s


def _face_flux(rho: np.ndarray, vel: np.ndarray, courant: np.ndarray, axis: int) -> np.ndarray:
    """Flux through the faces between neighbours along axis: vel [faces] times the upwind cell's
    density reconstructed at the face with a minmod-limited slope (Sweby's flux-limited upwind,
    second order where smooth, no new extrema)."""
    s = _limited_slopes(rho, axis)
    n = rho.shape[axis]
    left = [slice(None)] * rho.ndim
    right = [slice(None)] * rho.ndim
    left[axis], right[axis] = slice(0, n - 1), slice(1, n)
    left, right = tuple(left), tuple(right)
    from_left = rho[left] + 0.5 * (1.0 - courant) * s[left]
    from_right = rho[right] - 0.5 * (1.0 + courant) * s[right]
    return vel * np.where(vel > 0, from_left, from_right)


def upwind_step(rho: np.ndarray, vel: np.ndarray, dt: np.ndarray, dx: float) -> np.ndarray:
    """One conservative flux-limited upwind step of d rho / dt + div(rho u) = 0.

    Args:
        rho: [B, ny, nx] density (any unit per area); vel: [B, ny, nx, 2] (u, v) at cell centres
            (space units s-1, x along columns, y along rows); dt: [B] s; dx: cell size.

    Returns:
        [B, ny, nx]; the face velocity is the mean of its two cells, the flux takes the upwind
        cell's density (with a limited slope), and no flux crosses the grid's edge (the total is
        conserved).
    """
    u, v = vel[..., 0], vel[..., 1]
    k = (dt / dx)[:, None, None]
    uf = 0.5 * (u[:, :, 1:] + u[:, :, :-1])  # [B, ny, nx-1] faces between columns
    vf = 0.5 * (v[:, 1:, :] + v[:, :-1, :])  # [B, ny-1, nx] faces between rows
    fx = _face_flux(rho, uf, np.abs(uf) * k, axis=2)
    fy = _face_flux(rho, vf, np.abs(vf) * k, axis=1)
    div = np.zeros_like(rho)
    div[:, :, :-1] += fx
    div[:, :, 1:] -= fx
    div[:, :-1, :] += fy
    div[:, 1:, :] -= fy
    return np.clip(rho - k * div, 0.0, None)


def advect_density(rho0: np.ndarray, start_vel: np.ndarray, vel: np.ndarray, times: np.ndarray,
                   dx: float) -> np.ndarray:
    """Carry the start density with a predicted velocity to every predicted time.

    Args:
        rho0: [B, ny, nx] density at the start; start_vel: [B, ny, nx, 2] the observed velocity there.
        vel: [B, T, ny, nx, 2] predicted velocity at times [B, T] (s after the start, increasing).
        dx: cell size (the velocity's space units).

    Returns:
        [B, T, ny, nx]: over each interval the velocity is the mean of its two ends, in sub-steps
        with |u| dt / dx <= CFL, each rollout b the sub-steps of its own velocity (its result is
        the one it gets alone, whatever else is in the batch).
    """
    vel = np.nan_to_num(np.asarray(vel, dtype=np.float64))
    rho = np.nan_to_num(np.asarray(rho0, dtype=np.float64))
    prev_v = np.nan_to_num(np.asarray(start_vel, dtype=np.float64))
    prev_t = np.zeros(times.shape[0])
    out = np.empty(vel.shape[:-1])
    for k in range(vel.shape[1]):  # a loop over predicted frames, each one array op over the grid
        mid = 0.5 * (prev_v + vel[:, k])
        dt = times[:, k] - prev_t
        fastest = np.abs(mid).reshape(len(mid), -1).max(axis=1, initial=0.0)  # [B] each rollout its own
        n_sub = np.maximum(1, np.ceil(fastest * np.maximum(dt, 0.0) / (CFL * dx)).astype(int))
        for i in range(int(n_sub.max(initial=1))):  # rollout b takes its own n_sub[b] steps, as alone
            going = i < n_sub
            step = upwind_step(rho, mid, dt / n_sub, dx)
            rho = step if going.all() else np.where(going[:, None, None], step, rho)
        out[:, k] = rho
        prev_v, prev_t = vel[:, k], times[:, k]
    return out


# --- scoring ------------------------------------------------------------------------------------


@dataclass
class Counts:
    """TP, FP, FN per threshold and reported horizon: [n_thresholds, n_horizons] ints."""

    tp: np.ndarray
    fp: np.ndarray
    fn: np.ndarray

    @classmethod
    def empty(cls, n: int, h: int) -> Counts:
        return cls(*(np.zeros((n, h), dtype=np.int64) for _ in range(3)))

    def add(self, predicted: np.ndarray, observed: np.ndarray, thresholds: Sequence[float], region: np.ndarray) -> None:
        """predicted [K, S, H, ny, nx] (K trials), observed [S, H, ny, nx]; cells in region [ny, nx]."""
        for i, thr in enumerate(thresholds):
            p = (predicted > thr) & region
            o = (observed > thr) & region
            self.tp[i] += (p & o).sum(axis=(0, 1, 3, 4))
            self.fp[i] += (p & ~o).sum(axis=(0, 1, 3, 4))
            self.fn[i] += (~p & o).sum(axis=(0, 1, 3, 4))


def precision_recall(tp: int, fp: int, fn: int) -> dict[str, Any]:
    """{precision, recall, tp, fp, fn}; a ratio whose denominator is 0 is None (n/a)."""
    return {"precision": float(tp / (tp + fp)) if tp + fp else None,
            "recall": float(tp / (tp + fn)) if tp + fn else None,
            "tp": int(tp), "fp": int(fp), "fn": int(fn)}


@dataclass
class DangerRow:
    density: Counts
    pressure: Counts
    how: str


@dataclass
class DangerScorer:
    """Accumulates the danger counts of every predictor over batches of start frames (and test files).

    `evaluate_predictors` calls `begin` once per batch with the true fields and `add` per
    predictor with its rollouts; `section` is the report's `danger` entry.

    Attributes:
        thresholds: density thresholds (persons m-2); pressure_threshold: s-2.
        px_per_m, radius_px: the dataset's pixel scale and person radius (px), or None.
    """

    key = "danger"  # the report's entry
    thresholds: tuple[float, ...] = DEFAULT_DANGER
    pressure_threshold: float = DANGER_PRESSURE
    px_per_m: float | None = None
    radius_px: float | None = None
    skipped: str = ""
    rows: dict[str, DangerRow] = field(default_factory=dict)
    scales: list[DensityScale] = field(default_factory=list)
    _batch: dict[str, Any] = field(default_factory=dict)
    _cache: dict[int, tuple] = field(default_factory=dict)

    @property
    def wants_mass(self) -> bool:
        return bool(self.thresholds) and not self.skipped

    def _fields_density(self, fields: xr.Dataset) -> tuple[np.ndarray | None, DensityScale | None]:
        key = id(fields)
        if key not in self._cache:
            scale, why = density_scale(fields, px_per_m=self.px_per_m, radius_px=self.radius_px)
            rho = None
            if scale is not None:
                try:
                    rho = observed_density(fields, scale)
                except BadInput as exc:
                    why = f"{exc.message}, so their density in persons per m^2 is unknown"
            if rho is None:
                self.skipped = self.skipped or why
            elif scale not in self.scales:
                self.scales.append(scale)
            if len(self._cache) >= 2:  # the truth and the observations of one test file at a time
                self._cache.clear()
            self._cache[key] = (rho, scale, fields)  # the Dataset kept, so its id is not reused
        return self._cache[key][:2]

    def begin(self, *, truth: xr.Dataset, observed: xr.Dataset, batch: np.ndarray, idx: np.ndarray,
              times: np.ndarray, steps: int, cut: int, again: bool = False) -> None:
        """A batch of start frames [S], predicted frame indices idx [S, T], times [S, T] (s after each start);
        again: these start frames were begun before (other predictors' pass): the baseline row is not counted twice."""
        from crowdflow.evaluate import metrics as M
        from crowdflow.evaluate.report import report_horizons
        from crowdflow.io.framerate import frame_rate

        self._batch = {}
        if not self.thresholds or self.skipped:
            return
        rho_true, scale = self._fields_density(truth)
        rho_seen, _ = self._fields_density(observed) if observed is not truth else (rho_true, scale)
        if rho_true is None or rho_seen is None:
            return
        fps = frame_rate(truth)
        horizons = [round((k + 1) / fps, 6) for k in range(steps)]
        self.horizons = report_horizons(horizons)
        at = np.array([int(np.argmin(np.abs(np.asarray(horizons) - h))) for h in self.horizons])
        dx = float(truth.attrs[N.ATTR_DX])
        ny, nx = rho_true.shape[1:]
        true_rho = rho_true[idx[:, at]]  # [S, H, ny, nx]
        true_vel = M.velocity_of(truth, idx[:, at].ravel()).reshape(*true_rho.shape, 2)
        start_vel = M.velocity_of(observed, batch)  # [S, ny, nx, 2]
        self._batch = dict(at=at, dx=dx, scale=scale, times=times, region=M.interior_mask(ny, nx, cut=cut),
                           rho_true=true_rho, p_true=pressure_of(true_rho, true_vel, dx=dx, scale=scale),
                           rho0=rho_seen[batch], vel0=start_vel)
        if again:
            return
        # the baseline row: the start frame's density and pressure held
        b = self._batch
        held = np.repeat(b["rho0"][:, None], len(at), axis=1)
        p_held = np.repeat(pressure_of(b["rho0"], start_vel, dx=dx, scale=scale)[:, None], len(at), axis=1)
        self._count(DENSITY_PERSISTENCE, held[None], p_held[None], "the start frame's density held")

    def add(self, name: str, pred: np.ndarray, mass: np.ndarray | None = None,
            mass_radius: float | None = None) -> None:
        """One predictor's rollouts of the batch: pred [S, K, T, ny, nx, 2]; mass [S, K, T, ny, nx] or None."""
        b = self._batch
        if not b:
            return
        at = b["at"]
        S, K = pred.shape[:2]
        vel = np.swapaxes(pred[:, :, at], 0, 1)  # [K, S, H, ny, nx, 2]
        if mass is not None:
            rho = mass_to_density(np.swapaxes(mass[:, :, at], 0, 1), dx=b["dx"], radius=float(mass_radius),
                                  scale=b["scale"])
            how = "its own people (predicted mass / particle area)"
        else:
            flat = pred.reshape(S * K, *pred.shape[2:])  # [S K, T, ny, nx, 2]
            rep = np.repeat(np.arange(S), K)
            rho = advect_density(b["rho0"][rep], b["vel0"][rep], flat, b["times"][rep], b["dx"])[:, at]
            rho = np.swapaxes(rho.reshape(S, K, *rho.shape[1:]), 0, 1)
            how = "the start density carried by its predicted velocity (upwind continuity)"
        self._count(name, rho, pressure_of(rho, vel, dx=b["dx"], scale=b["scale"]), how)

    def _count(self, name: str, rho: np.ndarray, pressure: np.ndarray, how: str) -> None:
        b = self._batch
        h = len(b["at"])
        row = self.rows.setdefault(name, DangerRow(Counts.empty(len(self.thresholds), h), Counts.empty(1, h), how))
        row.density.add(rho, b["rho_true"], self.thresholds, b["region"])
        row.pressure.add(pressure, b["p_true"], (self.pressure_threshold,), b["region"])

    def section(self) -> dict[str, Any]:
        """The report's `danger` entry (status `skipped` with the reason where density is unknown)."""
        if not self.thresholds:
            return {"status": "off", "reason": "--danger none"}
        if self.skipped or not self.rows:
            return {"status": "skipped", "reason": self.skipped or "no start frame was scored"}
        hs = [f"{h:g}" for h in self.horizons]
        first = self.rows[DENSITY_PERSISTENCE]

        def table(c: Counts, labels: Sequence[str]) -> dict[str, dict[str, dict]]:
            return {lab: {h: precision_recall(c.tp[i, j], c.fp[i, j], c.fn[i, j]) for j, h in enumerate(hs)}
                    for i, lab in enumerate(labels)}

        d_labels = [f"{t:g}" for t in self.thresholds]
        p_labels = [f"{self.pressure_threshold:g}"]
        observed = {"density": {lab: {h: int(first.density.tp[i, j] + first.density.fn[i, j]) for j, h in enumerate(hs)}
                                for i, lab in enumerate(d_labels)},
                    "pressure": {p_labels[0]: {h: int(first.pressure.tp[0, j] + first.pressure.fn[0, j])
                                               for j, h in enumerate(hs)}}}
        sc = self.scales[0]
        return {
            "status": "ok", "density_thresholds": list(self.thresholds), "pressure_threshold": self.pressure_threshold,
            "units": {"density": "m-2", "pressure": "s-2"}, "horizons_s": [float(h) for h in self.horizons],
            "person_radius_m": sc.radius * sc.m_per_unit, "px_per_m": sc.px_per_m, "scale_source": sc.source,
            "pressure_radius_m": PRESSURE_RADIUS_M,
            "convention": "cells above the threshold at each horizon, interior cells (Errvel's boundary cut), pooled "
                          "over start frames and trials; precision = TP/(TP+FP), recall = TP/(TP+FN), null = n/a",
            "observed_cells": observed,
            "rows": [{"name": n, "density_from": r.how, "density": table(r.density, d_labels),
                      "pressure": table(r.pressure, p_labels)} for n, r in self.rows.items()],
        }


def _pr(x: dict) -> str:
    def f(v):
        return "-" if v is None else f"{100 * v:.0f}"
    return f"{f(x['precision'])}/{f(x['recall'])}"


def render_danger(report: dict):
    """The danger section as a rich Table (precision / recall in % per threshold and horizon), or a status line."""
    from rich import box
    from rich.table import Table

    d = report.get("danger")
    if not d:
        return None
    if d["status"] != "ok":
        return f"danger   [yellow]forecast {d['status']}: {d['reason']}[/]"
    hs = [f"{h:g}" for h in d["horizons_s"]]
    obs = d["observed_cells"]
    title = (f"danger forecast: precision / recall (%) of the interior cells above a density (m-2, person radius "
             f"{d['person_radius_m']:g} m) or crowd pressure (P, s-2) threshold, at {', '.join(hs)} s; - = n/a; "
             "observed cells above: " + ", ".join(f"{'P ' if q == 'pressure' else ''}{k}: "
                                                   + "/".join(str(v[h]) for h in hs)
                                                   for q in ("density", "pressure") for k, v in obs[q].items()))
    table = Table(title=title, title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False)
    table.add_column("predictor", no_wrap=True)
    cols = [("density", k) for k in obs["density"]] + [("pressure", k) for k in obs["pressure"]]
    for q, k in cols:
        for h in hs:
            table.add_column(f"{'P' if q == 'pressure' else ''}>{k} {h}s", justify="right", no_wrap=True)
    for r in d["rows"]:
        table.add_row(r["name"], *[_pr(r[q][k][h]) for q, k in cols for h in hs])
    return table


# --- the alarm map of a prediction -----------------------------------------------------------


def alarm_dataset(prediction: xr.Dataset, *, threshold: float, radius: float, scale: DensityScale) -> xr.Dataset:
    """alarm.nc: the predicted density (persons m-2), the alarm (1 where it exceeds the threshold)
    per predicted time, and with trials the share of trials above it.

    Args:
        prediction: prediction.nc (mass = mean over trials; mass_trial per trial of a stochastic model).
        threshold: persons m-2; radius: the model's particle radius (space units).
    """
    dx = float(prediction.attrs[N.ATTR_DX])
    rho = mass_to_density(prediction[N.VAR_MASS].values, dx=dx, radius=radius, scale=scale)
    dims = (N.DIM_TIME, N.DIM_Y, N.DIM_X)
    out = {N.VAR_DENSITY: (dims, rho.astype("f4"), {"long_name": "predicted crowd density (mean over trials)",
                                                    "units": "m-2", N.ATTR_THRESHOLD: float(threshold)}),
           "alarm": (dims, (rho > threshold).astype("u1"),
                     {"long_name": f"predicted density above {threshold:g} persons per m^2", "units": "1",
                      "flag_values": [0, 1], "flag_meanings": "below above", N.ATTR_THRESHOLD: float(threshold)})}
    if N.VAR_MASS_TRIAL in prediction:
        per = mass_to_density(prediction[N.VAR_MASS_TRIAL].values, dx=dx, radius=radius, scale=scale)
        out["alarm_share"] = (dims, (per > threshold).mean(axis=0).astype("f4"),
                              {"long_name": f"share of trials with density above {threshold:g} persons per m^2",
                               "units": "1"})
    coords = {k: prediction.coords[k] for k in (N.DIM_TIME, N.COORD_FRAME, N.DIM_Y, N.DIM_X) if k in prediction.coords}
    attrs = {k: prediction.attrs[k] for k in (N.ATTR_DX, N.ATTR_FPS, N.ATTR_SPACE_UNITS, N.ATTR_START_TIME,
                                              N.ATTR_START_FRAME, N.ATTR_MODEL, N.ATTR_ORIGIN) if k in prediction.attrs}
    attrs.update({"alarm_threshold": float(threshold), "person_radius_m": radius * scale.m_per_unit,
                  "source": "crowdflow predict --alarm"})
    if scale.px_per_m:  # fields in metres have none (0 read as a scale elsewhere)
        attrs[N.ATTR_PX_PER_M] = scale.px_per_m
    return xr.Dataset(out, coords=coords, attrs=attrs)


def plot_alarm(alarm: xr.Dataset, path: Path, *, panels: int = 4) -> None:
    """alarm.png: predicted density at up to `panels` predicted times (evenly spread, the last
    included), cells above the threshold outlined in red."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = alarm[N.DIM_TIME].values
    pick = np.unique(np.linspace(0, len(t) - 1, min(panels, len(t))).round().astype(int))
    rho, on = alarm[N.VAR_DENSITY].values, alarm["alarm"].values
    thr = float(alarm.attrs["alarm_threshold"])
    t0 = float(alarm.attrs.get(N.ATTR_START_TIME, 0.0))
    top = max(float(np.nanmax(rho, initial=0.0)), thr * 1.2)
    fig, axes = plt.subplots(1, len(pick), figsize=(3.6 * len(pick), 3.4), squeeze=False)
    for ax, k in zip(axes[0], pick):
        im = ax.imshow(rho[k], origin="upper", cmap="viridis", vmin=0.0, vmax=top)
        if on[k].any():
            ax.contour(on[k].astype(float), levels=[0.5], colors="red", linewidths=1.2)
        ax.set_title(f"+{float(t[k]) - t0:.2g} s: {int(on[k].sum())} cells > {thr:g}", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label="persons m-2")
    fig.suptitle(f"predicted density, alarm above {thr:g} persons per m^2 (red)", fontsize=9)
    fig.savefig(path, dpi=100)
    plt.close(fig)
