"""What-if simulation: people conserved but for exits, walls never crossed, edits change the geometry
as asked, events act, bad scene files give one clear line, and the outputs can be read back."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import shapely
import torch
from typer.testing import CliRunner

from crowdflow.cli.main import app
from crowdflow.errors import BadInput
from crowdflow.io import names as N
from crowdflow.sim.edits import with_exit_width, with_obstacle
from crowdflow.sim.events import parse_event
from crowdflow.sim.run import Material, make_crowd, simulate_scene
from crowdflow.sim.scene_file import SCENE_DIR, load_scene

runner = CliRunner()


def _run(cfg, *, people=None, duration=3.0, seed=0, **material):
    mat = Material.from_values({**cfg.material, **material})
    crowd = make_crowd(cfg, duration=duration, people=people, rng=np.random.default_rng(seed))
    rec, grid = simulate_scene(cfg, mat.params(cfg.radius), duration=duration, fps=cfg.fps, crowd=crowd)
    return rec, crowd


def _inside(walkable, x, tol):
    return shapely.contains_xy(walkable.buffer(tol), x[:, 0], x[:, 1])


@pytest.fixture(autouse=True)
def _one_thread(one_torch_thread):
    """One torch thread (fastest for a few hundred people), restored afterwards."""


# --- invariants -------------------------------------------------------------------------------

def test_bottleneck_conserves_people_but_for_the_exit_and_never_crosses_walls():
    cfg = load_scene("bottleneck").replace(fps=5.0)
    rec, crowd = _run(cfg, people=80, duration=6.0)
    n = crowd.state.n
    alive = np.asarray(rec.alive)
    left_by = np.array([np.sum(rec.left_time <= t + 1e-6) for t in rec.time])
    np.testing.assert_array_equal(alive.sum(1) + left_by, n)  # nobody appears or vanishes
    assert left_by[-1] > 0  # some got out in 6 s
    assert (rec.exit_of[np.isfinite(rec.left_time)] == 0).all()  # ... all through the exit
    walk = cfg.geometry.walkable_area()
    for x, a in zip(rec.x, rec.alive):
        assert _inside(walk, x[a], 0.02 * cfg.dx).all()


def test_enclosed_push_keeps_everyone_inside_the_closed_corridor():
    cfg = load_scene("enclosed-push").replace(fps=5.0)
    rec, crowd = _run(cfg, duration=3.0)
    alive = np.asarray(rec.alive)
    entered = np.array([(crowd.state.entry_time.numpy() <= t + 1e-6).sum() for t in rec.time])
    np.testing.assert_array_equal(alive.sum(1), entered)  # no exits: all who entered are still there
    assert not np.isfinite(rec.left_time).any()
    for x, a in zip(rec.x, rec.alive):
        assert _inside(cfg.geometry.walkable, x[a], 0.02 * cfg.dx).all()
    # pushed into the closed end: the crowd's front reaches it and the density rises there
    assert np.asarray(rec.x[-1])[alive[-1], 0].max() > 11.0
    assert np.asarray(rec.density[-1])[:, -8:].max() > np.asarray(rec.density[0])[:, -8:].max()


def test_stress_is_compressive_where_people_are_packed():
    cfg = load_scene("enclosed-push").replace(fps=5.0)
    rec, _ = _run(cfg, duration=3.0)
    s = np.asarray(rec.stress[-1])[rec.alive[-1]]
    x = np.asarray(rec.x[-1])[rec.alive[-1]]
    assert s[x[:, 0] > 10.0].mean() > max(s[x[:, 0] < 6.0].mean(), 0.0)  # tension (< 0) only where people spread


# --- what-if edits ------------------------------------------------------------------------------

def test_exit_width_edit_matches_the_wide_exit_scene():
    base, wide = load_scene("evacuation"), load_scene("evacuation-wide-exit")
    edited = with_exit_width(base, 2.4)
    assert edited.geometry.walkable.symmetric_difference(wide.geometry.walkable).area < 1e-9
    assert edited.geometry.exits[0].area.symmetric_difference(wide.geometry.exits[0].area).area < 1e-9
    assert edited.geometry.exits[0].width == pytest.approx(2.4)
    narrow = with_exit_width(base, 0.6)
    assert base.geometry.walkable.area - narrow.geometry.walkable.area == pytest.approx((1.2 - 0.6) * 1.5)
    assert narrow.geometry.exits[0].area.area == pytest.approx(base.geometry.exits[0].area.area / 2)


def test_added_pillar_removes_its_area_and_people_avoid_it():
    base = load_scene("evacuation")
    cfg = with_obstacle(base, "POINT (9.2 4)", radius=0.4)
    removed = base.geometry.walkable_area().area - cfg.geometry.walkable_area().area
    assert removed == pytest.approx(math.pi * 0.16, rel=0.01)
    rec, _ = _run(cfg.replace(fps=5.0), people=120, duration=4.0)
    for x, a in zip(rec.x, rec.alive):
        d = np.hypot(x[a, 0] - 9.2, x[a, 1] - 4.0)
        assert (d > 0.4 - 0.02 * cfg.dx).all()


def test_pillar_file_and_edit_agree():
    a = load_scene("evacuation-pillar").geometry.walkable_area()
    b = with_obstacle(load_scene("evacuation"), "POLYGON ((8.8 3.6, 9.6 3.6, 9.6 4.4, 8.8 4.4, 8.8 3.6))")
    assert a.symmetric_difference(b.geometry.walkable_area()).area < 1e-9


def test_edit_errors_name_the_problem():
    base = load_scene("evacuation")
    with pytest.raises(BadInput, match="touches none of the walkable area"):
        with_obstacle(base, "POINT (50 50)", radius=0.5)
    with pytest.raises(BadInput, match="positive width"):
        with_exit_width(base, -1.0)
    with pytest.raises(BadInput, match="no exit with a door line"):
        with_exit_width(load_scene("enclosed-push"), 2.0)


# --- timed events -------------------------------------------------------------------------------

def test_repel_event_pushes_people_away_from_the_point():
    base = load_scene("enclosed-push").replace(fps=5.0).with_geometry(entrances=())
    ev = parse_event("repel@0.4 POINT (6 1.5) radius=3 strength=6")
    quiet, _ = _run(base, duration=2.0)
    blast, _ = _run(base.replace(events=(ev,)), duration=2.0)

    def near(rec):
        x = np.asarray(rec.x[-1])
        return int((np.hypot(x[:, 0] - 6, x[:, 1] - 1.5) < 1.5).sum())
    assert near(blast) < near(quiet)


def test_attract_event_draws_people_to_the_call():
    base = load_scene("enclosed-push").replace(fps=5.0).with_geometry(entrances=(), body_forces=())
    ev = parse_event("attract@0 POINT (3 1.5) strength=2 speed=1.5")
    rec, _ = _run(base.replace(events=(ev,)), duration=2.0)
    x0, x1 = np.asarray(rec.x[0])[:, 0], np.asarray(rec.x[-1])[:, 0]
    assert np.mean(np.abs(x1 - 3)) < np.mean(np.abs(x0 - 3))


def test_obstacle_added_at_a_time_changes_the_walls_then():
    base = load_scene("evacuation").replace(fps=5.0)
    ev = parse_event("add-obstacle@1 POINT (5 4) radius=0.6")
    rec, _ = _run(base.replace(events=(ev,)), people=100, duration=2.0)
    assert [round(t, 3) for t, _ in rec.walls] == [0.0, 1.0]
    assert rec.walls[0][1].area - rec.walls[1][1].area == pytest.approx(math.pi * 0.36, rel=0.01)
    x = np.asarray(rec.x[-1])[rec.alive[-1]]
    assert (np.hypot(x[:, 0] - 5, x[:, 1] - 4) > 0.6 - 0.05).all()  # pushed out of it within a second


@pytest.mark.parametrize("text, message", [
    ("boom@3 POINT (1 1)", "unknown event kind 'boom'"),
    ("repel POINT (1 1)", "cannot read the event"),
    ("repel@3 POLYGON ((0 0, 1 0, 1 1, 0 0))", "acts from a point"),
    ("repel@3 POINT (1 1) radius=-2", "radius -2.0 must be > 0"),
    ("repel@3 POINT (1 1) until=2", "is not after its time"),
])
def test_bad_events_are_one_clear_error(text, message):
    with pytest.raises(BadInput, match=message.replace("(", r"\(").replace(")", r"\)")):
        parse_event(text)


# --- bad scene files through the real CLI -------------------------------------------------------

GOOD = (SCENE_DIR / "bottleneck.toml").read_text()


@pytest.mark.parametrize("change, message", [
    (lambda s: "speed = 3\n" + s, "unknown key 'speed' in the top level; valid keys: description, duration, dx"),
    (lambda s: s.replace("[geometry]", "[geometry]\nwalls = []"), "unknown key 'walls' in geometry"),
    (lambda s: s.replace("POLYGON ((0 2, 0 7", "POLYGN ((0 2, 0 7"), "geometry.walkable is not valid WKT"),
    (lambda s: s.replace('walkable = "POLYGON', 'walk = "POLYGON'), "unknown key 'walk' in geometry"),
    (lambda s: s.replace('body = ["goal"]', 'body = ["gravity"]'), "unknown body force 'gravity'; valid body forces: goal, centripetal"),
    (lambda s: s.replace("people = 170", "people = 170\ncolour = 1"), "unknown key 'colour' in spawn[0]"),
    (lambda s: s.replace("POLYGON ((0 2, 7 2, 7 7, 0 7, 0 2))", "POLYGON ((20 20, 27 20, 27 27, 20 27, 20 20))"),
     "spawn[0].area lies outside the walkable area"),
    (lambda s: s.replace("dx = 0.25", "dx = -1"), "dx = -1 must be > 0"),
    (lambda s: s.replace("dx = 0.25", ""), "has no dx"),
    (lambda s: s.replace("depth = 2.1", "depth = 2.1\nwidth = 3"), "unknown key 'width' in geometry.exits[0]"),
    (lambda s: s + "\n[[events]]\ntime = 1\nkind = \"boom\"\nat = \"POINT (1 1)\"\n", "unknown event kind 'boom'"),
    (lambda s: s.replace("[material]", "[material]\nviscosity = 2"), "unknown key 'viscosity' in material"),
    (lambda s: s.replace("name = ", "name == "), "is not valid TOML"),
    (lambda s: s.replace("dx = 0.25", "dx = 100"), "dx = 100 m is too coarse for the"),  # peaks 145 m outside
    (lambda s: s.replace("radius = 0.2", "radius = 5"), "radius = 5 m is outside a person's sensible range"),
    (lambda s: s.replace('door = "LINESTRING (3 1.05, 4 1.05)"', 'door = "POINT (3 1)"'),
     "geometry.exits[0].door is a Point, expected LineString"),
    # a door in the room: --exit-width moved the exit off the corridor, and nobody could leave (exit 0)
    (lambda s: s.replace('door = "LINESTRING (3 1.05, 4 1.05)"', 'door = "LINESTRING (1 5, 2 5)"'),
     "geometry.exits[0].door spans no opening: its ends lie 1 m and 2 m from the nearest wall"),
    (lambda s: s.replace('door = "LINESTRING (3 1.05, 4 1.05)"', 'door = "LINESTRING (3.5 1.05, 3.5 1.05)"'),
     "geometry.exits[0].door has no length"),  # the table said the exit was 0 m wide
    (lambda s: s.replace("people = 170", "people = 170\nvelocity = [1e30, 0]"),
     "spawn[0].velocity = [1e+30, 0] m/s is faster than anyone walks or runs"),
    (lambda s: "seed = 1.5\n" + s, "seed = 1.5 is not a whole number from 0 to 4294967295"),
    (lambda s: "seed = 5000000000\n" + s, "seed = 5000000000 is not a whole number from 0 to 4294967295"),
])
def test_each_bad_scene_file_gives_one_clear_line(tmp_path, change, message):
    bad = tmp_path / "bad.toml"
    bad.write_text(change(GOOD))
    res = runner.invoke(app, ["simulate", "--scene", str(bad), "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 2, res.output
    out = " ".join(res.output.split())
    assert out.startswith("error: scene ") and message in out, res.output
    assert len(res.output.strip().splitlines()) <= 3 and "Traceback" not in res.output  # one (wrapped) line


ENTRANCE = '\n[[geometry.entrances]]\narea = "POLYGON ((0 6, 1 6, 1 7, 0 7, 0 6))"\nrate = 1\nstart = 40\n'


@pytest.mark.parametrize("extra, args, message", [
    # a scene file's events ran without a word where the same --event is refused
    ('\n[[events]]\ntime = 100\nkind = "repel"\nat = "POINT (3.5 4)"\n', [],
     "the scene file's events[0] starts at 100 s, at or after the end of the 30 s run"),
    ('\n[[events]]\ntime = 1\nkind = "repel"\nat = "POINT (300 4)"\n', [],
     "the scene file's events[0] lies outside scene bottleneck"),
    ('\n[[events]]\ntime = 1\nkind = "remove-obstacle"\nat = "POINT (3.5 4)"\n', [],
     "the scene file's events[0] removes no obstacle"),
    (ENTRANCE, [], "the scene file's geometry.entrances[0] starts at 40 s, at or after the end of its 30 s run"),
    ("", ["--set", "centripetal_weight=5"],  # it ran and changed nothing: the scene has the goal force only
     "--set centripetal_weight is a value of the centripetal force, and scene bottleneck has goal"),
    ("", ["--event", "repel@40 POINT (3.5 4)"], "--event 'repel@40 POINT (3.5 4)' starts at 40 s"),
])
def test_what_a_scene_file_or_option_would_never_do_is_one_line(tmp_path, extra, args, message):
    bad = tmp_path / "bad.toml"
    bad.write_text(GOOD + extra)
    res = runner.invoke(app, ["simulate", "--scene", str(bad), *args, "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 2 and message in " ".join(res.output.split()), res.output
    assert "Traceback" not in res.output and not list((tmp_path / "c").rglob("trajectories.txt"))


def test_an_exit_width_the_exit_has_already_is_said_and_runs(tmp_path):
    """It ran as the unedited scene without a word; a sweep of widths may include it, so it is said, not refused."""
    r = runner.invoke(app, ["simulate", "--scene", "bottleneck", "--exit-width", "1m", "--duration", "0.5s",
                            "--no-video", "--cache-dir", str(tmp_path / "c")])
    assert r.exit_code == 0 and "--exit-width 1 m is the width the exit has already" in " ".join(r.output.split())


def test_a_shorter_preview_of_a_scene_with_later_events_runs(tmp_path):
    """The scene file's events are checked against its own duration, not a shorter --duration."""
    f = tmp_path / "s.toml"
    later = '\n[[events]]\ntime = 10\nkind = "repel"\nat = "POINT (3.5 4)"\n'
    f.write_text(GOOD + later + ENTRANCE.replace("40", "20"))
    r = runner.invoke(app, ["simulate", "--scene", str(f), "--duration", "0.5s", "--no-video", "--cache-dir",
                            str(tmp_path / "c")])
    assert r.exit_code == 0, r.output


