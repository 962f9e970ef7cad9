"""Dataset configs: the paper's settings, strict keys, missing files named with where to put them."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from crowdflow.cli.main import app
from crowdflow.datasets import ENV_DATA, dataset_names, load_dataset, parse_dataset, require_dataset
from crowdflow.errors import BadInput

runner = CliRunner()


def test_every_config_loads_and_the_expected_datasets_exist():
    names = dataset_names()
    assert set(names) >= {"drill1", "drill2", "drill3", "hajj", "hellfest", "marathon", "demo", "bottleneck"}
    for n in names:
        assert load_dataset(n).name == n


@pytest.mark.parametrize("name, radius, horizon, splits, force", [
    ("drill1", 20, 8.2, "4/2/2 videos", "goal"),
    ("drill2", 20, 8.2, "4/2/2 videos", "goal"),
    ("drill3", 20, 8.2, "4/2/2 videos", "goal"),
    ("hajj", 5, 2.0, "60/20/20 %", "centripetal"),
    ("hellfest", 5, 1.6, "40/30/30 %", "none"),
    ("marathon", 10, 2.4, "60/20/20 %", "none"),
])
def test_paper_settings(name, radius, horizon, splits, force):
    ds = load_dataset(name)
    assert (ds.particle_radius, ds.horizon, ds.splits.describe(), ds.body_force) == (radius, horizon, splits, force)


def test_trajectory_scenes_carry_scale_and_geometry():
    from crowdflow.io.geometry import parse_lines

    for name in ("demo", "bottleneck"):
        ds = load_dataset(name)
        assert ds.kind == "trajectories" and ds.px_per_m == 40 and ds.fps == 25
    g = parse_lines(load_dataset("bottleneck").geometry_text())
    # walkable 7 x 10 m minus the two barriers
    assert 55 < g.walkable.area < 70 and len(g.exits) == 1
    assert not load_dataset("demo").missing()  # shipped in the package


def _raw(**over):
    raw = {"description": "d", "kind": "video", "videos": ["a.mp4"], "particle_radius": 5, "horizon": 2.0,
           "body_force": "none", "splits": {"train": 0.6, "val": 0.2, "test": 0.2}}
    raw.update(over)
    return raw


def test_unknown_keys_are_an_error_listing_the_valid_ones():
    with pytest.raises(BadInput) as e:
        parse_dataset("x", _raw(radius=5))
    assert "unknown key(s) radius" in e.value.line() and "particle_radius" in e.value.line()
    with pytest.raises(BadInput, match=r"\[synth\]"):
        parse_dataset("x", _raw(synth={"zoom": 2}))


@pytest.mark.parametrize("over, match", [
    ({"splits": {"train": 0.6, "val": 0.3, "test": 0.3}}, "sum to 1"),
    ({"splits": {"train": ["b.mp4"], "val": [], "test": []}}, "not in `videos`"),
    ({"videos": ["a.mp4", "b.mp4"], "splits": {"train": ["a.mp4"], "val": ["a.mp4"], "test": ["b.mp4"]}},
     "in more than one split"),
    ({"splits": {"train": 0.6, "val": 0.4}}, "missing: test"),
    ({"body_force": "gravity"}, "body_force"),
    ({"particle_radius": 0}, "particle_radius"),
    ({"horizon": "2s"}, "horizon"),
    ({"kind": "trajectories"}, "needs `trajectories`"),
    ({"kind": "trajectories", "trajectories": "t.txt", "dx": 10}, r"cells are its \[synth\] dx"),  # (review)
])
def test_bad_configs_name_the_problem(over, match):
    with pytest.raises(BadInput, match=match):
        parse_dataset("x", _raw(**over))


def test_missing_files_are_named_with_where_to_put_them(tmp_path, monkeypatch):
    monkeypatch.setenv(ENV_DATA, str(tmp_path))
    with pytest.raises(BadInput) as e:
        require_dataset("hajj")
    line = e.value.line()
    assert "hajj/hajj.mp4" in line and str(tmp_path / "hajj" / "hajj.mp4") in line and "data/README.md" in line
    (tmp_path / "hajj").mkdir()
    (tmp_path / "hajj" / "hajj.mp4").write_bytes(b"\0")
    assert require_dataset("hajj").video_paths() == [tmp_path / "hajj" / "hajj.mp4"]


def test_datasets_command_lists_them_with_presence(tmp_path, monkeypatch):
    monkeypatch.setenv(ENV_DATA, str(tmp_path))
    r = runner.invoke(app, ["datasets"])
    assert r.exit_code == 0, r.output
    for name in ("drill1", "hajj", "hellfest", "marathon", "demo"):
        assert name in r.output
    assert "0/8" in r.output and "2/2" in r.output
    r = runner.invoke(app, ["datasets", "hajj"])
    assert r.exit_code == 0 and "missing" in r.output and "hajj/hajj.mp4" in r.output


def test_unknown_dataset_is_exit_2():
    r = runner.invoke(app, ["datasets", "atlantis"])
    assert r.exit_code == 2 and "unknown dataset 'atlantis'" in r.output and "hajj" in r.output


def test_a_dataset_of_several_runs_splits_them_whole():
    ds = load_dataset("juelich-uo")
    assert ds.kind == "trajectories" and len(ds.runs) == 4 and ds.sources == ds.runs
    assert (ds.traj_fps, ds.unit, ds.splits.describe()) == (16.0, "cm", "2/1/1 runs")
    assert ds.splits.role_of("juelich/uo/uo-180-180-095.txt") == "test"  # the most congested exit is held out
    assert ds.splits.role_of("juelich/uo/uo-180-180-120.txt") == "val"
    assert set(ds.files) == set(ds.runs)


def test_the_runs_are_found_in_the_shared_data():
    from crowdflow.datasets import data_roots

    ds = load_dataset("juelich-uo")
    if not any((r / ds.runs[0]).is_file() for r in data_roots()):
        pytest.skip("real data juelich/uo is absent (../shared/data is not laid beside this clone)")
    assert require_dataset("juelich-uo").missing() == []
    r = runner.invoke(app, ["datasets"])
    assert r.exit_code == 0 and "juelich-uo" in r.output and "4/4" in r.output


def test_synth_of_a_dataset_of_runs_asks_which_run(tmp_path):
    from crowdflow.synth.source import resolve_source

    with pytest.raises(BadInput, match="has 4 runs: which one"):
        resolve_source("juelich-uo")
    with pytest.raises(BadInput, match="has no run"):
        resolve_source("juelich-uo", run="juelich/uo/nope.txt")
