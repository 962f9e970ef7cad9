"""A compact SimVP-style video predictor of velocity fields (Gao et al., CVPR 2022), as a baseline.

SimVP is a CNN encoder applied to each input frame, a translator that mixes the frames'
features stacked along channels, and a CNN decoder applied to each output frame. Here, on the
last `N_IN` = 10 observed velocity fields (as the paper's video baselines take 10 flow frames):

    encoder   per frame   2 -> C, two 3 x 3 convolutions, GroupNorm, SiLU
    translator            N_IN C -> H -> H -> N_OUT C, 3 x 3 convolutions with a residual block
    decoder   per frame   C -> C -> 2, plus the last observed field (it predicts the change)

It predicts N_OUT = 10 frames at once and rolls forward on its own output for longer horizons
(a discrete-time model: predictions exist only at whole frames; asked for another time, it
returns the nearest frame). Trained with Adam on every window of N_IN + N_OUT consecutive
training frames, the best validation state kept; small enough to train in about a minute on
2 CPU cores on the usual grids.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
import xarray as xr
from torch import nn

from crowdflow.errors import BadInput
from crowdflow.limits import torch_threads
from crowdflow.io import names as N
from crowdflow.io.framerate import frame_rate
from crowdflow.evaluate.metrics import velocity_of
from crowdflow.nn.blocks import conv_block

N_IN = 10
N_OUT = 10


@dataclass(frozen=True, kw_only=True)
class SimVPConfig:
    """Attributes:
        channels: feature channels per frame (C); hidden: translator channels (H).
        epochs: passes over the training windows (a fixed amount of work, so a fit is the same on a
            busy machine as on a quiet one: at 60 s of wall clock the fit used to stop after 21 of 40
            epochs on the demo, and fewer under load); max_seconds: a guard against runaway fits only
            (the log says when it stopped a fit).
        lr: Adam learning rate; batch: windows per step; seed: initialisation and shuffling.
    """

    channels: int = 16
    hidden: int = 64
    epochs: int = 40
    max_seconds: float = 900.0
    lr: float = 2e-3
    batch: int = 16
    seed: int = 0


class SimVPNet(nn.Module):
    """[B, N_IN, 2, ny, nx] normalised fields -> [B, N_OUT, 2, ny, nx] normalised fields."""

    def __init__(self, cfg: SimVPConfig) -> None:
        super().__init__()
        c, h = cfg.channels, cfg.hidden
        self.encoder = nn.Sequential(conv_block(2, c), conv_block(c, c))
        self.translator_in = conv_block(N_IN * c, h)
        self.translator_mid = nn.Sequential(conv_block(h, h), nn.Conv2d(h, h, 3, padding=1))
        self.translator_out = nn.Conv2d(h, N_OUT * c, 3, padding=1)
        self.decoder = nn.Sequential(conv_block(c, c), nn.Conv2d(c, 2, 3, padding=1))
        self.c = c

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, _, ny, nx = x.shape
        z = self.encoder(x.reshape(b * t, 2, ny, nx)).reshape(b, t * self.c, ny, nx)
        z = self.translator_in(z)
        z = torch.nn.functional.silu(z + self.translator_mid(z))
        z = self.translator_out(z).reshape(b * N_OUT, self.c, ny, nx)
        dv = self.decoder(z).reshape(b, N_OUT, 2, ny, nx)
        return x[:, -1:] + dv


def _as_frames(ds: xr.Dataset) -> np.ndarray:
    """[n, 2, ny, nx] velocities, NaN as 0."""
    return np.nan_to_num(np.moveaxis(velocity_of(ds, slice(None)), -1, 1)).astype(np.float32)


def _windows(ds: xr.Dataset, length: int) -> np.ndarray:
    """Start indices of windows of `length` evenly spaced frames (dropped frames break a window)."""
    t = ds[N.DIM_TIME].values
    if len(t) < length:
        return np.zeros(0, dtype=int)
    dt = np.diff(t)
    step = np.median(dt)
    even = np.abs(dt - step) <= 0.25 * step  # [n-1] pair k..k+1 is one frame apart
    run = np.convolve(even.astype(int), np.ones(length - 1, dtype=int), mode="valid")  # pairs even per window
    return np.flatnonzero(run == length - 1)


class SimVP:
    """The SimVP-style baseline as a `Predictor` (deterministic, 10 input frames)."""

    name = "simvp"
    n_input_frames = N_IN
    stochastic = False

    def __init__(self, cfg: SimVPConfig | None = None) -> None:
        self.cfg = cfg or SimVPConfig()
        self.net: SimVPNet | None = None
        self.scale = 1.0
        self.fps = 0.0
        self.shape: tuple[int, int] | None = None
        self.log: dict = {}

    @property
    def n_params(self) -> int:
        net = self.net or SimVPNet(self.cfg)
        return sum(p.numel() for p in net.parameters())

    def _dataset(self, parts: list[xr.Dataset]) -> tuple[torch.Tensor, np.ndarray]:
        frames, index = [], []
        offset = 0
        for ds in parts:
            f = _as_frames(ds)
            w = _windows(ds, N_IN + N_OUT)
            frames.append(f)
            index.append(w + offset)
            offset += len(f)
        if not frames:
            return torch.zeros(0), np.zeros(0, dtype=int)
        return torch.from_numpy(np.concatenate(frames)) / self.scale, np.concatenate(index)

    def fit(self, train: list[xr.Dataset], val: list[xr.Dataset]) -> None:
        with torch_threads(1):  # its tensors are small: extra threads only contend
            self._fit(train, val)

    def _fit(self, train: list[xr.Dataset], val: list[xr.Dataset]) -> None:
        cfg = self.cfg
        if not train:
            raise BadInput("simvp needs training frames", "give a training split")
        shapes = {(ds.sizes[N.DIM_Y], ds.sizes[N.DIM_X]) for ds in [*train, *val]}
        if len(shapes) > 1:
            raise BadInput(f"simvp needs every split on one grid, got {sorted(shapes)}", "grid them alike")
        self.shape = shapes.pop()
        self.fps = frame_rate(train[0], where="the training fields")
        allv = np.concatenate([_as_frames(ds).ravel() for ds in train])
        self.scale = float(np.sqrt(np.mean(allv**2))) or 1.0
        x_tr, i_tr = self._dataset(train)
        x_va, i_va = self._dataset(val)
        if len(i_tr) == 0:
            raise BadInput(f"simvp needs runs of {N_IN + N_OUT} evenly spaced training frames and found none",
                           "use a longer training split (SimVP cannot train across dropped frames)")
        torch.manual_seed(cfg.seed)
        rng = np.random.default_rng(cfg.seed)
        net = SimVPNet(cfg)
        opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, cfg.epochs))
        best, best_state, t0, epochs = np.inf, None, time.perf_counter(), 0
        for epoch in range(cfg.epochs):
            net.train()
            order = rng.permutation(i_tr)
            for k in range(0, len(order), cfg.batch):
                x, y = _batch(x_tr, order[k:k + cfg.batch])
                loss = torch.mean((net(x) - y) ** 2)
                opt.zero_grad()
                loss.backward()
                opt.step()
                if time.perf_counter() - t0 > cfg.max_seconds:
                    break
            sched.step()
            epochs = epoch + 1
            score = _val_loss(net, x_va, i_va) if len(i_va) else float(loss.detach())
            if score < best:
                best, best_state = score, {k: v.detach().clone() for k, v in net.state_dict().items()}
            if time.perf_counter() - t0 > cfg.max_seconds:
                break
        net.load_state_dict(best_state)
        net.eval()
        self.net = net
        self.log = {"epochs": epochs, "val_loss": best, "seconds": time.perf_counter() - t0,
                    "windows": int(len(i_tr)), "stopped_by_time": epochs < cfg.epochs}

    def predict(self, fields: xr.Dataset, start: int, times: np.ndarray, *, trials: int = 1,
                seed: int = 0) -> np.ndarray:
        from crowdflow.evaluate.predictor import check_start, repeat_trials

        self._check(fields)
        check_start(fields, start, N_IN, self.name)
        pred = self._roll(fields, np.array([start]), np.asarray(times)[None])
        return repeat_trials(pred[0], trials)

    def predict_starts(self, fields: xr.Dataset, starts: np.ndarray, times: np.ndarray, *,
                       trials: int = 1, seed: int = 0) -> np.ndarray:
        """`predict` from every start in one forward pass per N_OUT frames: -> [S, trials, T, ny, nx, 2]."""
        from crowdflow.evaluate.predictor import check_starts, repeat_starts

        self._check(fields)
        starts = check_starts(fields, starts, N_IN, self.name)
        return repeat_starts(self._roll(fields, starts, np.asarray(times)), trials)

    def _check(self, fields: xr.Dataset) -> None:
        if self.net is None:
            raise BadInput("simvp was not fitted", "call fit(train, val) first")
        shape = (fields.sizes[N.DIM_Y], fields.sizes[N.DIM_X])
        if shape != self.shape:
            raise BadInput(f"simvp was trained on a {self.shape[1]} x {self.shape[0]} grid, the fields are "
                           f"{shape[1]} x {shape[0]}", "evaluate on fields gridded like the training ones")

    def _roll(self, fields: xr.Dataset, starts: np.ndarray, times: np.ndarray) -> np.ndarray:
        """[S, T, ny, nx, 2] predictions from starts [S] at times [S, T] (the nearest whole frames)."""
        steps = np.maximum(1, np.round(times * self.fps).astype(int))  # [S, T] frames ahead
        window = (starts[:, None] - N_IN + 1 + np.arange(N_IN)[None]).ravel()  # [S N_IN]
        frames = np.nan_to_num(np.moveaxis(velocity_of(fields, window), -1, 1)).astype(np.float32)
        x = torch.from_numpy(frames.reshape(len(starts), N_IN, *frames.shape[1:])) / self.scale  # [S, N_IN, 2, ny, nx]
        out = []
        with torch.no_grad(), torch_threads(1):
            while len(out) * N_OUT < steps.max():
                y = self.net(x)
                out.append(y)
                x = y[:, -N_IN:] if N_OUT >= N_IN else torch.cat((x[:, N_OUT:], y), dim=1)
        seq = torch.cat(out, dim=1).numpy() * self.scale  # [S, k N_OUT, 2, ny, nx]
        picked = seq[np.arange(len(starts))[:, None], steps - 1]  # [S, T, 2, ny, nx]
        return np.moveaxis(picked, 2, -1)

    def fit_params(self) -> dict:
        import dataclasses

        return {"version": 1, "config": dataclasses.asdict(self.cfg), "n_in": N_IN, "n_out": N_OUT}

    def fit_state(self) -> dict:
        return {"weights": self.net.state_dict(), "scale": float(self.scale), "fps": float(self.fps),
                "shape": list(self.shape), "log": {k: float(v) for k, v in self.log.items()}}

    def load_fit_state(self, state: dict) -> None:
        net = SimVPNet(self.cfg)
        net.load_state_dict(state["weights"])
        net.eval()
        self.net = net
        self.scale, self.fps = float(state["scale"]), float(state["fps"])
        self.shape = tuple(int(v) for v in state["shape"])
        self.log = dict(state["log"])


def _batch(x: torch.Tensor, idx: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    w = torch.as_tensor(idx)[:, None] + torch.arange(N_IN + N_OUT)[None]
    seq = x[w]  # [B, N_IN + N_OUT, 2, ny, nx]
    return seq[:, :N_IN], seq[:, N_IN:]


def _val_loss(net: SimVPNet, x: torch.Tensor, idx: np.ndarray, limit: int = 64) -> float:
    net.eval()
    sel = idx[np.linspace(0, len(idx) - 1, min(limit, len(idx))).astype(int)]
    with torch.no_grad():
        xb, yb = _batch(x, sel)
        return float(torch.mean((net(xb) - yb) ** 2))
