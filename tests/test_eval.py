"""`crowdflow eval` end to end on a tiny scene: table, JSON schema, CSV, PNG, errors, robustness."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from crowdflow.cli.main import app
from crowdflow.errors import BadInput
from crowdflow.io.fields import make_fields, write_fields
from crowdflow.io.flowfile import write_flow
from crowdflow.evaluate.report import REPORT_SCHEMA, REPORT_VERSION
from crowdflow.io.grid import GridSpec

runner = CliRunner()

# The keys of the report are a contract (pipelines and the closing notes read them): a change
# here needs REPORT_VERSION bumped.
TOP_KEYS = {"schema", "schema_version", "units", "convention", "horizon_s", "horizon_frames", "fps", "trials",
            "boundary_cells", "n_starts", "first_start", "last_start", "split", "source", "noise", "horizons_s",
            "px_per_m", "report_horizons_s", "danger",
            "rows", "robustness"}
ROW_KEYS = {"name", "n_params", "n_input_frames", "stochastic", "trials", "fit_s", "s_per_predicted_s",
            "errvel", "errvel_occupied", "errflow", "errflow_occupied", "curves", "at"}


def scene(tmp_path, *, n=60, fps=10.0, dx=4.0, ny=8, nx=10):
    """A drifting wave in px: fields.nc and the flow.h5 it would be gridded from."""
    grid = GridSpec(x0=0.0, y0=0.0, dx=dx, nx=nx, ny=ny)
    t = np.arange(n) / fps
    xx = grid.x_centres()[None, None, :]
    u = np.broadcast_to(5.0 + 3.0 * np.sin(0.3 * xx - 2.0 * t[:, None, None]), (n, ny, nx)).astype("f4")
    v = np.zeros_like(u) + 1.0
    ds = make_fields(grid=grid, time=t, fps=fps, space_units="px", u=u, v=v, mass=np.ones_like(u),
                     source="wave")
    write_fields(ds, tmp_path / "fields.nc")
    h, w = int(ny * dx), int(nx * dx)
    px = (np.arange(w) + 0.5)[None, None, :]
    fu = (5.0 + 3.0 * np.sin(0.3 * px - 2.0 * t[:, None, None])) / fps
    flow = np.stack((np.broadcast_to(fu, (n, h, w)), np.full((n, h, w), 1.0 / fps)), axis=-1).astype("f4")
    write_flow(tmp_path / "flow.h5", flow, time=t, fps=fps)
    return tmp_path / "fields.nc", tmp_path / "flow.h5"


def run_eval_cli(tmp_path, *args):
    f, fl = scene(tmp_path)
    return runner.invoke(app, ["eval", "--fields", str(f), "--flow", str(fl), "--cache-dir", str(tmp_path / "c"),
                               *args])


def test_eval_writes_table_json_csv_png(tmp_path):
    res = run_eval_cli(tmp_path, "--baselines", "persistence,constant-acceleration,mean-field",
                       "--horizon", "500ms", "--trials", "3", "--json", str(tmp_path / "m.json"),
                       "--csv", str(tmp_path / "m.csv"), "--plot", str(tmp_path / "c.png"))
    assert res.exit_code == 0, res.output
    assert "persistence" in res.output and "mean-field" in res.output and "Errflow" in res.output
    rep = json.loads((tmp_path / "m.json").read_text())
    assert set(rep) == TOP_KEYS
    assert rep["schema"] == REPORT_SCHEMA and rep["schema_version"] == REPORT_VERSION
    assert rep["horizon_frames"] == 5 and rep["units"]["errvel"] == "(px s-1)^2"
    # test split = frames 48..59; starts with 5 frames ahead inside it: 48..54
    assert (rep["n_starts"], rep["first_start"], rep["last_start"]) == (7, 48, 54)
    for row in rep["rows"]:
        assert set(row) == ROW_KEYS
        assert len(row["curves"]["errvel"]["mean"]) == 5
    by = {r["name"]: r for r in rep["rows"]}
    assert by["persistence"]["errvel"]["mean"] > 0 and by["persistence"]["errflow"]["mean"] > 0
    assert by["mean-field"]["n_params"] == 8 * 10 * 2
    assert (tmp_path / "m.csv").read_text().startswith("predictor,n_params")
    assert (tmp_path / "c.png").read_bytes()[:4] == b"\x89PNG"


def test_eval_second_run_is_cached(tmp_path):
    args = ("--baselines", "persistence", "--horizon", "0.3")
    assert run_eval_cli(tmp_path, *args).exit_code == 0
    res = run_eval_cli(tmp_path, *args)
    assert res.exit_code == 0 and "cached" in res.output


def test_eval_noise_reports_change(tmp_path):
    res = run_eval_cli(tmp_path, "--baselines", "persistence,mean-field", "--horizon", "0.3s",
                       "--noise", "gaussian:1", "--noise", "0.5*gaussian:1+0.5*uniform:0.7",
                       "--drop-frames", "0.5", "--json", str(tmp_path / "m.json"))
    assert res.exit_code == 0, res.output
    rep = json.loads((tmp_path / "m.json").read_text())
    conds = [c["condition"] for c in rep["robustness"]]
    assert conds == ["noise gaussian:1", "noise 0.5*gaussian:1+0.5*uniform:0.7", "drop-frames 0.5 (training)"]
    noisy = {r["name"]: r for r in rep["robustness"][0]["rows"]}
    assert noisy["persistence"]["errvel_change_pct"] > 0  # noise on the last frame hurts persistence
    assert noisy["mean-field"]["errvel_change_pct"] == pytest.approx(0.0)  # it never reads the test frames
    assert "change against clean" in res.output


@pytest.mark.parametrize("args, message", [
    (("--horizon", "2 parsecs"), "--horizon '2 parsecs' is not a duration"),
    (("--horizon", "10s"), "too short for a horizon of 100 frames"),
    (("--baselines", "oracle"), "unknown baseline(s) oracle"),
    (("--noise", "pink:3"), "unknown noise term"),
    (("--trials", "0"), "--trials 0 must be from 1 to 1000"),
    (("--trials", "100000"), "--trials 100000 must be from 1 to 1000"),  # minutes without a bar
    (("--split", "0.5,0.5"), "is not three fractions"),
    (("--split", "0.7,0.3,0"), "--split 0.7,0.3,0 leaves no test frames"),  # it said "frames 73..72, 0 frames"
    (("--split", "0.6,0.39,0.01"), "the test split (frame 59 alone) leaves no frame to forecast"),
])
def test_eval_bad_options_are_one_line(tmp_path, args, message):
    res = run_eval_cli(tmp_path, *args)
    assert res.exit_code == 2
    assert message in res.output
    assert "Traceback" not in res.output


def test_eval_with_empty_cache_says_what_to_run(tmp_path):
    res = runner.invoke(app, ["eval", "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 2 and "run `crowdflow train`" in res.output


def test_cross_behaviour_fits_on_one_run_and_tests_on_every_frame_of_another(tmp_path):
    f, _ = scene(tmp_path)
    other = tmp_path / "other"
    other.mkdir()
    g, _ = scene(other, n=30)
    res = runner.invoke(app, ["eval", "--fields", str(g), "--train-fields", str(f), "--baselines", "mean-field",
                              "--horizon", "0.5s", "--trials", "1", "--json", str(tmp_path / "m.json"),
                              "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    rep = json.loads((tmp_path / "m.json").read_text())
    assert rep["split"]["kind"] == "cross" and rep["split"]["test"] == [0, 30]
    assert (rep["first_start"], rep["last_start"]) == (0, 24)  # every start of the target with 5 frames ahead


def test_pipeline_table_to_options():
    from crowdflow.stages import eval as stage
    from crowdflow.stages import make_params

    o = make_params(stage.Params, {"horizon": "500ms", "trials": 3, "baselines": ["persistence", "mean-field"],
                                   "noise": "gaussian:0.1", "drop_frames": 0.5}, stage="eval").options()
    assert (o.horizon_s, o.trials, o.baselines, o.noise, o.drop_frames) == (
        0.5, 3, ("persistence", "mean-field"), ("gaussian:0.1",), (0.5,))
    with pytest.raises(BadInput, match="unknown key"):
        make_params(stage.Params, {"horizont": "2s"}, stage="eval")


def test_noise_terms_follow_the_paper_definitions():
    from crowdflow.evaluate.noise import UNIFORM_BOX, parse_noise, sample_noise

    rng = np.random.default_rng(0)
    assert not sample_noise(parse_noise("uniform:0"), (1000,), rng).any()
    u = sample_noise(parse_noise("uniform:1"), (20000,), rng)
    assert (np.abs(u) <= np.asarray(UNIFORM_BOX)).all() and (u != 0).all(axis=-1).all()
    half = sample_noise(parse_noise("uniform:0.5"), (20000,), rng)
    assert (half != 0).any(axis=-1).mean() == pytest.approx(0.5, abs=0.02)
    g = sample_noise(parse_noise("gaussian:2"), (20000,), rng)
    assert g.std() == pytest.approx(2.0, rel=0.03)
    mix = sample_noise(parse_noise("0.3*gaussian:1+0.7*uniform:0"), (20000,), rng)
    assert mix.std() == pytest.approx(0.3, rel=0.05)
    with pytest.raises(BadInput, match="above 1"):
        parse_noise("uniform:1.5")


def test_dropped_frames_keep_the_span_and_the_times():
    from crowdflow.evaluate.noise import drop_frames

    ds = make_fields(grid=GridSpec(x0=0, y0=0, dx=1, nx=2, ny=2), time=np.arange(101) * 0.1, fps=10.0,
                     u=np.zeros((101, 2, 2)), v=np.zeros((101, 2, 2)))
    kept = drop_frames(ds, 0.7, seed=3)
    t = kept.time.values
    assert len(t) == 2 + round(99 * 0.3) and t[0] == 0.0 and t[-1] == pytest.approx(10.0)
    assert np.all(np.diff(t) > 0)


@pytest.mark.parametrize("where,frame,refused", [("a start frame", 50, True), ("a scored frame", 59, True),
                                                 ("one cell of a scored frame", 55, True),
                                                 ("the training part only", 5, False),
                                                 ("one cell in every frame", None, True)])
def test_nan_in_the_test_split_is_named_not_blamed_on_a_predictor(tmp_path, where, frame, refused):
    from crowdflow.io.fields import open_fields

    f, _ = scene(tmp_path)
    ds = open_fields(f)
    if frame is None:
        ds["u"].values[:, 2, 2] = np.nan
    elif where.startswith("one cell"):
        ds["v"].values[frame, 3, 4] = np.nan
    else:
        ds["u"].values[frame] = np.nan
    write_fields(ds, tmp_path / "nan.nc")
    res = runner.invoke(app, ["eval", "--fields", str(tmp_path / "nan.nc"), "--baselines", "persistence",
                              "--horizon", "0.3s", "--trials", "1", "--cache-dir", str(tmp_path / "c")])
    text = " ".join(res.output.split())
    if not refused:
        assert res.exit_code == 0, res.output
        return
    var = "v" if where.startswith("one cell of") else "u"
    assert res.exit_code == 2, res.output
    if frame is None:
        assert "nan.nc: variable u has no finite value in any frame in 1 cell(s)" in text and "crop the grid" in text
        return
    assert f"nan.nc: variable {var} is NaN at time {frame / 10:g} s (frame {frame})" in text
    assert "diverged" not in text and "persistence" not in text and "--split" in text
    assert sum(ln.startswith("error:") for ln in res.output.splitlines()) == 1


def test_eval_header_mentions_errflow_only_where_it_is_scored(tmp_path):
    """Without --flow the table's header still described Errflow (units, horizon, crowd pixels, best of N trials),
    a column the table did not have."""
    f, fl = scene(tmp_path)
    args = ["eval", "--fields", str(f), "--baselines", "persistence", "--horizon", "500ms",
            "--cache-dir", str(tmp_path / "c")]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "Errvel" in res.output and "Errflow" not in res.output and "trials" not in res.output, res.output
    res = runner.invoke(app, [*args, "--flow", str(fl)])
    assert res.exit_code == 0 and "Errflow (px frame-1)^2 at 0.5 s" in " ".join(res.output.split()), res.output
