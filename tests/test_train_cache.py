"""Residual targets and validation start states are estimated once while the deterministic model is fixed."""

from __future__ import annotations

import pytest
import torch

import crowdflow.learn.train as T
from crowdflow.errors import BadInput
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
    real = T.starts_people
    monkeypatch.setattr(T, "starts_people", lambda *a, **k: calls.extend(c.start for c in a[3]) or real(*a, **k))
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


def test_start_states_estimated_together_are_each_clips_own_with_dropped_frames(one_torch_thread):
    """Training estimates the start people of a batch's clips together (`starts_people`): each clip's
    are those `start_people` gives it alone, dropped frames (--drop-frames) left out of the windows as there."""
    s = series_from_fields(drifting_blob(16), label="train", drop_frames=0.3, seed=2)
    assert not bool(s.valid.all())
    model = CrowdMPM(load_variant("full"), DataScales(radius=0.5, velocity_scale=1.0, frame_dt=0.1))
    opts = T.TrainOptions(radius=0.5)
    scenes = [T.scene_for(s)]
    clips = [c for c in clips_of([s], 3) if c.start >= 4][:4]
    seeds = [7, 3, 5, 1]
    together = T.starts_people(model, [s], scenes, clips, opts=opts, seeds=seeds)
    for c, seed, got in zip(clips, seeds, together):
        alone = T.start_people(model, s, scenes[0], c.start, opts=opts, seed=seed)
        assert got.n == alone.n > 0
        for name in ("x", "v", "C", "J"):
            torch.testing.assert_close(getattr(got, name), getattr(alone, name), rtol=1e-5, atol=1e-5)


def test_a_clip_longer_than_the_training_fields_is_refused(one_torch_thread):
    """--clip 100s on 1.5 s of training frames cut every clip at the series' end and recorded clip_s 100."""
    s = series_from_fields(drifting_blob(16), label="train")
    with pytest.raises(BadInput, match=r"--clip 100 s is longer than the training fields' 1.5 s; give at most"):
        T.train(load_variant("crowd"), [s], [s], opts=T.TrainOptions(radius=0.5, clip_s=100.0, epochs=1))
    T.train(load_variant("crowd"), [s], [s], opts=T.TrainOptions(radius=0.5, clip_s=1.5, epochs=1))


def test_fields_too_short_to_validate_on_are_refused_and_cache_nothing(tmp_path):
    """5 frames split 60/20/20 left one validation frame: the part was dropped, training kept no best epoch
    (val loss inf), cached that model, and showing it crashed on every rerun (exit 1)."""
    from typer.testing import CliRunner

    from crowdflow.cli.main import app
    from crowdflow.io.fields import write_fields

    write_fields(drifting_blob(5), tmp_path / "five.nc")
    res = CliRunner().invoke(app, ["train", "--fields", str(tmp_path / "five.nc"), "--model", "fluid", "--epochs",
                                   "1", "--no-correction", "--radius", "0.5", "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 2 and "has 1 validation frame(s): too few to validate on" in res.output, res.output
    assert "grid a longer video (at least 10 frames)" in res.output
    assert not list((tmp_path / "c").rglob("model.pt"))


def test_a_radius_no_person_has_is_refused_before_sampling(tmp_path):
    """--radius 0.01 px in 20 px cells sampled a million people per cell: out of memory, killed without a word."""
    from typer.testing import CliRunner

    from crowdflow.cli.main import app
    from crowdflow.io.fields import write_fields

    write_fields(drifting_blob(16), tmp_path / "f.nc")
    res = CliRunner().invoke(app, ["train", "--fields", str(tmp_path / "f.nc"), "--model", "fluid", "--epochs", "1",
                                   "--no-correction", "--radius", "0.001", "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 2 and "--radius 0.001 samples about" in res.output and "(at most 100)" in res.output
