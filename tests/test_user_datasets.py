"""`crowdflow datasets add`: a user's own video becomes a dataset that train and eval take by name."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from crowdflow import resources
from crowdflow.cli.main import app
from crowdflow.datasets import load_dataset, user_dataset_path

runner = CliRunner()
DEMO_WKT = Path(str(resources.package_data("demo_bottleneck.wkt")))


@pytest.fixture
def user_dir(tmp_path, monkeypatch):
    """An empty user config folder and working directory."""
    monkeypatch.setenv(resources.ENV_CONFIG_DIR, str(tmp_path / "user-config"))
    monkeypatch.delenv(resources.ENV_CONFIG_PATH, raising=False)
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    return tmp_path / "user-config"


@pytest.fixture(scope="module")
def tiny_render(tmp_path_factory):
    """A tiny rendered video of the demo scene: 12 px/m (84 x 84 px), 6 fps, 7 s, with its transform."""
    root = tmp_path_factory.mktemp("tiny")
    res = runner.invoke(app, ["synth", "demo", "--px-per-m", "12", "--fps", "6", "--start", "8s", "--duration", "7s",
                              "-o", str(root / "scene"), "--cache-dir", str(root / "c")])
    assert res.exit_code == 0, res.output
    return root / "scene"


def _ok(args):
    res = runner.invoke(app, args, terminal_width=300)
    assert res.exit_code == 0, res.output
    return res.output


def _fails(args):
    res = runner.invoke(app, args, terminal_width=300)
    assert res.exit_code != 0 and "Traceback" not in res.output, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) <= 3, res.output  # one clear line (and its fix)
    return res.output


def test_add_then_train_and_eval_by_name(user_dir, tiny_render, tmp_path):
    clip = tmp_path / "footage" / "clip.mp4"  # the user's video alone: no transform beside it
    clip.parent.mkdir()
    shutil.copy(tiny_render / "video.mp4", clip)
    out = _ok(["datasets", "add", "mine", "--video", str(clip), "--px-per-m", "12", "--scene", str(DEMO_WKT),
               "--body-force", "goal"])
    assert "mine" in out and str(user_dataset_path("mine")) in out.replace("\n", "")
    assert user_dataset_path("mine").is_file() and user_dataset_path("mine").parent.parent == user_dir
    # the transform written beside the clip is the one synth rendered with (top-down, origin bottom-left)
    written = json.loads(clip.with_name("clip.world_to_px.json").read_text())
    assert written == json.loads((tiny_render / "video.world_to_px.json").read_text())
    ds = load_dataset("mine")
    assert ds.origin == str(user_dir) and ds.px_per_m == 12 and ds.particle_radius == pytest.approx(2.4)
    assert ds.videos == (str(clip.resolve()),) and not ds.missing() and "exit: POLYGON" in ds.geometry_text()
    assert ds.dx == 6 and ds.grid_dx == 6  # 0.5 m cells at 12 px/m: grid's 20 px made a 5 x 5 grid eval refused
    listing = _ok(["datasets"])
    row = next(ln for ln in listing.splitlines() if ln.startswith("│ mine"))
    assert "1/1" in row and "built-in" not in row and "/" in row.split("│")[-2]  # a folder, not built-in
    assert f"{user_dataset_path('mine')} ({user_dir})" in _ok(["datasets", "mine"]).replace("\n", "")
    assert "built-in" in next(ln for ln in listing.splitlines() if ln.startswith("│ hajj"))
    cache = ["--cache-dir", str(tmp_path / "c")]
    out = _ok(["train", "--dataset", "mine", "--model", "fluid", "--epochs", "1", "--clips-per-epoch", "2", *cache])
    assert "extract  computed" in out and "clip.mp4" in out and "train    computed" in out
    grid = next((tmp_path / "c" / "grid").glob("*/*/fields.nc"))  # the dataset's own grid, named again
    out = _ok(["train", "--dataset", "mine", "--fields", str(grid), "--model", "fluid", "--epochs", "1",
               "--clips-per-epoch", "2", *cache])
    assert "the same fields as an earlier input, trained on once" in out and "train    cached" in out
    from crowdflow.io.fields import grid_of, open_fields

    with open_fields(grid) as fields:
        assert (grid_of(fields).dx, grid_of(fields).nx) == (6, 14)
    out = _ok(["eval", "--dataset", "mine", "--horizon", "1s", "--baselines", "persistence", *cache])  # 3 cells cut
    assert "extract  cached" in out and "persistence" in out and "fluid" in out


def test_a_dataset_replaced_with_another_scene_trains_again(user_dir, tiny_render, tmp_path):
    """train's cache key held the dataset's name, not its scene: after `datasets add --replace` without the walls
    and the goal force, `train --dataset` was a cache hit on the model with them (exit 0)."""
    from crowdflow.learn.checkpoint import load_checkpoint

    clip = tmp_path / "clip.mp4"
    shutil.copy(tiny_render / "video.mp4", clip)
    add = ["datasets", "add", "mine", "--video", str(clip), "--px-per-m", "12"]
    train = ["train", "--dataset", "mine", "--model", "fluid", "--epochs", "1", "--clips-per-epoch", "2",
             "--no-correction", "--cache-dir", str(tmp_path / "c")]
    _ok([*add, "--scene", str(DEMO_WKT), "--body-force", "goal"])
    assert "train    computed" in _ok([*train, "-o", str(tmp_path / "walls.pt")])
    _ok([*add, "--replace"])
    out = _ok([*train, "-o", str(tmp_path / "open.pt")])
    assert "train    computed" in out and "grid     cached" in out  # the same video's fields, another model
    walls, open_ = (load_checkpoint(tmp_path / f) for f in ("walls.pt", "open.pt"))
    assert walls.scene is not None and "goal" in walls.scene.body_forces and open_.scene is None
    assert "train    cached" in _ok(train)  # the replaced dataset's own model from now on
    out = _ok(["eval", "--dataset", "mine", "--model", str(tmp_path / "walls.pt"), "--horizon", "1s", "--baselines",
               "persistence", "--boundary-cells", "1", "--trials", "1", "--cache-dir", str(tmp_path / "c")])
    assert "<- train" not in out  # it named the cache's latest model of the dataset, not the --model evaluated
    evaluate = ["eval", "--dataset", "mine", "--horizon", "1s", "--baselines", "persistence", "--boundary-cells", "1",
                "--trials", "1", "--cache-dir", str(tmp_path / "c")]
    _ok([*add, "--replace", "--horizon", "3"])  # another horizon: a model without the output map does not use it
    assert "train    cached" in _ok(train) and "<- train" in _ok(evaluate)
    _ok([*add, "--replace", "--horizon", "3", "--scene", str(DEMO_WKT)])  # no model of this scene yet
    out = " ".join(_ok(evaluate).split())
    assert "<- train" not in out and "are of its earlier config" in out and "baselines only" in out


def test_the_horizon_is_in_the_key_of_a_model_with_its_output_map_only(user_dir, tiny_render, tmp_path):
    from crowdflow.stages.train import dataset_key

    clip = tmp_path / "clip.mp4"
    shutil.copy(tiny_render / "video.mp4", clip)
    add = ["datasets", "add", "mine", "--video", str(clip), "--px-per-m", "12"]
    _ok(add)
    keys = dataset_key("mine"), dataset_key("mine", correction=False)
    _ok([*add, "--replace", "--horizon", "3"])
    assert dataset_key("mine") != keys[0] and dataset_key("mine", correction=False) == keys[1]


def test_a_video_alone_is_a_dataset_and_a_transform_beside_it_gives_the_scale(user_dir, tiny_render, tmp_path):
    clip = tmp_path / "clip.mp4"
    shutil.copy(tiny_render / "video.mp4", clip)
    _ok(["datasets", "add", "plain", "--video", str(clip), "--fps", "6", "--dx", "10"])
    ds = load_dataset("plain")
    assert ds.fps == 6 and ds.px_per_m is None and ds.particle_radius == 10 and ds.geometry is None and ds.dx == 10
    assert ds.body_force == "none" and ds.splits.describe() == "60/20/20 %"
    assert "plain" in _ok(["datasets", "plain"])
    out = _ok(["datasets", "add", "rendered", "--video", str(tiny_render / "video.mp4"), "--fps", "6"])
    assert "scale 12 px/m" in out
    assert load_dataset("rendered").px_per_m == 12 and load_dataset("rendered").particle_radius == pytest.approx(2.4)


@pytest.mark.parametrize("args, says", [
    (["demo"], "built-in"),
    (["mine", "--video", "nowhere.mp4"], "video not found: nowhere.mp4"),
    (["mine", "--fps", "0"], "--fps 0.0 must be a number > 0"),
    (["mine", "--fps", "nan"], "--fps nan must be a number > 0"),
    (["mine", "--fps", "1e9"], "--fps 1e+09 frames per second is outside the sensible range"),  # blamed --horizon
    (["mine", "--fps", "8"], "--fps 8 contradicts the 6 fps video.mp4 says"),  # recorded, warned, never applied
    (["mine", "--fps", "1000", "--horizon", "0.001"], "--fps 1000 contradicts"),  # a horizon below one real frame
    (["mine", "--px-per-m", "-3"], "--px-per-m -3.0 must be a number > 0"),
    (["my data"], "is not a plain name"),
    (["x.toml"], "dataset name 'x.toml' ends in .toml"),  # it wrote x.toml.toml
    (["mine", "--radius", "1000"], "--radius 1000 px makes a person wider than video.mp4's 84 x 84 px frames"),
    (["mine", "--dx", "0"], "--dx 0.0 must be a number > 0"),
    (["mine", "--px-per-m", "12", "--dx", "0.5"], "--dx 0.5 px (0.0417 m at 12 px/m) is smaller than a pixel of the "
                                                  "video: datasets add's --dx is in px; give the cell in px of the "
                                                  "video; 0.5 m cells are --dx 6, or leave --dx out"),  # (helper-76)
    (["mine", "--px-per-m", "12", "--dx", "20"], "--dx 20 (1.67 m) grids video.mp4 (84 x 84 px) into 5 x 5 cells: no "
                                                 "interior once eval cuts its 3 boundary cells off each side; pass "
                                                 "--dx 12 or less"),
    (["mine", "--body-force", "wind"], "--body-force 'wind' is not one of"),
    (["mine", "--body-force", "goal"], "needs a scene with an exit"),
    (["mine", "--scene", "no.wkt", "--px-per-m", "12"], "scene file not found"),
    ([], "needs the new dataset's name"),
])
def test_bad_adds_are_one_line(user_dir, tiny_render, tmp_path, args, says):
    args = list(args)
    if args and "--video" not in args:
        args += ["--video", str(tiny_render / "video.mp4")]
    assert says in _fails(["datasets", "add", *args]).replace("\n", " ")
    assert not (user_dir / "datasets").exists() or not list((user_dir / "datasets").iterdir())


def test_the_default_cells_of_an_uncalibrated_video_leave_eval_an_interior(user_dir, tiny_render, tmp_path):
    """Without a scale the cells were grid's 20 px: an 84 px video's 5 x 5 grid, which eval refused after training.
    The default cells shrink to leave 7 each way (a line says so); the add was refused at first, which refused a
    video that had worked (review, helper-75)."""
    clip = tmp_path / "clip.mp4"  # no transform beside it: no scale
    shutil.copy(tiny_render / "video.mp4", clip)
    out = " ".join(_ok(["datasets", "add", "plain", "--video", str(clip)]).split())
    assert "cells of 12 px: the default 20 px grid clip.mp4 (84 x 84 px) into 5 x 5, no interior" in out, out
    assert load_dataset("plain").grid_dx == 12 and "grid cell       12 px" in _ok(["datasets", "plain"])
    _ok(["datasets", "add", "plain", "--video", str(clip), "--dx", "12", "--replace"])  # 7 x 7: the hint's --dx
    assert load_dataset("plain").grid_dx == 12


def test_built_in_datasets_keep_their_cells():
    """A config without `dx` grids as before: a scene at its [synth] dx, a video at grid's default."""
    assert load_dataset("demo").grid_dx == 20 and load_dataset("demo").dx is None
    assert load_dataset("hajj").grid_dx is None


