"""Training and prediction in the dataset's scene: the demo's walls hold, its door attracts, misplaced walls fail.

The demo (configs/datasets/demo.toml) is a 7 x 5 m room with a 1 m door, rendered by synth at 40 px/m
into a 280 x 280 px video: the room is y in [0, 200) px, the door x in [120, 160) px below it.
Synth writes that camera as the fields' `world_to_px` attribute (x_px = 40 x, y_px = 280 - 40 y).
"""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from crowdflow.errors import BadInput
from crowdflow.io.fields import make_fields, write_fields
from crowdflow.cache import default_store
from crowdflow.learn.checkpoint import load_checkpoint
from crowdflow.learn.predict import rollout_trials
from crowdflow.learn.scene import build_scene, dataset_scene
from crowdflow.stages import run
from crowdflow.stages import train as train_stage
from crowdflow.io.grid import GridSpec

GRID = GridSpec(x0=0.0, y0=0.0, dx=20.0, nx=14, ny=14)  # `grid --dx 20` of the demo video
FRAME = {"frame_width": 280.0, "frame_height": 280.0, "world_to_px": [40.0, 0.0, 0.0, -40.0, 0.0, 280.0]}


def room_fields(u: float, v: float, *, n: int = 40, frame=FRAME):
    """The demo room (rows above the door) full of people moving at (u, v) px/s."""
    room = (GRID.y_centres() < 200)[:, None] & np.ones(GRID.nx, bool)[None, :]
    shape = (n, GRID.ny, GRID.nx)
    mass = np.broadcast_to(room * 1.0, shape)
    return make_fields(grid=GRID, time=np.arange(n) / 25, fps=25, space_units="px", u=np.full(shape, u) * room,
                       v=np.full(shape, v) * room, mass=mass, occupancy=mass, attrs=frame, source="video.mp4")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A `fluid` model trained on the demo scene (the people push down into the wall beside the door)."""
    tmp = tmp_path_factory.mktemp("scene")
    write_fields(room_fields(30.0, 40.0), tmp / "fields.nc")
    res = run(train_stage.SPEC, {"fields": [tmp / "fields.nc"]},
              train_stage.Params(model="fluid", epochs=1, clips_per_epoch=2, clip=0.4, radius=8, dataset="demo"),
              store=default_store(tmp / "cache"))
    return load_checkpoint(res.output("model.pt"))


def test_demo_geometry_lands_on_the_video_pixels():
    spec = dataset_scene("demo", room_fields(0.0, 1.0, n=2))
    walk = spec.walkable_area()
    assert walk.bounds == (0.0, 0.0, 280.0, 280.0)
    assert walk.contains(shapely.Point(140, 240)) and not walk.contains(shapely.Point(60, 240))  # door, wall
    assert spec.body_forces == ("goal",)
    scene = build_scene(spec, GRID)
    exit_rows = np.nonzero(scene.exit_cell.reshape(GRID.ny, GRID.nx).numpy().any(1))[0]
    assert list(exit_rows) == [13]  # the door's far end, at the bottom of the image
    # the goal direction goes round the corner: beside the door it points down, above the wall towards the door
    g = scene.goal_dir.reshape(GRID.ny, GRID.nx, 2).numpy()
    assert g[11, 6, 1] > 0.9 and g[8, 1, 0] > 0.3


def test_the_checkpoint_keeps_the_scene_and_its_people_stay_out_of_the_walls(trained):
    assert trained.scene is not None and trained.scene.name == "demo"
    times = np.arange(1, 51) / 25  # 2 s: at 40 px/s people would walk 80 px into the wall without it
    vel, mass, traj = rollout_trials(trained, room_fields(30.0, 40.0), 0, times)
    pos, alive = traj[0]
    walk = trained.scene.walkable_area().buffer(2.0)  # px: the projection's margin
    pts = pos[alive]
    assert len(pts) > 100
    inside = shapely.contains_xy(walk, pts[:, 0], pts[:, 1])
    assert inside.all(), f"{(~inside).sum()} positions in a wall"
    below = pts[:, 1] > 205
    assert below.any() and ((pts[below, 0] > 118) & (pts[below, 0] < 162)).all()  # only through the door


def test_goal_attraction_turns_people_towards_the_door(trained):
    times = np.arange(1, 26) / 25
    vel, mass, _ = rollout_trials(trained, room_fields(30.0, 0.0), 0, times)  # moving right, not down
    occ = mass[0, -1] > 0.05 * mass[0, -1].max()
    vy = vel[0, -1, ..., 1][occ & (GRID.y_centres()[:, None] < 200)]
    assert vy.mean() > 5.0  # px/s towards the door (without the goal force it stays about 0)


def test_fields_of_another_video_are_one_line(tmp_path):
    write_fields(room_fields(30.0, 40.0, n=10, frame={"frame_width": 320.0, "frame_height": 240.0}),
                 tmp_path / "other.nc")
    with pytest.raises(BadInput, match="not of the video synth renders for dataset 'demo'.*cannot be placed"):
        run(train_stage.SPEC, {"fields": [tmp_path / "other.nc"]}, train_stage.Params(model="fluid", dataset="demo"),
            store=default_store(tmp_path / "c"))


def test_metres_fields_take_the_geometry_as_it_is():
    grid = GridSpec(x0=-3.5, y0=-2.0, dx=0.5, nx=14, ny=20)
    ds = make_fields(grid=grid, time=np.arange(2) / 25, fps=25, space_units="m", u=np.zeros((2, 20, 14)),
                     v=np.zeros((2, 20, 14)), mass=np.ones((2, 20, 14)))
    spec = dataset_scene("bottleneck", ds)
    assert spec.walkable.bounds == (-3.5, -2.0, 3.5, 8.0)
    assert spec.body_forces == ("goal",)


def test_the_desired_speed_is_what_the_crowd_showed_before_the_start(trained):
    """goal_speed = "observed": a queue that stood still through the frames before the start keeps standing,
    where the training field's speed (people walked 50 px/s there) walks it to the door."""
    import dataclasses

    from crowdflow.learn.variants import SPEED_OBSERVED, SPEED_TRAINING

    assert trained.variant.goal_speed == SPEED_OBSERVED
    times = np.arange(1, 26) / 25
    still = room_fields(0.0, 0.0, n=12)
    speeds = {}
    for source in (SPEED_OBSERVED, SPEED_TRAINING):
        ck = dataclasses.replace(trained, variant=dataclasses.replace(trained.variant, goal_speed=source),
                                 correction=None)
        vel, mass, _ = rollout_trials(ck, still, 11, times)
        occ = mass[0, -1] > 0.05 * mass[0, -1].max()
        speeds[source] = float(np.hypot(vel[0, -1, ..., 0], vel[0, -1, ..., 1])[occ].mean())
    assert speeds[SPEED_OBSERVED] < 3.0 < 20.0 < speeds[SPEED_TRAINING]


