"""Training CrowdMPM on observed fields (supp. 1.1, 1.6, 3).

Loss: the mean squared error between predicted and observed grid velocities over the observed
frames of each clip and the interior cells Errvel is scored on (BOUNDARY_CELLS left out; divided by
velocity_scale^2, so it is dimensionless); missing frames drop out. Adam with lr = lr0 0.9^(epoch / 50) (LambdaLR), batches of 4 clips. The default schedule
has three stages (docs/METHOD.md "Learning"): the deterministic terms (eps, k, alpha) first, then the
CVAE on the residual they leave (one frame ahead of each observed frame, the simulator fixed),
then everything jointly. Validation each epoch on the validation fields; the best epoch's
weights are kept. Deterministic for a seed (clip order, sampling jitter, latent draws).

The clips of a batch (and the validation clips) run side by side in one engine call
(`crowdflow.learn.batch`): the same loss of the same clips, one P2G / G2P / network call per
step for all of them. With `patience`, a stage ends once its validation loss has not improved
for that many epochs (the last stage ends training); `time_budget_s` bounds the wall time, the output
map's fit after the epochs included; the last epoch's record says why training stopped.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from crowdflow.errors import BadInput, NumericalError
from crowdflow.learn import distributed
from crowdflow.learn.checkpoint import Checkpoint, load_weights, save_checkpoint
from crowdflow.learn.closure import ClosureConfig
from crowdflow.learn.batch import Item, batch_errors
from crowdflow.learn.desired import start_speeds
from crowdflow.learn.data import Clip, FieldSeries, clips_of, mean_speed, observed_mean, velocity_scale
from crowdflow.learn.model import GOAL_LR, CrowdMPM, DataScales, observe, rollout
from crowdflow.learn.assimilate import ASSIMILATION_KEY, Assimilation, estimate_state, estimate_states
from crowdflow.learn.sampling import sample_entries
from crowdflow.learn.variants import Variant
from crowdflow.mpm.params import GOAL
from crowdflow.mpm.scene import Scene
from crowdflow.mpm.state import ParticleState

STAGE_DETERMINISTIC = "deterministic"
STAGE_RESIDUAL = "residual"
STAGE_JOINT = "joint"
VAL_CLIPS = 6
BOUNDARY_CELLS = 3
MIN_IMPROVEMENT = 1e-3  # early stopping: a validation loss this share below the stage's best counts as better
PEOPLE_SHARE = 0.5  # of --time-budget for the people's epochs where the closure network's rollouts and fits follow
LINEAR_SHARE = 0.9  # ... where the linear output map alone does (its validation rollouts take the rest)


@dataclass(kw_only=True)
class TrainOptions:
    """Attributes:
        epochs: number of epochs.
        seed: random seed.
        radius: particle radius (space units of the fields).
        clip_s: training clip length (s); None = the variant's.
        clips_per_epoch: clips per epoch; None = the variant's.
        val_horizon_s: validation rollout length (s); None = clip_s.
        device: cpu or cuda.
        threads: torch CPU threads (1: the step is many small ops; on a loaded 2-core machine 2 threads
            made the continuous convolution ~80x slower).
        dataset: a name for the checkpoint.
        walkable: optional shapely polygon for the scene (walls); superseded by `scene`.
        scene: the dataset's scene (crowdflow.io.geometry.SceneGeometry: walls, exits, body force) in
            the fields' units, or None (no walls, no body force); kept in the checkpoint.
        sample_threshold: occupied-cell threshold of the sampling (None: sampling.default_threshold).
        entries: people entering the view during a clip join where the observed field shows them.
        patience: epochs without a better validation loss after which a stage ends (a staged variant
            goes on to its next stage, the last stage stops training); None: every epoch is run.
        time_budget_s: the wall time of the whole training, the output map's fit included: the people's epochs
            stop after the one that would not leave time for another within their share (`people_budget`), the
            output map's rollouts and fits then fit in what is left (`crowdflow.learn.predict.fit_correction`).
        assimilation: how a clip's start state is estimated from the frames before it (the window
            and gain `predict` and `eval` then use: kept in the checkpoint).
        correction_horizon_s: after training, the start innovation's factors are fitted on the
            validation fields up to this horizon (`crowdflow.learn.correction`); None: no correction.
        closure: with a correction, also try the closure network (`crowdflow.learn.closure`) fitted on
            rollouts from the training fields; None: the linear correction only.
        one_video: the training and validation frames are one video's (a time split of one file): the
            output map may pull the forecast towards the training frames' mean velocity, the scene's own
            mean flow (`crowdflow.learn.correction`), where validation says it helps.
    """

    epochs: int = 10
    patience: int | None = None
    time_budget_s: float | None = None
    seed: int = 0
    radius: float = 10.0
    clip_s: float | None = None
    clips_per_epoch: int | None = None
    val_horizon_s: float | None = None
    device: str = "cpu"
    threads: int = 1
    dataset: str = ""
    walkable: object = None
    scene: object = None
    sample_threshold: float | None = None
    entries: bool = True
    assimilation: Assimilation = field(default_factory=Assimilation)
    correction_horizon_s: float | None = None
    closure: ClosureConfig | None = None
    one_video: bool = False
    extra: dict = field(default_factory=dict)


def stage_of(epoch: int, epochs: int, variant: Variant) -> str:
    """Which stage epoch `epoch` (0-based) is in under the variant's schedule."""
    if not variant.residual:
        return STAGE_DETERMINISTIC
    shares = np.asarray(variant.train.stages, dtype=float)
    ends = np.cumsum(shares / shares.sum()) * epochs
    if epoch < ends[0]:
        return STAGE_DETERMINISTIC
    return STAGE_RESIDUAL if epoch < ends[1] else STAGE_JOINT


