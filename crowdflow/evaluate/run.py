"""Evaluation: every predictor on every start frame of the test split, side by side.

`evaluate_predictors` rolls each (already fitted) predictor out from every start frame s of the
test split whose horizon fits in it (frames s+1 .. s+n predicted, n = horizon x fps), and pools
the squared errors (see `crowdflow.evaluate.metrics`) into curves over horizons, per trial.
`run_evaluation` fits the baselines, evaluates them beside the trained models and adds the
robustness conditions; the report itself (JSON, CSV, PNG, tables) is `crowdflow.evaluate.report`.
The cached `eval` stage is crowdflow.stages.eval.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from crowdflow.errors import BadInput, NumericalError
from crowdflow.flow.view import out_of_view
from crowdflow.io import names as N
from crowdflow.io.fields import check_cells_ever_finite, grid_of
from crowdflow.io.flowfile import FlowFile
from crowdflow.io.framerate import frame_rate
from crowdflow.evaluate import metrics as M
from crowdflow.evaluate.baselines import DEFAULT_BASELINES
from crowdflow.evaluate.report import METRICS, RowResult, build_report, robustness_entry
from crowdflow.evaluate.noise import add_noise
from crowdflow.evaluate.predictor import Predictor

def horizon_steps(fields: xr.Dataset, horizon_s: float) -> int:
    """Number of predicted frames of a horizon in seconds (at least one)."""
    fps = frame_rate(fields)
    n = int(round(horizon_s * fps))
    if n < 1:
        raise BadInput(f"horizon {horizon_s:g} s is shorter than one frame at {fps:g} fps",
                       f"use --horizon {1.0 / fps:g}s or longer")
    return n


def start_frames(test: slice, steps: int, *, n_input_frames: int = 1, stride: int = 1) -> np.ndarray:
    """Every start frame s of the test split with frames s+1..s+steps inside it."""
    first = max(test.start, n_input_frames - 1)
    starts = np.arange(first, test.stop - steps, max(1, stride))
    if len(starts) == 0:
        raise BadInput(f"the test split ({held_frames(test)}) is too short for a horizon of {steps} "
                       f"frame{'s' * (steps != 1)}",
                       "use a shorter --horizon, a larger test share of --split or a longer recording")
    return starts


def held_frames(test: slice) -> str:
    """What a test split holds, in words: `no frames`, `frame 59 alone`, `frames 48..59, 12 frames`."""
    n = test.stop - test.start
    return "no frames" if n <= 0 else (f"frame {test.start} alone" if n == 1 else
                                       f"frames {test.start}..{test.stop - 1}, {n} frames")


def check_flow_frame(flow: FlowFile, fields: xr.Dataset) -> None:
    """BadInput where the flow's frames are not the size of those the fields were gridded from (their
    `frame_width` / `frame_height` in video px over `pixel_size`): its Errflow would be of other pixels; or where
    both name their video's content (`source_sha`, extract's key of it) and the two differ: the flow of another
    video of the same size scored every forecast against other people's motion (exit 0)."""
    sha, flow_sha = fields.attrs.get(N.ATTR_SOURCE_SHA), flow.attrs.get(N.H5_ATTR_SOURCE_SHA)
    if sha and flow_sha and str(flow.attrs.get(N.H5_ATTR_METHOD, "")) != "truth" and str(sha) != str(flow_sha):
        raise BadInput(f"the flow {flow.path.name} was extracted from another video than the fields' "
                       f"({str(fields.attrs.get(N.ATTR_SOURCE, '')) or 'their own'}): its Errflow would score the "
                       "forecasts against other people's motion",
                       "pass the flow.h5 the fields were gridded from, or drop --flow (a re-encoded copy of the "
                       "video is another file: grid its own flow)")
    if "frame_width" not in fields.attrs or "frame_height" not in fields.attrs:
        return  # fields that do not say (foreign, simulated): nothing to compare
    ps = float(fields.attrs.get("pixel_size", 1.0))
    want = (round(float(fields.attrs["frame_width"]) / ps), round(float(fields.attrs["frame_height"]) / ps))
    if (flow.width, flow.height) != want:
        raise BadInput(f"the flow {flow.path.name} has frames of {flow.width} x {flow.height} px, the fields were "
                       f"gridded from frames of {want[0]} x {want[1]} px: its Errflow would compare other pixels",
                       "pass the flow.h5 of the fields' own video (the one `crowdflow grid` read), or drop --flow")


