"""`predict`: a model and ONE observed frame of fields in, the next seconds out.

Outputs: prediction.nc (u, v, mass at the asked times, per trial), trajectories.csv (the
people), and with `flow` the predicted per-pixel flow flow_pred.h5 (crowdflow.learn.predict).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from crowdflow.cache.stage import Stage, StageContext
from crowdflow.errors import BadInput
from crowdflow.io import names as N
from crowdflow.io.fields import open_fields
from crowdflow.learn.checkpoint import load_checkpoint
from crowdflow.learn.data import series_from_fields
from crowdflow.learn.inputs import FIELDS_FILE
from crowdflow.learn.predict import (FLOW_FILE, PREDICTION_FILE, TRAJECTORIES_FILE, prediction_times,
                                     predict_to_files, start_index)
from crowdflow.stages.contract import Prepared, Slot, StageSpec, as_input, as_path
from crowdflow.stages.train import MODEL_FILE


@dataclass(frozen=True, kw_only=True)
class Params:
    """Parameters of `predict`.

    Attributes:
        start: time of the observed start frame (s, or `4s`).
        horizon: predict every frame interval up to this (s, or `2s`); times: exact times after the
            start instead (`0.5s,1s,2s`).
        trials: stochastic trials (>= 1); seed: random seed (>= 0); flow: also the per-pixel flow.
    """

    start: float | str = 0.0
    horizon: float | str = "2s"
    times: str | None = None
    trials: int = 10
    seed: int = 0
    flow: bool = False

    def __post_init__(self) -> None:
        if self.trials < 1:
            raise BadInput(f"--trials {self.trials} must be >= 1", "e.g. --trials 10")
        if self.seed < 0:
            raise BadInput(f"--seed {self.seed} must be >= 0", "e.g. --seed 0")
        prediction_times(horizon=self.horizon, times=self.times, frame_dt=1.0)  # parses both


def _compute(ctx: StageContext) -> dict:
    import torch
    torch.set_num_threads(1)  # many small ops: one thread is fastest (see TrainOptions.threads)
    p = ctx.params
    ck = load_checkpoint(as_path(ctx.inputs["model"], MODEL_FILE))
    fields = open_fields(as_path(ctx.inputs["fields"], FIELDS_FILE))
    return predict_to_files(ck, fields, ctx.out_dir, start=p["start"], horizon=p["horizon"], times=p["times"],
                            trials=int(p["trials"]), seed=int(p["seed"]), flow=bool(p["flow"]))


def _prepare(inputs: dict[str, Any], params: Params) -> Prepared:
    """Fail fast (before the cache) on a foreign checkpoint, other units, a bad horizon or start."""
    model, fields = inputs["model"], inputs["fields"]
    ds = open_fields(as_path(fields, FIELDS_FILE))
    load_checkpoint(as_path(model, MODEL_FILE)).check_units(str(ds.attrs.get(N.ATTR_SPACE_UNITS, "px")),
                                                            ds.attrs.get(N.ATTR_PX_PER_M))
    start_index(ds, params.start)
    prediction_times(horizon=params.horizon, times=params.times, frame_dt=series_from_fields(ds).frame_dt)
    outputs = (PREDICTION_FILE, TRAJECTORIES_FILE) + ((FLOW_FILE,) if params.flow else ())
    return Prepared(inputs={"model": as_input(model), "fields": as_input(fields)}, params=asdict(params),
                    label=f"start {params.start}", outputs=outputs)


SPEC = StageSpec(stage=Stage(name="predict", version=1, fn=_compute, outputs=(PREDICTION_FILE, TRAJECTORIES_FILE)),
                 params=Params,
                 slots=(Slot("model", upstream=("train",), hint="run `crowdflow train` first, or pass --model"),
                        Slot("fields", upstream=("grid",), hint="run `crowdflow grid` first, or pass --fields")),
                 prepare=_prepare)