def stage_names(variant: Variant) -> list[str]:
    """The variant's stages in order."""
    return [STAGE_DETERMINISTIC, STAGE_RESIDUAL, STAGE_JOINT] if variant.residual else [STAGE_DETERMINISTIC]


class EarlyStop:
    """Early stopping with patience per stage, and a time budget; says why training stopped.

    An epoch counts as better where its validation loss is MIN_IMPROVEMENT (relative) below the
    stage's best so far. `stage(scheduled)` is the stage an epoch runs: the schedule's (`stage_of`), or a later one where
    the scheduled stage ran out of patience. `update` takes the epoch's validation loss and seconds
    and returns the reason training stops after it ('' while it goes on); `done` then holds.
    """

    def __init__(self, stages: list[str], patience: int | None, budget_s: float | None) -> None:
        if patience is not None and patience < 1:
            raise BadInput(f"--patience {patience} must be >= 1")
        if budget_s is not None and not budget_s > 0:
            raise BadInput(f"--time-budget {budget_s} s must be > 0")
        self.stages, self.patience, self.budget_s = stages, patience, budget_s
        self.forced = 0
        self.best = math.inf
        self.waited = 0
        self.nudged = False  # a waited epoch lowered the loss, by less than MIN_IMPROVEMENT
        self.elapsed = 0.0
        self.done = False
        self.current = stages[0]

    def stage(self, scheduled: str) -> str:
        k = max(self.stages.index(scheduled), self.forced)
        if self.stages[k] != self.current:
            self.current, self.best, self.waited = self.stages[k], math.inf, 0
        return self.current

    def update(self, stage: str, val_loss: float, seconds: float, *, last_epoch: bool) -> str:
        self.elapsed += seconds
        if math.isfinite(val_loss) and val_loss < self.best * (1.0 - MIN_IMPROVEMENT):
            self.best, self.waited, self.nudged = val_loss, 0, False
        else:
            self.waited += 1
            self.nudged = self.nudged or (math.isfinite(val_loss) and val_loss < self.best)
        reason = ""
        k = self.stages.index(stage)
        if self.patience is not None and self.waited >= self.patience:
            if k + 1 < len(self.stages):
                self.forced = k + 1
                return f"{stage}: {self.no_better()}: on to {self.stages[k + 1]}"
            reason = f"stopped: {self.no_better()}"
        elif self.budget_s is not None and self.elapsed + seconds > self.budget_s:
            reason = f"stopped: the time budget ({self.budget_s:g} s) leaves no time for another epoch"
        elif last_epoch:
            reason = "stopped: the last epoch (--epochs)"
        self.done = bool(reason)
        return reason


    def no_better(self) -> str:
        """Why the patience ran out: no lower validation loss, or only lower by less than MIN_IMPROVEMENT."""
        if self.nudged:
            return f"validation loss improved by less than {100 * MIN_IMPROVEMENT:g} % in {self.patience} epochs"
        return f"no better validation loss in {self.patience} epochs"