@dataclass
class FlowTruth:
    """The observed flow for Errflow, aligned to the fields by frame index.

    Attributes:
        flow: the open flow.h5; index: frame index -> pair index in the flow file.
        lattice: the fields' grid on the flow's pixels: a separable `PixelLattice` (px fields, a
            top-down scale), or `GroundPixels` (fields on the ground through a homography).
        cache: field frame index -> (FlowStats over interior pixels, over interior crowd pixels or
            None, dt): each true frame is read and reduced once, however many rollouts cover it.
            For GroundPixels: (true flow [P, 2] at the pixels counted, crowd [P] or None, dt).
    """

    flow: FlowFile
    index: dict[int, int]
    lattice: M.PixelLattice | M.GroundPixels
    cache: dict[int, tuple] = dataclasses.field(default_factory=dict)
    pending: Future | None = None  # {frame: cache entry} being reduced beside the rollouts (`ahead`)

    @classmethod
    def open(cls, flow: FlowFile, fields: xr.Dataset, *, cut: int) -> FlowTruth:
        check_flow_frame(flow, fields)
        cal = M.homography_of(fields)
        if cal is not None:
            lattice = M.ground_pixels(fields, grid_of(fields), cal, height=flow.height, width=flow.width, cut=cut)
        else:
            lattice = M.pixel_lattice(fields, grid_of(fields), height=flow.height, width=flow.width, cut=cut)
        index = {int(f): i for i, f in enumerate(flow.frame)}
        frames = fields[N.COORD_FRAME].values
        if not any(int(f) in index for f in frames):
            raise BadInput(f"the flow {flow.path.name} shares no frame index with the fields",
                           "pass the flow.h5 the fields were gridded from")
        return cls(flow=flow, index=index, lattice=lattice)

    def frames(self, field_frames: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """True flow [T, H, W, 2] (NaN where the flow lacks a frame), dt [T], crowd mask [T, H, W] or None."""
        f = self.flow
        out = np.full((len(field_frames), f.height, f.width, 2), np.nan, dtype=np.float32)
        dt = np.full(len(field_frames), 1.0 / f.fps)
        crowd = np.zeros((len(field_frames), f.height, f.width), dtype=bool) if f.has_mask else None
        for k, fr in enumerate(field_frames):
            i = self.index.get(int(fr))
            if i is None:
                continue
            out[k] = f.read(i)
            dt[k] = float(f.dt[i])
            if crowd is not None:
                crowd[k] = f.read_mask(i)
        return out, dt, crowd

    def ahead(self, field_frames: np.ndarray) -> None:
        """Start reading and reducing the frames [n] not cached yet on a background thread, while the
        predictors roll out the batch that is scored against them: numpy's array work and the flow's
        decompression leave the GIL to torch's thread, so the second core does it. At most
        `AHEAD_BYTES` of statistics are held ahead; `stats` reduces the rest itself."""
        self._collect()
        todo = self._todo(field_frames)
        todo = todo[:max(1, AHEAD_BYTES // self._bytes_per_frame())]
        if todo:
            self.pending = _background().submit(self._reduce, todo)

    def stats(self, field_frames: np.ndarray) -> tuple[M.FlowStats, M.FlowStats | None, np.ndarray]:
        """FlowStats of frames [n] (interior pixels; interior crowd pixels or None) and their dt [n];
        for GroundPixels: the true flow [n, P, 2] at the pixels counted, crowd [n, P] or None, dt [n]."""
        self._collect()
        self.cache.update(self._reduce(self._todo(field_frames)))
        got = [self.cache[int(f)] for f in field_frames]
        if isinstance(self.lattice, M.GroundPixels):
            crowd = None if got[0][1] is None else np.stack([g[1] for g in got])
            return np.stack([g[0] for g in got]), crowd, np.array([g[2] for g in got])
        crowd_stats = None if got[0][1] is None else _stack([g[1] for g in got])
        return _stack([g[0] for g in got]), crowd_stats, np.array([g[2] for g in got])

    def _todo(self, field_frames: np.ndarray) -> list[int]:
        return [f for f in dict.fromkeys(int(f) for f in field_frames) if f not in self.cache]

    def _collect(self) -> None:
        """Take in what the background thread reduced (its error, where it failed, is raised here)."""
        if self.pending is not None:
            job, self.pending = self.pending, None
            self.cache.update(job.result())

    def _bytes_per_frame(self) -> int:
        """About what one frame's cache entry holds (both regions)."""
        if isinstance(self.lattice, M.GroundPixels):
            return 9 * len(self.lattice.flat) + 64
        ny, nx = self.lattice.transfer.wy.shape[0], self.lattice.transfer.wx.shape[0]
        return 2 * (M.GRAM_OFFSETS ** 2 + 2) * ny * nx * 8 + 64

    def _reduce(self, todo: list[int]) -> dict[int, tuple]:
        """Cache entries of frames todo, read and reduced `FLOW_READ_FRAMES` at a time."""
        out: dict[int, tuple] = {}
        for k in range(0, len(todo), FLOW_READ_FRAMES):
            part = np.asarray(todo[k:k + FLOW_READ_FRAMES])
            true, dt, crowd = self.frames(part)
            if isinstance(self.lattice, M.GroundPixels):
                flat = self.lattice.flat
                true = true.reshape(len(part), -1, 2)[:, flat]
                crowd = None if crowd is None else crowd.reshape(len(part), -1)[:, flat]
                out.update((int(fr), (true[j], None if crowd is None else crowd[j], dt[j]))
                           for j, fr in enumerate(part))
                continue
            inner = self.lattice.interior
            every, *rest = M.flow_stats_over(self.lattice, true, [inner] if crowd is None else [inner, inner & crowd])
            on_crowd = rest[0] if rest else None
            out.update((int(fr), (_take(every, j), None if on_crowd is None else _take(on_crowd, j), dt[j]))
                       for j, fr in enumerate(part))
        return out

    def forget_before(self, frame: int) -> None:
        """Drop the cached frames before `frame` (rollouts run in order of start frame)."""
        for f in [f for f in self.cache if f < frame]:
            del self.cache[f]


FLOW_READ_FRAMES = 16  # true flow frames read and reduced at once
AHEAD_BYTES = 256 * 2 ** 20  # true flow statistics reduced ahead of the scoring, at most


@functools.cache
def _background() -> ThreadPoolExecutor:
    """The one thread that reduces true flow frames beside the rollouts (`FlowTruth.ahead`)."""
    return ThreadPoolExecutor(max_workers=1, thread_name_prefix="crowdflow-truth")


def _take(st: M.FlowStats, j: int) -> M.FlowStats:
    return M.FlowStats(gram=st.gram[j], proj=st.proj[j], energy=st.energy[j], count=st.count[j])


def _stack(parts: list[M.FlowStats]) -> M.FlowStats:
    return M.FlowStats(gram=np.stack([p.gram for p in parts]), proj=np.stack([p.proj for p in parts]),
                       energy=np.array([p.energy for p in parts]), count=np.array([p.count for p in parts]))


def fit_predictors(predictors: Sequence[Predictor], train: list[xr.Dataset], val: list[xr.Dataset],
                   *, report=None, store=None) -> dict[str, float]:
    """Fit each predictor on the training split; seconds per predictor.

    store: a cache Store, where fitted baselines are kept and found again (`crowdflow.evaluate.fitted`).
    """
    from crowdflow.evaluate.fitted import fit_cached

    seconds = {}
    for p in predictors:
        t0 = time.perf_counter()
        cached = fit_cached(p, train, val, store=store)
        seconds[p.name] = time.perf_counter() - t0
        if report and (seconds[p.name] > 1.0 or cached):
            how = "found fitted" if cached else "fitted"
            report(f"{'eval':<9}{how} {p.name} in {seconds[p.name]:.1f} s")
    return seconds


def _check(p: Predictor, pred: np.ndarray, want: tuple, s) -> np.ndarray:
    if pred.shape != want:
        raise NumericalError(f"{p.name} predicted shape {pred.shape} from frame {s}, expected {want}")
    if not np.isfinite(pred).all():
        raise NumericalError(f"{p.name} predicted non-finite velocities from frame {s}",
                             "the model diverged; try a smaller time step or check its training")
    return pred


def _predict(p: Predictor, fields: xr.Dataset, s: int, times: np.ndarray, trials: int, seed: int) -> np.ndarray:
    pred = np.asarray(p.predict(fields, int(s), times, trials=trials, seed=seed))
    return _check(p, pred, (trials, len(times), fields.sizes[N.DIM_Y], fields.sizes[N.DIM_X], 2), s)


def predict_with_mass(p: Predictor, fields: xr.Dataset, starts: np.ndarray, times: np.ndarray, trials: int,
                      seed: int) -> tuple[np.ndarray, np.ndarray]:
    """([S, trials, T, ny, nx, 2], [S, trials, T, ny, nx]) rollouts and predicted mass of a predictor
    with the optional `predict_mass` (same seeds as `predict_starts`); in one call where it has
    `predict_starts_mass` (all starts batched)."""
    if hasattr(p, "predict_starts_mass"):
        v, m = p.predict_starts_mass(fields, np.asarray(starts), times, trials=trials, seed=seed)
        want = (len(starts), trials, times.shape[1], fields.sizes[N.DIM_Y], fields.sizes[N.DIM_X], 2)
        return _check(p, np.asarray(v), want, starts[0]), np.asarray(m)
    vel, mass = [], []
    for i, s in enumerate(starts):
        v, m = p.predict_mass(fields, int(s), times[i], trials=trials, seed=seed + int(s))
        want = (trials, times.shape[1], fields.sizes[N.DIM_Y], fields.sizes[N.DIM_X], 2)
        vel.append(_check(p, np.asarray(v), want, s))
        mass.append(np.asarray(m))
    return np.stack(vel), np.stack(mass)


def predict_starts(p: Predictor, fields: xr.Dataset, starts: np.ndarray, times: np.ndarray, trials: int,
                   seed: int) -> np.ndarray:
    """[S, trials, T, ny, nx, 2] rollouts from starts [S] at times [S, T] after each start.

    One call of the predictor's `predict_starts` where it has one (all starts in one array op; start
    s seeded seed + s), else `predict` per start with seed + start.
    """
    if hasattr(p, "predict_starts"):
        pred = np.asarray(p.predict_starts(fields, np.asarray(starts), times, trials=trials, seed=seed))
        want = (len(starts), trials, times.shape[1], fields.sizes[N.DIM_Y], fields.sizes[N.DIM_X], 2)
        return _check(p, pred, want, f"{int(starts[0])}..{int(starts[-1])}")
    return np.stack([_predict(p, fields, int(s), times[i], trials, seed + int(s)) for i, s in enumerate(starts)])


BATCH_VALUES = 4_000_000  # predicted values of one predictor scored at once (a chunk of start frames)
PREDICT_VALUES = 40_000_000  # predicted values of all predictors held at once (a batch of start frames)


def start_batches(starts: np.ndarray, steps: int, ny: int, nx: int, trials: int) -> list[np.ndarray]:
    """Consecutive chunks of start frames, each small enough to hold its rollouts and Gram statistics."""
    per_start = steps * ny * nx * max(2 * trials, M.GRAM_OFFSETS ** 2)
    size = max(1, BATCH_VALUES // per_start)
    return [starts[k:k + size] for k in range(0, len(starts), size)]


def predict_batches(starts: np.ndarray, steps: int, ny: int, nx: int, trials: Sequence[int]) -> list[np.ndarray]:
    """Consecutive batches of start frames of about equal size, each predicted by every predictor at once.

    trials: the trials of each predictor; a batch holds every predictor's rollouts [S, k, T, ny, nx, 2]
    (`PREDICT_VALUES` values at most, or one start), so a batched predictor (a trained model's tiled
    engine calls) sees many starts in one call.
    """
    per_start = steps * ny * nx * 2 * max(1, sum(trials))
    size = max(1, PREDICT_VALUES // per_start)
    n = -(-len(starts) // size)  # batches
    return [part for part in np.array_split(starts, max(1, n)) if len(part)]


def evaluate_predictors(predictors: Sequence[Predictor], *, fields: xr.Dataset, starts: np.ndarray, steps: int,
                        trials: int = 10, seed: int = 0, cut: int = M.BOUNDARY_CELLS,
                        flow: FlowTruth | None = None, noise: str | None = None,
                        observed: xr.Dataset | None = None, progress_label: str = "eval",
                        scorers: Sequence[Any] = (), again: bool = False,
                        batch_trials: Sequence[int] | None = None, workers: int = 1) -> list[RowResult]:
    """Roll every predictor out from every start frame and pool its errors.

    Start frames go in batches (`predict_batches`): a predictor with `predict_starts` predicts a
    batch in one call; the errors are scored in chunks of the batch (`start_batches`), each one
    array op; Errflow comes from grid-side statistics of each true flow frame (`metrics.flow_stats`),
    computed once per frame.

    Args:
        predictors: fitted predictors (deterministic ones run one trial).
        fields: the true fields (the truth the predictions are compared with).
        starts: start frames; steps: predicted frames per rollout.
        trials: stochastic trials; seed: base seed (start s uses seed + s).
        cut: boundary cells left out.
        flow: the observed flow for Errflow, or None.
        noise: noise spec added to the observations the predictors see (never to the truth).
        observed: the observations the predictors see (default: the fields, plus noise).
        scorers: extra scores of the same rollouts (e.g. `crowdflow.analysis.danger.DangerScorer`):
            `begin(truth=, observed=, batch=, idx=, times=, steps=, cut=)` per batch, then
            `add(name, pred, mass, mass_radius)` per predictor; where a scorer `wants_mass`, a
            predictor with `predict_mass` gives its predicted mass too.
        again: these start frames went through the scorers before (with other predictors): their
            `begin(..., again=True)` adds no row of its own a second time.
        batch_trials: the trials of every predictor the start frames are batched for (default these
            predictors'): the passes of one evaluation batch alike, so each predictor sees the batches it would
            in one pass.
        workers: threads a predictor's batched engine rollouts may use (`predictor.rollout_workers`; the
            result is the same for any number).
    """
    from crowdflow.ui import progress

    observed = add_noise(fields, noise, seed=seed + 7919) if observed is None else observed
    rows = []
    for p in predictors:
        k = trials if p.stochastic else 1
        names = METRICS if flow is not None else METRICS[:2]
        rows.append(RowResult(name=p.name, n_params=int(p.n_params), n_input_frames=int(p.n_input_frames),
                              stochastic=bool(p.stochastic), errors={m: M.ErrorSums.empty(k, steps) for m in names}))
    t = fields[N.DIM_TIME].values
    ny, nx = fields.sizes[N.DIM_Y], fields.sizes[N.DIM_X]
    from crowdflow.evaluate.predictor import rollout_workers
    from crowdflow.limits import torch_threads

    ks = [row.errors["errvel"].sums.shape[0] for row in rows]
    region = scored_region(fields, cut)  # once: a tilted camera's footprint is placed on the grid per file
    want_mass = any(getattr(sc, "wants_mass", False) for sc in scorers)
    # One torch thread: rollouts are many small ops, and on 2 shared cores a second thread made a
    # 2 s CrowdMPM rollout 25x slower (13 s against 0.5 s).
    with progress("starts", transient=True) as bar, torch_threads(1), rollout_workers(workers):
        task = bar.add_task(progress_label, total=len(starts))
        for batch in predict_batches(np.asarray(starts), steps, ny, nx, ks if batch_trials is None else batch_trials):
            idx = batch[:, None] + 1 + np.arange(steps)[None]  # [S, T] predicted frame indices
            times = t[idx] - t[batch][:, None]
            if flow is not None:
                flow.ahead(fields[N.COORD_FRAME].values[idx.ravel()])
            for sc in scorers:
                sc.begin(truth=fields, observed=observed, batch=batch, idx=idx, times=times, steps=steps, cut=cut,
                         again=again)
            preds = []
            for p, row, k in zip(predictors, rows, ks):
                t0 = time.perf_counter()
                mass = None
                if want_mass and hasattr(p, "predict_mass"):
                    pred, mass = predict_with_mass(p, observed, batch, times, k, seed)
                else:
                    pred = predict_starts(p, observed, batch, times, k, seed)  # [S, k, T, ny, nx, 2]
                row.predict_s += time.perf_counter() - t0
                for sc in scorers:
                    sc.add(p.name, pred, mass, getattr(p, "person_radius", None))
                row.predicted_s += float(times[:, -1].sum()) * k
                preds.append(pred)
            score_batch(rows, preds, fields=fields, batch=batch, steps=steps, cut=cut, flow=flow, trials=trials,
                        region=region)
            bar.advance(task, len(batch))
    return rows


def scored_region(fields: xr.Dataset, cut: int) -> np.ndarray:
    """[ny, nx] bool, the cells Errvel counts: the interior, less a tilted camera's cells beyond its footprint
    (`crowdflow.flow.view`: zeros there, not a crowd's velocity)."""
    inner = M.interior_mask(fields.sizes[N.DIM_Y], fields.sizes[N.DIM_X], cut=cut)
    unseen = out_of_view(fields)
    return inner if unseen is None else inner & ~unseen


def score_batch(rows: list[RowResult], preds: list[np.ndarray], *, fields: xr.Dataset, batch: np.ndarray,
                steps: int, cut: int, flow: FlowTruth | None, trials: int, region: np.ndarray | None = None) -> None:
    """Add the errors of every predictor's rollouts preds [S, k, T, ny, nx, 2] from starts batch [S] to its row,
    chunk by chunk of starts (`start_batches`), the truth of each chunk read once for every predictor.
    region: `scored_region(fields, cut)`, made once by a caller that scores many batches (None: made here)."""
    frames = fields[N.COORD_FRAME].values
    ny, nx = fields.sizes[N.DIM_Y], fields.sizes[N.DIM_X]
    inner = scored_region(fields, cut) if region is None else region
    first = 0
    for chunk in start_batches(batch, steps, ny, nx, trials):
        at = slice(first, first + len(chunk))
        first += len(chunk)
        idx = chunk[:, None] + 1 + np.arange(steps)[None]  # [S, T] predicted frame indices
        truth = M.velocity_of(fields, idx.ravel())  # [S T, ny, nx, 2]
        occupied = M.occupied_mask(fields, idx.ravel())
        if flow is not None:
            flow.forget_before(int(frames[idx[0, 0]]))
            truth_flow = flow.stats(frames[idx.ravel()])
        for row, pred in zip(rows, preds):
            k = pred.shape[1]
            flat = np.swapaxes(pred[at], 0, 1).reshape(k, len(chunk) * steps, ny, nx, 2)
            _add(row.errors["errvel"], M.compute_frame_sums(predicted=flat, truth=truth, region=inner), chunk)
            _add(row.errors["errvel_occupied"],
                 M.compute_frame_sums(predicted=flat, truth=truth, region=inner & occupied), chunk)
            if flow is not None:
                _add_flow_errors(row, flow, flat, truth_flow, chunk)


def _add(acc: M.ErrorSums, sums_counts: tuple[np.ndarray, np.ndarray], batch: np.ndarray) -> None:
    """Pool sums [k, S T] and counts [S T] of a batch of S starts into [k, T] / [T]."""
    sums, counts = sums_counts
    s = len(batch)
    acc.add(sums.reshape(sums.shape[0], s, -1).sum(axis=1), counts.reshape(s, -1).sum(axis=0))


def _add_flow_errors(row: RowResult, flow: FlowTruth, flat: np.ndarray, truth_flow, batch: np.ndarray) -> None:
    """Errflow sums of a batch of rollouts flat [k, S T, ny, nx, 2] (eq. 17), from the frames' FlowStats
    (or, on the ground, from the true flow at the pixels counted: `metrics.ground_flow_sums`)."""
    if isinstance(flow.lattice, M.GroundPixels):
        true, crowd, dt = truth_flow
        every, on_crowd = M.ground_flow_sums(gp=flow.lattice, predicted=flat, truth=true, dt=dt, crowd=crowd)
        _add(row.errors["errflow"], every, batch)
        if crowd is not None:
            _add(row.errors["errflow_occupied"], on_crowd, batch)
        return
    every, on_crowd, dt = truth_flow
    pairs = M.predicted_pairs(flat)  # shared by both regions
    _add(row.errors["errflow"],
         M.flow_sums_from_stats(lattice=flow.lattice, predicted=flat, stats=every, dt=dt, pairs=pairs), batch)
    if on_crowd is not None:
        _add(row.errors["errflow_occupied"],
             M.flow_sums_from_stats(lattice=flow.lattice, predicted=flat, stats=on_crowd, dt=dt, pairs=pairs), batch)


DEFAULT_HORIZON_S = 4.0  # without --horizon: 4 s, or the longest the test split allows


@dataclass(frozen=True, kw_only=True)
class EvalOptions:
    """What `eval` is asked (all result-changing: they make the stage key).

    Attributes:
        horizon_s: longest horizon (s); None: `DEFAULT_HORIZON_S`, shortened to what the test split allows.
        trials: stochastic trials; seed: base seed.
        baselines: baseline names (default: all of them); cut: boundary cells left out; stride: every stride-th start.
        noise: noise specs, each an extra robustness condition at evaluation.
        drop_frames: fractions of training frames dropped, each an extra condition (baselines refit).
        split: (train, val, test) fractions of the fields' frames in time; None: the model's own
            split (saved in model.pt), else the dataset's, else 0.6 / 0.2 / 0.2.
        dataset: the dataset evaluated on ("" for plain files): its split fractions and its scene,
            which trained models run in (the target's own walls and exits).
    """

    horizon_s: float | None = None
    trials: int = 10
    seed: int = 0
    baselines: tuple[str, ...] = DEFAULT_BASELINES
    cut: int = M.BOUNDARY_CELLS
    stride: int = 1
    noise: tuple[str, ...] = ()
    drop_frames: tuple[float, ...] = ()
    split: tuple[float, float, float] | None = None
    dataset: str = ""

    def to_params(self) -> dict[str, Any]:
        """The stage parameters (JSON-able)."""
        return {"horizon_s": self.horizon_s, "trials": self.trials, "seed": self.seed,
                "baselines": list(self.baselines), "cut": self.cut, "stride": self.stride,
                "noise": list(self.noise), "drop_frames": list(self.drop_frames),
                "split": None if self.split is None else list(self.split), "dataset": self.dataset}

    @classmethod
    def from_params(cls, p: dict[str, Any]) -> EvalOptions:
        return cls(horizon_s=None if p.get("horizon_s") is None else float(p["horizon_s"]), trials=int(p["trials"]),
                   seed=int(p["seed"]), baselines=tuple(p["baselines"]), cut=int(p["cut"]), stride=int(p["stride"]),
                   noise=tuple(p["noise"]), drop_frames=tuple(float(x) for x in p["drop_frames"]),
                   split=None if p.get("split") is None else tuple(float(x) for x in p["split"]),
                   dataset=str(p.get("dataset", "")))

    def check(self) -> EvalOptions:
        """A BadInput for any option out of range (before anything is computed)."""
        from crowdflow.evaluate.baselines import parse_baselines
        from crowdflow.evaluate.noise import parse_noise
        from crowdflow.learn.splits import split_frames

        from crowdflow.limits import check_seed, check_trials

        check_seed(self.seed)
        check_trials(self.trials)
        if self.stride < 1:
            raise BadInput(f"--stride {self.stride} must be at least 1", "e.g. --stride 1 (every start frame)")
        if self.cut < 0:
            raise BadInput(f"--boundary-cells {self.cut} must be >= 0", "the paper cuts 3")
        parse_baselines(",".join(self.baselines) or "none")
        for spec in self.noise:
            parse_noise(spec)
        for f in self.drop_frames:
            if not 0.0 <= f < 1.0:
                raise BadInput(f"--drop-frames {f:g} must be in [0, 1)", "e.g. --drop-frames 0.5")
        self.check_refits()
        if self.split is not None:
            split_frames(10, self.split)
        return self

    def check_refits(self) -> None:
        """BadInput where --drop-frames has no baseline to refit: it refits only those fitted on the training frames
        (not the models, nor persistence), and printed a robustness row of '-' with exit 0."""
        from crowdflow.evaluate.baselines import UNFITTED

        if not self.drop_frames or any(b not in UNFITTED for b in self.baselines):
            return
        named = f"--baselines '{','.join(self.baselines) or 'none'}' fits {'nothing' if self.baselines else 'none'}"
        raise BadInput(f"--drop-frames {self.drop_frames[0]:g} refits the baselines on fewer training frames, and "
                       f"{named}: it has no effect", "drop --drop-frames, or name a baseline fitted on the training "
                       "frames, e.g. --baselines 'mean-field,regression'")


# --- one evaluation run: fit, evaluate, robustness ------------------------------------------


def _span(s: slice) -> list[int]:
    return [int(s.start), int(s.stop)]


def split_for(fields: xr.Dataset, train_fields: xr.Dataset | None, fractions: tuple[float, float, float]):
    """Train and validation fields, the test frames of `fields`, and the split's description.

    Same recording: `fields` split in time. Cross-behaviour: the train / validation parts of
    `train_fields` (its own test share unused) and every frame of `fields` as the test split.
    """
    from crowdflow.learn.splits import split_frames

    n = fields.sizes[N.DIM_TIME]
    if train_fields is None:
        tr, va, te = split_frames(n, fractions)
        desc = {"kind": "time", "fractions": list(fractions), "train": _span(tr), "val": _span(va),
                "test": _span(te)}
        return [fields.isel({N.DIM_TIME: tr})], [fields.isel({N.DIM_TIME: va})], te, desc
    tr, va, _ = split_frames(train_fields.sizes[N.DIM_TIME], fractions)
    desc = {"kind": "cross", "fractions": list(fractions), "train": _span(tr), "val": _span(va),
            "test": [0, n], "train_source": str(train_fields.attrs.get(N.ATTR_SOURCE, "")),
            "test_source": str(fields.attrs.get(N.ATTR_SOURCE, ""))}
    return ([train_fields.isel({N.DIM_TIME: tr})], [train_fields.isel({N.DIM_TIME: va})], slice(0, n), desc)


@dataclass
class EvalData:
    """What one evaluation runs on.

    Attributes:
        tests: the test fields (one or more files); ids: their content hashes (or "" unknown);
            names: their file names for messages.
        train_fields, val_fields: whole files to fit on (a dataset's split of files), or
            train_fields alone (cross-behaviour: one file cut in time), or neither (each test file
            cut in time).
    """

    tests: list[xr.Dataset]
    ids: list[str] = dataclasses.field(default_factory=list)
    names: list[str] = dataclasses.field(default_factory=list)
    train_fields: list[xr.Dataset] = dataclasses.field(default_factory=list)
    val_fields: list[xr.Dataset] = dataclasses.field(default_factory=list)


def _model_records(models: Sequence[Predictor]) -> list[tuple[str, Any]]:
    out = []
    for m in models:
        ck = getattr(m, "checkpoint", None)
        rec = ck.split_record() if ck is not None and hasattr(ck, "split_record") else None
        out.append((m.name, rec))
    return out


def resolve_fractions(options: EvalOptions, data: EvalData, records: Sequence[tuple[str, Any]], say) -> tuple:
    """The time split: --split, else a model's own (for a file it was split in), else the dataset's, else 60/20/20.

    records: (model name, its `SplitRecord` or None) per model (`_model_records`).
    """
    from crowdflow.learn.splits import DEFAULT_FRACTIONS

    if options.split is not None:
        return tuple(options.split)
    for name, rec in records:
        if rec is not None and rec.kind == "time" and rec.fractions and any(rec.fitted(i) for i in data.ids if i):
            say(f"{'eval':<9}split {','.join(f'{f:g}' for f in rec.fractions)} in time: {name}'s own")
            return tuple(rec.fractions)
    if options.dataset:
        from crowdflow.datasets import load_dataset

        sp = load_dataset(options.dataset).splits
        if not sp.by_video:
            return sp.fractions()
    return DEFAULT_FRACTIONS


def plan_split(data: EvalData, fractions: tuple) -> tuple[list, list, list[slice], dict]:
    """(train fields, val fields, test slice per test file, description)."""
    if data.val_fields or (data.train_fields and len(data.train_fields) > 1):
        desc = {"kind": "files", "train": [str(d.attrs.get(N.ATTR_SOURCE, "")) for d in data.train_fields],
                "val": [str(d.attrs.get(N.ATTR_SOURCE, "")) for d in data.val_fields],
                "test": [[0, d.sizes[N.DIM_TIME]] for d in data.tests], "test_files": data.names}
        return list(data.train_fields), list(data.val_fields), [slice(0, d.sizes[N.DIM_TIME]) for d in data.tests], desc
    train, val, tests, descs = [], [], [], []
    for d in data.tests:
        tr, va, te, desc = split_for(d, data.train_fields[0] if data.train_fields else None, fractions)
        if not data.train_fields or not train:
            train += tr
            val += va
        tests.append(te)
        descs.append(desc)
    desc = dict(descs[0])
    if len(descs) > 1:
        desc["test"] = [x["test"] for x in descs]
    desc["test_files"] = data.names
    return train, val, tests, desc


def check_unseen(models: Sequence[Predictor], data: EvalData, tests: list[slice]) -> None:
    """BadInput where a model would be scored on frames it was trained or validated on."""
    from crowdflow.learn.splits import check_not_fitted, velocity_digest

    digests: dict[int, str] = {}  # the test files' velocities, hashed once, only where a record can match them

    def digest_of(k: int) -> str:
        if k not in digests:
            digests[k] = velocity_digest(data.tests[k])
        return digests[k]

    for name, rec in _model_records(models):
        by_data = rec is not None and any(p.data for p in rec.parts)
        for k, (sha, fname, te) in enumerate(zip(data.ids, data.names, tests)):
            digest = digest_of(k) if by_data else ""
            if sha or digest:
                check_not_fitted(rec, sha, (te.start, te.stop), model=name, fields=fname, data=digest)


def longest_steps(slices: list[slice], need: int) -> int:
    """The most predicted frames any test part leaves room for (from one start frame, need observed frames)."""
    return max(sl.stop - 1 - max(sl.start, need - 1) for sl in slices)


def choose_steps(horizon_s: float | None, ref: xr.Dataset, tests: list[slice], need: int, say) -> int:
    """Predicted frames: of --horizon, else of `DEFAULT_HORIZON_S` shortened to what the test split allows."""
    if horizon_s is not None:
        return horizon_steps(ref, horizon_s)
    want = horizon_steps(ref, DEFAULT_HORIZON_S)
    room = longest_steps(tests, need)
    if room < 1:  # said before as "allows 0.04 s at most", then refused as too short for that
        held = "; ".join(held_frames(sl) for sl in tests)
        n = ref.sizes[N.DIM_TIME]
        raise BadInput(f"the test split ({held}) leaves no frame to forecast after a start frame ({n} time "
                       f"step{'s' * (n != 1)} in the fields)", "pass fields of a longer recording, or a larger test "
                       "share of --split")
    steps = min(want, room)
    if steps < want:
        say(f"{'eval':<9}[yellow]the test split allows {steps / frame_rate(ref):g} s at most: "
            f"evaluating to that horizon[/]")
    return steps


def plan_runs(data: EvalData, tests: list[slice], *, steps: int, need: int, options: EvalOptions,
              flow: FlowFile | None, say) -> list[dict[str, Any]]:
    """`evaluate_predictors` arguments per test file (files too short for the horizon left out)."""
    runs = []
    for d, te, name in zip(data.tests, tests, data.names):
        if longest_steps([te], need) < steps and len(data.tests) > 1:
            say(f"{'eval':<9}[yellow]{name} is too short for {steps} frames: left out[/]")
            continue
        starts = start_frames(te, steps, n_input_frames=need, stride=options.stride)
        check_finite(d, name, first=int(starts[0]) - need + 1, last=int(starts[-1]) + steps)
        truth = FlowTruth.open(flow, d, cut=options.cut) if flow is not None and len(data.tests) == 1 else None
        if truth is not None:
            check_flow_covers(truth, d, starts, steps, say)
        runs.append(dict(fields=d, starts=starts, steps=steps, trials=options.trials, seed=options.seed,
                         cut=options.cut, flow=truth))
    return runs


def check_flow_covers(truth: FlowTruth, fields: xr.Dataset, starts: np.ndarray, steps: int, say) -> None:
    """BadInput where the flow holds none of the frames the forecasts are scored at (Errflow was left out while
    the table's header promised it); a line saying how many it holds where it holds some."""
    frames = fields[N.COORD_FRAME].values if N.COORD_FRAME in fields.coords else np.arange(fields.sizes[N.DIM_TIME])
    scored = np.unique(frames[np.clip((np.asarray(starts)[:, None] + np.arange(1, steps + 1)).ravel(), 0,
                                      len(frames) - 1)])
    held = np.array([int(f) in truth.index for f in scored])
    have = np.array(sorted(truth.index))
    if not held.any():
        raise BadInput(f"the flow {truth.flow.path.name} holds frames {have[0]}..{have[-1]}; the forecasts are scored "
                       f"at frames {scored[0]}..{scored[-1]}, none of them in it",
                       "pass the flow.h5 of the fields' whole video (the one `crowdflow grid` read), or drop --flow")
    if not held.all():
        say(f"{'eval':<9}[yellow]Errflow over {int(held.sum())} of the {len(scored)} forecast frames: the flow "
            f"{truth.flow.path.name} holds frames {have[0]}..{have[-1]}[/]")


FINITE_VARIABLES = (N.VAR_U, N.VAR_V, N.VAR_MASS)


def check_finite(fields: xr.Dataset, name: str, *, first: int, last: int) -> None:
    """BadInput naming the first non-finite value among frames first..last (inclusive) of the fields.

    Those are the frames eval predicts from (each start and the frames before it a predictor reads)
    and scores against: a NaN there would make every predictor, the persistence baseline first,
    look as if it diverged.
    """
    first, last = max(first, 0), min(last, fields.sizes[N.DIM_TIME] - 1)
    for var in FINITE_VARIABLES:
        if var not in fields.data_vars:
            continue
        a = np.asarray(fields[var].values[first:last + 1])
        bad = ~np.isfinite(a).reshape(len(a), -1).all(axis=1)
        if bad.any():
            check_cells_ever_finite(fields, name, (var,))
            k = first + int(np.argmax(bad))
            t = float(fields[N.DIM_TIME].values[k])
            what = "NaN" if np.isnan(a[k - first]).any() else "infinite"
            frame = int(fields[N.COORD_FRAME].values[k]) if N.COORD_FRAME in fields.coords else k
            raise BadInput(f"{name}: variable {var} is {what} at time {t:g} s (frame {frame}), a frame eval "
                           "predicts from or scores against",
                           "fill or drop those frames (for crowdflow's fields: grid the flow again without "
                           "--allow-missing), or pass a --split whose test part leaves them out")


def run_evaluation(*, fields: xr.Dataset | list[xr.Dataset] | EvalData, options: EvalOptions,
                   models: Sequence[Predictor] = (), train_fields: xr.Dataset | None = None,
                   flow: FlowFile | None = None, source: dict[str, Any] | None = None, report=None,
                   store=None, scorers: Sequence[Any] = (), before_fits=None, workers: int = 1,
                   scene: str | Path | None = None) -> dict[str, Any]:
    """Fit the baselines, evaluate them and the (trained) models, add the robustness conditions.

    Args:
        fields: the test fields, several test files, or an `EvalData` (with its train / val files).
        train_fields: cross-behaviour (fit on this file's train part; test on every frame of fields).
        store: a cache Store for the fitted baselines (found again by a later eval), or None.
        scorers: extra scores of the clean rollouts (see `evaluate_predictors`); each one's
            `section()` goes into the report under its `key`.
        before_fits: called before the baselines are fitted; with it the models are rolled out and scored
            first, so a pipeline's background fits of the baselines (`crowdflow.stages.prefetch`) finish
            beside them (the report is the same).
        workers: threads the batched rollouts may use (the models' beside the fits run on one).
        scene: the test fields' own scene for the trained models (`eval --scene`: a dataset's name, a .wkt file in
            metres, or none), in place of the dataset's (`options.dataset`) or the one each was trained in.

    Returns:
        the report dict (see `build_report`); errors are pooled over every test file.
    """
    from crowdflow.evaluate.baselines import make_baseline
    from crowdflow.evaluate.noise import drop_frames

    say = report or (lambda line: None)
    data = _complete(fields if isinstance(fields, EvalData) else EvalData(
        tests=list(fields) if isinstance(fields, (list, tuple)) else [fields],
        train_fields=[train_fields] if train_fields is not None else []))
    train, val, tests, split = plan_split(data, resolve_fractions(options, data, _model_records(models), say))
    check_unseen(models, data, tests)
    baselines = [make_baseline(n) for n in options.baselines]
    if not models and not baselines:
        raise BadInput("nothing to evaluate: no model and no baseline", "pass --model or --baselines")
    predictors = [*models, *baselines]
    need = max(max(p.n_input_frames for p in predictors), 1)
    ref = data.tests[0]
    steps = choose_steps(options.horizon_s, ref, tests, need, say)
    runs = plan_runs(data, tests, steps=steps, need=need, options=options, flow=flow, say=say)  # checks first
    n_starts = sum(len(kw["starts"]) for kw in runs)

    def evaluate(preds, **extra):
        extra.setdefault("workers", workers)
        out = None
        for kw in runs:
            for p in preds:
                scene_for(p, kw["fields"], options.dataset, scene=scene)
            got = evaluate_predictors(preds, **kw, **extra)
            out = got if out is None else [merge_rows(a, b) for a, b in zip(out, got)]
        return out

    def announce(preds) -> None:
        say(f"{'eval':<9}{len(preds)} predictors x {n_starts} start frames x {steps} "
            f"frames ({steps / frame_rate(ref):g} s)" + (f" on {len(runs)} test files" if len(runs) > 1 else ""))

    if before_fits is not None and models and baselines:  # the models first, while the baselines' fits finish
        alike = [options.trials if p.stochastic else 1 for p in predictors]  # batched as in one pass
        announce(models)
        rows = evaluate(models, scorers=scorers, batch_trials=alike, workers=1)
        before_fits()
        fit_s = fit_predictors(baselines, train, val, report=say, store=store)
        announce(baselines)
        rows += evaluate(baselines, scorers=scorers, again=True, batch_trials=alike)
    else:
        fit_s = fit_predictors(baselines, train, val, report=say, store=store)
        announce(predictors)
        rows = evaluate(predictors, scorers=scorers)
    for r in rows:
        r.fit_s = fit_s.get(r.name, 0.0)
    starts = np.concatenate([kw["starts"] for kw in runs])
    out = build_report(rows, fields=ref, steps=steps, starts=starts, trials=options.trials, cut=options.cut,
                       split=split, source=source or {}, px_per_m=dataset_scale(options.dataset))
    for sc in scorers:
        out[sc.key] = sc.section()
    for spec in options.noise:
        noisy = evaluate(predictors, noise=spec, progress_label=f"noise {spec}")
        out["robustness"].append(robustness_entry(f"noise {spec}", noisy, out))
    for frac in options.drop_frames:
        refit = [make_baseline(n) for n in options.baselines]
        fit_predictors(refit, [drop_frames(d, frac, seed=options.seed) for d in train], val, store=store)
        dropped = evaluate(refit, progress_label=f"drop {frac:g}")
        out["robustness"].append(robustness_entry(f"drop-frames {frac:g} (training)", dropped, out))
    return out


def _complete(data: EvalData) -> EvalData:
    """The data with its ids and names filled in where not given ("" ids: unknown)."""
    data.ids = data.ids or [""] * len(data.tests)
    data.names = data.names or [str(d.attrs.get(N.ATTR_SOURCE, f"test {k}")) for k, d in enumerate(data.tests)]
    return data


def fit_ahead(data: EvalData, options: EvalOptions, records: Sequence[tuple[str, Any]], *,
              store) -> list[tuple[str, bool, float]]:
    """Fit the cacheable baselines into the store as `run_evaluation` will fit them, before it runs.

    The same split (`resolve_fractions` of the models' split records, which may be the records the
    models will have) and the same training sets (the drop-frames conditions' too) give the same
    fit keys, so `run_evaluation` later finds every fit (`crowdflow.evaluate.fitted`); a wrong guess
    of a record only costs a fit it does itself. Returns (baseline, found in the store, seconds) per fit.
    """
    from crowdflow.evaluate.baselines import make_baseline
    from crowdflow.evaluate.fitted import cacheable, fit_cached
    from crowdflow.evaluate.noise import drop_frames

    data = _complete(data)
    train, val, _, _ = plan_split(data, resolve_fractions(options, data, records, lambda line: None))
    sets = [train] + [[drop_frames(d, frac, seed=options.seed) for d in train] for frac in options.drop_frames]
    done = []
    for part in sets:
        for name in options.baselines:
            p = make_baseline(name)
            if cacheable(p):
                t0 = time.perf_counter()
                found = fit_cached(p, part, val, store=store)
                done.append((name, found, time.perf_counter() - t0))
    return done


def dataset_scale(name: str) -> float | None:
    """px per m of the videos a dataset's scenes are rendered at (None: no dataset or uncalibrated)."""
    if not name:
        return None
    from crowdflow.datasets import load_dataset

    ds = load_dataset(name)
    ppm = ds.synth.get("px_per_m", ds.px_per_m) if ds.kind == "trajectories" else ds.px_per_m
    return float(ppm) if ppm else None


def merge_rows(a: RowResult, b: RowResult) -> RowResult:
    """One predictor's errors pooled over two test files."""
    for m, acc in a.errors.items():
        acc.add(b.errors[m].sums, b.errors[m].counts)
    a.predict_s += b.predict_s
    a.predicted_s += b.predicted_s
    return a


def scene_for(p: Predictor, fields: xr.Dataset, dataset: str, *, scene: str | Path | None = None) -> None:
    """Give a trained model the target's own scene: the one given (`scene`, with the model's own body forces,
    as `predict --scene`), else the dataset's walls and exits on these fields."""
    if not hasattr(p, "scene_spec") or not (dataset or scene is not None):
        return
    from crowdflow.learn.scene import dataset_scene, named_scene, trained_forces

    if scene is not None:
        p.scene_spec = named_scene(str(scene), fields, trained=trained_forces(p.checkpoint), where="the test fields")
        return
    p.scene_spec = dataset_scene(dataset, fields, where="the test fields")

