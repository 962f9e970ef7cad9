"""The early disk-space check of the stages that write in proportion to the input's length:
`grid` (fields.nc, on pixels and on the ground), `analyze` (analysis.nc, per-frame PNGs, MP4), `predict`
(prediction.nc, trajectories.csv) and `simulate` (fields.nc, trajectories, the video).
Free space is monkeypatched (shutil.disk_usage), as for extract (tests/test_segments_codecs.py)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from crowdflow.analysis.outputs import output_bytes
from crowdflow.cache.store import Store
from crowdflow.cli.main import app
from crowdflow.errors import BadInput
from crowdflow.flow.gridding import fields_bytes
from crowdflow.io.fields import make_fields, open_fields, write_fields
from crowdflow.io.flowfile import write_flow
from crowdflow.io.grid import GridSpec
from crowdflow.stages import grid as grid_stage
from crowdflow.stages import run


def _free(monkeypatch, free: int) -> None:
    monkeypatch.setattr(shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(10**12, 10**12 - free, free))


def _flow(tmp_path, n=40):
    flow = np.random.default_rng(2).normal(size=(n, 48, 64, 2)).astype(np.float32)
    write_flow(tmp_path / "flow.h5", flow, time=np.arange(n) / 10, fps=10, mask=flow[..., 0] > 0)
    return tmp_path / "flow.h5"


def test_fields_estimate_is_the_float32_variables():
    assert fields_bytes(100, 50, mask="background") == 100 * (5 * 4 * 50 + 16)  # u, v, mass, occupancy, body
    assert fields_bytes(100, 50, mask="png") == 100 * (4 * 4 * 50 + 16)
    assert fields_bytes(100, 50, mask="none") == 100 * (3 * 4 * 50 + 16)


def test_a_grid_that_will_not_fit_fails_before_any_segment(tmp_path, monkeypatch):
    path = _flow(tmp_path)
    calls = []
    real = grid_stage.grid_flow
    monkeypatch.setattr(grid_stage, "grid_flow", lambda *a, **k: calls.append(1) or real(*a, **k))
    params = grid_stage.Params(dx=2, segment=1.6)  # 32 x 24 cells, 40 frames: 123 kB of fields
    need = fields_bytes(40, 32 * 24, mask="background")
    _free(monkeypatch, int(need * 0.8))
    store = Store(tmp_path / "cache")
    with pytest.raises(BadInput, match=r"no space left on device for the fields of flow.h5 \(40 frames x 768 cells"):
        run(grid_stage.SPEC, {"flow": path}, params, store=store)
    assert calls == [] and store.entries("grid") == []
    _free(monkeypatch, int(need * 3))
    res = run(grid_stage.SPEC, {"flow": path}, params, store=store)
    assert calls and open_fields(res.primary).sizes["time"] == 40


def test_a_calibrated_grid_is_estimated_on_its_ground_cells(tmp_path, monkeypatch):
    path = _flow(tmp_path)
    params = grid_stage.Params(dx=0.1, px_per_m=10.0, mask="none")  # cells of 0.1 m on the 6.4 x 4.8 m seen
    need = fields_bytes(40, 64 * 48, mask="none")
    _free(monkeypatch, int(need * 0.9))  # as a pixel grid (dx 0.1 px: 307200 cells) it would be 100x the size
    with pytest.raises(BadInput, match=r"40 frames x 3072 cells"):  # 64 x 48 cells of 0.1 m
        run(grid_stage.SPEC, {"flow": path}, params, store=Store(tmp_path / "cache"))


def _fields(tmp_path, n=30):
    grid = GridSpec(x0=0, y0=0, dx=4, nx=40, ny=30)
    rng = np.random.default_rng(0)
    u = rng.normal(size=(n, 30, 40)).astype("f4")
    ds = make_fields(grid=grid, time=np.arange(n) / 10, fps=10, u=u, v=u[::-1].copy(), mass=np.ones_like(u))
    write_fields(ds, tmp_path / "f.nc")
    return tmp_path / "f.nc", ds


def test_analyze_maps_that_will_not_fit_fail_before_any_is_drawn(tmp_path, monkeypatch):
    path, ds = _fields(tmp_path)
    plain = output_bytes(ds, "speed", png=False, video=False)
    maps = output_bytes(ds, "speed", png=True, video=True)
    assert maps > 20 * plain  # 30 maps of 960 x 650 px against 30 x 1200 floats
    assert output_bytes(ds, "speed", png=True, video=True, every=10) < maps / 5
    _free(monkeypatch, int(3 * plain))
    runner = CliRunner()
    cache = str(tmp_path / "c")
    res = runner.invoke(app, ["analyze", "speed", str(path), "--png", "--video", "-o", str(tmp_path / "o"),
                              "--cache-dir", cache])
    assert res.exit_code == 2 and "no space left on device for the speed analysis of 30 frames with its maps" \
        in res.output and "Traceback" not in res.output
    assert not (tmp_path / "o").exists() and not list((tmp_path / "c").glob("analyze/*/*/*.png"))
    res = runner.invoke(app, ["analyze", "speed", str(path), "--cache-dir", cache])
    assert res.exit_code == 0, res.output  # the analysis alone fits


# --- predict and simulate: refused before the rollout / the run ----------------------------------

from tests.test_predict import trained  # noqa: E402,F401  (the module's trained model, a fixture)


def _refusal(res, what: str, need: float, free: int) -> None:
    """One line naming the output, its estimate and the free space; exit 2, no traceback."""
    from crowdflow.limits import _gb

    assert res.exit_code == 2, res.output
    assert f"no space left on device for {what}: it needs about {_gb(need)}" in res.output, res.output
    assert f"which has {_gb(free)} free" in res.output and "Traceback" not in res.output


def test_a_prediction_that_will_not_fit_fails_before_the_rollout(trained, tmp_path, monkeypatch):
    from crowdflow.learn.checkpoint import load_checkpoint
    from crowdflow.learn.predict import prediction_bytes
    from crowdflow.stages import predict as predict_stage

    ck, fields = load_checkpoint(trained / "model.pt"), open_fields(trained / "f.nc")
    need = prediction_bytes(fields, times=3, trials=2, stochastic=ck.variant.stochastic,
                            radius=float(ck.scales.radius), flow=False)
    assert need > 3 * 5 * 4 * fields.sizes["x"] * fields.sizes["y"]  # the fields and the trajectories
    calls = []
    real = predict_stage.predict_to_files
    monkeypatch.setattr(predict_stage, "predict_to_files", lambda *a, **k: calls.append(1) or real(*a, **k))
    args = ["predict", "--model", str(trained / "model.pt"), "--fields", str(trained / "f.nc"), "--start", "1",
            "--horizon", "0.3s", "--trials", "2", "--cache-dir", str(tmp_path / "c"), "-o", str(tmp_path / "p.nc")]
    free = int(need * 0.9)
    _free(monkeypatch, free)
    res = CliRunner().invoke(app, args)
    _refusal(res, "the prediction of 3 times x 2 trials", need, free)
    assert calls == [] and not (tmp_path / "p.nc").exists() and not list((tmp_path / "c").rglob("*.nc"))
    _free(monkeypatch, int(need * 2))
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0 and calls, res.output
    written = sum(f.stat().st_size for f in next((tmp_path / "c" / "predict").rglob("prediction.nc")).parent.iterdir())
    assert written <= need  # the estimate is an upper bound of what is written


def _simulate(tmp_path, *extra):
    return CliRunner().invoke(app, ["simulate", "--scene", "bottleneck", "--people", "30", "--duration", "1s",
                                    "--cache-dir", str(tmp_path / "c"), *extra])


def test_a_simulation_that_will_not_fit_fails_before_the_run(tmp_path, monkeypatch):
    from crowdflow.sim import outputs as O
    from crowdflow.sim.run import scene_grid
    from crowdflow.sim.scene_file import load_scene, scene_path
    from crowdflow.stages import simulate as simulate_stage

    cfg = load_scene(scene_path("bottleneck"))
    frames = round(1.0 * cfg.fps) + 1
    need = O.output_bytes(cfg, scene_grid(cfg), frames=frames, people=30, video=True)
    assert need > 2 * O.output_bytes(cfg, scene_grid(cfg), frames=frames, people=30, video=False)  # the video's share
    calls = []
    real = simulate_stage.simulate_scene
    monkeypatch.setattr(simulate_stage, "simulate_scene", lambda *a, **k: calls.append(1) or real(*a, **k))
    free = int(need * 0.9)
    _free(monkeypatch, free)
    res = _simulate(tmp_path, "-o", str(tmp_path / "o"))
    _refusal(res, f"the run of 30 people x {frames} frames with its video", need, free)
    assert calls == [] and not (tmp_path / "o").exists() and not list((tmp_path / "c").rglob("*.nc"))
    res = _simulate(tmp_path, "--no-video")  # without the video it fits
    assert res.exit_code == 0 and calls, res.output
    _free(monkeypatch, int(need * 2))
    res = _simulate(tmp_path, "-o", str(tmp_path / "o"))
    assert res.exit_code == 0, res.output
    written = sum(f.stat().st_size for f in (tmp_path / "o").iterdir())
    assert need / 10 < written <= need  # an upper bound, not a wild one
