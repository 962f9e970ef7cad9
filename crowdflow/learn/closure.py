"""A learned closure of the people's field: what their P2G cannot hold, read from the observed history.

The linear output statistics of `crowdflow.learn.correction` carry the start's misfit and the last
K observed frames forward with one weight per neighbour, lag and component. What they miss is
nonlinear: the walkers' lateral sway (a period of about 1.4 s on the Juelich corridor runs) whose
phase the history shows, patterns that travel faster than the mean flow, and how both fade where the
people's mass thins. The closure is a small convolutional network of each predicted frame,

    F(tau) = P(tau) + s N([h_0 .. h_{K-1}, r] / s, P(tau) / s, m(tau) / m_ref, tau / tau_max),

with P, m the people's forecast (velocity, P2G mass) at the lag tau, h_k the observed frames t0 - k dt
(NaN as 0), r = h_0 - P(t0 + dt) the start's innovation, s the training targets' RMS velocity and
tau_max the fitted horizon (tau is held there beyond it). N is built of 3 x 3 convolutions and residual
blocks of two of them (GroupNorm, SiLU), its last convolution initialised to zero (an untrained closure is
the people's field alone): convolutions only, so a closure fitted on one grid applies to any other in the
same units, as the people model does. In the lag-heads form (`LagHeadNet`, the default) a body reads the
start's history and innovation once and a light head per lag adds that lag's people's forecast; in the
per-lag form (`ClosureNet`, closures fitted before it) the whole network reads everything once per lag.

It is fitted after the people's training on rollouts of the trained model from start frames of the
training fields (and of part of the validation fields), each to every frame up to the horizon, by
Adam on the squared error over interior cells of the observed frames: a fixed number of epochs, each
over `lags_per_start` random lags of every start (the people's rollouts are the cost; the network
sees each again every epoch), and beside them over observed windows (`Windows`): every start of the
training fields, its "forecast" the last observed frame, marked by a source channel. A rollout costs
about 1.4 s of the people's engine on the Juelich corridor runs; a window costs nothing, so the network
learns how the observed history moves from every start there is (SimVP's data) and how the people's
forecast corrects it from the rollouts. Whether a model keeps it or the linear correction is decided on
validation starts neither has been fitted on (`crowdflow.learn.predict.fit_correction`).

Held-out Juelich corridor run (the 0.95 m exit), 76 starts, Errvel (px/s)^2 at 0.5 / 1 / 2 / 4 s.
One trained people model (the previous release's weights), its output maps fitted on the same starts
(96 training, 32 validation): the people's field alone 45.9 / 54.5 / 66.5 / 80.7, the linear correction
34.0 / 46.4 / 60.9 / 76.4, this closure 33.4 / 39.1 / 46.3 / 53.7. On 96 + 36 starts the closure scored
33.8 / 39.2 / 46.1 / 53.6 and the same network on the history alone (no people's forecast, no mass)
39.2 / 43.7 / 50.7 / 55.9. With 280 training starts 30.7 / 36.5 / 44.3 / 52.7, with 24 epochs instead
of 12 32.0 / 37.7 / 45.4 / 53.2 (these without the lag weights);
on the 96 + 36 starts with lag weights of power 1 29.6 / 36.6 / 45.1 / 53.1, power 2 27.6 / 35.3 / 44.8 /
53.1. `crowdflow train` and `eval` of this release (192 training starts, power 2): 26.4 / 34.0 / 43.5 /
53.1 (the SimVP-style row 21.2 / 29.8 / 42.9 / 70.3).

The two forms on one `crowdflow train` run's rollouts (people val loss 0.0669; 224 fitting starts, 2,508
windows), scored on its 16 held-out validation starts (Errvel overall) and, swapped into that model.pt, by
`eval` on the held-out run (0.5 / 1 / 2 / 4 s): per-lag, 12 epochs 21.10, 23.8 / 31.3 / 41.8 / 52.4;
lag-heads of 4 lags per body pass, 12 epochs 21.03, 25.8 / 33.0 / 43.1 / 52.8 (seed 1: 21.03, 25.5 / 33.0 /
42.8 / 53.3), 24 epochs 20.49, 24.7 / 32.0 / 41.9 / 52.6 (the mean of the two 12-epoch seeds 20.46); one pass
per 16 lags, 12 epochs, 21.54, 27.5 / 34.5 / 44.3 / 53.9. An epoch of the lag-heads form takes 23.1 s against
the per-lag form's 35.7 s (quiet machine, 2 threads), so its 24 epochs cost 1.3x the per-lag form's 12. The
default is the best on validation; on the held-out run it is no better than the per-lag form (2-4 % behind at
0.5-1 s, more than the 1-2 % between two seeds): 16 held-out validation starts do not see what the test run
shows.

Where a start's forecast falls short is the first second. On those 16 validation starts the default above reached 13.6
at the first frame, persistence 13.9 and the SimVP-style predictor (the eval's fit, on the same history) 6.6; a closure
fitted on the first 10 lags alone 8.7. Drawing half the lags from the first second did not move it (13.9): one network
of 64 lags serves the short ones worst. Two changes, both the default since, each chosen on those validation starts
(the same run's rollouts, 24 epochs; Errvel overall, then the first frame, then 0.5 / 1 / 2 / 4 s):

| closure | validation | first | 0.5 s | 1 s | 2 s | 4 s | held-out run: 0.5 s | 1 s | 2 s | 4 s |
|---|---|---|---|---|---|---|---|---|---|---|
| lag heads (the previous default) | 20.49 | 13.6 | 28.9 | 37.0 | 46.5 | 48.6 | 24.7 | 32.0 | 41.9 | 52.6 |
| with the lag embedding | 20.22 | 12.3 | 26.2 | 36.4 | 46.6 | 46.4 | 22.1 | 29.6 | 41.1 | 53.7 |
| and the first second's own (bands) | 19.95 | 9.3 | 24.3 | 33.8 | 46.6 | 46.4 | 19.6 | 27.7 | 40.2 | 53.2 |

The held-out run's columns (76 starts, the closures swapped into that run's model.pt, `crowdflow eval --dataset
juelich-uo --stride 20 --trials 1`; the SimVP-style row there 19.6 / 28.8 / 43.2 / 81.9, at the first frame 7.6
against full's 15.1, 13.5 and 10.2) were read after the choice. The bands cost a second closure fit: 24 epochs of
27-29 s each on the Juelich corridor runs (2 cores, both used since), about 22 minutes for the two.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import torch
from torch import nn

from crowdflow.flow.view import out_of_view
from crowdflow.io import names as N
from crowdflow.io.framerate import frame_interval
from crowdflow.learn.correction import FitData, interior_mask
from crowdflow.learn.sampling import grid_velocities
from crowdflow.limits import torch_threads, usable_cpus
from crowdflow.nn.blocks import conv_block

NETWORK = "network"
BANDS = "bands"  # the design of `ClosureBands` in model.pt
LEAD_CHANNELS = 5  # per lag: P (2), m / m_ref, tau / tau_max, source (1: the people's forecast, 0: a window)
TAU_CHANNEL = 3  # the lead channel of tau / tau_max
LEGACY_LEAD_CHANNELS = 4  # closures fitted before windows (no source channel)
LAG_HEADS, PER_LAG = "lag-heads", "per-lag"  # the network's forms (`LagHeadNet`, `ClosureNet`)
AUTO = "auto"  # ClosureConfig.mirror: across the mean flow (`mirror_axes`)
ACROSS = 0.2  # `mirror_axes`: a mean flow is over this share of the rms speed, and runs along an axis where
#   its other component is at most this share of that one


@dataclass(frozen=True, kw_only=True)
class ClosureConfig:
    """Attributes:
        form: LAG_HEADS (`LagHeadNet`: a body per start, a head per lag) or PER_LAG (`ClosureNet`: the whole
            network per lag, the form of closures fitted before it).
        hidden: feature channels; depth: residual blocks (of the body, in the lag-heads form); head_depth: the
            lag-heads form's residual blocks per lag.
        lag_embedding: the lag-heads form's `LagEmbedding` (each lag scales and shifts its head's features; the
            module's table has its figures).
        bands_s: the horizons (s) of the shorter closures besides the one to the fitted horizon (`ClosureBands`;
            empty: one closure); a band at or beyond the fitted horizon is left out. One second: a closure fitted
            on the first 16 lags (Juelich, 16 fps) reached 9.3 at the first frame against 8.7 for the first 10.
        epochs: passes over the fitting starts (a fixed amount of work, the same on a busy machine; under
            `train --time-budget`, at most as many as fit in the time left, `fit_closure`'s seconds);
            lags_per_start: random lags of each start per epoch; lags_per_sample: how many of them share one
            pass of the lag-heads form's body (the per-lag form: 1); the windows' samples alike; batch:
            predicted frames per Adam step; lr: Adam's learning rate (cosine-annealed to 0 over the epochs);
            seed: initialisation and shuffling. A sample of all 16 lags of a start leaves 2 samples per Adam
            step, and the fit learns slower (held-out validation starts, Juelich: 21.54 against 21.03 for 4).
        lag_weight_power: each lag's squared error weighs (e_mean / e_tau)^power in the loss, e_tau the mean
            squared misfit of the people's field at that lag on the fitting starts: without it the long lags'
            larger misfits take the gradient (held-out validation starts, Juelich, 0.5 s / 4 s: 30.9 / 41.1
            unweighted, 26.8 / 40.3 at power 1, 25.3 / 40.2 at power 2). Drawing the lags in proportion to the
            weights instead (half the draws in the first second; an unweighted loss) scored 20.73 against 20.49 on
            one `train` run's 16 held-out validation starts, and its first frame 13.9 against 13.6.
        window_ratio: observed windows (`Windows`) drawn per epoch, as a multiple of the rollout samples (0: none).
            Juelich corridor runs, one people model, 96 rollout starts of the training runs, 12 epochs, Errvel
            at 0.5 / 1 / 2 / 4 s on 48 validation starts: none 39.9 / 50.7 / 66.4 / 77.4, 2: 35.8 / 46.1 / 63.1 /
            76.1, 6: 32.9 / 42.0 / 61.2 / 76.9 (on the held-out run: 30.3 / 38.7 / 50.1 / 59.8, 27.9 / 35.7 /
            47.5 / 60.6, 25.7 / 33.3 / 45.2 / 59.5), for 2x and 5x the fitting time. Drawing the windows' lags
            in proportion to the lag weights (each then weighing their mean) instead of uniformly scored 34.9 /
            44.5 / 62.0 / 76.1 there at 2, but `train` on Juelich with it (3 windows per sample, 10 epochs) kept
            21.88 on its held-out validation starts against 21.70 for the per-lag default then (2, 12 epochs,
            uniform lags).
        mirror: the axes ("x", "y", "xy" or "" for none) across which each sample is reflected at random (half of
            them per axis), its velocities' component along the axis negated (`mirrored`): a mirror image of a crowd
            is a crowd the closure should also correct, unless it turns the flow round. AUTO: the axis across the
            training fields' mean flow, if it is one of the grid's (`mirror_axes`). Juelich corridor runs (flow
            along y), the people of one `train` run, held-out validation starts, Errvel overall / first frame / 0.5 s
            of the closure to 1 s: none 12.27 / 9.34 / 24.3, "x" 11.60 / 9.07 / 23.3, "xy" 12.81 / 10.5 / 24.8; the
            closure to 4 s: none 20.22, "x" 19.76 (at 1 / 2 / 4 s: 36.4 / 46.6 / 46.4 against 35.1 / 44.1 / 45.2);
            both bands: 19.95 -> 19.43, and on the held-out run 19.6 / 27.7 / 40.2 / 53.2 -> 18.6 / 26.1 / 38.1 /
            50.7 at 0.5 / 1 / 2 / 4 s. Tried beside it, not kept for their cost: the closure to 1 s 1.5x wider
            (hidden 48: 11.45, 1.7x the fitting time); the mean of two closures, mirrored and not (to 1 s 11.35,
            to 4 s 19.30: twice the fitting time).
        max_seconds: a guard against runaway fits only (the fit says when it stopped one).
        min_starts: fewer fitting starts than this: no closure (too little to learn a network from).
        min_cells: a grid with fewer interior cells than this gets no closure: each start's frames are then
            a few dozen cells of 26 channels, which the network memorises (on a 10 x 10 grid, 16 interior
            cells, 48 random starts: training error 0.005 and held-out 1.18 against 0.76 for no closure;
            on a 24 x 24 grid it learns the same map, held-out 0.03).
    """

    form: str = LAG_HEADS
    hidden: int = 32
    depth: int = 3
    head_depth: int = 1
    lag_embedding: bool = True
    bands_s: tuple[float, ...] = (1.0,)
    epochs: int = 24
    lags_per_start: int = 16
    lags_per_sample: int = 4
    batch: int = 32
    lr: float = 2e-3
    lag_weight_power: float = 2.0
    window_ratio: float = 2.0
    mirror: str = AUTO
    seed: int = 0
    max_seconds: float = 1800.0
    min_starts: int = 16
    min_cells: int = 200


class ClosureNet(nn.Module):
    """The per-lag form: base [B, 2K + 2, ny, nx], lead [B, L, lead, ny, nx] (normalised) -> [B, L, 2, ny, nx] the
    normalised misfits F - P, the whole network run on base and lead together once per (start, lag)."""

    def __init__(self, history: int, hidden: int, depth: int, lead: int = LEAD_CHANNELS) -> None:
        super().__init__()
        self.inp = nn.Conv2d(2 * history + 2 + lead, hidden, 3, padding=1)
        self.blocks = _residual_blocks(hidden, depth)
        self.out = _zero_conv(hidden)

    def forward(self, base: torch.Tensor, lead: torch.Tensor) -> torch.Tensor:
        b, n = lead.shape[:2]
        x = torch.cat([base[:, None].expand(-1, n, -1, -1, -1), lead], dim=2).flatten(0, 1)
        return self.out(_through(self.blocks, nn.functional.silu(self.inp(x)))).unflatten(0, (b, n))


class LagHeadNet(nn.Module):
    """The lag-heads form: base [B, 2K + 2, ny, nx], lead [B, L, lead, ny, nx] -> [B, L, 2, ny, nx].

    A body reads each start's history and innovation once (a 3 x 3 convolution in, `depth` residual blocks);
    each lag adds a 3 x 3 convolution of its own lead channels (the people's forecast, its mass, the lag, the
    source) to the body's features, and a head of `head_depth` residual blocks and a 3 x 3 convolution out
    (initialised to zero) gives its misfit. Fitting sees many lags of a start for one pass of the body, and
    applying runs the body once per start instead of once per predicted frame.
    """

    def __init__(self, history: int, hidden: int, depth: int, head_depth: int = 1, lead: int = LEAD_CHANNELS,
                 lag_embedding: bool = False) -> None:
        super().__init__()
        self.inp = nn.Conv2d(2 * history + 2, hidden, 3, padding=1)
        self.blocks = _residual_blocks(hidden, depth)
        self.lead = nn.Conv2d(lead, hidden, 3, padding=1)
        self.head = _residual_blocks(hidden, head_depth)
        self.out = _zero_conv(hidden)
        self.embed = LagEmbedding(hidden) if lag_embedding else None

    def body(self, base: torch.Tensor) -> torch.Tensor:
        """[B, 2K + 2, ny, nx] -> [B, hidden, ny, nx]."""
        return _through(self.blocks, nn.functional.silu(self.inp(base)))

    def heads(self, z: torch.Tensor, lead: torch.Tensor) -> torch.Tensor:
        """z [B, hidden, ny, nx], lead [B, L, lead, ny, nx] -> [B, L, 2, ny, nx]."""
        b, n = lead.shape[:2]
        h = z[:, None] + self.lead(lead.flatten(0, 1)).unflatten(0, (b, n))  # [B, L, hidden, ny, nx]
        if self.embed is None:
            return self.out(_through(self.head, nn.functional.silu(h).flatten(0, 1))).unflatten(0, (b, n))
        (g_in, b_in), (g_out, b_out) = self.embed(lead[:, :, TAU_CHANNEL].mean(dim=(-2, -1)).flatten())
        h = _through(self.head, nn.functional.silu(h.flatten(0, 1) * (1 + g_in) + b_in))
        return self.out(h * (1 + g_out) + b_out).unflatten(0, (b, n))

    def forward(self, base: torch.Tensor, lead: torch.Tensor) -> torch.Tensor:
        return self.heads(self.body(base), lead)


class LagEmbedding(nn.Module):
    """A lag's own scale and shift of the head's features (FiLM, Perez et al. 2018) before and after its residual
    blocks: tau / tau_max [N] -> ((gamma, beta) in, (gamma, beta) out), each [N, hidden, 1, 1], from Fourier features
    of tau through a small MLP whose last layer starts at zero (no modulation).

    Without it a lag reaches the shared head only through its lead channels, and one network serves 64 lags alike:
    on the Juelich corridor runs it then stays at persistence's error at the first frame where a closure fitted on
    the first 10 lags alone (and the SimVP-style predictor) nearly halves it.
    """

    FREQUENCIES = 5  # sin, cos of pi 2^k tau, k < FREQUENCIES, beside tau and sqrt(tau)

    def __init__(self, hidden: int) -> None:
        super().__init__()
        width = 2 + 2 * self.FREQUENCIES
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.SiLU(), nn.Linear(hidden, 4 * hidden))
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, tau: torch.Tensor) -> tuple[tuple[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]:
        k = torch.pi * 2.0 ** torch.arange(self.FREQUENCIES, dtype=tau.dtype, device=tau.device)
        t = tau[:, None].clamp(0.0, 1.0)
        g_in, b_in, g_out, b_out = self.mlp(torch.cat([t, t.sqrt(), torch.sin(k * t), torch.cos(k * t)], dim=1)
                                            )[..., None, None].chunk(4, dim=1)
        return (g_in, b_in), (g_out, b_out)


def _residual_blocks(hidden: int, n: int) -> nn.ModuleList:
    """n residual branches of two 3 x 3 convolutions (GroupNorm, SiLU between), as flat Sequentials: the state's
    keys are i.0 (conv) .. i.3 (conv)."""
    return nn.ModuleList(nn.Sequential(*conv_block(hidden, hidden), nn.Conv2d(hidden, hidden, 3, padding=1))
                         for _ in range(n))


def _through(blocks: nn.ModuleList, z: torch.Tensor) -> torch.Tensor:
    """z [B, hidden, ny, nx] through the residual blocks: z + block(z), each in turn."""
    for block in blocks:
        z = z + block(z)
    return z


def _zero_conv(hidden: int) -> nn.Conv2d:
    """The 3 x 3 convolution out to the two velocity components, initialised to zero: an untrained closure adds
    nothing."""
    out = nn.Conv2d(hidden, 2, 3, padding=1)
    nn.init.zeros_(out.weight)
    nn.init.zeros_(out.bias)
    return out


@dataclass(frozen=True)
class Features:
    """The closure's inputs: base [B, 2K + 2, ny, nx] per start (history and innovation), lead [B, T, lead, ny, nx]
    per start and lag (the people's forecast, its mass, the lag); float32, normalised."""

    base: np.ndarray
    lead: np.ndarray

    def starts(self, b: np.ndarray, t: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """(base [B, 2K + 2, ny, nx], lead [B, L, lead, ny, nx]) of starts b [B] at lag indices t [B, L]."""
        return torch.from_numpy(self.base[b]), torch.from_numpy(self.lead[np.asarray(b)[:, None], t])


def features(velocity: np.ndarray, mass: np.ndarray, first: np.ndarray, frames: np.ndarray, times: np.ndarray, *,
             scale: float, mass_ref: float, horizon_s: float, lead: int = LEAD_CHANNELS) -> Features:
    """Normalised inputs of B starts of the people's rollouts.

    Args:
        velocity: [B, T, ny, nx, 2] P at `times`; mass: [B, T, ny, nx]; first: [B, ny, nx, 2] P(t0 + dt);
        frames: [B, K, ny, nx, 2] the observed frames t0, t0 - dt, ... (NaN as 0); times: [T] s after the start.
        lead: channels per lag (LEAD_CHANNELS: with the source channel, 1 here; LEGACY_LEAD_CHANNELS: without).
    """
    b, k = frames.shape[:2]
    ny, nx = frames.shape[2:4]
    r = np.nan_to_num(frames[:, 0]) - first
    hist = np.nan_to_num(frames).transpose(0, 1, 4, 2, 3).reshape(b, 2 * k, ny, nx)
    base = np.concatenate([hist, r.transpose(0, 3, 1, 2)], axis=1) / scale
    tau = np.clip(np.asarray(times, dtype=np.float64) / max(horizon_s, 1e-9), 0.0, 1.0)
    per_lag = [velocity.transpose(0, 1, 4, 2, 3) / scale, mass[:, :, None] / max(mass_ref, 1e-12),
               np.broadcast_to(tau[None, :, None, None, None], (b, len(tau), 1, ny, nx))]
    if lead == LEAD_CHANNELS:
        per_lag.append(np.ones((b, len(tau), 1, ny, nx)))
    return Features(base=base.astype(np.float32), lead=np.concatenate(per_lag, axis=2).astype(np.float32))


@dataclass(frozen=True)
class Windows:
    """Windows of observed fields standing in for the people's rollouts: the closure's cheap samples.

    A rollout costs the people's engine; a window costs nothing but memory, so the network can see every start of
    the training fields (about 2,500 on the Juelich corridor runs against a few hundred rollouts). A window at t0 has
    the features of a rollout whose forecast is the last observed frame at every lag (P = h_0), with no innovation
    (r = 0), no people's mass, and the source channel 0; its target is what a rollout's would be, F - P at the lag.

    Attributes:
        frames: per file [n, 2, ny, nx] float32 the observed fields / s (NaN as 0); observed: per file [n] bool.
        starts: [W, 2] int (file, t0): t0 has `history` frames up to it and len(times) after it.
        seen: per file [ny, nx] bool, the cells its camera sees (`crowdflow.flow.view`), or None: every cell;
            () where no file has unseen cells.
    """

    frames: tuple[np.ndarray, ...]
    observed: tuple[np.ndarray, ...]
    starts: np.ndarray
    seen: tuple[np.ndarray | None, ...] = ()

    def seen_of(self, w: np.ndarray) -> np.ndarray:
        """[B, ny, nx] bool, the cells the camera of each window w [B] sees."""
        ny, nx = self.frames[0].shape[2:]
        out = np.ones((len(w), ny, nx), dtype=bool)
        for i, f in enumerate(self.starts[w, 0]):
            if self.seen and self.seen[f] is not None:
                out[i] = self.seen[f]
        return out

    def __len__(self) -> int:
        return len(self.starts)

    def batch(self, w: np.ndarray, t: np.ndarray, *, history: int, tau: np.ndarray
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, np.ndarray]:
        """(base [B, 2K + 2, ny, nx], lead [B, L, lead, ny, nx], targets [B, L, 2, ny, nx], observed [B, L] bool) of
        windows w [B] at lag indices t [B, L], in `features()`' layout; tau [T] the lags / tau_max."""
        files, t0s, t = self.starts[w, 0], self.starts[w, 1], np.asarray(t)
        ny, nx = self.frames[0].shape[2:]
        n = t.shape[1]
        base = np.zeros((len(w), 2 * history + 2, ny, nx), np.float32)  # the innovation r stays 0
        lead = np.zeros((len(w), n, LEAD_CHANNELS, ny, nx), np.float32)  # P, m, tau, source: m and the source stay 0
        y = np.empty((len(w), n, 2, ny, nx), np.float32)
        seen = np.empty((len(w), n), dtype=bool)
        for f in np.unique(files):  # one gather per file
            i = np.flatnonzero(files == f)
            fr, t0, after = self.frames[f], t0s[i], t0s[i, None] + 1 + t[i]
            base[i, :2 * history] = fr[t0[:, None] - np.arange(history)].reshape(len(i), 2 * history, ny, nx)
            lead[i, :, :2] = fr[t0][:, None]  # P = h_0
            y[i] = fr[after] - fr[t0][:, None]
            seen[i] = self.observed[f][after]
        lead[:, :, 3] = tau[t][:, :, None, None]
        return torch.from_numpy(base), torch.from_numpy(lead), torch.from_numpy(y), seen


WINDOW_VALUES = 5e7  # at most this many float32 values of observed frames are held for the windows (~200 MB)


def window_spans(n: int, *, need: int, budget: int) -> list[slice]:
    """The frames of a file of n that windows are read from: all of them, or where more than `budget` frames,
    evenly spread blocks of them (each of at least 4 x `need`, the frames one window spans) within the budget."""
    if n <= budget:
        return [slice(0, n)]
    length = min(n, max(4 * need, budget // 16))
    count = max(1, budget // length)
    return [slice(int(a), int(a) + length) for a in np.linspace(0, n - length, count).round()]


def observation_windows(fields, *, history: int, steps: int, scale: float, shape: tuple[int, int],
                        frame_dt: float, max_values: float = WINDOW_VALUES) -> Windows | None:
    """The windows of `fields` (xarray Datasets of velocity fields) on grids of `shape` (ny, nx) at the frame
    interval `frame_dt` (s; the lags' spacing): every t0 with `history` frames up to it and `steps` after it,
    within the frames `window_spans` keeps of each file (at most `max_values` values in all; hours of video are
    read in evenly spread blocks). None where no file has one."""
    need = history + steps
    files = [ds for ds in fields if (ds.sizes[N.DIM_Y], ds.sizes[N.DIM_X]) == tuple(shape)
             and ds.sizes[N.DIM_TIME] >= need and np.isclose(frame_interval(ds), frame_dt, rtol=1e-3)]
    budget = int(max_values // (2 * shape[0] * shape[1] * max(len(files), 1)))
    frames, observed, starts, seen = [], [], [], []
    for ds in files:
        unseen = out_of_view(ds)  # a tilted camera's cells beyond its footprint
        for span in window_spans(ds.sizes[N.DIM_TIME], need=need, budget=max(budget, need)):
            index = np.arange(span.start, span.stop)
            v = grid_velocities(ds, index).transpose(0, 3, 1, 2) / scale  # [n, 2, ny, nx]
            u = np.asarray(ds[N.VAR_U].values[index])
            f = len(frames)
            frames.append(v.astype(np.float32))
            seen.append(None if unseen is None else ~unseen)
            observed.append(np.isfinite(u).reshape(len(index), -1).any(-1))
            t0 = np.arange(history - 1, len(index) - steps)
            starts.append(np.stack([np.full_like(t0, f), t0], -1))
    if not frames:
        return None
    return Windows(frames=tuple(frames), observed=tuple(observed), starts=np.concatenate(starts),
                   seen=tuple(seen) if any(c is not None for c in seen) else ())


APPLY_FRAMES = 64  # predicted frames per network call when a closure is applied


def network(form: str, *, history: int, hidden: int, depth: int, head_depth: int = 1,
            lead: int = LEAD_CHANNELS, lag_embedding: bool = False) -> nn.Module:
    """The closure network of `form` (LAG_HEADS or PER_LAG) for `history` observed frames (lag_embedding: the
    lag-heads form's `LagEmbedding`)."""
    if form == LAG_HEADS:
        return LagHeadNet(history, hidden, depth, head_depth, lead, lag_embedding)
    if form == PER_LAG:
        return ClosureNet(history, hidden, depth, lead)
    raise ValueError(f"unknown closure form {form!r} (known: {LAG_HEADS}, {PER_LAG})")


@dataclass(frozen=True, kw_only=True, eq=False)  # eq=False: its state is a dict of tensors
class Closure:
    """A fitted closure network and the scales its inputs are normalised with.

    Attributes:
        lag_s: dt of the innovation (s), the model's one-frame forecast it is taken against.
        times_s: the fitted lags (s); the last is tau_max.
        history: K, the observed frames read.
        velocity_scale: s (velocity units); mass_ref: m_ref (the P2G mass's 90th percentile on the fitting starts).
        form: LAG_HEADS or PER_LAG (closures fitted before the lag heads); hidden, depth, head_depth: the network's
            shape; lead: its input channels per lag (LEGACY_LEAD_CHANNELS: a closure fitted before windows, without
            the source channel); state: its weights (name -> tensor).
        n_starts: fitting starts (rollouts); n_windows: observed windows it was fitted on besides them;
        selection: how it was chosen (for the log).
        mirror: the axes its fit reflected samples across (`ClosureConfig.mirror`); `apply` then averages the
            network's misfit over the forecast and its mirror images, each reflected back, so that the closure of
            a crowd's mirror image is the mirror image of its closure, as the fit taught it. Juelich, the 40-minute
            model's closures, its 16 held-out validation starts, Errvel overall / first frame / 0.5 / 1 / 2 / 4 s:
            19.45 / 8.96 / 23.4 / 32.4 / 44.1 / 45.2 alone, 18.99 / 8.45 / 22.2 / 31.4 / 42.9 / 44.9 averaged with
            the image across x (across y, which the fit never saw: 36.3). Closures fitted before it record none.
    """

    lag_s: float
    times_s: tuple[float, ...]
    history: int
    velocity_scale: float
    mass_ref: float
    hidden: int
    depth: int
    state: dict
    lead: int = LEAD_CHANNELS
    form: str = PER_LAG
    head_depth: int = 1
    lag_embedding: bool = False
    n_starts: int = 0
    n_windows: int = 0
    selection: str = ""
    design: str = NETWORK
    mirror: tuple[str, ...] = ()

    @property
    def horizon_s(self) -> float:
        return float(self.times_s[-1])

    @cached_property
    def net(self) -> nn.Module:
        net = network(self.form, history=self.history, hidden=self.hidden, depth=self.depth,
                      head_depth=self.head_depth, lead=self.lead, lag_embedding=self.lag_embedding)
        net.load_state_dict({k: torch.as_tensor(v) for k, v in self.state.items()})
        return net.eval()

    def apply(self, velocity: np.ndarray, first: np.ndarray, frames: np.ndarray, times: np.ndarray, *,
              mass: np.ndarray | None = None, first_mass: np.ndarray | None = None,
              in_scene: bool = False, recent: np.ndarray | None = None) -> np.ndarray:
        """F = P + s N(...), the interface of `Correction.apply` (a closure has no pulls: in_scene and recent are
        unused).

        Args:
            velocity: [..., T, ny, nx, 2] P at `times`; mass: [..., T, ny, nx] (required).
            first: [..., ny, nx, 2] P(t0 + lag_s); first_mass: unused.
            frames: [..., K', ny, nx, 2] (leading axes broadcast to first's; K' >= `history`).
            times: [T] seconds after the start.
        """
        if mass is None:
            raise ValueError("a closure reads the people's mass: pass mass=")
        lead = first.shape[:-3]
        shape = velocity.shape
        t, (ny, nx) = shape[-4], shape[-3:-1]
        v = velocity.reshape(-1, t, ny, nx, 2)
        m = np.broadcast_to(mass, shape[:-1]).reshape(-1, t, ny, nx)
        f = np.broadcast_to(frames[..., :self.history, :, :, :], lead + (self.history, ny, nx, 2)).reshape(
            -1, self.history, ny, nx, 2)
        feats = features(v, m, first.reshape(-1, ny, nx, 2), f, times, scale=self.velocity_scale,
                         mass_ref=self.mass_ref, horizon_s=self.horizon_s, lead=self.lead)
        out = np.empty(v.shape, dtype=np.float32)
        per_call = max(1, APPLY_FRAMES // t)  # starts per network call, each with all its lags
        with torch.no_grad():
            for c in range(0, len(v), per_call):
                b = np.arange(c, min(c + per_call, len(v)))
                misfit = self._misfit(*feats.starts(b, np.broadcast_to(np.arange(t), (len(b), t))))
                out[b] = misfit.numpy().transpose(0, 1, 3, 4, 2)
        return (v + out * self.velocity_scale).reshape(shape).astype(velocity.dtype)

    def _misfit(self, base: torch.Tensor, lead: torch.Tensor) -> torch.Tensor:
        """N(base, lead) [B, L, 2, ny, nx], averaged over the mirror images of `mirror` (each reflected back)."""
        every = torch.ones(len(base), dtype=torch.bool)
        total, images = None, [()]
        for axis in self.mirror:  # the group the axes generate: (), (x,), (y,), (x, y)
            images += [image + (axis,) for image in images]
        for image in images:
            b, ld = base, lead
            for axis in image:
                b, ld = mirrored(b, every, axis, lagged=False), mirrored(ld, every, axis, lagged=True)
            m = self.net(b, ld)
            for axis in image:
                m = mirrored(m, every, axis, lagged=True)
            total = m if total is None else total + m
        return total / len(images)

    def to_dict(self) -> dict:
        return {"design": NETWORK, "lag_s": self.lag_s, "times_s": list(self.times_s), "history": self.history,
                "velocity_scale": self.velocity_scale, "mass_ref": self.mass_ref, "hidden": self.hidden,
                "depth": self.depth, "lead": self.lead, "form": self.form, "head_depth": self.head_depth,
                "lag_embedding": self.lag_embedding,
                "state": {k: v.detach().cpu().clone() for k, v in self.state.items()},
                "n_starts": self.n_starts, "n_windows": self.n_windows, "selection": self.selection,
                "mirror": list(self.mirror)}

    @classmethod
    def from_dict(cls, d: dict) -> Closure:
        c = cls(lag_s=float(d["lag_s"]), times_s=tuple(float(t) for t in d["times_s"]), history=int(d["history"]),
                velocity_scale=float(d["velocity_scale"]), mass_ref=float(d["mass_ref"]), hidden=int(d["hidden"]),
                depth=int(d["depth"]), state=dict(d["state"]), lead=int(d.get("lead", LEGACY_LEAD_CHANNELS)),
                form=str(d.get("form", PER_LAG)), head_depth=int(d.get("head_depth", 1)),
                lag_embedding=bool(d.get("lag_embedding", False)),
                n_starts=int(d.get("n_starts", 0)), n_windows=int(d.get("n_windows", 0)),
                selection=str(d.get("selection", "")), mirror=tuple(str(a) for a in d.get("mirror", ())))
        if set(c.mirror) - {"x", "y"}:
            raise ValueError(f"closure mirror axes {list(c.mirror)} are not 'x' and 'y'")
        try:
            c.net  # noqa: B018  (weights of another shape, or an unknown form, fail here)
        except (RuntimeError, ValueError) as exc:
            raise ValueError(f"closure weights do not fit its network ({str(exc).splitlines()[0]})") from None
        return c


@dataclass(frozen=True, kw_only=True, eq=False)
class ClosureBands:
    """Closures of nested horizons: part k, fitted on the lags up to its horizon H_k, serves the lags in
    (H_{k-1}, H_k], the last one every lag beyond H_{K-2} (beyond its own horizon too, as a single closure does).

    One network of 64 lags serves the short ones worst: on one `train` run's Juelich rollouts, a closure fitted on
    the first second alone reached 9.3 (px/s)^2 at the first frame of its 16 held-out validation starts where the one
    to 4 s reached 12.3 (SimVP-style: 6.6). The parts share the interface of `Closure`; the fit costs one closure
    fit per part.
    """

    parts: tuple[Closure, ...]
    selection: str = ""
    design: str = BANDS

    @property
    def lag_s(self) -> float:
        return self.parts[0].lag_s

    @property
    def history(self) -> int:
        return max(c.history for c in self.parts)

    @property
    def times_s(self) -> tuple[float, ...]:
        return self.parts[-1].times_s

    @property
    def horizon_s(self) -> float:
        return self.parts[-1].horizon_s

    @property
    def n_windows(self) -> int:
        return self.parts[-1].n_windows

    def part_of(self, times: np.ndarray) -> np.ndarray:
        """[T] int: the part that serves each of `times` (s after the start)."""
        ends = np.array([c.horizon_s for c in self.parts[:-1]]) * (1 + 1e-9)
        return np.searchsorted(ends, np.asarray(times, dtype=np.float64), side="left")

    def apply(self, velocity: np.ndarray, first: np.ndarray, frames: np.ndarray, times: np.ndarray, *,
              mass: np.ndarray | None = None, first_mass: np.ndarray | None = None,
              in_scene: bool = False, recent: np.ndarray | None = None) -> np.ndarray:
        """`Closure.apply`, each lag by the part of its band."""
        if mass is None:
            raise ValueError("a closure reads the people's mass: pass mass=")
        times = np.asarray(times, dtype=np.float64)
        mass = np.broadcast_to(mass, velocity.shape[:-1])
        out = np.empty_like(velocity)
        part = self.part_of(times)
        for k, c in enumerate(self.parts):
            t = np.flatnonzero(part == k)
            if t.size:
                out[..., t, :, :, :] = c.apply(velocity[..., t, :, :, :], first, frames, times[t],
                                               mass=mass[..., t, :, :])
        return out

    def to_dict(self) -> dict:
        return {"design": BANDS, "parts": [c.to_dict() for c in self.parts], "selection": self.selection}

    @classmethod
    def from_dict(cls, d: dict) -> ClosureBands:
        parts = tuple(Closure.from_dict(p) for p in d["parts"])
        if not parts or any(a.horizon_s >= b.horizon_s for a, b in zip(parts, parts[1:])):
            raise ValueError("closure bands need one part or more, in increasing horizons")
        return cls(parts=parts, selection=str(d.get("selection", "")))


def output_map_from_dict(d: dict | None):
    """The Correction, Closure or ClosureBands a checkpoint's `correction` entry holds, or None."""
    from crowdflow.learn.correction import Correction

    if d and d.get("design") == NETWORK:
        return Closure.from_dict(d)
    if d and d.get("design") == BANDS:
        return ClosureBands.from_dict(d)
    return Correction.from_dict(d)


def lag_weights_of(target: np.ndarray, observed: np.ndarray, mask: np.ndarray, power: float) -> np.ndarray:
    """[T] float32 (e_mean / e_tau)^power, e_tau the mean squared target over the interior of observed frames.

    Args:
        target: [S, T, 2, ny, nx] the normalised misfit; observed: [S, T] bool; mask: [ny, nx] the interior, or
            [S, ny, nx] the interior cells each start's camera sees.
    """
    w = np.asarray(observed, dtype=np.float64)
    if mask.ndim == 3:
        per_start = mask[:, None, None]
        sq = (target.astype(np.float64) ** 2 * per_start).sum(axis=(2, 3, 4)) / np.maximum(
            2.0 * mask.sum(axis=(1, 2)), 1.0)[:, None]  # [S, T]
        w = w * mask.any(axis=(1, 2))[:, None]  # a start that sees none of the interior counts for nothing
    else:
        sq = (target.astype(np.float64) ** 2 * mask).sum(axis=(2, 3, 4)) / max(2.0 * mask.sum(), 1.0)  # [S, T]
    e = (sq * w).sum(axis=0) / np.maximum(w.sum(axis=0), 1.0)
    e = np.where(e > 0, e, np.nan)
    ratio = np.nan_to_num(np.nanmean(e) / e, nan=1.0) if np.isfinite(e).any() else np.ones(len(e))
    return (ratio ** power).astype(np.float32)


def _scales(data: FitData) -> tuple[float, float]:
    """(s, m_ref) of fitting data: the RMS observed velocity and the 90th percentile of the positive P2G mass, over
    the cells the cameras see."""
    w = np.asarray(data.observed, dtype=bool)
    if data.seen is not None:  # [S, T, ny, nx]: the observed frames' seen cells
        w = w[:, :, None, None] & data.seen[:, None]
    s = float(np.sqrt(np.mean(data.target[w] ** 2))) if w.any() else 1.0
    positive = data.mass[w][data.mass[w] > 0]
    return max(s, 1e-6), float(np.percentile(positive, 90)) if positive.size else 1.0


@dataclass(frozen=True)
class Seen:
    """The cells a tilted camera sees, for the closure's loss: rollouts [S, ny, nx] bool per fitting start (its
    file's camera), interior [ny, nx] bool (Errvel's interior cells)."""

    rollouts: np.ndarray
    interior: np.ndarray

    def rollout_mask(self, b: np.ndarray) -> np.ndarray:
        """[B, ny, nx] bool, the interior cells seen from starts b [B]."""
        return self.rollouts[np.asarray(b)] & self.interior


ROLLOUT, WINDOW = 0, 1  # the source of a fitting sample


@dataclass(frozen=True)
class Samples:
    """One epoch's fitting samples in random order: source [n] (ROLLOUT or WINDOW), index [n] (the rollout start or
    the window), lags [n, L] (lag indices)."""

    source: np.ndarray
    index: np.ndarray
    lags: np.ndarray

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, part: slice) -> Samples:
        return Samples(self.source[part], self.index[part], self.lags[part])


def _epoch_samples(rng: np.random.Generator, observed: np.ndarray, *, per_start: int, per_sample: int, ratio: float,
                   n_windows: int) -> Samples:
    """`per_start` observed lags of every rollout start (observed [S, T] bool; all of them where it has fewer),
    in samples of `per_sample` lags (a start's last sample topped up with its own lags), and ratio x as many
    window samples at random distinct lags."""
    n_lags = observed.shape[1]
    index, lags = [], []
    for b in range(len(observed)):
        seen = np.flatnonzero(observed[b])
        if seen.size == 0:
            continue
        chosen = rng.choice(seen, min(per_start, seen.size), replace=False)
        chosen = np.concatenate([chosen, rng.choice(chosen, -len(chosen) % per_sample)])  # whole samples
        lags.append(chosen.reshape(-1, per_sample))
        index.append(np.full(len(lags[-1]), b))
    rolls = sum(len(i) for i in index)
    n_win = int(round(ratio * rolls)) if n_windows else 0
    win_lags = np.argsort(rng.random((n_win, n_lags)), axis=1)[:, :per_sample] if n_lags >= per_sample else \
        rng.integers(0, n_lags, (n_win, per_sample))
    source = np.concatenate([np.full(rolls, ROLLOUT), np.full(n_win, WINDOW)])
    idx = np.concatenate([*index, rng.integers(0, max(n_windows, 1), n_win)]).astype(int)
    lag = np.concatenate([*lags, win_lags]).astype(int).reshape(-1, per_sample)
    order = rng.permutation(len(source))
    return Samples(source[order], idx[order], lag[order])


def epochs_within(seconds: float, first_epoch_s: float, most: int) -> int:
    """How many epochs of `first_epoch_s` each fit in `seconds` (the first included): 1 .. most."""
    return int(max(1, min(most, seconds // max(first_epoch_s, 1e-9))))


def fit_closure(data: FitData, *, lag_s: float, times_s: tuple[float, ...], cfg: ClosureConfig = ClosureConfig(),
                windows_of=None, log=None, progress=None, label: str = "closure", seconds: float | None = None
                ) -> Closure:
    """The closure fitted on `data` (the fitting starts' uncorrected rollouts), `cfg.epochs` epochs of Adam, or as many
    of them as fit in `seconds` of wall time by the first epoch's (at least one; the cosine schedule then runs over
    that many).

    windows_of: `scale -> Windows | None`, the observed windows drawn beside the rollouts (`cfg.window_ratio`
        window samples per rollout sample and epoch), their fields normalised by the rollouts' velocity scale.
    log: called with a line per epoch (None: quiet); progress: with (what, samples done, samples of the epoch,
        "samples") after each Adam step; label: what the lines and the progress call it.
    """
    s, mass_ref = _scales(data)
    k = data.history.shape[1]
    times = np.asarray(times_s, dtype=np.float64)
    horizon = float(times[-1])
    tau = np.clip(times / max(horizon, 1e-9), 0.0, 1.0).astype(np.float32)
    feats = features(data.velocity, data.mass, data.first, data.history, times, scale=s, mass_ref=mass_ref,
                     horizon_s=horizon)
    target = ((data.target - data.velocity).transpose(0, 1, 4, 2, 3) / s).astype(np.float32)  # [S, T, 2, ny, nx]
    observed = np.asarray(data.observed, dtype=bool)
    ny, nx = target.shape[-2:]
    mask = torch.from_numpy(interior_mask(ny, nx)).float()  # Errvel's interior cells
    windows = windows_of(s) if windows_of is not None and cfg.window_ratio > 0 else None
    seen = None
    if data.seen is not None or (windows is not None and windows.seen):  # a tilted camera's: only what it sees
        seen = Seen(rollouts=np.ones((len(target), ny, nx), bool) if data.seen is None else np.asarray(data.seen),
                    interior=mask.numpy().astype(bool))
    lag_weights = torch.from_numpy(lag_weights_of(target, observed, mask.numpy() if seen is None else
                                                  seen.rollout_mask(np.arange(len(target))), cfg.lag_weight_power))
    torch.manual_seed(cfg.seed)
    embed = cfg.lag_embedding and cfg.form == LAG_HEADS
    net = network(cfg.form, history=k, hidden=cfg.hidden, depth=cfg.depth, head_depth=cfg.head_depth,
                  lag_embedding=embed)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    rng = np.random.default_rng(cfg.seed)
    per_start = min(cfg.lags_per_start, len(times))
    per_sample = min(cfg.lags_per_sample, per_start) if cfg.form == LAG_HEADS else 1
    per_step = max(1, cfg.batch // per_sample)  # samples per Adam step
    axes = mirror_axes(cfg.mirror, data)
    if log and axes:
        log(f"{label}: samples mirrored across {' and '.join(axes)}")
    t0 = time.perf_counter()
    net.train()
    epochs, epoch = cfg.epochs, 0  # 0: the untrained closure, as before
    while epoch < epochs:
        for group in opt.param_groups:  # cosine-annealed to 0 over the epochs (torch's CosineAnnealingLR)
            group["lr"] = cfg.lr * 0.5 * (1.0 + math.cos(math.pi * epoch / epochs))
        samples = _epoch_samples(rng, observed, per_start=per_start, per_sample=per_sample,
                                 ratio=cfg.window_ratio if windows else 0.0, n_windows=len(windows or ()))
        total = 0.0
        for j in range(0, len(samples), per_step):
            part = samples[j:j + per_step]
            flips = {a: torch.from_numpy(rng.random(len(part)) < 0.5) for a in axes}
            loss = _sample_loss(net, part, feats, target, observed, windows, history=k, tau=tau, mask=mask,
                                lag_weights=lag_weights, flips=flips, seen=seen)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(part)
            if progress:
                progress(f"{label} epoch {epoch + 1}/{epochs}", j + len(part), len(samples), "samples")
        epoch += 1
        if log:
            n_win = int((samples.source == WINDOW).sum())
            log(f"{label} epoch {epoch}/{epochs}: loss {total / max(len(samples), 1) * s * s:.4g}"
                + (f" ({len(samples) - n_win} rollout and {n_win} window samples)" if n_win else ""))
        if epoch == 1 and seconds is not None:
            epochs = epochs_within(seconds, time.perf_counter() - t0, epochs)
            if log and epochs < cfg.epochs:
                log(f"{label}: {epochs} of {cfg.epochs} epochs fit its {seconds:.0f} s of the time budget")
        if time.perf_counter() - t0 > cfg.max_seconds and epoch < epochs:
            if log:
                log(f"{label} fit stopped after {epoch} epochs ({cfg.max_seconds:g} s)")
            break
    net.eval()
    return Closure(lag_s=lag_s, times_s=tuple(float(t) for t in times), history=k, velocity_scale=s, mass_ref=mass_ref,
                   form=cfg.form, hidden=cfg.hidden, depth=cfg.depth, head_depth=cfg.head_depth, lag_embedding=embed,
                   state={n: v.detach().clone() for n, v in net.state_dict().items()},
                   n_starts=len(target), n_windows=len(windows or ()), mirror=axes)


def fit_closure_bands(data: FitData, *, lag_s: float, times_s: tuple[float, ...],
                      cfg: ClosureConfig = ClosureConfig(), windows_of=None, log=None, progress=None,
                      seconds: float | None = None) -> Closure | ClosureBands:
    """`fit_closure` once per band of `cfg.bands_s` shorter than the fitted horizon (on the lags up to it), then to the
    horizon: a `ClosureBands`, or the one `Closure` where no band is shorter. `seconds`: the wall time of all of
    them (None: `cfg.epochs` each), shared evenly by the bands still to fit (an epoch costs about the same in each).

    On every usable CPU, whatever the caller's torch threads (training steps the engine on one): its batches of
    convolutions gain from a second core where the engine's small steps do not (an epoch on the Juelich rollouts,
    2 cores: 27-29 s against 42-43 s on one thread).
    """
    times = np.asarray(times_s, dtype=np.float64)
    ends = [int(np.searchsorted(times, b * (1 + 1e-9), side="right")) for b in sorted(cfg.bands_s)]
    ends = sorted({n for n in ends if 0 < n < len(times)}) + [len(times)]
    parts, t0 = [], time.perf_counter()
    with torch_threads(usable_cpus()):
        for i, n in enumerate(ends):
            label = f"closure to {times[n - 1]:g} s" if len(ends) > 1 else "closure"
            share = None if seconds is None else max(0.0, seconds - (time.perf_counter() - t0)) / (len(ends) - i)
            parts.append(fit_closure(data.first_lags(n), lag_s=lag_s, times_s=tuple(times_s[:n]), cfg=cfg,
                                     windows_of=windows_of, log=log, progress=progress, label=label, seconds=share))
    return parts[0] if len(parts) == 1 else ClosureBands(parts=tuple(parts))


def mirror_axes(mirror: str, data: FitData) -> tuple[str, ...]:
    """The axes a fit reflects its samples across: those of `mirror` ("x", "y", "xy", ""), or for AUTO the axis
    across the mean observed flow of the fitting starts (flow along y: "x"), none where the mean flow runs along
    neither axis (its smaller component over ACROSS of the larger) or there is none (its speed under ACROSS of the
    rms speed: a standing or swaying crowd)."""
    if mirror != AUTO:
        if set(mirror) - {"x", "y"}:
            raise ValueError(f"mirror {mirror!r}: use 'x', 'y', 'xy', '' or {AUTO!r}")
        return tuple(a for a in "xy" if a in mirror)
    observed = np.asarray(data.observed, dtype=bool)
    if data.seen is None:
        frames = np.nan_to_num(data.target[observed])  # [n, ny, nx, 2]
    else:  # the cells the cameras see, [n, 1, 1, 2] (a tilted camera's zeros beyond its footprint are no flow)
        frames = np.nan_to_num(data.target[observed[:, :, None, None] & data.seen[:, None]])[:, None, None]
    if frames.size == 0:
        return ()
    mean = np.abs(frames.mean(axis=(0, 1, 2)))  # [2] |mean u|, |mean v|
    small, large = int(np.argmin(mean)), int(np.argmax(mean))
    rms = float(np.sqrt((frames ** 2).sum(axis=-1).mean()))  # a mean flow is one above ACROSS of the rms speed
    if small == large or mean[large] <= ACROSS * rms or mean[small] > ACROSS * mean[large]:
        return ()
    return ("xy"[small],)


def mirrored(t: torch.Tensor, which: torch.Tensor, axis: str, lagged: bool) -> torch.Tensor:
    """The samples `which` [B] of t reflected across `axis` ("x": x -> -x, u -> -u; "y" alike), the others as they are.

    t: base [B, 2K + 2, ny, nx] (u, v pairs) or, lagged, lead [B, L, lead, ny, nx] / targets [B, L, 2, ny, nx] (u, v
    first). The mass, tau and source channels are scalars: only reflected in space.
    """
    comp, dim = (0, -1) if axis == "x" else (1, -2)
    sign = torch.ones(t.shape[-3], dtype=t.dtype)
    if lagged:
        sign[comp] = -1.0
    else:
        sign[comp::2] = -1.0
    flipped = torch.flip(t, dims=(dim,)) * sign[:, None, None]
    return torch.where(which.reshape(-1, *([1] * (t.dim() - 1))), flipped, t)


def _sample_loss(net: nn.Module, part: Samples, feats: Features, target: np.ndarray, observed: np.ndarray,
                 windows: Windows | None, *, history: int, tau: np.ndarray, mask: torch.Tensor,
                 lag_weights: torch.Tensor, flips: dict[str, torch.Tensor] | None = None,
                 seen: Seen | None = None) -> torch.Tensor:
    """The weighted mean squared misfit over the interior of one Adam step's samples and their lags; flips:
    axis -> [B] bool, the samples reflected across it (`mirrored`); seen: the cells a tilted camera sees (None:
    every cell), a sample's misfit then its mean over the interior cells its camera sees."""
    bases, leads, ys, ws, masks = [], [], [], [], []
    roll, win = part.source == ROLLOUT, part.source == WINDOW
    if roll.any():
        b, t = part.index[roll], part.lags[roll]
        base, lead = feats.starts(b, t)
        bases.append(base)
        leads.append(lead)
        ys.append(torch.from_numpy(target[b[:, None], t]))
        ws.append(lag_weights[t] * torch.from_numpy(observed[b[:, None], t].astype(np.float32)))
        if seen is not None:
            masks.append(seen.rollout_mask(b))
    if win.any():
        base, lead, y, observed_lags = windows.batch(part.index[win], part.lags[win], history=history, tau=tau)
        bases.append(base)
        leads.append(lead)
        ys.append(y)
        ws.append(lag_weights[part.lags[win]] * torch.from_numpy(observed_lags.astype(np.float32)))
        if seen is not None:
            masks.append(seen.interior & windows.seen_of(part.index[win]))
    base, lead, y = torch.cat(bases), torch.cat(leads), torch.cat(ys)
    cells = None if seen is None else torch.from_numpy(np.concatenate(masks))  # [B, ny, nx] bool
    for axis, which in (flips or {}).items():
        base, lead, y = (mirrored(t, which, axis, lagged) for t, lagged in ((base, False), (lead, True), (y, True)))
        if cells is not None:  # the cells seen are mirrored with their sample
            cells = torch.where(which[:, None, None], torch.flip(cells, dims=(-1 if axis == "x" else -2,)), cells)
    out = net(base, lead)  # [B, L, 2, ny, nx], either form
    if cells is None:
        sq = ((out - y) ** 2 * mask).mean(dim=(2, 3, 4))  # [B, L]
    else:  # the mean over the interior cells seen, on the interior's scale: a sample seen whole weighs as before
        on = cells.to(out.dtype)[:, None, None]
        sq = ((out - y) ** 2 * on).mean(dim=(2, 3, 4)) * (mask.sum() / on.sum(dim=(2, 3, 4)).clamp_min(1.0))
    return (sq * torch.cat(ws)).mean()
