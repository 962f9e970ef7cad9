"""Bad inputs of `simulate`, `run`, the cache and scene files: one clear line, nothing left behind.

The promise of tests/test_bad_inputs.py (one `error:` line, exit 2, no traceback, nothing new in
the cache or at -o), for the cases a sweep found hanging, crashing or leaving folders.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from crowdflow.cli.main import app
from crowdflow.io.flowfile import write_flow
from tests.conftest import write_translation_video
from tests.test_bad_inputs import _fields, check_promise, run_case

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


def test_more_local_workers_than_the_machine_runs_are_refused_before_a_cluster_starts(tmp_path, files, monkeypatch):
    """--workers 12 on 2 CPUs missed heartbeats (a dask traceback); 1000 would need 70 GB of worker processes."""
    distributed = pytest.importorskip("distributed")

    def no_cluster(*a, **k):
        raise AssertionError("a LocalCluster was started")

    monkeypatch.setattr(distributed, "LocalCluster", no_cluster)
    monkeypatch.setattr("crowdflow.limits.usable_cpus", lambda: 2)
    p = tmp_path / "p.toml"
    p.write_text(f'[[stage]]\nname = "analyze"\nfields = "{files["fields"]}"\n')
    res = run_case(tmp_path, ["run", str(p), "--workers", "1000"], out=False)
    _says(res, "--workers 1000 is more than 4 (2 per CPU of this machine's 2); give --workers 2")


# --- 4, 8: pipeline files ----------------------------------------------------------------------------

@pytest.mark.parametrize("body, says, not_said", [
    ('name = "simulate"\nscene = "bottleneck"\npeople = 5\nset = "eps=1"\n', "set = 'eps=1' is not a table", None),
    ('name = "predict"\nhorizon = "0.2s"\ntrials = "1"\n', "trials = '1' is a string, not a whole number", "horizon"),
    ('name = "train"\nepochs = "1"\n', "epochs = '1' is a string, not a whole number; write it without quotes, "
                                       "e.g. epochs = 1", "--epochs"),
    # a parameter's own check said the CLI's flag (--dx -5), which the file does not have
    ('name = "grid"\ndx = -5\n', "stage 'grid': dx = -5 must be a positive cell size", "--dx"),
    ('name = "analyze"\nevery = 0\npng = true\n', "every = 0 must be a whole number >= 1; e.g. every = 5", "--every"),
    ('name = "grid"\ndx = [20]\n', "dx = [20] is a list, not a number; write one value, e.g. dx = 20", "tuple"),
    ('name = "grid"\nroi = { x = 1 }\n', "roi = {...} is a table, not a list; write roi = [x0, y0, x1, y1]", "unpack"),
    # true was taken as 1 (every = true thinned to every frame) and 1 as true
    ('name = "analyze"\nevery = true\npng = true\n', "every = true is true/false, not a whole number; "
                                                     "write e.g. every = 1", None),
    ('name = "analyze"\npng = 1\n', "png = 1 is a number, not true/false; write png = true or false", None),
    ('name = "extract"\nmethod = true\n', 'method = true is true/false, not text; write it in quotes', None),
])
def test_a_pipeline_value_of_the_wrong_type_names_its_key_and_file(tmp_path, body, says, not_said):
    p = tmp_path / "p.toml"
    p.write_text("[[stage]]\n" + body)
    res = run_case(tmp_path, ["run", str(p)], out=False)
    _says(res, says)
    _says(res, str(p))
    assert not_said is None or not_said not in res.output, res.output


@pytest.mark.parametrize("line, says", [
    ('events = "repel@0.5 POINT (3 4)"',
     """events = 'repel@0.5 POINT (3 4)' is one string, not a list of events; write events = ["repel@0.5"""),
    ('obstacles = ["POINT (3 4)"]', "each obstacle is a pair [WKT, radius in m]"),
    ('obstacles = "POINT (3 4)"', "each obstacle is a pair [WKT, radius in m]"),
])
def test_a_pipeline_string_where_a_list_goes_is_named(tmp_path, line, says):
    """It was read letter by letter: "cannot read the event 'r'", "obstacle ('P',) is not (WKT, radius m > 0)"."""
    p = tmp_path / "p.toml"
    p.write_text(f'[[stage]]\nname = "simulate"\nscene = "bottleneck"\npeople = 5\n{line}\n')
    res = run_case(tmp_path, ["run", str(p)], out=False)
    _says(res, says)
    assert "'r'" not in res.output and "('P'" not in res.output


def test_a_later_stages_bad_input_file_is_found_before_the_first_stage_runs(tmp_path, files):
    p = tmp_path / "p.toml"
    p.write_text(f'[[stage]]\nname = "analyze"\nquantity = "speed"\nfields = "{files["fields"]}"\n'
                 f'[[stage]]\nname = "analyze"\nquantity = "speed"\nfields = "{files["random"]}"\n')
    _says(run_case(tmp_path, ["run", str(p)], out=False), "not a readable netCDF file")
    assert _folders(tmp_path / "cache") == []


def test_a_later_stages_missing_relative_input_is_found_before_the_first_stage_runs(tmp_path, files):
    """A relative path found neither beside the pipeline file nor from the working folder (grid committed its
    entry, then analyze said `file not found`)."""
    p = tmp_path / "p.toml"
    p.write_text(f'[[stage]]\nname = "grid"\nflow = "{files["flow"]}"\n'
                 '[[stage]]\nname = "analyze"\nquantity = "speed"\nfields = "../short/nope.nc"\n')
    _says(run_case(tmp_path, ["run", str(p)], out=False), "fields file not found: ../short/nope.nc (neither beside")
    assert _folders(tmp_path / "cache") == []


def test_a_pipeline_predict_stage_with_a_horizon_and_times_is_refused(tmp_path, files):
    """The CLI refused --times with --horizon; a pipeline's predict stage dropped the horizon without a word."""
    p = tmp_path / "p.toml"
    p.write_text(f'[[stage]]\nname = "predict"\nfields = "{files["fields"]}"\nstart = "0.1s"\nhorizon = "1s"\n'
                 'times = "0.5"\n')
    _says(run_case(tmp_path, ["run", str(p)], out=False), 'times = "0.5" and horizon = "1s" both say when to predict')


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


@pytest.mark.parametrize("event, says", [
    ("add-obstacle@0.5 POINT (3 4) until=1s", "an add-obstacle event does not use until (it takes radius); drop "
                                              "until; to take the obstacle away, add a remove-obstacle event"),
    ("repel@1 POINT (3 4) speed=2", "a repel event does not use speed (it takes radius, strength, until)"),
    ("remove-obstacle@1 POINT (3 4) strength=2", "a remove-obstacle event does not use strength"),
])
def test_an_event_key_its_kind_never_reads_is_refused(tmp_path, event, says):
    """An obstacle's until= was accepted and never removed it; speed= on a repel changed nothing."""
    _says(run_case(tmp_path, SIM + ["--event", event], out=False), says)


