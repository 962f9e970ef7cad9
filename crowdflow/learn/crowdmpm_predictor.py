"""CrowdMPM behind the `Predictor` protocol: `fit` trains a variant, `predict` rolls it out.

So `eval` (and anyone else) can run a CrowdMPM variant exactly like a baseline:

    p = CrowdMPMPredictor.from_variant("crowd", radius=0.2, epochs=10)
    p.fit(train_fields, val_fields)
    p.predict(fields, start, times, trials=10, seed=0)  # [trials, T, ny, nx, 2]

A model.pt that `crowdflow train` already wrote is wrapped by `crowdflow.evaluate.trained.TrainedModel`.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from crowdflow.errors import BadInput
from crowdflow.learn.checkpoint import Checkpoint
from crowdflow.learn.data import series_from_fields
from crowdflow.learn.model import CrowdMPM, DataScales
from crowdflow.learn.predict import rollout_trials
from crowdflow.learn.train import TrainOptions, train
from crowdflow.learn.variants import Variant, load_variant


class CrowdMPMPredictor:
    """A CrowdMPM variant as a Predictor (see crowdflow.evaluate.predictor)."""

    n_input_frames = 1

    def __init__(self, variant: Variant, *, options: TrainOptions, checkpoint: Checkpoint | None = None) -> None:
        self.variant = variant
        self.options = options
        self.checkpoint = checkpoint
        self.name = variant.name
        self.stochastic = variant.stochastic

    @classmethod
    def from_variant(cls, name: str, *, radius: float, epochs: int = 10, seed: int = 0, **options) -> CrowdMPMPredictor:
        return cls(load_variant(name), options=TrainOptions(radius=radius, epochs=epochs, seed=seed, **options))

    @property
    def n_params(self) -> int:
        if self.checkpoint is not None:
            return int(sum(v.numel() for v in self.checkpoint.weights.values()))
        return CrowdMPM(self.variant, DataScales(radius=1.0, velocity_scale=1.0)).n_params

    def fit(self, train_fields: list[xr.Dataset], val_fields: list[xr.Dataset]) -> None:
        """Train the variant (once: a fitted predictor keeps its checkpoint)."""
        if self.checkpoint is not None:
            return
        tr = [series_from_fields(ds, label=f"train{k}") for k, ds in enumerate(train_fields)]
        va = [series_from_fields(ds, label=f"val{k}") for k, ds in enumerate(val_fields)]
        self.checkpoint = train(self.variant, tr, va, opts=self.options)

    def predict(self, fields: xr.Dataset, start: int, times: np.ndarray, *, trials: int = 1,
                seed: int = 0) -> np.ndarray:
        if self.checkpoint is None:
            raise BadInput(f"the {self.name} model is not trained", "call fit first or load a checkpoint")
        vel, _, _ = rollout_trials(self.checkpoint, fields.isel(time=slice(0, start + 1)), start,
                                   np.asarray(times, dtype=float), trials=trials, seed=seed)
        return vel