def people_budget(opts: TrainOptions, train_series: list[FieldSeries], val_series: list[FieldSeries]) -> float | None:
    """The wall time (s) of the people's epochs: `PEOPLE_SHARE` of the time budget where the closure network's
    rollouts and fits follow them, `LINEAR_SHARE` where the linear output map alone does, all of it without one."""
    budget = opts.time_budget_s
    if budget is None or not opts.correction_horizon_s or not val_series:
        return budget
    if not budget > 0:
        raise BadInput(f"--time-budget {budget} s must be > 0")
    from crowdflow.learn.predict import closure_applies

    fits_closure = closure_applies([s.fields for s in val_series], [s.fields for s in train_series], opts.closure)
    return (PEOPLE_SHARE if fits_closure else LINEAR_SHARE) * budget


def _seconds(s: float) -> str:
    return f"{s:.0f} s" if s >= 10 else f"{s:.2g} s"


def clip_seed(seed: int, epoch: int, index: int) -> int:
    return (seed * 1_000_003 + epoch * 10_007 + index) % (2**31 - 1)


def scene_for(s: FieldSeries, walkable=None, device: str = "cpu", spec=None) -> Scene:
    """The engine scene of a series: the dataset's (spec), else walls of `walkable` alone."""
    if spec is not None:
        from crowdflow.learn.scene import build_scene
        return build_scene(spec, s.grid, device=device)
    return Scene.build(s.grid, walkable=walkable, device=device)


def walkable_of(opts: TrainOptions):
    """Where people may be sampled: the scene's walkable area, else opts.walkable."""
    return opts.scene.walkable_area() if opts.scene is not None else opts.walkable


def resolve_device(name: str) -> torch.device:
    """`cpu` or `cuda` (BadInput where CUDA is asked for and absent)."""
    if name not in ("cpu", "cuda"):
        raise BadInput(f"--device {name}", "use cpu or cuda")
    if name == "cuda" and not torch.cuda.is_available():
        raise BadInput("--device cuda: this machine has no CUDA device (or torch was built without CUDA)",
                       "use --device cpu")
    return torch.device(name)


def generator(seed: int, device: torch.device) -> torch.Generator:
    return torch.Generator(device=device).manual_seed(seed)


def start_people(model: CrowdMPM, s: FieldSeries, scene: Scene, index: int, *, opts: TrainOptions, seed: int):
    """People at observed frame `index`, estimated from the frames before it as `predict` does."""
    a = opts.assimilation
    return estimate_state(model, s.fields, scene, end_frame=index, k=a.k, gain=a.gain,
                          final_iterations=a.final_iterations, fill=a.fill, radius=opts.radius,
                          threshold=opts.sample_threshold, seed=seed,
                          ref_mass=s.ref_mass, velocity=s.velocity, valid=s.valid.numpy(),
                          settle_iterations=a.settle)


START_CHUNK = 32  # clips whose start states are estimated together (`starts_people`)


def starts_people(model: CrowdMPM, series: list[FieldSeries], scenes: list[Scene], clips: list[Clip], *,
                  opts: TrainOptions, seeds: list[int]) -> list[ParticleState]:
    """`start_people` of every clip (clip k seeded seeds[k]), the windows of one series' clips estimated
    together on copies of its scene (`crowdflow.learn.assimilate.estimate_states`: each clip's people
    those `start_people` gives it alone, to float rounding, from far fewer engine calls)."""
    a = opts.assimilation
    out: list[ParticleState | None] = [None] * len(clips)
    by_series: dict[int, list[int]] = {}
    for k, c in enumerate(clips):
        by_series.setdefault(c.series, []).append(k)
    for i, every in by_series.items():
        s = series[i]
        for first in range(0, len(every), START_CHUNK):  # copies at once: memory bounded however many clips
            ks = every[first:first + START_CHUNK]
            states = estimate_states(model, s.fields, scenes[i], end_frames=[clips[k].start for k in ks],
                                     seeds=[seeds[k] for k in ks], ref_masses=[s.ref_mass] * len(ks), k=a.k,
                                     gain=a.gain, final_iterations=a.final_iterations, fill=a.fill, radius=opts.radius,
                                     threshold=opts.sample_threshold, settle_iterations=a.settle,
                                     velocity=s.velocity, valid=s.valid.numpy())
            for k, state in zip(ks, states):
                out[k] = state
    return out


