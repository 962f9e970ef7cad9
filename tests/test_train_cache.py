"""Residual targets and validation start states are estimated once while the deterministic model is fixed."""

from __future__ import annotations

import torch

import crowdflow.learn.train as T
from crowdflow.learn.data import clips_of, series_from_fields
from crowdflow.learn.model import CrowdMPM, DataScales
from crowdflow.learn.variants import load_variant

from tests.test_train import drifting_blob


def test_residual_targets_are_estimated_once_per_clip_start_while_the_deterministic_model_is_fixed(
        monkeypatch, one_torch_thread):
    s = series_from_fields(drifting_blob(16), label="train")
    model = CrowdMPM(load_variant("full"), DataScales(radius=0.5, velocity_scale=1.0, frame_dt=0.1))
    opts = T.TrainOptions(radius=0.5)
    scenes = [T.scene_for(s)]
    clips = clips_of([s], 3)[9:12]
    calls = []
    real = T.start_people
    monkeypatch.setattr(T, "start_people", lambda *a, **k: calls.append(a[3]) or real(*a, **k))
    cache = T.DeterministicCache()
    first = T.residual_targets(model, [s], scenes, clips, opts=opts, epoch=0, cache=cache)
    assert len(first) == len(clips) and len(calls) == len(clips)
    with torch.no_grad():  # the CVAE learns: the targets stay
        for p in model.residual_parameters():
            p.add_(0.1)
    again = T.residual_targets(model, [s], scenes, clips, opts=opts, epoch=1, cache=cache)
    assert len(calls) == len(clips)
    assert all(torch.equal(a[2], b[2]) for a, b in zip(first, again))
    # a fresh estimate gives the same targets (the cache changes no result)
    fresh = T.residual_targets(model, [s], scenes, clips, opts=opts, epoch=1)
    assert all(torch.allclose(a[2], b[2]) for a, b in zip(first, fresh))
    with torch.no_grad():  # eps / k / alpha moved: every target is estimated again
        model.deterministic_parameters()[0].add_(0.5)
    T.residual_targets(model, [s], scenes, clips, opts=opts, epoch=2, cache=cache)
    assert len(calls) == 3 * len(clips)
