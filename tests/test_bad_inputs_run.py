"""Bad inputs of `simulate`, `run`, the cache and scene files: one clear line, nothing left behind.

The promise of tests/test_bad_inputs.py (one `error:` line, exit 2, no traceback, nothing new in
the cache or at -o), for the cases a sweep found hanging, crashing or leaving folders.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from crowdflow.cli.main import app
from crowdflow.io.flowfile import write_flow
from tests.conftest import write_translation_video
from tests.test_bad_inputs import _fields, run_case

runner = CliRunner()
SIM = ["simulate", "--scene", "bottleneck", "--people", "5", "--duration", "1s", "--no-video"]


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("files")
    (d / "random.nc").write_bytes(bytes(range(256)) * 8)
    (d / "bowtie.wkt").write_text("walkable: POLYGON ((0 0, 7 7, 7 0, 0 7, 0 0))\n")
    (d / "dx_tiny.toml").write_text('name = "x"\ndx = 1e-6\nradius = 0.2\nduration = 2.0\nfps = 10\n'
                                    '[geometry]\nwalkable = "POLYGON ((0 0, 5 0, 5 5, 0 5, 0 0))"\n'
                                    '[[spawn]]\narea = "POLYGON ((1 1, 2 1, 2 2, 1 2, 1 1))"\npeople = 2\n')
    (d / "channels.toml").write_text('name = "mine"\neps = "learned"\n[eps_net]\nchannels = [0, -3]\n')
    write_flow(d / "flow.h5", np.full((6, 32, 48, 2), 0.1, np.float32), time=np.arange(6) / 10.0, fps=10.0)
    write_translation_video(d / "clip.avi", n=12)
    return {"dir": d, "flow": d / "flow.h5", "video": d / "clip.avi", "random": d / "random.nc",
            "bowtie": d / "bowtie.wkt",
            "dx_tiny": d / "dx_tiny.toml", "channels": d / "channels.toml", "fields": _fields(d / "fields.nc")}


def _folders(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*")) if root.exists() else []


def _says(res, text: str) -> None:
    assert text in res.output, res.output


# --- 1, 3: simulate's frame rate and threads --------------------------------------------------------

def test_an_impossible_frame_rate_is_refused_before_the_run(tmp_path, monkeypatch):
    from crowdflow.stages import simulate

    def ran(*a, **k):
        raise AssertionError("the run started: 1e6 frames would take hours")

    monkeypatch.setattr(simulate, "simulate_scene", ran)
    _says(run_case(tmp_path, SIM + ["--fps", "1e6"]), "--fps 1e+06 is above the limit of 1000 frames per second")


def test_a_scene_files_impossible_frame_rate_is_refused(tmp_path, files):
    scene = tmp_path / "fast.toml"
    scene.write_text(files["dx_tiny"].read_text().replace("dx = 1e-6", "dx = 0.4").replace("fps = 10", "fps = 1e6"))
    _says(run_case(tmp_path, ["simulate", "--scene", str(scene), "--no-video"]), "fps = 1e+06 is above the limit")


def test_threads_beyond_the_machine_are_refused(tmp_path):
    _says(run_case(tmp_path, SIM + ["--threads", "100000"]), "--threads 100000 must be from 1 to")


# --- 2: the scheduler address ------------------------------------------------------------------------

@pytest.mark.parametrize("address, says", [
    ("bogus", "is not a scheduler address"), ("xyz://h:1", "unknown protocol"),
    ("tcp://h:99999", "a port from 1 to 65535"), ("tcp://127.0.0.1:1", "cannot reach the dask scheduler"),
])
def test_a_bad_scheduler_address_is_one_line_and_no_client_is_made(tmp_path, files, monkeypatch, address, says):
    distributed = pytest.importorskip("distributed")

    def no_client(*a, **k):
        raise AssertionError("a dask Client was made: its __del__ prints a traceback at exit")

    monkeypatch.setattr(distributed, "Client", no_client)
    p = tmp_path / "p.toml"
    p.write_text(f'[[stage]]\nname = "analyze"\nfields = "{files["fields"]}"\n')
    res = run_case(tmp_path, ["run", str(p), "--scheduler", address], out=False)
    _says(res, says)


# --- 4, 8: pipeline files ----------------------------------------------------------------------------

@pytest.mark.parametrize("body, says, not_said", [
    ('name = "simulate"\nscene = "bottleneck"\npeople = 5\nset = "eps=1"\n', "set = 'eps=1' is not a table", None),
    ('name = "predict"\nhorizon = "0.2s"\ntrials = "1"\n', "trials = '1' is a string, not a whole number", "horizon"),
    ('name = "train"\nepochs = "1"\n', "epochs = '1' is a string, not a whole number; write it without quotes, "
                                       "e.g. epochs = 1", "--epochs"),
])
def test_a_pipeline_value_of_the_wrong_type_names_its_key_and_file(tmp_path, body, says, not_said):
    p = tmp_path / "p.toml"
    p.write_text("[[stage]]\n" + body)
    res = run_case(tmp_path, ["run", str(p)], out=False)
    _says(res, says)
    _says(res, str(p))
    assert not_said is None or not_said not in res.output, res.output


def test_a_later_stages_bad_input_file_is_found_before_the_first_stage_runs(tmp_path, files):
    p = tmp_path / "p.toml"
    p.write_text(f'[[stage]]\nname = "analyze"\nquantity = "speed"\nfields = "{files["fields"]}"\n'
                 f'[[stage]]\nname = "analyze"\nquantity = "speed"\nfields = "{files["random"]}"\n')
    _says(run_case(tmp_path, ["run", str(p)], out=False), "not a readable netCDF file")
    assert _folders(tmp_path / "cache") == []


@pytest.mark.parametrize("second, says", [
    ("[[stage]]\nname = 3\n", "stage 1 has name 3"),
    ('description = 3\n[[stage]]\nname = "analyze"\n', "description = 3 is not a string"),
    ('[[stage]]\nname = "analyze"\nfields = "/no/such/fields.nc"\n', "fields file not found"),
])
def test_every_pipeline_is_checked_before_the_first_runs(tmp_path, files, second, says):
    good, bad = tmp_path / "good.toml", tmp_path / "bad.toml"
    good.write_text(f'[[stage]]\nname = "analyze"\nquantity = "speed"\nfields = "{files["fields"]}"\n')
    bad.write_text(second)
    _says(run_case(tmp_path, ["run", str(good), str(bad)], out=False), says)
    assert _folders(tmp_path / "cache") == []


# --- 5, 9: scene and geometry files ------------------------------------------------------------------

@pytest.mark.parametrize("args", [
    ["grid", "{flow}", "--px-per-m", "40", "--scene", "{random}"],
    ["synth", "demo", "--geometry", "{random}", "--duration", "1s"],
])
def test_a_binary_geometry_file_is_named_not_a_crash(tmp_path, files, args):
    args = [a.format(**files) for a in args]
    _says(run_case(tmp_path, args), "is not a text file of WKT lines")


def test_datasets_add_names_a_binary_scene_file(tmp_path, files, monkeypatch):
    monkeypatch.setenv("CROWDFLOW_CONFIG_DIR", str(tmp_path / "configs"))
    res = CliRunner().invoke(app, ["datasets", "add", "mine", "--video", str(files["video"]), "--horizon", "0.1",
                                   "--px-per-m", "40", "--scene", str(files["random"])])
    assert res.exit_code == 2 and "is not a text file of WKT lines" in res.output, res.output
    assert not (tmp_path / "configs").exists() or not list((tmp_path / "configs").rglob("*.toml"))


def test_a_bow_tie_is_self_intersecting_not_empty(tmp_path, files):
    from crowdflow.errors import BadInput
    from crowdflow.io.geometry import read_lines

    with pytest.raises(BadInput, match="is self-intersecting"):
        read_lines(files["bowtie"])


def test_a_too_fine_dx_is_refused_before_the_disk_check(tmp_path, files):
    res = run_case(tmp_path, ["simulate", "--scene", str(files["dx_tiny"]), "--no-video"])
    _says(res, "dx = 1e-06 m makes a grid of")
    assert "no space left" not in res.output


def test_removing_an_obstacle_where_there_is_none_is_refused(tmp_path):
    res = run_case(tmp_path, SIM + ["--event", "remove-obstacle@0.5 POINT (3 4)"])
    _says(res, "removes no obstacle")


def test_removing_an_obstacle_an_earlier_event_added_is_accepted():
    from crowdflow.sim.scene_file import load_scene
    from crowdflow.sim.whatif import WhatIf, apply_what_if

    apply_what_if(load_scene("bottleneck"), WhatIf(events=("add-obstacle@0.2 POINT (3 4)",
                                                           "remove-obstacle@0.5 POINT (3 4)")))


# --- 6: a model TOML's sizes -------------------------------------------------------------------------

def test_a_model_tomls_negative_channels_are_refused(tmp_path, files):
    res = run_case(tmp_path, ["train", "--fields", str(files["fields"]), "--model", str(files["channels"]),
                              "--epochs", "1", "--clip", "0.2s", "--clips-per-epoch", "1"])
    _says(res, "[eps_net].channels = [0, -3] must be a list of whole numbers from 1 to")
    assert "Warning" not in res.output, res.output


# --- 7, 9: the cache ---------------------------------------------------------------------------------

@pytest.mark.parametrize("args", [
    ["synth", "demo", "--px-per-m", "0"],
    ["analyze", "divergence", "{random}"],
])
def test_a_bad_input_leaves_no_folder_in_the_cache(tmp_path, files, args):
    run_case(tmp_path, [a.format(**files) for a in args])
    assert _folders(tmp_path / "cache") == []


def test_the_store_lock_removes_its_empty_stage_folder(tmp_path):
    from crowdflow.cache.store import Store

    store = Store(tmp_path / "cache")
    with store.lock("grid", "ab" * 16):
        assert (tmp_path / "cache" / "grid").is_dir()
    assert _folders(tmp_path / "cache") == []


def test_cache_clear_of_an_unknown_stage_lists_the_stages(tmp_path):
    res = run_case(tmp_path, ["cache", "clear", "nosuchstage"], out=False)
    _says(res, "unknown stage 'nosuchstage'; give one of: synth, extract")


def test_cache_verify_of_a_file_is_refused(tmp_path, files):
    res = runner.invoke(app, ["cache", "verify", "--cache-dir", str(files["random"])])
    assert res.exit_code == 2 and "is a file, not a folder" in res.output, res.output