def resume_optimiser(optimiser: torch.optim.Optimizer, scheduler, last: dict) -> None:
    """Adam's state and the learning-rate schedule of a checkpoint's last epoch. A state saved before
    the goal parameters had their own group restarts Adam's moments but keeps the schedule's epoch."""
    if len(last["optimiser"]["param_groups"]) == len(optimiser.param_groups):
        optimiser.load_state_dict(last["optimiser"])
        scheduler.load_state_dict(last["scheduler"])
        return
    scheduler.last_epoch = int(last["scheduler"]["last_epoch"])
    for group, base, f in zip(optimiser.param_groups, scheduler.base_lrs, scheduler.lr_lambdas):
        group["lr"] = base * f(scheduler.last_epoch)


def model_device(model: CrowdMPM) -> torch.device:
    p = next(model.parameters(), None)
    return p.device if p is not None else torch.device("cpu")


class DeterministicCache:
    """Values that depend only on the deterministic parameters (eps, k, alpha) and a key, e.g. estimated
    start states (`estimate_state` runs the deterministic model) and residual targets.

    Valid while those parameters are unchanged: every `get` compares them with the ones the stored values
    were made with and empties the cache when they moved (an optimiser step on them). The CVAE's
    parameters are not part of it: during the residual stage the deterministic ones are frozen, so a clip
    start's target is estimated once for the whole stage, and the validation's start states once for the
    residual stage and the epoch before it.
    """

    def __init__(self) -> None:
        self.values: dict = {}
        self.params: list[torch.Tensor] | None = None

    def valid_for(self, model: CrowdMPM) -> None:
        now = [p.detach() for p in model.deterministic_parameters()]
        if self.params is None or len(now) != len(self.params) or not all(
                torch.equal(a, b) for a, b in zip(now, self.params)):
            self.values.clear()
            self.params = [p.clone() for p in now]

    def get(self, model: CrowdMPM, key, make: Callable[[], object]):
        """The value stored under key for the model's current deterministic parameters, else make()."""
        self.valid_for(model)
        if key not in self.values:
            self.values[key] = make()
        return self.values[key]

    def get_many(self, model: CrowdMPM, keys: list, make: Callable[[list[int]], list]) -> list:
        """The values under keys, those not stored made at once: make(positions in keys) -> their values."""
        self.valid_for(model)
        todo = [k for k, key in enumerate(keys) if key not in self.values]
        if todo:
            for k, value in zip(todo, make(todo)):
                self.values[keys[k]] = value
        return [self.values[key] for key in keys]


def entries_of(s: FieldSeries, clip: Clip, *, opts: TrainOptions, seed: int):
    """The rollout's entry callback: people the observed frame clip.frames[k] shows arriving."""
    def entries(k: int, model_mass: torch.Tensor):
        frame = clip.frames[k]
        if not bool(s.valid[frame]):
            return None
        return sample_entries(s.fields, frame, model_mass.cpu().numpy(), radius=opts.radius, seed=seed,
                              threshold=opts.sample_threshold, ref_mass=s.ref_mass, walkable=walkable_of(opts))
    return entries


def interior(d2: torch.Tensor) -> torch.Tensor:
    """[T, ny, nx] errors without the BOUNDARY_CELLS outermost cells, the cells Errvel is scored on (where the
    grid is large enough), so the loss and the validation Errvel ask for the same field."""
    c = BOUNDARY_CELLS if min(d2.shape[1:]) > 2 * BOUNDARY_CELLS else 0
    return d2[:, c:d2.shape[1] - c, c:d2.shape[2] - c]


def interior_mean(d2: torch.Tensor, seen: torch.Tensor | None) -> torch.Tensor:
    """The mean of [T, ny, nx] errors over the interior cells a pixel of the camera reaches (`FieldSeries.seen`;
    None: all of them), as eval's Errvel counts them: a tilted camera's unseen cells hold zeros, and a forecast of
    the crowd walking on into them was penalised as if it should stop at the view's edge."""
    inner = interior(d2)
    if seen is None:
        return inner.mean()
    w = interior(seen.to(device=d2.device, dtype=d2.dtype)[None].expand(d2.shape[0], -1, -1))
    return (inner * w).sum() / w.sum().clamp_min(1.0)


