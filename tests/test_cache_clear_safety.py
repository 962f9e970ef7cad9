"""`cache clear` removes only what the cache wrote; damaged entries are listed, shown and verified in plain words.

Sweep 18, findings 1, 2 and 18: `cache clear` removed the whole `--cache-dir` (a folder that was no
cache, or a cache holding other files), and a damaged entry was invisible to `cache list` and `show`.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from crowdflow.cache.store import MANIFEST, Store, host_tag
from crowdflow.cli.main import app

runner = CliRunner()
GRID, ANALYZE = "c7" + "1" * 30, "30" + "2" * 30


def _entry(store: Store, stage: str, key: str) -> Path:
    tmp = store.tempdir(stage, key)
    (tmp / "out.txt").write_text("data")
    return store.commit(tmp, stage, key, {"stage": stage, "key": key, "label": "in.txt"}).path


def _cache(root: Path) -> Store:
    """A cache with one grid and one analyze entry."""
    store = Store(root)
    _entry(store, "grid", GRID)
    _entry(store, "analyze", ANALYZE)
    return store


def _cli(*args: str):
    return runner.invoke(app, ["cache", *args])


def _files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


# --- finding 1: a folder that is no cache ------------------------------------------------------------

@pytest.mark.parametrize("stage", [[], ["grid"]])
def test_a_folder_that_is_no_cache_is_refused_and_nothing_removed(tmp_path, stage):
    d = tmp_path / "D"
    (d / "grid" / "myproj").mkdir(parents=True)
    (d / "grid" / "myproj" / "notes.txt").write_text("x")
    (d / "top.txt").write_text("y")
    res = _cli("clear", *stage, "--cache-dir", str(d))
    assert res.exit_code == 2, res.output
    said = f"error: {d} is not a crowdflow cache (no artifacts in it): nothing was removed; check --cache-dir"
    assert said in res.output
    assert _files(d) == ["grid/myproj/notes.txt", "top.txt"]


@pytest.mark.parametrize("make", [True, False])
def test_an_empty_or_missing_cache_has_nothing_to_clear(tmp_path, make):
    d = tmp_path / "c"
    if make:
        (d / "grid").mkdir(parents=True)
    res = _cli("clear", "--cache-dir", str(d))
    assert res.exit_code == 0 and "nothing to clear" in res.output, res.output
    assert d.is_dir() == make


# --- finding 2: files the cache does not own ---------------------------------------------------------

def _cache_with_foreign_files(root: Path):
    """`_cache` with a user's README at the top and a project folder inside the grid stage's folder."""
    store = _cache(root)
    (root / "README.txt").write_text("mine")
    (root / "grid" / "myproj").mkdir()
    (root / "grid" / "myproj" / "notes.txt").write_text("precious")
    return store


def test_clear_keeps_foreign_files_and_the_root(tmp_path):
    root = tmp_path / "c"
    store = _cache_with_foreign_files(root)
    res = _cli("clear", "--cache-dir", str(root))
    assert res.exit_code == 0, res.output
    assert "removed 2 artifact(s)" in res.output
    assert "kept 2 file(s) that are not artifacts: README.txt, grid/myproj/notes.txt" in res.output
    assert _files(root) == ["README.txt", "grid/myproj/notes.txt"]
    assert not (root / "analyze").exists() and not store.entry_path("grid", GRID).parent.exists()


def test_clear_of_a_stage_keeps_foreign_files_and_the_other_stages(tmp_path):
    root = tmp_path / "c"
    store = _cache_with_foreign_files(root)
    res = _cli("clear", "grid", "--cache-dir", str(root))
    assert res.exit_code == 0, res.output
    assert "removed 1 artifact(s)" in res.output and "kept 1 file(s) that are not artifacts: grid/myproj/notes.txt" \
        in res.output
    assert "README" not in res.output
    assert (root / "README.txt").is_file() and (root / "grid" / "myproj" / "notes.txt").is_file()
    assert [e.key for e in store.entries()] == [ANALYZE]


def test_clear_removes_leftovers_of_killed_runs_but_not_lookalikes(tmp_path):
    root = tmp_path / "c"
    store = _cache(root)
    parent = store.entry_path("grid", GRID).parent
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (parent / f".tmp-{GRID[:8]}-{dead.pid}-{host_tag()}-x").mkdir()
    (parent / f"{'c7' + '3' * 30}.lock").write_text("")
    store.work_path("grid", "c7" + "4" * 30).mkdir()
    (parent / "notes.lock").write_text("not a key")  # named like a lock, not as the cache names one
    (parent / ("c7" + "5" * 30)).mkdir()  # a key folder without a manifest: not an entry
    (parent / ("c7" + "5" * 30) / "mine.txt").write_text("x")
    res = _cli("clear", "--cache-dir", str(root))
    assert res.exit_code == 0, res.output
    assert "removed 2 artifact(s) and 3 leftover(s) of unfinished runs" in res.output
    assert _files(root) == [f"grid/c7/{'c7' + '5' * 30}/mine.txt", "grid/c7/notes.lock"]


def test_clear_leaves_what_a_running_stage_uses(tmp_path):
    import fcntl

    root = tmp_path / "c"
    store = _cache(root)
    key = "c7" + "6" * 30
    (store.work_path("grid", key) / "segment-000000.h5").parent.mkdir()
    (store.work_path("grid", key) / "segment-000000.h5").write_bytes(b"x")
    with open(store.entry_path("grid", key).parent / f"{key}.lock", "a+") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        res = _cli("clear", "--cache-dir", str(root))
    assert res.exit_code == 0 and "removed 2 artifact(s)" in res.output, res.output
    assert "left 2 item(s) a running crowdflow is using" in res.output
    assert store.work_path("grid", key).is_dir()


def test_verify_leaves_files_named_like_the_caches_own(tmp_path):
    root = tmp_path / "c"
    store = _cache(root)
    parent = store.entry_path("grid", GRID).parent
    (parent / "notes.lock").write_text("mine")
    (parent / "plan.work").mkdir()
    (parent / "plan.work" / "a.txt").write_text("mine")
    res = _cli("verify", "--cache-dir", str(root))
    assert res.exit_code == 0 and "2 artifact(s) verified" in res.output, res.output
    assert (parent / "notes.lock").is_file() and (parent / "plan.work" / "a.txt").is_file()


def test_clear_of_one_key_removes_only_that_entry(tmp_path):
    root = tmp_path / "c"
    store = _cache(root)
    res = _cli("clear", GRID[:6], "--cache-dir", str(root))
    assert res.exit_code == 0 and "removed 1 artifact(s)" in res.output, res.output
    assert [e.key for e in store.entries()] == [ANALYZE]
    res = _cli("clear", "abcdef", "--cache-dir", str(root))
    assert res.exit_code == 2 and "no cached artifact has a key starting with 'abcdef'" in res.output


# --- finding 18: damaged entries ---------------------------------------------------------------------

def _truncate(path: Path) -> None:
    path.write_text(path.read_text()[:40])


def _no_outputs(path: Path) -> None:
    m = json.loads(path.read_text())
    del m["outputs"]
    path.write_text(json.dumps(m))


DAMAGE = [
    (_truncate, "manifest.json is not valid JSON"),
    (lambda p: p.write_text("[1, 2]"), "manifest.json is not a JSON object"),
    (_no_outputs, "manifest.json has no 'outputs'"),
    (lambda p: (p.parent / "out.txt").unlink(), "output out.txt is missing"),
]


@pytest.fixture(params=DAMAGE, ids=["truncated", "not-an-object", "no-outputs", "missing-output"])
def damaged(request, tmp_path) -> tuple[Path, str]:
    root = tmp_path / "c"
    store = _cache(root)
    damage, reason = request.param
    damage(store.entry_path("grid", GRID) / MANIFEST)
    return root, reason


def test_a_damaged_entry_is_listed_as_damaged(damaged):
    root, reason = damaged
    res = _cli("list", "--cache-dir", str(root))
    assert res.exit_code == 0, res.output
    assert f"damaged: {reason}" in res.output and GRID[:8] in res.output
    assert "1 artifact(s), 1 damaged" in res.output


def test_show_of_a_damaged_entry_says_so_and_how_to_fix_it(damaged):
    root, reason = damaged
    res = _cli("show", GRID[:4], "--cache-dir", str(root))
    assert res.exit_code == 2
    assert f"error: grid {GRID[:8]} is damaged: {reason}; remove it with `crowdflow cache clear {GRID[:8]}`, " \
           "or rerun the grid stage with --force" in res.output


def test_verify_names_the_damage_in_plain_words(damaged):
    root, reason = damaged
    res = _cli("verify", "--cache-dir", str(root))
    assert res.exit_code == 1
    assert f"corrupt grid {GRID[:8]}: {reason}; removed" in res.output
    assert "1 artifact(s) verified, 1 corrupt removed" in res.output
    assert "(" + "'outputs')" not in res.output and "list indices" not in res.output


def test_a_damaged_entry_is_cleared_by_its_key(damaged):
    root, _ = damaged
    res = _cli("clear", GRID[:8], "--cache-dir", str(root))
    assert res.exit_code == 0 and "removed 1 artifact(s)" in res.output, res.output
    assert not (root / "grid").exists() and Store(root).damaged() == []


def test_a_stage_whose_upstream_is_damaged_says_so(damaged):
    from crowdflow.cache.stage import upstream
    from crowdflow.errors import BadInput

    root, reason = damaged
    with pytest.raises(BadInput, match=f"no grid artifact in the cache .* \\(only 1 damaged: {GRID[:8]}, "):
        upstream(Store(root), "grid", for_stage="analyze")


def test_a_whole_cache_lists_as_before(tmp_path):
    root = tmp_path / "c"
    _cache(root)
    res = _cli("list", "--cache-dir", str(root))
    assert res.exit_code == 0 and "damaged" not in res.output
    assert res.output.rstrip().endswith("2 artifact(s)")


def test_a_linked_cache_folder_is_cleared_through_its_link(tmp_path):
    """`.crowdflow/cache` or ~/.cache as a symlink to another disk: cleared like the folder it points to."""
    real = tmp_path / "real"
    _cache(real)
    link = tmp_path / "link"
    link.symlink_to(real, target_is_directory=True)
    res = _cli("clear", "--cache-dir", str(link))
    assert res.exit_code == 0 and "removed 2 artifact(s)" in res.output, res.output
    assert real.is_dir() and link.is_symlink()


def test_a_short_hex_folder_with_a_manifest_is_not_an_entry(tmp_path):
    """A web project's docs/ab/abc/manifest.json under the cache folder is the user's, not an artifact."""
    root = tmp_path / "c"
    _cache(root)
    user = root / "docs" / "ab" / "abc"
    user.mkdir(parents=True)
    (user / "manifest.json").write_text("{}")
    (user / "mine.txt").write_text("mine")
    res = _cli("clear", "--cache-dir", str(root))
    assert res.exit_code == 0 and "removed 2 artifact(s)" in res.output, res.output
    assert (user / "mine.txt").is_file() and (user / "manifest.json").is_file()
