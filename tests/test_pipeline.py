"""`crowdflow run`: a chain of stages through the cache; reruns only what changed."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from crowdflow.cache import Store
from crowdflow.cli.main import app
from crowdflow.errors import BadInput
from crowdflow.pipeline import load_pipeline, run_pipeline
from tests.conftest import write_translation_video


def _pipeline(tmp_path: Path, dx: int = 16) -> Path:
    write_translation_video(tmp_path / "v.avi", n=10)
    p = tmp_path / "p.toml"
    p.write_text(f'[[stage]]\nname = "extract"\nvideo = "v.avi"\nmethod = "dis"\npreset = "fast"\n\n'
                 f'[[stage]]\nname = "grid"\ndx = {dx}\n')
    return p


def test_second_run_is_all_hits_and_a_changed_parameter_reruns_only_downstream(tmp_path):
    store = Store(tmp_path / "cache")
    p = _pipeline(tmp_path)
    first = run_pipeline(p, store=store)
    assert not first["extract"].cached and not first["grid"].cached
    second = run_pipeline(p, store=store)
    assert second["extract"].cached and second["grid"].cached
    p.write_text(p.read_text().replace("dx = 16", "dx = 32"))
    third = run_pipeline(p, store=store)
    assert third["extract"].cached and not third["grid"].cached
    assert third["grid"].entry.manifest["inputs"]["flow"]["key"] == first["extract"].entry.key


def test_unknown_stage_and_key_are_named(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('[[stage]]\nname = "extrakt"\n')
    with pytest.raises(BadInput, match="valid stage names"):
        load_pipeline(p)
    write_translation_video(tmp_path / "v.avi", n=4)
    p.write_text('[[stage]]\nname = "extract"\nvideo = "v.avi"\npresett = "fast"\n')
    with pytest.raises(BadInput, match="unknown key.*presett.*valid keys"):
        run_pipeline(p, store=Store(tmp_path / "cache"))
    # an input's name is a valid key too, and the nearest is offered (eval's input is `models`)
    p.write_text('[[stage]]\nname = "eval"\nmodel = "m.pt"\n')
    with pytest.raises(BadInput, match=r"unknown key\(s\) model for stage 'eval'; did you mean models\? valid keys: "
                                       r"inputs fields, flow, models, train_fields, val_fields, scene; options "):
        run_pipeline(p, store=Store(tmp_path / "cache"))


def test_a_stage_named_twice_is_counted_twice(tmp_path):
    """The summary counted the results by stage name: two extracts and a grid, all cached, read '2 cached, 1
    computed'."""
    p = _pipeline(tmp_path)
    text = p.read_text().split("\n\n")
    p.write_text(f"{text[0]}\n\n{text[0]}\nstride = 2\n\n{text[1]}")
    lines: list[str] = []
    store = Store(tmp_path / "cache")
    run_pipeline(p, store=store)
    run_pipeline(p, store=store, report=lines.append)
    assert any("3 stage(s), 3 cached, 0 computed" in line for line in lines), lines


def test_stage_without_its_upstream_says_what_to_add(tmp_path):
    p = tmp_path / "p.toml"
    p.write_text('[[stage]]\nname = "grid"\n')
    with pytest.raises(BadInput, match="takes its flow from a 'extract' stage before it"):
        run_pipeline(p, store=Store(tmp_path / "cache"))


def test_run_through_the_cli(tmp_path):
    p = _pipeline(tmp_path)
    r = CliRunner().invoke(app, ["run", str(p), "--cache-dir", str(tmp_path / "c")])
    assert r.exit_code == 0, r.output
    assert "2 stage(s), 0 cached, 2 computed" in r.output
    r = CliRunner().invoke(app, ["run", str(p), "--cache-dir", str(tmp_path / "c")])
    assert "2 stage(s), 2 cached, 0 computed" in r.output
    r = CliRunner().invoke(app, ["run", str(tmp_path / "missing.toml")])
    assert r.exit_code == 2 and "pipeline file not found" in r.output


def test_a_parameter_checks_flags_are_said_as_the_files_toml_keys():
    """The hint a user copies into the pipeline file is TOML: strings quoted, flags true, other flags untouched."""
    from crowdflow.pipeline import as_keys

    keys = {"horizon": "float | str", "times": "str | None", "png": "bool", "every": "int", "dx": "float"}
    assert as_keys("--dx -5, e.g. --dx 20", keys) == "dx = -5, e.g. dx = 20"
    assert as_keys("--times 0.5,1 and --horizon 2s", keys) == 'times = "0.5,1" and horizon = "2s"'
    assert as_keys("add --png, or drop --every; see --model", keys) == "add png = true, or drop every; see --model"


def test_a_pipelines_whole_numbers_key_the_same_entry_as_the_command_lines_floats(tmp_path):
    """`px_per_m = 12`, `fps = 6` (TOML ints) keyed another entry than `synth --px-per-m 12 --fps 6` (typer's
    floats): the manifests differed in 12 vs 12.0 only, and the pipeline rendered the scene again."""
    from crowdflow.cache.stage import input_keys, stage_key
    from crowdflow.pipeline import split_table
    from crowdflow.stages import synth

    table = {"scene": "demo", "px_per_m": 12, "fps": 6, "start": "5s", "duration": "20s"}
    _, from_file = split_table("synth", table, tmp_path)
    from_cli = synth.Params(scene="demo", px_per_m=12.0, fps=6.0, start="5s", duration="20s")

    def key(params) -> str:
        prep = synth.SPEC.prepare({}, params)
        return stage_key(synth.SPEC.stage, prep.params, input_keys(prep.inputs)[0])

    assert key(from_file) == key(from_cli)
    assert (from_file.px_per_m, from_file.fps) == (12.0, 6.0) and isinstance(from_file.fps, float)


def test_whole_numbers_inside_fixed_length_and_nested_tuples_are_floats_too(tmp_path):
    """grid's `roi = [0, 0, 60, 40]` kept its ints (only `tuple[float, ...]` was converted) where `--roi 0,0,60,40`
    gives floats: another cache entry (review, helper-75)."""
    from crowdflow.pipeline import split_table

    _, from_file = split_table("grid", {"roi": [0, 0, 60, 40], "dx": 6}, tmp_path)
    assert from_file.roi == (0.0, 0.0, 60.0, 40.0) and all(isinstance(v, float) for v in from_file.roi)
    assert isinstance(from_file.dx, float)