def test_batched_starts_each_take_their_own_observed_speed(trained, one_torch_thread):
    """Starts whose windows show a standing and a walking crowd share one tiled engine call and each
    rolls out as it does alone."""
    from crowdflow.evaluate.trained import TrainedModel

    still, walking = room_fields(0.0, 0.0, n=20), room_fields(30.0, 40.0, n=40)
    mixed = walking.copy(deep=True)
    for name in ("u", "v"):
        mixed[name].values[:20] = still[name].values
    import tempfile
    from pathlib import Path

    from crowdflow.learn.checkpoint import save_checkpoint

    with tempfile.TemporaryDirectory() as tmp:
        save_checkpoint(trained, Path(tmp) / "model.pt")
        p = TrainedModel(Path(tmp) / "model.pt")
        starts = np.array([15, 35])
        times = np.tile(np.arange(1, 6) / 25, (2, 1))
        batched = p.predict_starts(mixed, starts, times, seed=1)
        one = np.stack([p.predict(mixed, int(s), times[i], seed=1 + int(s)) for i, s in enumerate(starts)])
    np.testing.assert_allclose(batched, one, rtol=1e-4, atol=1e-4)
    speed = np.hypot(batched[..., 0], batched[..., 1]).mean(axis=(1, 2, 3, 4))
    assert speed[0] < 0.3 * speed[1]