def test_a_scene_files_event_key_its_kind_never_reads_is_refused():
    from crowdflow.errors import BadInput
    from crowdflow.sim.events import event_from_table

    with pytest.raises(BadInput, match="events.0.: a repel event does not use speed"):
        event_from_table({"time": 1, "kind": "repel", "at": "POINT (3 4)", "speed": 3}, where="events[0]",
                         fail=lambda m, h: BadInput(m, h))
    ev = event_from_table({"time": 1, "kind": "attract", "at": "POINT (3 4)", "speed": 3, "until": 2},
                          where="events[0]", fail=lambda m, h: BadInput(m, h))
    assert ev.speed == 3 and ev.until == 2


@pytest.mark.parametrize("event, says", [
    ("add-obstacle@0.5 POINT (300 400)", "lies outside scene bottleneck (its walkable area lies within x 0..7, y"),
    ("repel@0.5 POINT (300 400)", "lies outside scene bottleneck"),
    ("add-obstacle@0.5 POLYGON ((-5 -5, 50 -5, 50 50, -5 50, -5 -5))", "covers the whole walkable area"),
])
def test_an_event_that_acts_nowhere_in_the_scene_is_refused_before_the_run(tmp_path, event, says):
    """They ran and did nothing (exit 0), or the covering obstacle was refused halfway through the run."""
    _says(run_case(tmp_path, SIM + ["--event", event]), says)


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


# --- sweep 17: a flow of another video, a missing bench model, absurd datasets, singular maps, clear lines -

@pytest.fixture(scope="module")
def gridded(tmp_path_factory) -> dict[str, Path]:
    """fields.nc gridded from a 48 x 32 px flow, and a flow of other (24 x 16 px) frames."""
    d = tmp_path_factory.mktemp("gridded")
    t = np.arange(30) / 10.0
    write_flow(d / "flow.h5", np.full((30, 32, 48, 2), 0.1, np.float32), time=t, fps=10.0)
    write_flow(d / "small.h5", np.full((30, 16, 24, 2), 0.1, np.float32), time=t, fps=10.0)
    res = runner.invoke(app, ["grid", str(d / "flow.h5"), "--mask", "none", "--dx", "4", "--cache-dir",
                              str(d / "c"), "-o", str(d / "fields.nc")])
    assert res.exit_code == 0, res.output
    return {"fields": d / "fields.nc", "flow": d / "flow.h5", "small": d / "small.h5"}


EVAL = ["eval", "--baselines", "persistence", "--trials", "1", "--horizon", "0.1s", "--danger", "none"]


def test_eval_refuses_a_flow_of_frames_of_another_size_than_the_fields_video(tmp_path, gridded):
    res = run_case(tmp_path, EVAL + ["--fields", str(gridded["fields"]), "--flow", str(gridded["small"])], out=False)
    _says(res, "the flow small.h5 has frames of 24 x 16 px, the fields were gridded from frames of 48 x 32 px")
    _says(res, "pass the flow.h5 of the fields' own video")