def clip_loss(model: CrowdMPM, s: FieldSeries, scene: Scene, clip: Clip, *, opts: TrainOptions, seed: int,
              residual: bool) -> tuple[torch.Tensor, int]:
    """Mean squared velocity error over the clip's observed frames (dimensionless) and their count."""
    state = start_people(model, s, scene, clip.start, opts=opts, seed=seed)
    if state.n == 0:
        return torch.zeros(()), 0
    times = s.time[list(clip.frames)]
    gen = generator(seed, state.x.device)
    with model.speeds(s.grid, start_speeds(model.variant, s.fields, [clip.start])):
        out = rollout(model, state, scene, times, residual=residual, generator=gen,
                      entries=entries_of(s, clip, opts=opts, seed=seed) if opts.entries else None)
    keep = s.valid[list(clip.frames)]
    if not bool(keep.any()):
        return torch.zeros(()), 0
    target = s.velocity[list(clip.frames)].to(out.velocity.device)
    err = ((out.velocity - target) ** 2).sum(-1)[keep.to(out.velocity.device)]  # [T_kept, ny, nx]
    loss = interior_mean(err, s.seen) / model.scales.velocity_scale**2
    if not torch.isfinite(loss):
        raise NumericalError(f"training loss is not finite on clip {s.label}:{clip.start} ({state.n} people)",
                             "lower the learning rate or check the fields' units")
    return loss, int(keep.sum())


def batch_loss(model: CrowdMPM, series: list[FieldSeries], scenes: list[Scene], clips: list[Clip], *,
               opts: TrainOptions, seeds: list[int], residual: bool) -> tuple[torch.Tensor, int]:
    """The sum of `clip_loss` over the clips and how many count, from batched engine runs
    (`crowdflow.learn.batch`: the clips side by side in one run, the same loss of the same clips)."""
    states = starts_people(model, series, scenes, clips, opts=opts, seeds=seeds)
    items = [Item(series[c.series], c, state, entries_of(series[c.series], c, opts=opts, seed=sd) if opts.entries
                  else None) for c, sd, state in zip(clips, seeds, states)]
    dev = model_device(model)
    errs = batch_errors(model, items, [scenes[c.series] for c in clips], residual=residual,
                        generator=lambda k: generator(seeds[k], dev))
    total, count = torch.zeros((), device=dev), 0
    for err, it in zip(errs, items):
        if err is None:
            continue
        loss = interior_mean(err, it.series.seen) / model.scales.velocity_scale**2
        if not torch.isfinite(loss):
            raise NumericalError(f"training loss is not finite on clip {it.series.label}:{it.clip.start} "
                                 f"({it.state.n} people)", "lower the learning rate or check the fields' units")
        total, count = total + loss, count + 1
    return total, count


def errvel(model: CrowdMPM, series: list[FieldSeries], scenes: list[Scene], clips: list[Clip], *,
           opts: TrainOptions, cache: DeterministicCache | None = None) -> tuple[float, float]:
    """Validation: (loss, Errvel) over fixed clips; Errvel = mean |v - v^|^2 over interior nodes (data units^2).

    cache: keeps the clips' start states while the deterministic parameters do not change.
    """
    if not clips:
        return float("nan"), float("nan")
    losses, errs = [], []
    dev = model_device(model)
    cache = cache or DeterministicCache()
    with torch.no_grad():
        seeds = [clip_seed(opts.seed, -1, k) for k in range(len(clips))]
        keys = [("val", c.series, c.start, seed) for c, seed in zip(clips, seeds)]
        states = cache.get_many(model, keys, lambda todo: starts_people(
            model, series, scenes, [clips[k] for k in todo], opts=opts, seeds=[seeds[k] for k in todo]))
        items = [Item(series[c.series], c, state) for c, state in zip(clips, states)]
        all_d2 = batch_errors(model, items, [scenes[c.series] for c in clips], residual=True,
                              generator=lambda k: generator(k, dev))
        for d2, it in zip(all_d2, items):
            if d2 is None:
                continue
            mean = float(interior_mean(d2, it.series.seen))
            losses.append(mean / model.scales.velocity_scale**2)
            errs.append(mean)
    return float(np.mean(losses)) if losses else float("nan"), float(np.mean(errs)) if errs else float("nan")


def validation_clips(series: list[FieldSeries], length: int) -> list[Clip]:
    """Up to VAL_CLIPS clips spread evenly over the validation fields (fixed: the same every epoch)."""
    every = clips_of(series, length)
    full = [c for c in every if len(c.frames) == length] or every
    if len(full) <= VAL_CLIPS:
        return full
    idx = np.linspace(0, len(full) - 1, VAL_CLIPS).round().astype(int)
    return [full[i] for i in idx]


