"""One entry as segment tasks and a join (crowdflow.cache.segmented), in one process: the local bytes,
kept segments, a killed writer's leftovers, no entry before the join, two joins of one key."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from crowdflow.cache import Store
from crowdflow.cache.segmented import Opened, join_entry, open_entry, run_segment
from crowdflow.stages import make_params, run, spec
from crowdflow.stages.contract import prepared
from tests.conftest import write_translation_video

SEGMENT = 0.2  # s: 5 frames of a 25 fps clip, so 30 frames are 6 segments


def _clip(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    video = folder / "clip.avi"
    write_translation_video(video, n=30)
    return video


def _open(name: str, inputs: dict, params, store: Store, earlier=None) -> tuple:
    st, prep = prepared(spec(name), inputs, params, store=store, earlier=earlier)
    return st, open_entry(st, inputs=prep.inputs, params=prep.params, store=store, label=prep.label)


def _all(st, opened: Opened) -> list:
    return [run_segment(st, opened, i, last=i == opened.count - 1) for i in range(opened.count)]


def _bytes(store: Store, stage: str) -> dict[str, bytes]:
    return {f.name: f.read_bytes() for e in store.entries(stage) for f in e.path.iterdir() if f.name != "manifest.json"}


@pytest.fixture(scope="module")
def local(tmp_path_factory):
    """extract + grid of a 6-segment clip run the one-process way; (video, store, results)."""
    folder = tmp_path_factory.mktemp("local")
    video = _clip(folder)
    store = Store(folder / "cache")
    ex = run(spec("extract"), {"video": video}, make_params(spec("extract").params, {"segment": SEGMENT},
                                                           stage="extract"), store=store)
    gr = run(spec("grid"), {}, _grid_params(), store=store, earlier={"extract": ex})
    return video, store, {"extract": ex, "grid": gr}


def _grid_params():
    return make_params(spec("grid").params, {"dx": 16, "segment": SEGMENT}, stage="grid")


def _extract_params():
    return make_params(spec("extract").params, {"segment": SEGMENT}, stage="extract")


def test_segment_tasks_give_the_local_bytes(tmp_path, local):
    video, local_store, results = local
    store = Store(tmp_path / "cache")
    st, opened = _open("extract", {"video": video}, _extract_params(), store)
    assert isinstance(opened, Opened) and opened.count == 6
    assert opened.key == results["extract"].entry.key
    ex = join_entry(st, opened, list(reversed(_all(st, opened))))  # records in any order
    assert not ex.cached and ex.entry.manifest["meta"]["segments"] == 6
    assert ex.entry.manifest["meta"] == {**results["extract"].entry.manifest["meta"]}
    st, opened = _open("grid", {}, _grid_params(), store, earlier={"extract": ex})
    assert opened.count >= 2
    gr = join_entry(st, opened, _all(st, opened))
    assert gr.entry.manifest["meta"] == results["grid"].entry.manifest["meta"]
    for stage in ("extract", "grid"):
        assert _bytes(store, stage) == _bytes(local_store, stage)
    assert not list(store.root.glob("*/*/*.work"))  # the work folders went with the joins


def test_a_finished_segment_is_kept_and_a_dead_writer_swept(tmp_path, local):
    video, local_store, _ = local
    store = Store(tmp_path / "cache")
    st, opened = _open("extract", {"video": video}, _extract_params(), store)
    first = run_segment(st, opened, 2, last=False)
    assert first.record["made"] == [2]
    work = store.work_path("extract", opened.key)
    done = work / "segment-000002.h5"
    stamp = done.stat().st_mtime_ns
    dead = work / ".tmp-999999-segment-000003.h5"  # what a worker killed mid-segment leaves
    dead.write_bytes(b"half a segment")
    assert store.load("extract", opened.key) is None  # no entry before the join, only the work folder
    st, again = _open("extract", {"video": video}, _extract_params(), store)  # a rerun, another client
    records = _all(st, again)
    assert records[2].record["kept"] == [2] and records[2].record["made"] == []
    assert done.stat().st_mtime_ns == stamp  # never recomputed
    assert not dead.exists()
    ex = join_entry(st, again, records)
    assert ex.entry.manifest["meta"]["resumed_segments"] == 1
    assert _bytes(store, "extract") == _bytes(local_store, "extract")


def test_the_last_task_goes_on_to_the_end(tmp_path, local):
    """A container whose frame count is short: one task (the last) makes every segment."""
    video, local_store, _ = local
    store = Store(tmp_path / "cache")
    st, opened = _open("extract", {"video": video}, _extract_params(), store)
    one = run_segment(st, opened, 0, last=True)
    assert one.record["made"] == [0, 1, 2, 3, 4, 5]
    join_entry(st, opened, [one])
    assert _bytes(store, "extract") == _bytes(local_store, "extract")


def test_the_second_join_finds_the_entry(tmp_path, local):
    video, _, _ = local
    store = Store(tmp_path / "cache")
    st, a = _open("extract", {"video": video}, _extract_params(), store)
    st, b = _open("extract", {"video": video}, _extract_params(), store)  # both opened before either joined
    assert isinstance(b, Opened)
    done = _all(st, a)
    assert not join_entry(st, a, done).cached
    late = _all(st, b)  # tasks of the second client after the first one's join: nothing computed
    assert all(d.entry_found for d in late) and not store.work_path("extract", a.key).exists()
    assert join_entry(st, b, late).cached
    found = _open("extract", {"video": video}, _extract_params(), store)[1]
    assert not isinstance(found, Opened) and found.cached


def test_a_missing_segment_fails_the_join_and_keeps_the_others(tmp_path, local):
    video, _, _ = local
    store = Store(tmp_path / "cache")
    st, opened = _open("extract", {"video": video}, _extract_params(), store)
    done = _all(st, opened)
    work = store.work_path("extract", opened.key)
    os.unlink(work / "segment-000001.h5")
    from crowdflow.errors import BadInput

    with pytest.raises(BadInput, match="segment 1"):
        join_entry(st, opened, done)
    assert store.load("extract", opened.key) is None
    assert (work / "segment-000000.h5").is_file()  # a rerun goes on from them
