"""Training: the loss goes down on a tiny scene, checkpoints round-trip and resume, bad inputs are one line."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from crowdflow.cli.main import app
from crowdflow.errors import BadInput
from crowdflow.io.fields import make_fields, write_fields
from crowdflow.learn.checkpoint import load_checkpoint, save_checkpoint
from crowdflow.learn.data import clips_of, series_from_fields
from crowdflow.learn.model import CrowdMPM, DataScales
from crowdflow.learn.train import TrainOptions, stage_of, train
from crowdflow.learn.variants import available_variants, load_variant, variant_from_dict
from crowdflow.io.grid import GridSpec

GRID = GridSpec(x0=0.0, y0=0.0, dx=1.0, nx=12, ny=10)


def drifting_blob(n: int = 30, *, speed: float = 1.0, grid: GridSpec = GRID):
    """A disc of crowd drifting right and slowing down: the velocity field a model can learn."""
    yy, xx = np.meshgrid(grid.y_centres(), grid.x_centres(), indexing="ij")
    u = np.zeros((n, grid.ny, grid.nx))
    m = np.zeros_like(u)
    for t in range(n):
        blob = ((xx - 4 - 0.03 * t) ** 2 + (yy - 5) ** 2) < 9
        m[t] = 2.0 * blob
        u[t] = blob * speed * (1 - 0.015 * t)
    return make_fields(grid=grid, time=np.arange(n) / 10, fps=10, space_units="m", u=u, v=np.zeros_like(u), mass=m)


def test_every_variant_config_loads_and_counts_parameters():
    assert available_variants() == ["crowd", "crowd-active", "fluid", "fluid-learned", "full"]
    counts = {name: CrowdMPM(load_variant(name), DataScales(radius=1.0, velocity_scale=1.0)).n_params
              for name in available_variants()}
    assert counts["fluid"] == 1  # one eps; the goal relaxation stays as set (goal = "fixed")
    assert counts["fluid"] < counts["fluid-learned"] < counts["crowd"] < counts["crowd-active"] < counts["full"]


@pytest.mark.parametrize("section, key, value, says", [
    ("train", "lr", -1, r"\[train\]\.lr = -1 must be a number > 0; e\.g\. lr = 0\.003"),  # crashed torch's Adam
    ("train", "lr", 0, r"lr = 0 must be a number > 0"),  # trained nothing
    ("material", "eps_scale", -5.0, r"eps_scale = -5\.0 must be a number > 0"),
    ("material", "refine_sampling", 2.5, r"refine_sampling = 2\.5 must be a whole number >= 0"),
    ("material", "refine_sampling", -3, r"refine_sampling = -3 must be a whole number >= 0"),
    ("material", "gamma", 3.0, r"gamma = 3\.0 must be a number >= 0 and at most 2"),
    ("cvae", "kl_weight", -1, r"kl_weight = -1 must be a number >= 0"),
    ("alpha_net", "alpha_max", -2, r"alpha_max = -2 must be a number > 0"),
    ("eps_net", "output_range", 1.5, r"output_range = 1\.5 must be a number > 0 and at most 0\.99"),
    ("train", "grad_clip", float("nan"), r"grad_clip must be a number, not nan"),
])
def test_a_model_configs_numbers_out_of_range_are_one_line(section, key, value, says):
    with pytest.raises(BadInput, match=says):
        variant_from_dict({"name": "x", section: {key: value}})
    assert variant_from_dict({"name": "x", "material": {"refine_sampling": 0}, "cvae": {"kl_weight": 0}})


def test_a_model_configs_name_must_be_text():
    with pytest.raises(BadInput, match="name = 5 must be a string"):
        variant_from_dict({"name": 5})


def test_unknown_config_keys_are_errors_naming_the_valid_ones():
    with pytest.raises(BadInput, match="unknown key.*colour.*valid keys"):
        variant_from_dict({"name": "x", "colour": "red"})
    with pytest.raises(BadInput, match=r"\[eps_net\].*unknown key.*width"):
        variant_from_dict({"name": "x", "eps_net": {"width": 3}})
    with pytest.raises(BadInput, match="unknown model variant 'nope'.*fluid"):
        load_variant("nope")


def test_staged_schedule():
    full = load_variant("full")
    stages = [stage_of(e, 8, full) for e in range(8)]
    assert stages == ["deterministic"] * 4 + ["residual"] * 2 + ["joint"] * 2
    assert {stage_of(e, 8, load_variant("crowd")) for e in range(8)} == {"deterministic"}


def test_missing_and_dropped_frames_leave_the_loss():
    ds = drifting_blob(20)
    s = series_from_fields(ds, drop_frames=0.5, seed=1)
    assert 0 < int(s.valid.sum()) < 20
    again = series_from_fields(ds, drop_frames=0.5, seed=1)
    assert torch.equal(s.valid, again.valid)
    for c in clips_of([s], 4):
        assert s.valid[c.start]  # people are only sampled from observed frames
    with pytest.raises(BadInput, match="drop-frames"):
        series_from_fields(ds, drop_frames=1.0)


def small_training(tmp_path: Path, epochs: int, *, resume=None, name="fluid", lr=0.1, grid: GridSpec = GRID):
    from dataclasses import replace
    ds = drifting_blob(30, grid=grid)
    tr = series_from_fields(ds.isel(time=slice(0, 20)), label="train")
    va = series_from_fields(ds.isel(time=slice(20, 30)), label="val")
    v = load_variant(name)
    v = replace(v, train=replace(v.train, lr=lr))
    return train(v, [tr], [va], opts=TrainOptions(epochs=epochs, radius=0.3, clip_s=0.3, clips_per_epoch=4, seed=3),
                 out_path=tmp_path / "model.pt", resume=resume)


def test_a_few_epochs_lower_the_validation_loss(tmp_path):
    # A grid whose interior (the cells the loss and Errvel score, BOUNDARY_CELLS in) holds the blob.
    ck = small_training(tmp_path, 4, grid=GridSpec(x0=-3.0, y0=0.0, dx=1.0, nx=16, ny=12))
    val = [r["val_loss"] for r in ck.history]
    assert min(val[1:]) < val[0]
    assert ck.best_val == min(val)


def test_checkpoint_round_trip_resume_and_determinism(tmp_path):
    ck = small_training(tmp_path, 2)
    loaded = load_checkpoint(tmp_path / "model.pt", variant="fluid", grid=GRID)
    assert loaded.epoch == 1 and loaded.variant == ck.variant and loaded.scales == ck.scales
    for k, v in ck.weights.items():
        assert torch.equal(v, loaded.weights[k])
    # resuming 2 -> 3 epochs gives the same model as 3 epochs straight
    (tmp_path / "r").mkdir()
    resumed = small_training(tmp_path / "r", 3, resume=loaded)
    (tmp_path / "s").mkdir()
    straight = small_training(tmp_path / "s", 3)
    assert [r["val_loss"] for r in resumed.history] == pytest.approx([r["val_loss"] for r in straight.history],
                                                                     rel=1e-5)
    for k, v in straight.last["weights"].items():
        assert torch.allclose(v, resumed.last["weights"][k], atol=1e-6)


def test_checkpoint_of_another_variant_or_grid_is_an_error(tmp_path):
    small_training(tmp_path, 1)
    with pytest.raises(BadInput, match="is a 'fluid' model, not 'crowd'"):
        load_checkpoint(tmp_path / "model.pt", variant="crowd")
    other = GridSpec(x0=0.0, y0=0.0, dx=2.0, nx=6, ny=5)
    with pytest.raises(BadInput, match="trained on grid 12 x 10 cells"):
        load_checkpoint(tmp_path / "model.pt", grid=other)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(BadInput, match="not a readable model checkpoint"):
        load_checkpoint(tmp_path / "junk.pt")


def test_cli_train_is_cached_and_bad_inputs_are_one_line(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write_fields(drifting_blob(30), tmp_path / "f.nc")
    runner = CliRunner()
    args = ["train", "--fields", "f.nc", "--model", "fluid", "--epochs", "1", "--radius", "0.3", "--clip", "0.3s",
            "--clips-per-epoch", "2", "-o", "model.pt"]
    first = runner.invoke(app, args)
    assert first.exit_code == 0, first.output
    assert "1 parameters" in first.output and "computed" in first.output and (tmp_path / "model.pt").is_file()
    second = runner.invoke(app, args)
    assert second.exit_code == 0 and "cached" in second.output
    bad = runner.invoke(app, ["train", "--fields", "f.nc", "--model", "nope"])
    assert bad.exit_code == 2 and "unknown model variant 'nope'" in bad.output and "Traceback" not in bad.output
    none = runner.invoke(app, ["train"])  # nothing in this cache to chain from: one line naming what to run
    assert none.exit_code == 2 and "no grid artifact" in none.output and "crowdflow grid" in none.output


def test_bare_train_chains_from_the_latest_grid_artifact(tmp_path, monkeypatch):
    from crowdflow.cache import Store
    from crowdflow.flow.gridding import GridParams
    from crowdflow.stages import grid as grid_stage
    from crowdflow.stages import run
    from crowdflow.io.flowfile import write_flow

    monkeypatch.chdir(tmp_path)
    flow = np.zeros((12, 40, 48, 2), np.float32)
    flow[..., 0] = 0.3
    write_flow(tmp_path / "flow.h5", flow, time=np.arange(12) / 10, fps=10)
    g = run(grid_stage.SPEC, {"flow": tmp_path / "flow.h5"}, GridParams(dx=8, mask="none"),
            store=Store(tmp_path / ".crowdflow" / "cache"))
    r = CliRunner().invoke(app, ["train", "--model", "fluid", "--epochs", "1", "--radius", "3", "--clip", "0.3s",
                                 "--clips-per-epoch", "1"])
    assert r.exit_code == 0, r.output
    assert f"train    <- grid {g.entry.short}" in r.output and "computed" in r.output


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_without_a_gpu_is_one_line(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write_fields(drifting_blob(10), tmp_path / "f.nc")
    r = CliRunner().invoke(app, ["train", "--fields", "f.nc", "--device", "cuda"])
    assert r.exit_code == 2 and "no CUDA device" in r.output and "--device cpu" in r.output


def test_people_entering_the_view_join_the_rollout():
    from crowdflow.learn.data import Clip
    from crowdflow.learn.train import entries_of, scene_for, start_people
    from crowdflow.learn.model import rollout
    # a crowd that fills the left edge from frame 3 on
    grid = GRID
    n = 8
    m = np.zeros((n, grid.ny, grid.nx))
    u = np.zeros_like(m)
    m[:, 3:7, 5:8] = 2.0  # the crowd present from the start
    u[:, 3:7, 5:8] = 0.5
    m[3:, 2:8, 0:2] = 2.0  # people walking in at the left edge
    u[3:, 2:8, 0:2] = 1.0
    ds = make_fields(grid=grid, time=np.arange(n) / 10, fps=10, space_units="m", u=u, v=np.zeros_like(u), mass=m)
    s = series_from_fields(ds)
    model = CrowdMPM(load_variant("fluid"), DataScales(radius=0.3, velocity_scale=1.0, frame_dt=0.1))
    opts = TrainOptions(radius=0.3)
    clip = Clip(0, 0, tuple(range(1, n)))
    people = start_people(model, s, scene_for(s), 0, opts=opts, seed=0)
    with torch.no_grad():
        without = rollout(model, people, scene_for(s), s.time[1:])
        with_entries = rollout(model, people, scene_for(s), s.time[1:], entries=entries_of(s, clip, opts=opts, seed=0))
    assert without.mass[-1][2:8, 0:2].sum() < 1e-3
    assert with_entries.mass[-1][2:8, 0:2].sum() > 0.5 * np.pi * 0.3**2
    assert with_entries.positions.shape[1] > without.positions.shape[1]
    assert not with_entries.alive[0, people.n:].any()  # the newcomers are not there at the start


def test_a_masked_frame_drops_out_of_the_loss():
    from crowdflow.learn.data import Clip
    from crowdflow.learn.train import clip_loss, scene_for
    ds = drifting_blob(12)
    garbage = ds.copy(deep=True)
    garbage["u"][5] = 1e3  # a frame of nonsense...
    s_clean, s_bad = series_from_fields(ds), series_from_fields(garbage)
    s_bad.valid[5] = False  # ...marked missing
    s_clean.valid[5] = False
    model = CrowdMPM(load_variant("fluid"), DataScales(radius=0.3, velocity_scale=1.0, frame_dt=0.1))
    opts = TrainOptions(radius=0.3)
    clip = Clip(0, 2, (3, 4, 5, 6))
    a, n_a = clip_loss(model, s_clean, scene_for(s_clean), clip, opts=opts, seed=0, residual=False)
    b, n_b = clip_loss(model, s_bad, scene_for(s_bad), clip, opts=opts, seed=0, residual=False)
    assert n_a == n_b == 3 and torch.allclose(a, b)
    s_bad.valid[5] = True
    c, _ = clip_loss(model, s_bad, scene_for(s_bad), clip, opts=opts, seed=0, residual=False)
    assert c > 100 * a


def test_the_split_trained_with_is_saved_in_the_model(tmp_path):
    from crowdflow.cache import default_store
    from crowdflow.cache.hashing import hash_file
    from crowdflow.stages import run
    from crowdflow.stages import train as stage

    paths = []
    for k in range(3):
        paths.append(tmp_path / f"run{k}.nc")
        write_fields(drifting_blob(20 + 5 * k), paths[-1])
    store = default_store(tmp_path / "cache")
    params = stage.Params(model="fluid", epochs=1, radius=0.3, clip=0.3, clips_per_epoch=2)
    by_time = load_checkpoint(run(stage.SPEC, {"fields": paths[:1]}, params, store=store).primary).split_record()
    assert by_time.kind == "time" and [(p.role, p.start, p.stop) for p in by_time.parts] == [
        ("train", 0, 12), ("val", 12, 16), ("test", 16, 20)]
    assert by_time.parts[0].sha == hash_file(paths[0])
    by_run = load_checkpoint(run(stage.SPEC, {"fields": paths}, replace(params, roles=("train", "val", "test")),
                                 store=store).primary)
    rec = by_run.split_record()
    assert rec.kind == "files" and [(p.name, p.role, p.stop) for p in rec.parts] == [
        ("run0.nc", "train", 20), ("run1.nc", "val", 25), ("run2.nc", "test", 30)]
    assert rec.fitted(hash_file(paths[2])) == []  # the test run was never seen


def test_training_steps_reach_every_layer_of_eps_and_k_nets(tmp_path):
    """The heads start at zero (factor 1): the first step moves them, the next ones every layer behind."""
    ck = small_training(tmp_path, 2, name="crowd", lr=1e-3)
    torch.manual_seed(3)
    init = CrowdMPM(load_variant("crowd"), ck.scales).state_dict()
    last = ck.last["weights"]
    nets = [k for k in init if k.startswith(("eps_net.", "k_net."))]
    assert any(k.startswith("eps_net.") for k in nets) and any(k.startswith("k_net.") for k in nets)
    unmoved = [k for k in nets if torch.equal(init[k], last[k])]
    assert not unmoved, f"parameters no step changed: {unmoved}"


def test_the_goal_relaxation_is_learned_and_old_checkpoints_keep_its_fixed_values(tmp_path):
    """Variants above `fluid` learn 1/tau and a desired-speed factor; weights saved without them load
    with the fixed values (w / tau = GOAL_WEIGHT / GOAL_TAU, factor 1), and other missing weights are refused."""
    import math

    from crowdflow.errors import BadInput
    from crowdflow.learn.checkpoint import load_weights
    from crowdflow.learn.model import GOAL_PARAMETERS, GOAL_TAU, GOAL_WEIGHT

    scales = DataScales(radius=1.0, velocity_scale=1.0)
    crowd = CrowdMPM(load_variant("crowd"), scales)
    assert {id(p) for p in crowd.goal_parameters()} <= {id(p) for p in crowd.deterministic_parameters()}
    assert len(crowd.goal_parameters()) == 2 and not CrowdMPM(load_variant("fluid"), scales).goal_parameters()
    assert float(crowd.goal_rate.detach()) == pytest.approx(GOAL_WEIGHT / GOAL_TAU)
    old = {k: v for k, v in crowd.state_dict().items() if k not in GOAL_PARAMETERS}
    fresh = CrowdMPM(load_variant("crowd"), scales)
    with torch.no_grad():
        fresh.log_goal_rate.fill_(0.0)
    load_weights(fresh, old)
    assert float(fresh.log_goal_rate.detach()) == 0.0  # missing: left as the module has it (built with the fixed rate)
    load_weights(fresh, crowd.state_dict())
    assert float(fresh.log_goal_rate.detach()) == pytest.approx(math.log(GOAL_WEIGHT / GOAL_TAU))
    broken = dict(old)
    broken.pop(next(iter(broken)))
    with pytest.raises(BadInput, match="do not fit its variant"):
        load_weights(fresh, broken)


def test_the_desired_motion_term_turns_a_stationary_field_into_its_own_steady_state():
    """A corridor whose crowd walks at 0.8 m/s towards its exit: with the training fields' speed as the goal
    force's desired speed and the scene's navigation towards the exit, people started at rest (or twice too
    fast) relax to the observed field, and a state started on it stays there."""
    import shapely

    from crowdflow.learn.data import mean_speed
    from crowdflow.learn.model import observe, rollout
    from crowdflow.learn.sampling import sample_from_frame
    from crowdflow.mpm.scene import Scene

    grid = GridSpec(x0=0.0, y0=0.0, dx=0.5, nx=16, ny=6)
    n, speed = 10, 0.8
    u = np.full((n, grid.ny, grid.nx), speed)
    fields = make_fields(grid=grid, time=np.arange(n) / 10, fps=10, space_units="m", u=u, v=np.zeros_like(u),
                         mass=np.ones_like(u))
    series = series_from_fields(fields, label="train")
    model = CrowdMPM(load_variant("crowd"), DataScales(radius=0.2, velocity_scale=1.5, space_units="m"))  # not the speed
    model.set_desired_speed(grid, mean_speed([series]))
    walk = shapely.box(0.0, 0.0, 8.0, 3.0)
    goal = shapely.box(7.5, 0.0, 8.0, 3.0)
    scene = Scene.build(grid, walkable=walk, goals=[goal], body_forces=("goal",))
    start = sample_from_frame(fields, 0, radius=0.2)
    inner = (slice(1, -1), slice(1, 9))  # interior cells upstream of the exit, where people stay
    with torch.no_grad():
        for factor in (0.0, 1.0, 2.0):
            state = start.replace(v=start.v * factor)
            out = rollout(model, state, scene, torch.tensor([0.5, 1.0], dtype=torch.float64), residual=False)
            v = out.velocity[-1][inner]
            assert float((v[..., 0] - speed).abs().max()) < 0.08 * speed, factor
            assert float(v[..., 1].abs().max()) < 0.05 * speed
        at_start, _ = observe(start, grid)
        assert float((at_start[inner][..., 0] - speed).abs().max()) < 0.05 * speed


def test_resuming_an_optimiser_state_of_one_group_keeps_the_schedule():
    """A last-epoch state saved before the goal parameters had their own Adam group: the rates go on
    from its epoch (0.9^(e / decay)), not from the start."""
    from crowdflow.learn.train import resume_optimiser

    a, b = torch.nn.Parameter(torch.zeros(2)), torch.nn.Parameter(torch.zeros(()))
    old_opt = torch.optim.Adam([a], lr=1e-3)
    old_sched = torch.optim.lr_scheduler.LambdaLR(old_opt, lambda e: 0.9 ** (e / 50))
    for _ in range(10):
        old_opt.step()
        old_sched.step()
    last = {"optimiser": old_opt.state_dict(), "scheduler": old_sched.state_dict()}
    opt = torch.optim.Adam([{"params": [a]}, {"params": [b], "lr": 0.02}], lr=1e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda e: 0.9 ** (e / 50))
    resume_optimiser(opt, sched, last)
    assert sched.last_epoch == 10
    assert [g["lr"] for g in opt.param_groups] == pytest.approx([1e-3 * 0.9 ** 0.2, 0.02 * 0.9 ** 0.2])
    same = torch.optim.Adam([a], lr=1e-3)
    same_sched = torch.optim.lr_scheduler.LambdaLR(same, lambda e: 0.9 ** (e / 50))
    resume_optimiser(same, same_sched, last)
    assert same_sched.last_epoch == 10 and same.param_groups[0]["lr"] == pytest.approx(1e-3 * 0.9 ** 0.2)


def test_early_stop_on_tiny_improvements_says_so():
    from crowdflow.learn.train import EarlyStop
    stop = EarlyStop(["deterministic"], 2, None)
    said = [stop.update("deterministic", val, 1.0, last_epoch=False) for val in (1.0, 0.9999, 0.9998)]
    assert said[-1] == "stopped: validation loss improved by less than 0.1 % in 2 epochs" and stop.done
    worse = EarlyStop(["deterministic"], 2, None)
    said = [worse.update("deterministic", val, 1.0, last_epoch=False) for val in (1.0, 1.1, 1.2)]
    assert said[-1] == "stopped: no better validation loss in 2 epochs"


def test_the_eta_is_bounded_by_the_time_budget():
    from rich.progress import Progress

    from crowdflow.ui import BoundedTimeRemaining
    now = [0.0]
    bar = Progress(BoundedTimeRemaining(), get_time=lambda: now[0], auto_refresh=False)
    task = bar.add_task("train", total=10**12, deadline=5.0)
    for k in range(1, 4):
        now[0] = float(k)
        bar.update(task, completed=k)
    assert str(bar.columns[0].render(bar.tasks[0])) == "0:00:02"  # not the 10**12 clips' 277777777:46:40


def test_a_resume_on_other_validation_frames_forgets_the_old_best():
    from types import SimpleNamespace

    from crowdflow.learn.splits import time_record
    from crowdflow.stages.train import _compare_best_on
    mine = time_record([("a.nc", "sha-a", 30)], (0.6, 0.2, 0.2))
    other = time_record([("b.nc", "sha-b", 30)], (0.6, 0.2, 0.2))
    for record, kept in ((mine, 0.5), (other, float("inf"))):
        ck = SimpleNamespace(best_val=0.5, best_epoch=3, split_record=lambda: mine)
        _compare_best_on(ck, record)
        assert ck.best_val == kept and ck.best_epoch == (3 if record is mine else -1)


@pytest.mark.parametrize("damage, says", [
    ("shape", r"do not fit its variant 'fluid' \(log_eps is 3 x 3, expected a number\)"),
    ("nan", r"the model file's weight log_eps holds non-finite values"),
    ("scale", r"missing or damaged field \(ValueError: scales.velocity_scale = nan is not a positive number\)"),
    ("grid", r"bad.pt is a crowdflow checkpoint with a damaged grid \(grid spacing dx=0.0 must be a positive"),
])
def test_a_checkpoint_with_damaged_weights_or_scales_is_one_line(tmp_path, damage, says):
    """A weight of the wrong shape crashed predict, eval and analyze stress in load_state_dict (exit 1); NaN weights
    or scales were blamed on eps at the first step, and a resumed training kept them."""
    small_training(tmp_path, 1)
    data = torch.load(tmp_path / "model.pt", weights_only=False)
    key = "log_eps"
    assert key in data["weights"], list(data["weights"])
    if damage == "shape":
        data["weights"][key] = torch.zeros(3, 3)
    elif damage == "nan":
        data["weights"][key] = data["weights"][key] * float("nan")
    elif damage == "grid":  # the grid's own check named neither the file nor a fix
        data["grid"]["dx"] = 0.0
    else:
        data["scales"]["velocity_scale"] = float("nan")
    torch.save(data, tmp_path / "bad.pt")
    with pytest.raises(BadInput, match=says):
        load_checkpoint(tmp_path / "bad.pt").model()
