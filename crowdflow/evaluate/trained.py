"""A trained CrowdMPM variant (model.pt) as a `Predictor`, so `eval` and `bench` can give it a row."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import xarray as xr

from crowdflow.errors import BadInput
from crowdflow.io import names as N
from crowdflow.evaluate.predictor import Predictor, workers_now


class TrainedModel:
    """A trained CrowdMPM variant (model.pt) as a Predictor: rolled out from the people estimated
    from the K observed frames up to the start (K of its training, `n_input_frames`).

    Uses the training stage's own rollout (`crowdflow.learn.predict.rollout_trials`), so eval
    and `crowdflow predict` give the same fields.
    """

    def __init__(self, path: Path) -> None:
        from crowdflow.learn.assimilate import assimilation_of
        from crowdflow.learn.checkpoint import load_checkpoint

        self.scene_spec = None  # the target's scene (eval sets it: --scene, else the dataset's), else the trained one

        self.path = Path(path)
        self.checkpoint = load_checkpoint(self.path)
        self.name = self.checkpoint.variant.name
        dropped = float(self.checkpoint.train_params.get("drop_frames", 0.0) or 0.0)
        if dropped > 0:  # a robustness row (paper table 2): say how it was trained
            self.name = f"{self.name} (drop {dropped:g})"
        self.stochastic = bool(self.checkpoint.variant.stochastic)
        self.n_params = int(self.checkpoint.model().n_params)
        self.n_input_frames = assimilation_of(self.checkpoint.train_params).k

    def fit(self, train: list[xr.Dataset], val: list[xr.Dataset]) -> None:
        """Trained already (by `crowdflow train`)."""

    def predict(self, fields: xr.Dataset, start: int, times: np.ndarray, *, trials: int = 1,
                seed: int = 0) -> np.ndarray:
        return self.predict_mass(fields, start, times, trials=trials, seed=seed)[0]

    @property
    def person_radius(self) -> float:
        """The particle radius r_p (space units): a predicted mass / (pi r_p^2) is its people."""
        return float(self.checkpoint.scales.radius)

    def predict_mass(self, fields: xr.Dataset, start: int, times: np.ndarray, *, trials: int = 1,
                     seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(velocity [trials, T, ny, nx, 2], mass [trials, T, ny, nx]): the P2G mass of the persons the people
        stand for too (crowd area per cell, space units^2, `crowdflow.learn.model.observe_persons`), for the
        danger forecast."""
        from crowdflow.learn.predict import rollout_trials

        try:
            vel, mass, _ = rollout_trials(self.checkpoint, fields.isel({N.DIM_TIME: slice(0, start + 1)}), start,
                                          np.asarray(times, dtype=float), trials=trials, seed=seed,
                                          scene_spec=self.scene_spec, persons=True)
        except BadInput as exc:
            if "no crowd" not in exc.message:
                raise
            vel = np.zeros((trials, len(times), fields.sizes[N.DIM_Y], fields.sizes[N.DIM_X], 2))
            mass = np.zeros(vel.shape[:-1])
        return vel, mass

    def predict_starts(self, fields: xr.Dataset, starts: np.ndarray, times: np.ndarray, *, trials: int = 1,
                       seed: int = 0) -> np.ndarray:
        """`predict` from every start (start s seeded seed + s, as eval seeds `predict`), the model and
        scene built once and the rollouts batched (`crowdflow.learn.predict.rollout_starts`):
        -> [S, trials, T, ny, nx, 2]."""
        return self.predict_starts_mass(fields, starts, times, trials=trials, seed=seed)[0]

    def predict_starts_mass(self, fields: xr.Dataset, starts: np.ndarray, times: np.ndarray, *, trials: int = 1,
                            seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """`predict_mass` from every start, batched like `predict_starts`: ([S, trials, T, ny, nx, 2],
        [S, trials, T, ny, nx])."""
        from crowdflow.learn.predict import rollout_starts

        starts = np.asarray(starts, dtype=int)
        vel, mass, _ = rollout_starts(self.checkpoint, fields, starts, np.asarray(times, dtype=float), trials=trials,
                                      seeds=seed + starts, scene_spec=self.scene_spec, persons=True,
                                      workers=workers_now())
        return vel, mass


def load_model(path: Path) -> Predictor:
    """A trained CrowdMPM variant from its model.pt, as a Predictor."""
    return TrainedModel(path)


def unique_names(models: list[Predictor]) -> list[Predictor]:
    """Two models of one variant get their file's name in the row name, or for a cache entry's model.pt its
    folder's (the key's first characters): a relative model.pt gave "fluid ()", and two files of one folder the
    same name."""
    seen: dict[str, int] = {}
    for m in models:
        seen[m.name] = seen.get(m.name, 0) + 1
    for m in models:
        if seen[m.name] > 1 and isinstance(m, TrainedModel):
            label = m.path.name if m.path.name != "model.pt" else m.path.resolve().parent.name[:8]
            m.name = f"{m.name} ({label})"
    return models