def test_videos_of_two_frame_sizes_are_refused_when_added(user_dir, tiny_render, tmp_path):
    """train --dataset failed only after extracting and gridding both, on grids 'of another size'."""
    import cv2

    wr = cv2.VideoWriter(str(tmp_path / "other.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 6.0, (64, 48))
    for k in range(30):
        wr.write(np.full((48, 64, 3), 5 * k, np.uint8))
    wr.release()
    out = _fails(["datasets", "add", "mine", "--video", str(tiny_render / "video.mp4"), "--video",
                  str(tmp_path / "other.avi"), "--horizon", "0.5"]).replace("\n", " ")
    assert "need one frame size; they are video.mp4 84 x 84, other.avi 64 x 48 px" in out, out
    assert not (user_dir / "datasets").exists() or not list((user_dir / "datasets").iterdir())


def test_a_failed_add_writes_no_transform_beside_the_video(user_dir, tiny_render, tmp_path):
    """The transform was written before the name and the exits were checked, and the next add took its scale."""
    clip = tmp_path / "clip.mp4"
    shutil.copy(tiny_render / "video.mp4", clip)
    noexit = tmp_path / "noexit.wkt"
    noexit.write_text("walkable: POLYGON ((0 0, 7 0, 7 7, 0 7, 0 0))\n")
    assert "--body-force goal needs an exit" in _fails(["datasets", "add", "m5", "--video", str(clip), "--scene",
                                                        str(noexit), "--px-per-m", "12", "--body-force", "goal"])
    assert not clip.with_name("clip.world_to_px.json").exists()
    other = tmp_path / "other.mp4"
    shutil.copy(tiny_render / "video.mp4", other)
    _ok(["datasets", "add", "mine", "--video", str(other), "--dx", "10"])
    assert "exists already" in _fails(["datasets", "add", "mine", "--video", str(clip), "--scene", str(DEMO_WKT),
                                       "--px-per-m", "11"])
    assert not clip.with_name("clip.world_to_px.json").exists()
    out = _ok(["datasets", "add", "m6", "--video", str(clip), "--dx", "10"])
    assert "px/m from the world_to_px.json" not in out and "uncalibrated px" in out


def test_a_scene_without_a_scale_or_off_the_video_is_one_line(user_dir, tiny_render, tmp_path):
    clip = tmp_path / "clip.mp4"
    shutil.copy(tiny_render / "video.mp4", clip)
    assert "--scene needs the video's scale" in _fails(["datasets", "add", "mine", "--video", str(clip),
                                                        "--scene", str(DEMO_WKT)])
    far = tmp_path / "far.wkt"
    far.write_text("walkable: POLYGON ((100 100, 110 100, 110 110, 100 110, 100 100))\n")
    assert "lies mostly outside clip.mp4" in _fails(["datasets", "add", "mine", "--video", str(clip), "--scene",
                                                     str(far), "--px-per-m", "12"])
    assert not clip.with_name("clip.world_to_px.json").exists()
    pixels = tmp_path / "pixels.wkt"  # a room traced on the 84 x 84 px frame, in px: read as metres, 84 m across
    pixels.write_text("walkable: POLYGON ((0 0, 84 0, 84 60, 0 60, 0 0))\n"
                      "exit: POLYGON ((80 0, 84 0, 84 60, 80 60, 80 0))\n")
    said = " ".join(_fails(["datasets", "add", "mine", "--video", str(clip), "--scene", str(pixels),
                            "--px-per-m", "12"]).split())
    assert "its coordinates look like pixels" in said and "(its coordinates / 12)" in said
    assert not clip.with_name("clip.world_to_px.json").exists() and not user_dataset_path("mine").exists()
    bad = tmp_path / "bad.wkt"
    bad.write_text("walkable: POLYGON ((0 0, 1 0\n")
    _fails(["datasets", "add", "mine", "--video", str(clip), "--scene", str(bad), "--px-per-m", "12"])


def test_an_existing_name_needs_replace_and_add_options_need_add(user_dir, tiny_render):
    video = str(tiny_render / "video.mp4")
    _ok(["datasets", "add", "mine", "--video", video])
    assert "exists already" in _fails(["datasets", "add", "mine", "--video", video, "--horizon", "3"])
    _ok(["datasets", "add", "mine", "--video", video, "--horizon", "3", "--replace"])
    assert load_dataset("mine").horizon == 3
    assert "belongs to `crowdflow datasets add NAME`" in _fails(["datasets", "mine", "--video", video])
    for option in (["--replace"], ["--horizon", "3"], ["--description", "x"], ["--horizon", "2"],
                   ["--body-force", "none"], ["--description", ""]):  # ignored by a listing (the last 3: the defaults)
        assert f"{option[0]} belongs to `crowdflow datasets add NAME`" in _fails(["datasets", *option])
    assert "unreadable" not in _ok(["datasets", "mine"])


# --- sweep 18, 12, 15 and 19: a user's hand-written config ---------------------------------------------

MINE = ('description = "mine"\nkind = "video"\nvideos = ["/no/clip.mp4"]\nparticle_radius = 8\nhorizon = 0.2\n'
        'body_force = "none"\npx_per_m = 40\n[splits]\ntrain = 0.6\nval = 0.2\ntest = 0.2\n')


def _write(user_dir: Path, name: str, text: str | bytes) -> Path:
    path = user_dir / "datasets" / f"{name}.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    return path


def _with_geometry(lines: str) -> str:
    return MINE.replace('"none"', '"goal"').replace("[splits]", f'geometry = "{lines}"\n[splits]')


def test_a_hand_written_goal_force_needs_a_geometry_with_an_exit(user_dir, tmp_path):
    path = _write(user_dir, "mine", MINE.replace('"none"', '"goal"'))
    says = f'{path}: body_force = "goal" needs a geometry with an exit to head for; add a geometry with an `exit:'
    assert says in _fails(["datasets", "mine"]).replace("\n", "")
    assert says in _fails(["train", "--dataset", "mine", "--epochs", "1", "--clips-per-epoch", "1",
                           "--cache-dir", str(tmp_path / "c")]).replace("\n", "")
    walls = "walkable: POLYGON ((0 0, 7 0, 7 7, 0 7, 0 0))"
    _write(user_dir, "mine", _with_geometry(walls))
    assert "needs a geometry with an exit" in _fails(["datasets", "mine"]).replace("\n", "")
    _write(user_dir, "mine", _with_geometry(walls + "\\nexit: POLYGON ((6 0, 7 0, 7 1, 6 1, 6 0))"))
    assert load_dataset("mine").body_force == "goal"
    assert load_dataset("drill1").body_force == "goal"  # the built-in configs keep their own rule


def test_a_config_that_is_not_utf8_is_named(user_dir):
    path = _write(user_dir, "mine", b"\xff\xfe bad")
    out = _fails(["datasets", "mine"]).replace("\n", "")
    assert f"dataset 'mine' config {path} is not UTF-8 text (byte 0xff at offset 0); fix or remove the config" in out


def test_a_broken_config_is_marked_in_the_listing_and_hides_none_of_the_others(user_dir):
    _write(user_dir, "mine", MINE.replace("horizon", "horizn"))
    _write(user_dir, "raw", b"\xff\xfe bad")
    _write(user_dir, "ok", MINE)
    table = _ok(["datasets"])
    rows = {ln.split("│")[1].strip(): ln for ln in table.splitlines() if ln.startswith("│")}
    assert "broken" in rows["mine"] and "broken" in rows["raw"] and "broken" not in rows["ok"]
    assert "built-in" in rows["hajj"] and "built-in" in rows["drill1"]
    listing = "".join(table.split())  # rich wraps the long temporary paths anywhere, a word included
    for said in ("broken mine: ", "unknown key(s) horizn; valid keys:", "broken raw: dataset 'raw' config",
                 "is not UTF-8 text"):
        assert "".join(said.split()) in listing, said


def test_replacing_a_datasets_scale_says_to_remove_the_transform_an_earlier_add_wrote(user_dir, tiny_render, tmp_path):
    """`datasets add --replace` with another --px-per-m was refused by the transform the first add had written
    beside the video, and the hint said only to pass the old scale (helper-76)."""
    clip = tmp_path / "plain.mp4"
    shutil.copy(tiny_render / "video.mp4", clip)
    scene = ["--scene", str(DEMO_WKT)]  # the scene is placed by a top-down transform the add writes
    _ok(["datasets", "add", "sc", "--video", str(clip), "--px-per-m", "12", *scene])
    assert (tmp_path / "plain.world_to_px.json").is_file()
    out = " ".join(_fails(["datasets", "add", "sc", "--video", str(clip), "--px-per-m", "10", "--replace",
                           *scene]).split())
    assert f"for another scale remove {tmp_path / 'plain.world_to_px.json'}" in out, out
    (tmp_path / "plain.world_to_px.json").unlink()
    _ok(["datasets", "add", "sc", "--video", str(clip), "--px-per-m", "10", "--replace", *scene])  # the hint works
    assert load_dataset("sc").px_per_m == 10


def test_a_horizon_the_test_split_cannot_hold_is_said_at_the_add(user_dir, tiny_render, tmp_path):
    """A 7 s video's test split holds 8 frames: the default 2 s horizon was accepted without a word, and eval --dataset
    then scored 1.17 s (or refused --horizon 2s) after training (helper-76)."""
    clip = tmp_path / "clip.mp4"
    shutil.copy(tiny_render / "video.mp4", clip)
    out = " ".join(_ok(["datasets", "add", "short", "--video", str(clip)]).split())
    assert "--horizon 2 s is 12 frames, and clip.mp4's test split (its last 20 %) holds 8: eval --dataset scores " \
           "1.17 s at most" in out, out
    assert "test split" not in _ok(["datasets", "add", "short", "--video", str(clip), "--horizon", "1", "--replace"])