def residual_targets(model: CrowdMPM, series: list[FieldSeries], scenes: list[Scene], clips: list[Clip], *,
                     opts: TrainOptions, epoch: int, cache: DeterministicCache | None = None):
    """One-frame residuals of the deterministic model: (v_obs, mass_obs, residual) per clip start.

    residual = (v_obs(t + 1) - v_model(t + 1)) / velocity_scale * (frame_dt / interval): the
    dimensionless velocity change per training frame interval; the condition is the model's field at t.
    A target depends on the deterministic parameters, the clip start and its sampling seed alone (one
    seed per clip start, not per epoch): `cache` keeps it for the epochs those parameters stay frozen.
    `epoch` is kept for callers; the targets do not depend on it.
    """
    cache = cache or DeterministicCache()
    clips = [c for c in clips if bool(series[c.series].valid[c.frames[0]])]
    seeds = [clip_seed(opts.seed, -2, c.start + 1_000 * c.series) for c in clips]
    keys = [("residual", c.series, c.start, seed) for c, seed in zip(clips, seeds)]

    def make(todo: list[int]) -> list:
        chosen = [clips[k] for k in todo]
        with torch.no_grad():
            states = starts_people(model, series, scenes, chosen, opts=opts, seeds=[seeds[k] for k in todo])
        return [residual_target(model, series[c.series], scenes[c.series], c, state)
                for c, state in zip(chosen, states)]
    return [t for t in cache.get_many(model, keys, make) if t is not None]


def residual_target(model: CrowdMPM, s: FieldSeries, scene: Scene, clip: Clip, state: ParticleState):
    """(v0, m0, residual) of one clip start from its people `state` (see `residual_targets`), None where
    the start shows nobody."""
    vs = model.scales.velocity_scale
    nxt = clip.frames[0]
    if state.n == 0:
        return None
    with torch.no_grad():
        v0, m0 = observe(state, s.grid)
        with model.speeds(s.grid, start_speeds(model.variant, s.fields, [clip.start])):
            pred = rollout(model, state, scene, s.time[[nxt]], residual=False)
    interval = float(s.time[nxt] - s.time[clip.start])
    res = (s.velocity[nxt].to(v0.device) - pred.velocity[0]) / vs * (model.scales.frame_dt / interval)
    res = torch.where((m0 > 1e-6).unsqueeze(-1), res, torch.zeros_like(res))
    return v0, m0, res


def cvae_step(model: CrowdMPM, batch, optimiser, *, seed: int) -> float:
    """One optimiser step of the CVAE on a batch of residual targets: recon + kl_weight KL."""
    v = torch.stack([b[0] for b in batch])
    m = torch.stack([b[1] for b in batch])
    x = torch.stack([b[2] for b in batch])
    out = model.cvae(x, v, m, velocity_scale=model.scales.velocity_scale,
                     generator=generator(seed, x.device))
    occ = (m > 1e-6).to(x.dtype)
    recon = (((out.recon - x) ** 2).sum(-1) * occ).sum() / occ.sum().clamp(min=1.0)
    loss = recon + model.variant.cvae.kl_weight * out.kl(occ)
    optimiser.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), model.variant.train.grad_clip)
    optimiser.step()
    return float(loss.detach())


ProgressFn = Callable[[int, int, str, float], None]