def test_the_scene_files_seed_is_the_runs_seed(tmp_path):
    """`seed = 5` in the scene file was read and ignored: the run was the unseeded one."""
    f = tmp_path / "s.toml"
    f.write_text("seed = 5\n" + GOOD)
    cache = ["--duration", "0.5s", "--no-video", "--cache-dir", str(tmp_path / "c")]
    r = runner.invoke(app, ["simulate", "--scene", str(f), *cache])
    assert r.exit_code == 0 and "computed" in r.output, r.output
    r = runner.invoke(app, ["simulate", "--scene", str(f), "--seed", "5", *cache])
    assert r.exit_code == 0 and "cached" in r.output, r.output  # the same run
    r = runner.invoke(app, ["simulate", "--scene", str(f), "--seed", "0", *cache])
    assert r.exit_code == 0 and "computed" in r.output, r.output


@pytest.mark.parametrize("args, message", [
    (["--scene", "nowhere"], "unknown scene 'nowhere'; pass a .toml file or one of: bottleneck"),
    (["--scene", "missing.toml"], "scene file not found: missing.toml"),
    (["--scene", "bottleneck", "--set", "viscosity=2"], "--set: unknown parameter 'viscosity'"),
    (["--scene", "bottleneck", "--set", "eps"], "--set 'eps' is not key=value"),
    (["--scene", "bottleneck", "--add-obstacle", "POINT (50 50)"], "touches none of the walkable area"),
    # what-ifs that ran as the unedited scene, exit 0: an obstacle on the outer wall's far side, the exit's own width
    (["--scene", "bottleneck", "--add-obstacle", "POLYGON ((7 3, 8 3, 8 4, 7 4, 7 3))"],
     "touches none of the walkable area"),
    (["--scene", "enclosed-push", "--exit-width", "2m"], "has no exit with a door line"),
    (["--scene", "bottleneck", "--exit-width", "wide"], "'wide' is not a length"),
    (["--scene", "bottleneck", "--event", "boom@1 POINT (1 1)"], "unknown event kind 'boom'"),
    (["--scene", "bottleneck", "--people", "3", "--density", "2"], "--people and --density both set the crowd"),
    (["--scene", "bottleneck", "--duration", "soon"], "--duration 'soon' is not a duration"),
    (["--scene", "bottleneck", "--model", "nope.pt"], "model not found: nope.pt"),
])
def test_bad_options_give_one_clear_line(tmp_path, args, message):
    res = runner.invoke(app, ["simulate", *args, "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 2, res.output
    assert message in " ".join(res.output.split()) and "Traceback" not in res.output


# --- end to end through the CLI -----------------------------------------------------------------

def test_cli_writes_trajectories_pedpy_reads_fields_and_video_then_caches(tmp_path):
    import pedpy
    import xarray as xr

    out = tmp_path / "out"
    args = ["simulate", "--scene", "bottleneck", "--people", "60", "--duration", "3s", "--fps", "5",
            "--exit-width", "1.5m", "-o", str(out), "--cache-dir", str(tmp_path / "c")]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    for name in ("trajectories.txt", "people.csv", "fields.nc", "geometry.wkt", "stress.png", "summary.json",
                 "simulate.mp4"):
        assert (out / name).stat().st_size > 0, name
    assert "people out" in res.output and "corridor" in res.output and "ms per step" in res.output
    from crowdflow.io.geometry import parse_lines
    scene = parse_lines((out / "geometry.wkt").read_text())  # crowdflow reads its own scene back (predict --scene)
    assert len(scene.exits) == 1 and "# exit corridor end" in (out / "geometry.wkt").read_text()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["people"] == 60 and summary["exits"][0]["width"] == pytest.approx(1.5)
    assert sum(summary["exits"][0]["per_second"]) == summary["exits"][0]["people"] == summary["left"]
    people = np.loadtxt(out / "people.csv", delimiter=",", skiprows=1)
    assert people.shape[1] == 8 and np.unique(people[:, 0]).size == 60 and np.isfinite(people).all()
    traj = pedpy.load_trajectory(trajectory_file=out / "trajectories.txt")
    assert traj.frame_rate == 5 and traj.data["id"].nunique() == 60
    ds = xr.open_dataset(out / "fields.nc")
    assert {N.VAR_U, N.VAR_V, N.VAR_DENSITY, N.VAR_STRESS} <= set(ds.data_vars) and ds.attrs["space_units"] == "m"
    counted = ds[N.VAR_DENSITY].isel(time=0).sum().item() * ds.attrs["dx"] ** 2
    assert counted == pytest.approx(60, rel=1e-4)
    # the scene is a floor plan, y up (its fields were labelled and drawn y down, the curl's sense reversed)
    assert ds.attrs[N.ATTR_Y_AXIS] == "up" and "up" in ds["y"].attrs["long_name"]
    ds.close()
    res = runner.invoke(app, ["analyze", "curl", str(out / "fields.nc"), "--cache-dir", str(tmp_path / "c"),
                              "-o", str(tmp_path / "curl")])
    assert res.exit_code == 0, res.output
    curl = xr.open_dataset(tmp_path / "curl" / "analysis.nc")
    assert "y up" in curl["curl"].attrs["long_name"]
    from crowdflow.analysis.render import y_is_up

    assert y_is_up(curl.attrs)  # the maps drawn from it too (analysis.nc had dropped y_axis)
    again = runner.invoke(app, args)
    assert again.exit_code == 0 and "cached" in again.output
    # the fields are an analyze input: stress and density maps straight from a simulation
    res = runner.invoke(app, ["analyze", "stress", str(out / "fields.nc"), "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["analyze", "density", str(out / "fields.nc"), "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 0 and "density max" in res.output, res.output


def _checkpoint(path: Path, *, space_units: str = "m") -> Path:
    from crowdflow.learn.checkpoint import Checkpoint, save_checkpoint
    from crowdflow.learn.model import CrowdMPM, DataScales
    from crowdflow.learn.variants import load_variant
    from crowdflow.io.grid import GridSpec

    variant = load_variant("crowd")
    scales = DataScales(radius=0.2, velocity_scale=1.0, space_units=space_units, frame_dt=0.1)
    save_checkpoint(Checkpoint(variant=variant, scales=scales, grid=GridSpec(x0=0, y0=0, dx=0.25, nx=8, ny=8),
                               dataset="test", weights=CrowdMPM(variant, scales).state_dict()), path)
    return path


def test_cli_simulates_with_a_trained_model(tmp_path):
    model = _checkpoint(tmp_path / "model.pt")
    args = ["simulate", "--scene", "bottleneck", "--model", str(model), "--people", "40", "--duration", "1s",
            "--no-video", "-o", str(tmp_path / "o"), "--cache-dir", str(tmp_path / "c")]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["people"] == 40 and summary["in_scene_at_end"] + summary["left"] == 40
    px = _checkpoint(tmp_path / "px.pt", space_units="px")
    res = runner.invoke(app, [*args[:4], str(px), *args[5:]])
    assert res.exit_code == 2 and "trained on fields in px; scenes are in metres" in " ".join(res.output.split())
    res = runner.invoke(app, [*args, "--set", "eps=2"])
    assert res.exit_code == 2 and "--model and --set both give the material" in res.output


def test_bottleneck_material_matches_the_demo_jupedsim_run_from_its_starts():
    """The scene's hand-set material is calibrated on the embedded demo (JuPedSim, 170 people): as
    many leave in 30 s from the same starting positions (JuPedSim: 83)."""
    from crowdflow.io.trajectories import read_trajectories
    from crowdflow.sim.run import crowd_from_trajectories

    demo = Path(__file__).parents[1] / "crowdflow" / "data" / "demo_bottleneck.txt.gz"
    traj = read_trajectories(demo)
    f0 = traj.frame.min()
    last = np.array([traj.frame[traj.id == i].max() for i in np.unique(traj.id)])
    jupedsim_out = int((last < traj.frame.max()).sum())
    cfg = load_scene("bottleneck").replace(fps=5.0)
    crowd = crowd_from_trajectories(traj, cfg)
    mat = Material.from_values(cfg.material)
    rec, _ = simulate_scene(cfg, mat.params(cfg.radius), duration=float(traj.frame.max() - f0) / traj.fps,
                            fps=cfg.fps, crowd=crowd)
    out = int(np.isfinite(rec.left_time).sum())
    assert abs(out - jupedsim_out) <= 10, (out, jupedsim_out)


def test_people_first_seen_outside_the_scene_are_counted_and_said(tmp_path):
    """--start-from the demo's trajectories shifted half of them out of the bottleneck: they were dropped silently."""
    from crowdflow.io.trajectories import make_trajectories, read_trajectories, write_juelich_text

    traj = read_trajectories(Path(__file__).parents[1] / "crowdflow" / "data" / "demo_bottleneck.txt.gz")
    away = traj.id % 2 == 0
    moved = make_trajectories(id=traj.id, frame=traj.frame, x=np.where(away, traj.x + 100.0, traj.x), y=traj.y,
                              fps=traj.fps)
    write_juelich_text(moved, tmp_path / "half.txt")
    res = runner.invoke(app, ["simulate", "--scene", "bottleneck", "--start-from", str(tmp_path / "half.txt"),
                              "--duration", "0.5s", "--fps", "4", "--no-video", "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    n_away, n = len(np.unique(traj.id[away])), len(np.unique(traj.id))
    assert f"left out {n_away} of the {n} people of --start-from" in " ".join(res.output.split()), res.output


def test_a_start_from_file_without_a_frame_rate_is_told_to_add_the_header_line(tmp_path):
    """simulate has no --unit or --traj-fps, and its --fps is the recording's: the fix is the file's header.
    A `# unit: m` line says the unit."""
    (tmp_path / "bare.txt").write_text("1 0 1.0 3.0 1.7\n1 1 1.1 3.0 1.7\n")
    base = ["simulate", "--scene", "bottleneck", "--duration", "0.5s", "--fps", "4", "--no-video", "--cache-dir",
            str(tmp_path / "c"), "--start-from"]
    res = runner.invoke(app, [*base, str(tmp_path / "bare.txt")])
    assert res.exit_code == 2 and "add a `# framerate: 25` line to its header" in res.output, res.output
    (tmp_path / "said.txt").write_text("# framerate: 16\n# unit: m\n1 0 1.0 3.0 1.7\n1 1 1.1 3.0 1.7\n")
    res = runner.invoke(app, [*base, str(tmp_path / "said.txt")])
    assert res.exit_code == 0, res.output


def test_exit_width_edit_is_monotonic_and_valid_for_any_width():
    from hypothesis import given, settings
    from hypothesis import strategies as st

    base = load_scene("evacuation")

    @settings(max_examples=25, deadline=None)
    @given(st.floats(0.3, 3.0), st.floats(0.3, 3.0))
    def check(w1, w2):
        a, b = with_exit_width(base, min(w1, w2)), with_exit_width(base, max(w1, w2))
        for cfg, w in ((a, min(w1, w2)), (b, max(w1, w2))):
            assert cfg.geometry.walkable.is_valid and cfg.geometry.walkable.geom_type == "Polygon"
            assert cfg.geometry.exits[0].width == pytest.approx(w)
            assert cfg.geometry.exits[0].area.within(cfg.geometry.walkable.buffer(1e-9))
        assert a.geometry.walkable.area <= b.geometry.walkable.area + 1e-9
        gain = b.geometry.walkable.area - a.geometry.walkable.area
        assert gain == pytest.approx((max(w1, w2) - min(w1, w2)) * 1.5, abs=1e-6)
    check()


def test_wider_exit_lowers_the_peak_stress_near_it_and_raises_the_flow():
    """The paper's Fig. 7 (middle): a wider exit relieves the crush in front of it."""
    from crowdflow.sim.outputs import exit_flows

    out = {}
    for name in ("evacuation", "evacuation-wide-exit"):
        cfg = load_scene(name).replace(fps=5.0)
        crowd = make_crowd(cfg, duration=15.0, rng=np.random.default_rng(0))
        rec, grid = simulate_scene(cfg, Material.from_values(cfg.material).params(cfg.radius), duration=15.0,
                                   fps=cfg.fps, crowd=crowd)
        out[name] = exit_flows(rec, cfg, grid)[0]
    base, wide = out["evacuation"], out["evacuation-wide-exit"]
    assert wide.peak_stress_near < 0.85 * base.peak_stress_near
    assert wide.flow > 1.3 * base.flow and wide.people > base.people


def test_random_rooms_conserve_people_and_keep_them_inside():
    """Fuzz the sim layer (spawn, path-distance goals, exits) over random rooms with a door."""
    from hypothesis import given, settings
    from hypothesis import strategies as st
    from shapely.geometry import box

    from crowdflow.io.geometry import Exit, SceneGeometry
    from crowdflow.sim.scene_file import SceneConfig, Spawn

    @settings(max_examples=6, deadline=None)
    @given(st.floats(3.0, 8.0), st.floats(3.0, 6.0), st.floats(0.6, 2.0), st.floats(0.2, 0.8), st.integers(10, 60))
    def check(w, h, door, where, n):
        y0 = 0.2 + where * (h - door - 0.4)
        room, corridor = box(0, 0, w, h), box(w, y0, w + 1.0, y0 + door)
        walk = shapely.Polygon(room.union(corridor).simplify(1e-9).exterior)
        geometry = SceneGeometry(walkable=walk, exits=(Exit(name="door", area=box(w + 0.7, y0, w + 1.0, y0 + door)),),
                                 body_forces=("goal",))
        cfg = SceneConfig(name="fuzz", dx=0.25, radius=0.2, fps=5.0, geometry=geometry,
                          spawn=(Spawn(area=room, people=n),))
        rec, crowd = _run(cfg, duration=1.6)
        alive = np.asarray(rec.alive)
        left_by = np.array([np.sum(rec.left_time <= t + 1e-6) for t in rec.time])
        np.testing.assert_array_equal(alive.sum(1) + left_by, crowd.state.n)
        assert (rec.exit_of[np.isfinite(rec.left_time)] == 0).all()
        for x, a in zip(rec.x, rec.alive):
            assert _inside(walk, x[a], 0.02 * cfg.dx).all()
        assert np.isfinite(np.asarray(rec.stress)).all()
    check()


def test_device_option_is_checked(tmp_path):
    res = runner.invoke(app, ["simulate", "--scene", "bottleneck", "--device", "tpu9", "--cache-dir", str(tmp_path)])
    assert res.exit_code == 2 and "unknown device 'tpu9'" in res.output
    if not torch.cuda.is_available():
        res = runner.invoke(app, ["simulate", "--scene", "bottleneck", "--device", "cuda", "--cache-dir", str(tmp_path)])
        assert res.exit_code == 2 and "no CUDA GPU is available here" in res.output


def test_scene_file_events_load_with_their_defaults(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(GOOD + '\n[[events]]\ntime = 2\nkind = "repel"\nat = "POINT (3.5 4)"\n'
                 '\n[[events]]\ntime = 4\nkind = "add-obstacle"\nat = "POINT (3.5 3)"\nradius = 0.3\n')
    cfg = load_scene(f)
    repel, pillar = cfg.events
    assert (repel.kind, repel.time, repel.radius, repel.is_force) == ("repel", 2.0, 1.5, True)
    assert pillar.obstacle.area == pytest.approx(math.pi * 0.09, rel=0.01) and not pillar.is_force


def test_a_field_of_zeros_has_no_peak_place_or_time():
    """With no stress anywhere the peaks table put it at the first cell's centre, outside the scene."""
    from crowdflow.io.grid import GridSpec
    from crowdflow.sim.outputs import peak_of

    grid = GridSpec(x0=-0.25, y0=-0.25, dx=0.25, nx=4, ny=3)
    times = np.arange(5) * 0.1
    assert peak_of(np.zeros((5, 3, 4)), grid, times) == {"value": 0.0, "x": None, "y": None, "time": None}
    field = np.zeros((5, 3, 4))
    field[3, 2, 1] = 2.0
    assert peak_of(field, grid, times) == {"value": 2.0, "x": 0.125, "y": 0.375, "time": pytest.approx(0.3)}
    from rich.console import Console

    from crowdflow.sim.whatif import summary_tables

    summary = {"scene": "s", "exits": [], "stress_units": "s-2", "peak_density": peak_of(field, grid, times),
               "peak_stress": peak_of(np.zeros((5, 3, 4)), grid, times)}
    console = Console(width=100, record=True)
    for table in summary_tables(summary):
        console.print(table)
    rows = {ln.split("│")[1].strip(): ln for ln in console.export_text().splitlines() if ln.count("│") >= 4}
    assert "(0.125, 0.375)" in rows["density"] and "(-0.125" not in rows["stress"] and " - " in rows["stress"]


def test_summary_json_numbers_are_rounded_where_written(tmp_path):
    """An exit widened to 2 m was `"width": 1.9999999999999964` and a 1 s run `"duration": 0.9999999999999999`
    in summary.json (the float arithmetic of the scene edit and the clock): 6 significant digits as written."""
    out = tmp_path / "o"
    res = runner.invoke(app, ["simulate", "--scene", "evacuation", "--exit-width", "2m", "--duration", "1s",
                              "--people", "20", "--fps", "5", "--no-video", "-o", str(out),
                              "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["exit_widths"] == {"exit": 2.0} and summary["exits"][0]["width"] == 2.0, summary
    assert summary["duration"] == 1.0, summary
    floats = re.findall(r"-?\d+\.\d+(?:e-?\d+)?", (out / "summary.json").read_text())
    assert floats and all(len(f.lstrip("-").split("e")[0].replace(".", "").lstrip("0")) <= 6 for f in floats), floats
