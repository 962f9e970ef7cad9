"""Fitted baselines as cached artifacts: a second `eval` on the same training split reuses the fit.

A baseline that can be cached has `fit_params()` (its JSON-able configuration), `fit_state()`
(what fit learned: tensors, numbers, strings) and `load_fit_state(state)`. Its fit is the `fit`
stage's artifact `fit.pt`, keyed by the baseline's name and parameters and by the content of the
training and validation fields (so another horizon, trial count or stride finds it again).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib

import numpy as np
import torch
import xarray as xr

from crowdflow.cache.hashing import canonical_json
from crowdflow.cache.stage import Stage, StageContext, run_stage

FIT_FILE = "fit.pt"


def fields_hash(ds: xr.Dataset) -> str:
    """Content hash of a (possibly sliced) fields Dataset: every variable, the time axis and the attributes."""
    h = hashlib.blake2b(digest_size=16)
    for name in sorted(ds.data_vars):
        h.update(name.encode())
        h.update(np.ascontiguousarray(ds[name].values).tobytes())
    for name in sorted(ds.coords):
        h.update(name.encode())
        h.update(np.ascontiguousarray(ds[name].values).tobytes())
    h.update(canonical_json({k: str(v) for k, v in ds.attrs.items()}).encode())
    return h.hexdigest()


def cacheable(p) -> bool:
    return all(hasattr(p, m) for m in ("fit_params", "fit_state", "load_fit_state"))


def _fit_fn(ctx: StageContext, *, predictor, train, val) -> dict:
    predictor.fit(train, val)
    torch.save(predictor.fit_state(), ctx.output(FIT_FILE))
    return {"baseline": predictor.name}


FIT = Stage(name="fit", version=1, fn=_fit_fn, outputs=(FIT_FILE,))


def fit_cached(p, train: list[xr.Dataset], val: list[xr.Dataset], *, store=None) -> bool:
    """Fit p, or load its fit from the store; True where it was found there."""
    if store is None or not cacheable(p):
        p.fit(train, val)
        return False
    params = {"baseline": p.name, "params": p.fit_params(), "train": [fields_hash(d) for d in train],
              "val": [fields_hash(d) for d in val]}
    stage = dataclasses.replace(FIT, fn=functools.partial(_fit_fn, predictor=p, train=train, val=val))
    result = run_stage(stage, inputs={}, params=params, store=store, label=p.name)
    if result.cached:
        p.load_fit_state(torch.load(result.primary, weights_only=True))
    return result.cached