def test_eval_refuses_a_flow_that_holds_none_of_the_scored_frames_and_says_how_many_it_holds(tmp_path, gridded):
    """A flow of the video's first second: Errflow was left out without a word (its header still promised it);
    a flow of the last frames alone scored Errflow on the frames it has without saying so."""
    from crowdflow.io.flowfile import FlowWriter

    first = tmp_path / "first.h5"
    write_flow(first, np.full((10, 32, 48, 2), 0.1, np.float32), time=np.arange(10) / 10.0, fps=10.0)
    res = run_case(tmp_path, EVAL + ["--fields", str(gridded["fields"]), "--flow", str(first)], out=False)
    _says(res, "the flow first.h5 holds frames 0..9; the forecasts are scored at frames 25..29, none of them in it")
    last = tmp_path / "last.h5"
    with FlowWriter(last, height=32, width=48, fps=10.0, method="truth", params={}, source_sha="",
                    source_name="") as w:
        for f in (28, 29):
            w.append(np.full((32, 48, 2), 0.1, np.float32), time=f / 10.0, frame=f, dt=0.1)
    res = runner.invoke(app, EVAL + ["--fields", str(gridded["fields"]), "--flow", str(last),
                                     "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    _says(res, "Errflow over 2 of the 5 forecast frames: the flow last.h5 holds frames 28..29")


def test_eval_refuses_the_flow_of_another_video_of_the_same_size(tmp_path):
    """The flow of another take of the same camera (frames of the same size) scored Errflow against other people's
    motion with exit 0: the fields keep their video's content hash (`source_sha`) and so does the flow."""
    t = np.arange(30) / 10.0
    flows = {}
    for name, sha in (("own", "a1" * 16), ("other", "b2" * 16)):
        flows[name] = tmp_path / f"{name}.h5"
        write_flow(flows[name], np.full((30, 32, 48, 2), 0.1, np.float32), time=t, fps=10.0, method="farneback",
                   source_sha=sha, source_name=f"{name}.mp4")
    fields = tmp_path / "fields.nc"
    res = runner.invoke(app, ["grid", str(flows["own"]), "--mask", "none", "--dx", "4", "--cache-dir",
                              str(tmp_path / "c"), "-o", str(fields)])
    assert res.exit_code == 0, res.output
    res = run_case(tmp_path, EVAL + ["--fields", str(fields), "--flow", str(flows["other"])], out=False)
    _says(res, "the flow other.h5 was extracted from another video than the fields' (own.mp4)")
    _says(res, "pass the flow.h5 the fields were gridded from, or drop --flow")
    res = runner.invoke(app, EVAL + ["--fields", str(fields), "--flow", str(flows["own"]),
                                     "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 0 and "Errflow" in res.output, res.output


def test_the_flow_check_passes_the_fields_own_flow(gridded):
    from crowdflow.evaluate.run import check_flow_frame
    from crowdflow.io.fields import open_fields
    from crowdflow.io.flowfile import open_flow

    with open_flow(gridded["flow"]) as ff:
        check_flow_frame(ff, open_fields(gridded["fields"]))


@pytest.mark.parametrize("model, says", [
    ("nope.pt", "--model file not found: "), ("folder", "is a folder, not a file"),
    ("random", "not a readable model checkpoint"),
])
def test_bench_models_refuses_a_bad_model_before_any_benchmark(tmp_path, files, monkeypatch, model, says):
    import crowdflow.bench.aggregate as aggregate

    def ran(*a, **k):
        raise AssertionError("SILENT: the benchmark ran, the model only 'skipped'")

    monkeypatch.setattr(aggregate, "run_bench", ran)
    (tmp_path / "folder").mkdir()
    path = {"random": files["random"], "folder": tmp_path / "folder"}.get(model, tmp_path / model)
    res = run_case(tmp_path, ["bench", "models", "--quick", "--model", str(path), "-o", str(tmp_path / "b")],
                   out=False, outs=[tmp_path / "b"])
    _says(res, says)


@pytest.fixture
def user_config(tmp_path, monkeypatch) -> Path:
    from crowdflow import resources

    monkeypatch.setenv(resources.ENV_CONFIG_DIR, str(tmp_path / "user-config"))
    monkeypatch.delenv(resources.ENV_CONFIG_PATH, raising=False)
    return tmp_path / "user-config"


def _add_fails(tmp_path, user_config, args: list[str]):
    res = runner.invoke(app, ["datasets", "add", *args])
    check_promise(res, tmp_path / "cache", set(), [user_config / "datasets" / "mine.toml"])
    return res


@pytest.mark.parametrize("extra, says", [
    (["--px-per-m", "1e9"], "--px-per-m 1e+09 px per m is outside the sensible range of 1 to 10000 px per m"),
    (["--px-per-m", "0.01"], "--px-per-m 0.01 px per m is outside the sensible range"),
    (["--radius", "1e9"], "--radius 1e+09 px is outside the sensible range of 0.5 to 1000 px"),
    (["--px-per-m", "40", "--radius", "400"], "a person's radius of 10 m is outside the sensible range of 0.05 to 1 m"),
], ids=["ppm-huge", "ppm-tiny", "radius-huge", "radius-in-metres"])
def test_datasets_add_refuses_a_physically_impossible_scale_or_radius(tmp_path, files, user_config, extra, says):
    res = _add_fails(tmp_path, user_config, ["mine", "--video", str(files["video"]), "--horizon", "0.1", *extra])
    _says(res, says)


def test_datasets_add_refuses_a_one_frame_video(tmp_path, user_config):
    write_translation_video(tmp_path / "one.avi", n=1)
    res = _add_fails(tmp_path, user_config, ["mine", "--video", str(tmp_path / "one.avi"), "--horizon", "0.01"])
    _says(res, "video one.avi has 1 frame(s): no flow can be extracted from fewer than 2")


def test_datasets_add_says_a_reserved_name_is_reserved(tmp_path, files, user_config):
    res = runner.invoke(app, ["datasets", "add", "add", "--video", str(files["video"]), "--horizon", "0.1"])
    check_promise(res, tmp_path / "cache", set(), [user_config / "datasets" / "add.toml"])
    _says(res, "dataset name 'add' is reserved")
    assert "not a plain name" not in res.output


def test_grid_refuses_a_flows_singular_world_to_px(tmp_path, files):
    import shutil

    import h5py

    flow = tmp_path / "w2p.h5"
    shutil.copy(files["flow"], flow)
    with h5py.File(flow, "a") as h5:
        h5.attrs["world_to_px"] = np.zeros(6)
    res = run_case(tmp_path, ["grid", str(flow), "--mask", "none"])
    _says(res, "w2p.h5: world_to_px = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0] is singular")
    _says(res, "four or more non-collinear point pairs")


def test_a_singular_world_to_px_beside_a_video_is_refused_where_it_is_read(tmp_path):
    from crowdflow.errors import BadInput
    from crowdflow.io.geometry import read_transform

    p = tmp_path / "v.world_to_px.json"
    p.write_text('{"world_to_px": [1, 2, 2, 4, 0, 0]}')  # rows proportional: the ground onto a line
    with pytest.raises(BadInput, match="is singular"):
        read_transform(p)


def test_grid_refuses_a_singular_calibration_saying_so(tmp_path, files):
    cal = tmp_path / "cal.json"
    cal.write_text('{"image_to_ground": [1, 2, 3, 2, 4, 6, 0, 0, 1]}')
    res = run_case(tmp_path, ["grid", str(files["flow"]), "--mask", "none", "--calibration", str(cal)])
    _says(res, "is singular (determinant 0)")
    _says(res, "four or more non-collinear point pairs")


@pytest.mark.parametrize("args, says", [
    (["extract", "{dir}"], "video {dir} is a folder, not a file"),
    (["grid", "{dir}"], "flow file {dir} is a folder, not a file"),
    (["grid", "{flow}", "--mask", "none", "--calibration", "{dir}"], "calibration file {dir} is a folder"),
    (["grid", "{flow}", "--mask", "{dir}"], "mask image {dir} is a folder, not a file"),
    (["analyze", "divergence", "{dir}"], "{dir} is a folder, not a file"),
    (["predict", "--model", "{dir}", "--fields", "{dir}"], "fields file {dir} is a folder"),
    (["simulate", "--scene", "{dir}", "--no-video"], "scene file {dir} is a folder, not a file"),
    (["run", "{dir}"], "pipeline file {dir} is a folder, not a file"),
    (["predict", "--model", "{dir}", "--fields", "{fields}"], "model checkpoint {dir} is a folder, not a file"),
    (["train", "--fields", "{fields}", "--model", "{dir_toml}"], "model config {dir_toml} is a folder, not a file"),
])
def test_a_folder_where_a_file_belongs_is_said_to_be_a_folder(tmp_path, files, args, says):
    folder = tmp_path / "a_folder.nc"
    folder.mkdir()
    (tmp_path / "variant.toml").mkdir()
    fill = {"dir": str(folder), "flow": str(files["flow"]), "fields": str(files["fields"]),
            "dir_toml": str(tmp_path / "variant.toml")}
    res = run_case(tmp_path, [a.format(**fill) for a in args], out=args[0] != "run")
    _says(res, says.format(**fill))
    assert "not found" not in res.output


def test_datasets_add_says_a_video_folder_is_a_folder(tmp_path, user_config):
    (tmp_path / "clip.mp4").mkdir()
    res = _add_fails(tmp_path, user_config, ["mine", "--video", str(tmp_path / "clip.mp4")])
    _says(res, "is a folder, not a file")


def test_analyze_prediction_from_an_empty_cache_says_to_run_predict(tmp_path):
    res = run_case(tmp_path, ["analyze", "divergence", "--prediction"])
    _says(res, "no predict artifact in the cache")
    _says(res, "run `crowdflow predict` first")
    assert "crowdflow grid" not in res.output


@pytest.mark.parametrize("word", ["backgrund", "nosuch"])
def test_grid_names_a_mistyped_mask_mode_with_the_choices(tmp_path, files, word):
    res = run_case(tmp_path, ["grid", str(files["flow"]), "--mask", word])
    _says(res, f"unknown mask '{word}'; choose one of none, background, or give a PNG image")


@pytest.mark.parametrize("option", ["--json", "--csv", "--plot"])
def test_eval_output_errors_name_the_option_given(tmp_path, files, option):
    folder = tmp_path / "a_folder"
    folder.mkdir()
    res = run_case(tmp_path, EVAL + ["--fields", str(files["fields"]), option, str(folder)], out=False)
    _says(res, f"{option} {folder} is a folder; give a file path for {option}")
    assert "error: -o" not in res.output and "for -o" not in res.output


def test_eval_refuses_a_model_given_twice_and_a_plot_that_is_no_png(tmp_path, files):
    """The same model twice was rolled out and printed twice; --plot x.txt got a PNG under a .txt name."""
    model = tmp_path / "m.pt"
    model.write_bytes(b"x")
    res = run_case(tmp_path, EVAL + ["--fields", str(files["fields"]), "--model", str(model), "--model",
                                     str(tmp_path / "." / "m.pt")], out=False)
    _says(res, "is given twice; give each model once")
    res = run_case(tmp_path, EVAL + ["--fields", str(files["fields"]), "--plot", str(tmp_path / "m.txt")], out=False)
    _says(res, "the plot is a PNG image; give a file ending in .png, e.g. m.png")
    assert not (tmp_path / "m.txt").exists()


def test_an_output_that_is_a_named_pipe_is_refused_and_stays_one(tmp_path, files):
    """The atomic replace of an artifact turned a named pipe (or, as root, /dev/null) into a regular file, exit 0."""
    import os
    import stat

    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    res = run_case(tmp_path, ["grid", str(files["flow"]), "--mask", "none", "-o", str(fifo)], out=False)
    _says(res, f"-o {fifo} is a named pipe, not a file; give a file path for -o")
    assert stat.S_ISFIFO(fifo.stat().st_mode)


def test_a_failed_copy_names_the_option_that_gave_the_path(tmp_path):
    from crowdflow.cache.stage import place_output
    from crowdflow.errors import BadInput

    src = tmp_path / "metrics.csv"
    src.write_text("x\n")
    with pytest.raises(BadInput, match=r"cannot write --csv .*; choose another --csv"):
        place_output(src, tmp_path / "no" / "such" / "m.csv", "--csv")


# --- sweep 18, 3 and 13: a scene's crowd and its exits ------------------------------------------------

def _scene(tmp_path: Path, files, *, spawn: str = "people = 2", radius: str = "0.2", exits: int = 0) -> Path:
    """dx_tiny with a usable dx, a 1 m^2 spawn area holding `spawn`, and `exits` exits all named 'e'."""
    text = files["dx_tiny"].read_text().replace("dx = 1e-6", "dx = 0.4").replace("people = 2", spawn)
    text = text.replace("radius = 0.2", f"radius = {radius}")
    text += '[[geometry.exits]]\nname = "e"\narea = "POLYGON ((4.7 2, 5 2, 5 3, 4.7 3, 4.7 2))"\n' * exits
    path = tmp_path / "scene.toml"
    path.write_text(text)
    return path


def _no_run(monkeypatch) -> None:
    from crowdflow.stages import simulate

    def placed(*a, **k):
        raise AssertionError("people were placed: the check came after allocating")

    monkeypatch.setattr(simulate, "make_crowd", placed)


@pytest.mark.parametrize("spawn, says", [
    ("people = 100000", "spawn[0] asks for 100000 people in 1 m^2 (100000 persons/m^2), more than the 12 persons/m^2 "
                        "that can stand there (bodies of 0.2 m radius pack 7.2, the densest real crowds 12); lower "
                        "people or enlarge the area"),
    ("density = 50.0", "spawn[0] asks for density = 50 persons/m^2, more than the 12 persons/m^2"),
])
def test_a_spawn_denser_than_people_can_stand_is_refused_before_placing_anyone(tmp_path, files, monkeypatch, spawn,
                                                                                says):
    _no_run(monkeypatch)
    _says(run_case(tmp_path, ["simulate", "--scene", str(_scene(tmp_path, files, spawn=spawn)), "--no-video"]), says)


@pytest.mark.parametrize("spawn, radius", [("people = 12", "0.2"), ("density = 11.5", "0.2"),
                                           ("people = 110", "0.05")])
def test_the_densest_real_crowds_and_packed_small_bodies_are_accepted(tmp_path, files, spawn, radius):
    from crowdflow.sim.scene_file import load_scene

    load_scene(_scene(tmp_path, files, spawn=spawn, radius=radius))  # 12 m-2; 110 of the 115 m-2 r = 0.05 m packs


@pytest.mark.parametrize("option, says", [
    (["--people", "100000"], "--people 100000 puts 2857 persons/m^2 in the 35 m^2 of scene bottleneck's spawn areas, "
                             "more than the 12 persons/m^2"),
    (["--density", "1e6"], "--density 1e+06 puts 1000000 persons/m^2"),
])
def test_a_crowd_option_denser_than_people_can_stand_is_refused(tmp_path, monkeypatch, option, says):
    _no_run(monkeypatch)
    args = [a for a in SIM if a not in ("--people", "5")] + option
    _says(run_case(tmp_path, args), says)


def test_the_memory_guard_counts_the_scene_files_own_people(tmp_path, files, monkeypatch):
    _no_run(monkeypatch)
    scene = _scene(tmp_path, files, spawn="people = 10")
    res = run_case(tmp_path, ["simulate", "--scene", str(scene), "--no-video"], env={"CROWDFLOW_MAX_MEMORY": "1e5"})
    _says(res, "simulate with 10 people would need about")
    _says(res, "available (CROWDFLOW_MAX_MEMORY)")  # the limit is the variable's: the fix names it too
    _says(res, "or raise CROWDFLOW_MAX_MEMORY")


@pytest.mark.parametrize("value", ["-5", "0", "inf"])
def test_a_memory_limit_that_is_no_positive_number_is_named(tmp_path, files, value):
    """CROWDFLOW_MAX_MEMORY=-5 said grid would need more than the -0.00488 KiB available: choose a larger --dx."""
    res = run_case(tmp_path, ["grid", str(files["flow"]), "--dx", "8"], env={"CROWDFLOW_MAX_MEMORY": value})
    _says(res, f"CROWDFLOW_MAX_MEMORY='{value}' is not a positive number of bytes; e.g. 8e9, or unset it")


def test_two_exits_of_one_name_are_refused(tmp_path, files):
    res = run_case(tmp_path, ["simulate", "--scene", str(_scene(tmp_path, files, exits=2)), "--no-video"])
    _says(res, "two exits are named 'e'; give each exit its own name")


@pytest.mark.parametrize("kind", ["model", "pipeline"])
def test_a_config_toml_that_is_not_utf8_text_is_one_line(tmp_path, files, kind):
    bad = tmp_path / "latin1.toml"
    bad.write_bytes('name = "caf\xe9"\n'.encode("latin-1"))
    args = (["train", "--fields", str(files["fields"]), "--model", str(bad)] if kind == "model" else ["run", str(bad)])
    res = run_case(tmp_path, args, out=kind != "pipeline")
    _says(res, "is not UTF-8 text (byte 0xe9 at offset 11)")
    assert "Traceback" not in res.output and "unexpectedly" not in res.output


@pytest.mark.parametrize("obstacle, says", [
    ("POLYGON ((-1 1.9, 8 1.9, 8 7.5, -1 7.5, -1 1.9))", "spawn[0].area lies outside the walkable area (or under an"),
    ("POLYGON ((0 2.5, 7 2.5, 7 7.5, 0 7.5, 0 2.5))", "asks for 170 people in 3.5 m^2 (49 persons/m^2)"),
])
def test_an_added_obstacle_over_the_spawn_is_checked_like_the_scene(tmp_path, obstacle, says):
    """A what-if obstacle over the bottleneck's spawn area: no free space (a ZeroDivisionError) or 170 people in
    3.5 m^2 (run at 49 persons/m^2) before; refused as a scene file saying so would be."""
    res = run_case(tmp_path, ["simulate", "--scene", "bottleneck", "--add-obstacle", obstacle, "--no-video"])
    _says(res, "scene bottleneck with the what-if edits: ")
    _says(res, says)


def test_analyze_refuses_a_model_for_a_map_that_does_not_roll_it_out(tmp_path, files):
    """`analyze speed --model M` ignored the model (and keyed a cache entry of its own): only stress uses it."""
    res = run_case(tmp_path, ["analyze", "speed", str(files["fields"]), "--model", str(files["random"])])
    _says(res, "--model is for `analyze stress` (a model's rollout), not for speed; drop --model")


# --- a sixth sweep: Ctrl-C inside a netCDF write, ~ in paths, geometry kinds, edges of windows ---------------

def test_a_ctrl_c_inside_a_netcdf_write_waits_for_it_then_interrupts_leaving_nothing(tmp_path, files, monkeypatch):
    """A KeyboardInterrupt raised inside xarray's locked netCDF write hung its close for good (one Ctrl-C during
    `grid`). The SIGINT now lands after the write: the write completes, then KeyboardInterrupt, no file left."""
    import os
    import signal

    import xarray as xr

    from crowdflow.io.fields import open_fields, write_fields

    real = xr.Dataset.to_netcdf
    finished = []

    def interrupted(self, *a, **k):
        os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C arrives mid-write
        out = real(self, *a, **k)
        finished.append(True)
        return out

    monkeypatch.setattr(xr.Dataset, "to_netcdf", interrupted)
    out = tmp_path / "out.nc"
    with pytest.raises(KeyboardInterrupt):
        write_fields(open_fields(files["fields"]), out)
    assert finished == [True] and not out.exists() and not list(tmp_path.glob(".out.nc*"))
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handler is put back


def _sigint_inside_a_deferred_block(times: int = 1, ran: list | None = None) -> list[str]:
    import os
    import signal

    from crowdflow.io.interrupt import deferred_interrupt

    ran = [] if ran is None else ran
    with deferred_interrupt():
        for _ in range(times):
            os.kill(os.getpid(), signal.SIGINT)
            ran.append("after a signal")
    ran.append("after the block")
    return ran


def test_a_deferred_ctrl_c_goes_to_the_handler_it_had_and_a_second_one_at_once():
    import signal

    with pytest.raises(KeyboardInterrupt):  # the default handler: KeyboardInterrupt at the block's end
        _sigint_inside_a_deferred_block()
    got = []
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)  # ignored: ignored inside too, as it was
    try:
        assert _sigint_inside_a_deferred_block() == ["after a signal", "after the block"]
        signal.signal(signal.SIGINT, lambda s, f: got.append(s))  # a handler of the caller's: called once, after
        assert _sigint_inside_a_deferred_block() == ["after a signal", "after the block"] and got == [signal.SIGINT]
    finally:
        signal.signal(signal.SIGINT, before)
    ran = []
    with pytest.raises(KeyboardInterrupt):  # the second Ctrl-C is not held: the block stops there
        _sigint_inside_a_deferred_block(times=3, ran=ran)
    assert ran == ["after a signal"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_deferred_block_inside_another_leaves_the_signal_to_the_outer_one():
    import os
    import signal

    from crowdflow.io.interrupt import deferred_interrupt

    ran = []
    with pytest.raises(KeyboardInterrupt):
        with deferred_interrupt():
            with deferred_interrupt():
                os.kill(os.getpid(), signal.SIGINT)
            ran.append("rest of the outer block")
    assert ran == ["rest of the outer block"]


def test_a_cache_dir_of_an_unknown_users_home_is_one_line(tmp_path, files):
    res = runner.invoke(app, ["grid", str(files["flow"]), "--dx", "8", "--cache-dir=~nosuchuser_zz/x"])
    assert res.exit_code == 2 and "--cache-dir ~nosuchuser_zz/x: no such user's home folder" in res.output, res.output


def test_a_cache_dir_with_a_tilde_is_the_home_folder_for_every_writer(tmp_path, files, monkeypatch):
    """`--cache-dir=~/x` reaches crowdflow unexpanded: h5py wrote ./~/x while netCDF-C expanded ~ itself, so
    grid failed with a wrong 'Permission denied'. It is the home folder's x throughout."""
    from crowdflow.cache.store import ENV_CACHE, default_root

    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.chdir(tmp_path)
    assert default_root(Path("~/cf")) == tmp_path / "home" / "cf"
    monkeypatch.setenv(ENV_CACHE, "~/env-cf")
    assert default_root(None) == tmp_path / "home" / "env-cf"
    res = runner.invoke(app, ["grid", str(files["flow"]), "--dx", "8", "--mask", "none", "--cache-dir=~/cf"])
    assert res.exit_code == 0, res.output
    assert list((tmp_path / "home" / "cf" / "grid").rglob("fields.nc")) and not (tmp_path / "~").exists()


def test_a_fields_file_in_a_folder_named_tilde_is_read_from_there(tmp_path, files, monkeypatch):
    from crowdflow.io.fields import open_fields, write_fields

    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.chdir(tmp_path)
    (tmp_path / "~").mkdir()
    write_fields(open_fields(files["fields"]), Path("~/f.nc"))  # netCDF-C would write $HOME/f.nc
    assert (tmp_path / "~" / "f.nc").is_file() and not (tmp_path / "home").exists()
    assert open_fields(Path("~/f.nc")).sizes["time"] > 0


@pytest.mark.parametrize("dx", ["1e-300", "1e-310", "5e-324"])
def test_grid_with_a_cell_size_that_overflows_the_cell_count_is_refused(tmp_path, files, dx):
    """The cell count overflowed an int (1e-300) or a float (1e-310): exit 1, OverflowError; --dx 1e-20 was refused."""
    _says(run_case(tmp_path, ["grid", str(files["flow"]), "--dx", dx]), "makes more cells than can be counted; choose "
          "a larger --dx, e.g. --dx 0.48 (100 cells across the frame)")


@pytest.mark.parametrize("shape", ["LINESTRING (3 0, 4 0)", "POINT (3.5 0)"])
def test_a_geometry_line_that_is_not_an_area_is_refused(tmp_path, shape):
    """An `exit: LINESTRING` crashed synth's rasteriser (AttributeError: no attribute 'exterior')."""
    wkt = tmp_path / "scene.wkt"
    wkt.write_text(f"walkable: POLYGON ((0 2, 0 7, 7 7, 7 2, 4 2, 4 0, 3 0, 3 2, 0 2))\nexit: {shape}\n")
    res = run_case(tmp_path, ["synth", "demo", "--duration", "0.5s", "--geometry", str(wkt)])
    _says(res, f"'exit' is a {shape.split()[0].title().replace('string', 'String')}; each line of a geometry file")
    _says(res, "draw the exit as a POLYGON")


def test_a_scene_door_off_the_walkable_area_is_refused(tmp_path):
    """A door drawn outside the floor plan ran, reporting a 10 m wide door in a 7 m wide room."""
    from crowdflow.resources import find

    text = find("scenes", "bottleneck").read_text()
    scene = tmp_path / "door.toml"
    scene.write_text(text.replace('door = "LINESTRING (3 1.05, 4 1.05)"', 'door = "LINESTRING (30 1.05, 40 1.05)"'))
    assert scene.read_text() != text
    res = run_case(tmp_path, ["simulate", "--scene", str(scene), "--duration", "1s", "--no-video"])
    _says(res, "geometry.exits[0].door lies outside the walkable area")


def test_extract_starting_after_the_last_frame_says_so_not_that_the_video_is_corrupt(tmp_path, files):
    """12 frames at 25 fps: the last at 0.44 s, the video 0.48 s long. --start 0.46 blamed the file."""
    res = run_case(tmp_path, ["extract", str(files["video"]), "--start", "0.46"])
    _says(res, "--start 0.46 s is after the last frame (0.44 s) of clip.avi; pass an earlier --start")


def test_datasets_add_suggests_a_horizon_shorter_than_the_video(tmp_path, files, user_config):
    from crowdflow.flow.video import probe

    info = probe(files["video"])
    length = info.n_frames / info.fps
    res = _add_fails(tmp_path, user_config, ["mine", "--video", str(files["video"]), "--horizon", f"{2 * length:g}"])
    _says(res, f"e.g. --horizon {min(2.0, float(f'{0.2 * length:.1g}')):g}")  # a fifth of it, not the one refused


def test_datasets_add_refuses_one_video_given_twice(tmp_path, files, user_config):
    again = files["dir"] / ".." / files["dir"].name / files["video"].name
    res = _add_fails(tmp_path, user_config, ["mine", "--video", str(files["video"]), "--video", str(again),
                                             "--horizon", "0.1"])
    _says(res, f"--video {again} is given twice (also as {files['video']})")


@pytest.mark.parametrize("how", ["copy", "hard link"])
def test_datasets_add_refuses_two_videos_of_the_same_bytes(tmp_path, files, user_config, how):
    """A byte-identical copy (or a hard link) trained on the same frames twice, recorded as one file split in time:
    only the paths were compared (helper-76)."""
    import os
    import shutil

    twin = tmp_path / "twin.avi"
    (shutil.copy if how == "copy" else os.link)(files["video"], twin)
    res = _add_fails(tmp_path, user_config, ["mine", "--video", str(files["video"]), "--video", str(twin),
                                             "--horizon", "0.1"])
    _says(res, f"--video {twin} holds the same bytes as --video {files['video']}")


def test_eval_of_fields_with_no_frame_to_forecast_says_so_once(tmp_path, files):
    """One time step: it said 'the test split allows 0.04 s at most: evaluating to that horizon', then that the
    split was too short for that horizon."""
    from crowdflow.io.fields import open_fields, write_fields

    one = tmp_path / "one.nc"
    write_fields(open_fields(files["fields"]).isel(time=[0]), one)
    res = run_case(tmp_path, ["eval", "--fields", str(one), "--trials", "1", "--baselines", "persistence"],
                   out=False)
    _says(res, "the test split (no frames) leaves no frame to forecast after a start frame (1 time step in the fields)")
    assert "evaluating to that horizon" not in res.output


def test_eval_baselines_of_commas_alone_are_refused(tmp_path, files):
    _says(run_case(tmp_path, ["eval", "--fields", str(files["fields"]), "--baselines", ","], out=False),
          "--baselines ',' names no baseline")


def test_train_names_the_fields_file_that_places_a_datasets_walls_differently(tmp_path):
    """`train --fields mine.nc --dataset demo` of fields at 20 px/m blamed 'the fields of dataset demo'."""
    from crowdflow.errors import BadInput
    from crowdflow.io.fields import make_fields, write_fields
    from crowdflow.io.geometry import WorldToPixel
    from crowdflow.io.grid import GridSpec
    from crowdflow.learn.inputs import scene_of_dataset

    z = np.zeros((3, 14, 14))
    paths = []
    for ppm in (40.0, 20.0):
        paths.append(tmp_path / f"f{ppm:g}.nc")
        attrs = {"px_per_m": ppm, "world_to_px": WorldToPixel.top_down(ppm, (-1.0, 8.0)).to_attr()}
        write_fields(make_fields(grid=GridSpec(x0=0, y0=0, dx=20, nx=14, ny=14), time=np.arange(3) / 25, fps=25,
                                 space_units="px", u=z, v=z, mass=z + 1, attrs=attrs), paths[-1])
    with pytest.raises(BadInput, match=re.escape(f"{paths[0]} and {paths[1]} place the geometry of dataset 'demo' "
                                                 "differently (40 and 20 px/m)")):
        scene_of_dataset("demo", paths)
    assert scene_of_dataset("demo", paths[:1]) is not None


@pytest.mark.parametrize("args, says", [
    (["--set", "eps=1,eps=2"], "--set eps is given twice; give each key once"),
    (["--event", "repel@0.5 POINT (3 4) radius=1 radius=2"], "gives radius twice; give each key once"),
    (["--set", "r_a=0"], "the incompressible radius r_a=0 must be > 0 (and below r_b="),  # said r_b must exceed it
])
def test_simulate_refuses_a_key_given_twice_and_names_a_zero_radius(tmp_path, args, says):
    _says(run_case(tmp_path, SIM + args), says)


@pytest.mark.parametrize("command", [["grid", "{flow}", "--dx", "8"], ["extract", "{video}"]])
def test_a_file_output_given_as_a_folder_by_its_slash_is_refused(tmp_path, files, command):
    """`-o out/` wrote a file named `out` (and predict its alarm map beside it as out.alarm.nc)."""
    args = [a.format(**{k: str(v) for k, v in files.items()}) for a in command]
    res = run_case(tmp_path, args + ["-o", f"{tmp_path}/outdir/"], out=False, outs=[tmp_path / "outdir"])
    _says(res, f"-o {tmp_path}/outdir/ names a folder (it ends in /)")


def test_a_sigterm_cleans_up_as_a_ctrl_c_does_and_exits_143(tmp_path, files, monkeypatch):
    """`timeout`'s SIGTERM killed grid with its default action, leaving the entry's lock and temporary files."""
    import os
    import signal

    from crowdflow.stages import grid as grid_stage

    real = grid_stage.grid_flow  # the stage's own name for it (bound when the stage module was imported)

    def terminated(*a, **k):
        os.kill(os.getpid(), signal.SIGTERM)
        return real(*a, **k)

    monkeypatch.setattr(grid_stage, "grid_flow", terminated)
    cache = tmp_path / "cache"
    before = signal.signal(signal.SIGTERM, signal.SIG_DFL)  # a new process's (an earlier test may have set another)
    try:
        res = runner.invoke(app, ["grid", str(files["flow"]), "--dx", "8", "--mask", "none", "--cache-dir", str(cache)])
        after = signal.getsignal(signal.SIGTERM)
    finally:
        signal.signal(signal.SIGTERM, before)
    assert res.exit_code == 143 and "terminated: the stages finished so far are in the cache" in res.output, res.output
    left = [p.name for p in cache.rglob("*") if p.name.endswith(".lock") or ".tmp" in p.name]
    assert left == [] and not list(cache.rglob("fields.nc"))
    assert after == signal.SIG_DFL  # the handler is the command's alone


@pytest.mark.parametrize("rows, says", [
    (["1 0 3 4 1.7", "1 1 3 4.1 1.7", "1.5 0 3 5 1.7"], "row 3 of the data has id 1.5, not a whole number"),
    (["1 0 3 4 1.7", "9223372036854775808 0 3 6 1.7"], "row 2 of the data has id 9223372036854775808, not a whole"),
    (["1 0.5 3 4 1.7", "1 1 3 4.1 1.7"], "row 1 of the data has frame 0.5, not a whole number"),
])
def test_trajectory_ids_and_frames_must_be_whole_numbers(tmp_path, rows, says):
    """Id 1.5 became 1 ("person 1 appears twice in frame 0"); 2^63 wrapped around to a person not in the file."""
    traj = tmp_path / "t.txt"
    traj.write_text("# framerate: 25 fps\n# id frame x/m y/m z/m\n" + "\n".join(rows) + "\n")
    _says(run_case(tmp_path, ["synth", str(traj), "--px-per-m", "20"]), says)


def test_an_output_inside_a_file_says_the_file_is_no_folder(tmp_path, files):
    """`-o flow.h5/x.nc` said 'folder flow.h5 does not exist'; it exists, as a file."""
    res = run_case(tmp_path, ["grid", str(files["flow"]), "--dx", "8", "-o", str(files["flow"] / "x.nc")], out=False)
    _says(res, f"{files['flow']} is a file, not a folder")


def test_a_config_path_entry_that_is_no_folder_is_said_once(tmp_path, monkeypatch):
    """CROWDFLOW_CONFIG_PATH=/mistyped was left out without a word."""
    from crowdflow import resources

    monkeypatch.setattr(resources, "_WARNED", set())
    monkeypatch.setenv(resources.ENV_CONFIG_PATH, str(tmp_path / "nonexist"))
    res = runner.invoke(app, ["datasets"])
    assert res.exit_code == 0
    text = " ".join(res.output.split())  # rich wraps the warning
    assert text.count(f"{resources.ENV_CONFIG_PATH} entry {tmp_path / 'nonexist'} is not a folder") == 1, text


@pytest.mark.parametrize("edit, says", [
    ("group", "'flow' is a group, not a dataset"),
    ("time_str", "'time' holds |S1, not numbers (seconds)"),
])
def test_a_flow_file_of_groups_or_strings_is_one_line_not_a_crash(tmp_path, files, edit, says):
    """h5py's Group has no ndim, numpy's isfinite takes no strings: both were 'failed unexpectedly', exit 1."""
    import shutil

    import h5py

    bad = tmp_path / "bad.h5"
    shutil.copy(files["flow"], bad)
    with h5py.File(bad, "a") as h5:
        if edit == "group":
            del h5["flow"]
            h5.create_group("flow")
        else:
            n = h5["time"].shape[0]
            del h5["time"]
            h5["time"] = np.array([b"x"] * n)
    _says(run_case(tmp_path, ["grid", str(bad), "--mask", "none"], out=False), says)


def test_a_still_image_or_a_sound_given_as_the_video_is_named(tmp_path):
    """A PNG renamed .mp4 read as a video of one frame ("1 frame(s) in the chosen window"); a WAV got a fix (convert
    it with ffmpeg) that cannot work without a video stream."""
    import cv2

    png = tmp_path / "still.mp4"
    cv2.imwrite(str(tmp_path / "s.png"), np.zeros((16, 16, 3), np.uint8))
    (tmp_path / "s.png").rename(png)
    _says(run_case(tmp_path, ["extract", str(png)], out=False), "still.mp4 is a PNG image, not a video")
    wav = tmp_path / "sound.mp4"
    wav.write_bytes(b"RIFF\x24\x00\x00\x00WAVEfmt " + bytes(32))
    _says(run_case(tmp_path, ["extract", str(wav)], out=False), "sound.mp4 is an audio file (WAV), not a video")


def test_a_time_axis_with_nan_is_said_to_hold_nan_not_to_be_unsorted(tmp_path, files):
    import xarray as xr

    with xr.open_dataset(files["fields"], decode_times=False) as ds:
        ds = ds.load()
    t = ds["time"].values.astype(float)
    t[1] = np.nan
    ds = ds.assign_coords(time=("time", t, ds["time"].attrs))
    ds.to_netcdf(tmp_path / "t.nc")
    _says(run_case(tmp_path, ["analyze", "speed", str(tmp_path / "t.nc")], out=False), "time is nan at index 1")


def test_grid_allow_missing_says_how_many_frames_it_gridded_as_missing(tmp_path):
    flow = np.full((6, 32, 48, 2), 0.1, np.float32)
    flow[2, :4, :4, 0] = np.nan
    write_flow(tmp_path / "f.h5", flow, time=np.arange(6) / 10.0, fps=10.0)
    res = runner.invoke(app, ["grid", str(tmp_path / "f.h5"), "--mask", "none", "--allow-missing", "--cache-dir",
                              str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    _says(res, "1 of 6 frames had NaN or infinite flow: gridded as missing (NaN u and v; the flow's pair 2)")


@pytest.mark.parametrize("roi, says", [
    ("0,0,21,21", "--roi 21 x 21 px is no whole number of 20 px cells: the grid spans 0..40 x 0..40 px"),
    ("0,0,40,20", None),  # a whole number of cells: no line
])
def test_grid_says_where_its_cells_reach_past_the_roi(files, tmp_path, roi, says):
    res = runner.invoke(app, ["grid", str(files["flow"]), "--mask", "none", f"--roi={roi}", "--cache-dir",
                              str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    assert (says in res.output) if says else ("no whole number" not in res.output), res.output


def test_a_bad_fields_file_beside_a_dataset_is_named_before_the_datasets_chain_runs(tmp_path, files, monkeypatch):
    import crowdflow.stages.chain as chain

    def chain_ran(*a, **k):
        raise AssertionError("the dataset's extract and grid ran before --fields was checked")
    monkeypatch.setattr(chain, "dataset_grids", chain_ran)
    res = run_case(tmp_path, ["train", "--dataset", "demo", "--fields", str(files["random"]), "--epochs", "1"])
    _says(res, "random.nc is a binary file of an unknown kind")


def test_the_cluster_paths_join_says_the_missing_frames_as_one_machine_does(tmp_path):
    from crowdflow.flow.gridding import GridParams
    from crowdflow.flow.grid_segments import grid_in_segments, grid_one, join_grid, open_grid

    flow = np.full((40, 32, 48, 2), 0.1, np.float32)
    flow[[2, 33], :4, :4, 0] = np.nan  # in the first segment and the last
    write_flow(tmp_path / "f.h5", flow, time=np.arange(40) / 10.0, fps=10.0)
    p = GridParams(mask="none", allow_missing=True, segment=0.1)  # one batch of frames a segment
    said: list[str] = []
    work = tmp_path / "work"
    count = open_grid(tmp_path / "f.h5", tmp_path, p, work, cells=6)
    assert count > 1
    records = [grid_one(tmp_path / "f.h5", p, work, i) for i in range(count)]  # the segment tasks
    join_grid(work, tmp_path / "joined.nc", records, report=said.append)
    alone: list[str] = []
    grid_in_segments(tmp_path / "f.h5", tmp_path / "alone.nc", p, report=alone.append)
    assert [s for s in said if "gridded as missing" in s] == [s for s in alone if "gridded as missing" in s] != []


def test_a_flow_that_moves_a_cell_farther_than_the_frame_in_one_frame_is_refused(tmp_path):
    flow = np.full((6, 32, 48, 2), 0.1, np.float32)
    flow[3, 10:20, 10:20, 0] = 6e4  # float16's range: a broken or hand-made file, no optical flow
    write_flow(tmp_path / "f.h5", flow, time=np.arange(6) / 10.0, fps=10.0)
    res = run_case(tmp_path, ["grid", str(tmp_path / "f.h5"), "--mask", "none"])
    _says(res, "f.h5: frame 3 moves a cell 7.61e+03 px in one frame, farther than the 60 px the frame and grid span")


@pytest.mark.parametrize("command, says", [
    (["grid", "{video}"], "is a video, not an HDF5 file (flow.h5); run `crowdflow extract {video}` first"),
    (["analyze", "divergence", "{video}"], "is a video, not a readable netCDF file (fields.nc); run `crowdflow "
                                            "extract {video}` and then `crowdflow grid`"),
    (["train", "--fields", "{video}", "--epochs", "1"], "run `crowdflow extract {video}` and then `crowdflow grid`"),
    (["predict", "--model", "{video}", "--fields", "{fields}"], "is a video, not a readable model checkpoint"),
], ids=["grid", "analyze", "train", "predict"])
def test_a_video_where_a_stages_file_is_asked_for_is_named_with_extract(tmp_path, files, command, says):
    """The first thing a new user types, `crowdflow grid video.mp4`, said the video was 'a binary file of an
    unknown kind' and asked for a flow.h5 without saying how to get one."""
    video = str(files["video"])
    res = run_case(tmp_path, [c.format(video=video, fields=files["fields"]) for c in command])
    _says(res, says.format(video=video))


@pytest.mark.parametrize("head", [
    b"\x00\x00\x00\x20ftypisom" + bytes(20),  # MP4
    b"\x00\x00\x00\x14ftypqt  " + bytes(20),  # QuickTime MOV
    b"RIFF\x10\x00\x00\x00AVI LIST" + bytes(16),  # AVI
    b"\x1a\x45\xdf\xa3\x9f\x42\x86\x81" + bytes(24),  # Matroska / WebM
    b"FLV\x01\x05" + bytes(27),  # FLV
    (b"\x47" + bytes(187)) * 3,  # MPEG-TS: a sync byte every 188 bytes
], ids=["mp4", "mov", "avi", "mkv", "flv", "ts"])
def test_video_containers_are_told_from_their_first_bytes(tmp_path, head):
    from crowdflow.io.kinds import sniff

    (tmp_path / "v").write_bytes(head + bytes(range(256)))
    assert sniff(tmp_path / "v") == "video"


def test_utf8_text_whose_character_the_first_read_cuts_is_text(tmp_path):
    """sniff decodes the first 4096 bytes: an accented character across byte 4096 made a UTF-8 trajectory file
    'not UTF-8 text' (review, helper-75)."""
    from crowdflow.io.kinds import sniff

    path = tmp_path / "t.txt"
    path.write_bytes(b"#" * 4095 + "\u00e9\n1 0 1.0 2.0\n".encode())
    assert sniff(path) == "text"
    for n in (4095, 4098):  # the file itself ends inside a character (4099 bytes: as long as the read): not text
        path.write_bytes(b"#" * n + b"\xc3")
        assert sniff(path) == "other", n