def make_checkpoint(model: CrowdMPM, grid, opts: TrainOptions) -> Checkpoint:
    speed = None if model.desired_speed is None else model.desired_speed[1].reshape(grid.ny, grid.nx).tolist()
    return Checkpoint(variant=model.variant, scales=model.scales, grid=grid, dataset=opts.dataset, scene=opts.scene,
                      desired_speed=speed,
                      weights={k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
                      train_params={"epochs": opts.epochs, "seed": opts.seed, "radius": opts.radius,
                                    "clip_s": opts.clip_s, "sample_threshold": opts.sample_threshold,
                                    ASSIMILATION_KEY: opts.assimilation.to_params(), **opts.extra})


def train(variant: Variant, train_series: list[FieldSeries], val_series: list[FieldSeries], *,
          opts: TrainOptions, out_path=None, resume: Checkpoint | None = None,
          on_clip: ProgressFn | None = None, on_epoch: Callable[[dict], None] | None = None,
          on_note: Callable[[str], None] | None = None,
          on_work: Callable[[str, int, int, str], None] | None = None) -> Checkpoint:
    """Train a variant; returns the checkpoint (best weights + last state), also saved to out_path each epoch.

    Args:
        variant: the model variant.
        train_series, val_series: training and validation fields (same grid).
        opts: training options.
        out_path: where to save the checkpoint after every epoch (None: not saved).
        resume: continue from this checkpoint's last epoch.
        on_clip: progress callback (done, total, stage, loss).
        on_epoch: called with each epoch's record; on_note: with a line on the correction's fit; on_work: with
            (what, done, total, unit) as the output map's rollouts and fit go (a progress bar).
    """
    started = time.perf_counter()
    if not train_series:
        raise BadInput("no training fields", "pass --fields or --dataset")
    grid = train_series[0].grid
    from crowdflow.learn.checkpoint import same_grid
    for s in train_series + val_series:
        if not same_grid(s.grid, grid):
            raise BadInput(f"fields {s.label} are on another grid than {train_series[0].label}",
                           "grid every video of a dataset with the same --dx and region")
    device = resolve_device(opts.device)
    torch.manual_seed(opts.seed)
    torch.set_num_threads(opts.threads)
    frame_dt = train_series[0].frame_dt
    clip_s = opts.clip_s or variant.train.clip_s
    length = max(1, int(round(clip_s / frame_dt)))
    longest = max(int(s.valid.numel()) for s in train_series) - 1  # frames after a clip's start frame
    if opts.clip_s and length > longest:  # every clip was cut at its series' end: what ran was not the clip asked
        kept = resume is not None and resume.train_params.get("clip_s") == opts.clip_s
        what = f"the resumed model's clip of {clip_s:g} s" if kept else f"--clip {clip_s:g} s"
        raise BadInput(f"{what} is longer than the training fields' {longest * frame_dt:g} s",
                       f"give at most --clip {longest * frame_dt:g}s" + (" (or train anew on these fields)" if kept
                                                                          else ", or leave --clip out"))
    val_len = max(1, int(round((opts.val_horizon_s or clip_s) / frame_dt)))
    scales = resume.scales if resume else DataScales(
        radius=opts.radius, velocity_scale=velocity_scale(train_series), frame_dt=frame_dt,
        space_units=str(train_series[0].fields.attrs.get("space_units", "px")))
    model = CrowdMPM(variant, scales).to(device)
    if resume is not None and opts.scene is None:
        opts = replace(opts, scene=resume.scene)
    if opts.scene is not None and GOAL in opts.scene.body_forces:
        speed = resume.desired_speed if resume is not None and resume.desired_speed else mean_speed(train_series)
        model.set_desired_speed(grid, speed)
    goal = {id(p) for p in model.goal_parameters()}
    optimiser = torch.optim.Adam([{"params": [p for p in model.parameters() if id(p) not in goal]},
                                  {"params": model.goal_parameters(), "lr": GOAL_LR}], lr=variant.train.lr)
    decay = variant.train.lr_decay_epochs
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimiser, lambda e: 0.9 ** (e / decay))
    ck = resume or make_checkpoint(model, grid, opts)
    start_epoch = 0
    if resume is not None:
        load_weights(model, resume.last["weights"] if resume.last else resume.weights)
        if resume.last:
            resume_optimiser(optimiser, scheduler, resume.last)
        start_epoch = resume.epoch + 1
    ranks = distributed.init(opts.device)  # under torchrun: each batch's clips dealt over the ranks
    ranks.sync(model)
    scene = scene_for(train_series[0], opts.walkable, device.type, opts.scene)  # every series has this grid
    scenes, val_scenes = [scene] * len(train_series), [scene] * len(val_series)
    all_clips = clips_of(train_series, length)
    if not all_clips:
        frames = sum(int(s.valid.numel()) for s in train_series)
        gone = frames - sum(int(s.valid.sum()) for s in train_series)
        if gone > 0.5 * frames:  # --drop-frames (or missing frames) broke every run of frames
            raise BadInput(f"the training fields have no clip of observed frames ({length} frames each): {gone} of "
                           f"their {frames} frames are dropped or missing",
                           "drop fewer frames (a smaller --drop-frames), or pass fields with fewer missing frames")
        raise BadInput(f"the training fields have no clip of observed frames ({length} frames each)",
                       "pass longer fields or a shorter --clip")
    val_clips = validation_clips(val_series, val_len)
    per_epoch = min(opts.clips_per_epoch or variant.train.clips_per_epoch or len(all_clips), len(all_clips))
    batch = variant.train.batch
    budget_s = people_budget(opts, train_series, val_series)
    if on_note and budget_s is not None and budget_s < opts.time_budget_s:
        on_note(f"time budget: {_seconds(budget_s)} of {_seconds(opts.time_budget_s)} for the people, "
                "the rest for the output map")
    stopper = EarlyStop(stage_names(variant), opts.patience, budget_s)
    fixed = DeterministicCache()  # start states and residual targets while eps, k, alpha do not move
    for epoch in range(start_epoch, opts.epochs):
        t0 = time.perf_counter()
        stage = stopper.stage(stage_of(epoch, opts.epochs, variant))
        rng = np.random.default_rng(clip_seed(opts.seed, epoch, 0))
        chosen = [all_clips[i] for i in rng.choice(len(all_clips), size=per_epoch, replace=False)]
        model.train()
        losses = []
        if stage == STAGE_RESIDUAL:
            for p in model.deterministic_parameters():
                p.requires_grad_(False)
            targets = residual_targets(model, train_series, scenes, chosen, opts=opts, epoch=epoch, cache=fixed)
            for b in range(0, len(targets), batch):
                losses.append(cvae_step(model, targets[b:b + batch], optimiser, seed=clip_seed(opts.seed, epoch, b)))
                if on_clip:
                    on_clip(min(b + batch, len(targets)), len(targets), stage, losses[-1])
            for p in model.deterministic_parameters():
                p.requires_grad_(True)
        else:
            residual = stage == STAGE_JOINT
            if stage == STAGE_DETERMINISTIC:
                for p in model.residual_parameters():
                    p.requires_grad_(False)
            for b in range(0, len(chosen), batch):
                optimiser.zero_grad()
                part = chosen[b:b + batch]
                mine = ranks.mine(len(part))
                total, count = batch_loss(model, train_series, scenes, [part[k] for k in mine], opts=opts,
                                          residual=residual, seeds=[clip_seed(opts.seed, epoch, b + k) for k in mine])
                total, count, stepped = ranks.backward(model, total, count)  # gradients of the whole batch
                if stepped:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), variant.train.grad_clip)
                    optimiser.step()
                losses.append(total / max(count, 1))
                if on_clip:
                    on_clip(min(b + batch, len(chosen)), len(chosen), stage, losses[-1])
            for p in model.residual_parameters():
                p.requires_grad_(True)
        scheduler.step()
        model.eval()
        val_loss, val_err = errvel(model, val_series, val_scenes, val_clips, opts=opts, cache=fixed)
        record = {"epoch": epoch, "stage": stage, "train_loss": float(np.mean(losses)) if losses else float("nan"),
                  "val_loss": val_loss, "val_errvel": val_err, "seconds": round(time.perf_counter() - t0, 3),
                  "lr": optimiser.param_groups[0]["lr"]}
        stop = stopper.update(stage, val_loss, record["seconds"], last_epoch=epoch + 1 == opts.epochs)
        if stop:
            record["stopped"] = stop
        ck.history.append(record)
        better = math.isfinite(val_loss) and val_loss < ck.best_val
        if better or ck.best_epoch < 0:
            ck.best_val = val_loss if math.isfinite(val_loss) else ck.best_val
            ck.best_epoch = epoch
            ck.weights = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
        ck.epoch = epoch
        ck.last = {"weights": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
                   "optimiser": optimiser.state_dict(), "scheduler": scheduler.state_dict()}
        if out_path is not None:
            save_checkpoint(ck, out_path)
        if on_epoch:
            on_epoch(record)
        if stopper.done:
            break
    if opts.correction_horizon_s and val_series and ranks.writer:  # under torchrun, the rank that writes fits it
        from crowdflow.learn.predict import fit_correction

        corr = fit_correction(ck, [s.fields for s in val_series], horizon_s=opts.correction_horizon_s,
                              scene_spec=opts.scene, train_fields=[s.fields for s in train_series],
                              closure=opts.closure, log=on_note, progress=on_work,
                              deadline=None if opts.time_budget_s is None else started + opts.time_budget_s,
                              scene_mean=observed_mean(train_series) if opts.one_video else None)
        if on_note and corr is not None:
            on_note(f"output map: {corr.selection}")
        ck.correction = None if corr is None else corr.to_dict()
        if out_path is not None:
            save_checkpoint(ck, out_path)
    return ck
