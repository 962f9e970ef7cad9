"""Every stage of the pipeline, one module each: its inputs, a frozen parameter dataclass, its outputs.

    synth    trajectories or a named scene -> video.mp4, flow_truth.h5, truth.nc, trajectories
    extract  video                         -> flow.h5
    grid     flow.h5                       -> fields.nc
    train    fields.nc (one or more)       -> model.pt, train_log.json
    predict  model.pt + fields.nc          -> prediction.nc, trajectories.csv (+ flow_pred.h5)
    eval     fields.nc + models (+ flow)   -> metrics.json, metrics.csv, curves.csv, curves.png
    analyze  fields.nc or prediction.nc    -> analysis.nc (+ maps)
    simulate scene (+ model.pt)            -> trajectories, fields.nc, stress map, summary

Each module declares `SPEC` (a `StageSpec`) and `Params`; `run(SPEC, inputs, params, store=...)`
runs any of them through the cache (crowdflow.stages.contract).
"""

from __future__ import annotations

import importlib

from crowdflow.errors import BadInput
from crowdflow.stages.contract import Prepared, Slot, StageSpec, make_params, resolve_inputs, run

NAMES = ("synth", "extract", "grid", "train", "predict", "eval", "analyze", "simulate")


def spec(name: str) -> StageSpec:
    """The StageSpec of a stage by its verb (its module is imported on first use)."""
    if name not in NAMES:
        raise BadInput(f"unknown stage {name!r}", f"valid stage names: {', '.join(NAMES)}")
    return importlib.import_module(f"crowdflow.stages.{name}").SPEC


__all__ = ["NAMES", "Prepared", "Slot", "StageSpec", "make_params", "resolve_inputs", "run", "spec"]
