"""Splits: time and whole-file records, saved with a model; eval refuses frames a model was fitted on."""

from __future__ import annotations

import pytest

from crowdflow.errors import BadInput
from crowdflow.learn.splits import SplitRecord, check_not_fitted, files_record, split_frames, time_record


def test_time_record_cuts_each_file_and_round_trips():
    rec = time_record([("a.nc", "sha-a", 100), ("b.nc", "sha-b", 50)], (0.6, 0.2, 0.2))
    assert [(p.name, p.role, p.start, p.stop) for p in rec.parts[:3]] == [
        ("a.nc", "train", 0, 60), ("a.nc", "val", 60, 80), ("a.nc", "test", 80, 100)]
    assert SplitRecord.from_dict(rec.to_dict()) == rec
    assert [p.role for p in rec.fitted("sha-b")] == ["train", "val"]
    assert split_frames(100, (0.6, 0.2, 0.2)) == (slice(0, 60), slice(60, 80), slice(80, 100))


def test_check_not_fitted_refuses_overlap_with_train_or_val_only():
    rec = time_record([("a.nc", "sha-a", 100)], (0.6, 0.2, 0.2))
    check_not_fitted(rec, "sha-a", (80, 100), model="m", fields="a.nc")  # the test part: fine
    check_not_fitted(rec, "sha-other", (0, 100), model="m", fields="o.nc")  # another file: fine
    with pytest.raises(BadInput, match="validated on frames 60..79 of a.nc") as e:
        check_not_fitted(rec, "sha-a", (70, 100), model="m", fields="a.nc")
    assert "--split 0.6,0.2,0.2" in e.value.line()


def test_files_record_marks_whole_runs():
    rec = files_record([("r1", "s1", 10), ("r2", "s2", 20), ("r3", "s3", 30)], ["train", "val", "test"])
    assert rec.kind == "files" and rec.describe() == "train r1, val r2, test r3"
    with pytest.raises(BadInput, match="trained on frames 0..9 of r1"):
        check_not_fitted(rec, "s1", (0, 10), model="m", fields="r1")
    check_not_fitted(rec, "s3", (0, 30), model="m", fields="r3")
    with pytest.raises(BadInput):
        files_record([("r1", "s1", 10)], ["holdout"])
