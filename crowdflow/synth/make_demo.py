"""Regenerate the embedded `demo` scene with JuPedSim: a high-density bottleneck evacuation.

    pip install 'crowdflow[sim]'        # JuPedSim (pulls in Qt and VTK, > 1 GB)
    python -m crowdflow.synth.make_demo [--out crowdflow/data] [--seed 7]

A 7 m x 5 m room holds ~170 people at ~5 persons/m^2 who all push towards a 1 m wide door in
the middle of its lower wall, which opens into a 2 m corridor; the exit is at the corridor's
end. JuPedSim's collision-free speed model (Tordeux et al. 2016, doi 10.1007/978-3-319-33482-0_29)
with a short time gap packs them densely in front of the door. 30 s are recorded at 25 fps.

Writes `demo_bottleneck.txt.gz` (PeTrack text, metres) and `demo_bottleneck.wkt` (walkable area
and exit) into --out, and prints the density reached in front of the door. Needs only
JuPedSim, shapely and numpy (no PedPy, no torch).
"""

from __future__ import annotations

import argparse
import sqlite3
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from crowdflow.io.trajectories import make_trajectories, write_juelich_text

DATA_DIR = Path(__file__).resolve().parents[1] / "data"
NAME = "demo_bottleneck"


@dataclass(frozen=True, kw_only=True)
class DemoSetup:
    """The demo scene's parameters (metres, seconds)."""

    room_width: float = 7.0  # m
    room_depth: float = 5.0  # m
    door_width: float = 1.0  # m
    corridor_length: float = 2.0  # m
    n_people: int = 170
    spacing: float = 0.36  # m, minimum distance between initial positions
    radius: tuple[float, float] = (0.15, 0.18)  # m, CSM body radius range
    desired_speed: tuple[float, float] = (1.0, 1.4)  # m/s
    time_gap: float = 0.3  # s, CSM T: short = pushing, dense packing
    duration: float = 30.0  # s
    fps: int = 25
    dt: float = 0.01  # s, simulation step

    def polygons(self):
        """(walkable, room, exit) shapely polygons; the door is centred on the room's lower wall."""
        from shapely.geometry import Polygon, box

        w, d, L = self.room_width, self.room_depth, self.corridor_length
        xc, half = w / 2, self.door_width / 2
        room = box(0.0, L, w, L + d)
        corridor = box(xc - half, 0.0, xc + half, L + 1e-9)
        walkable = room.union(corridor).simplify(1e-6)
        exit_ = box(xc - half, 0.0, xc + half, 0.3)
        return Polygon(walkable.exterior), room, exit_


def simulate(setup: DemoSetup, seed: int, sqlite_path: Path) -> None:
    import jupedsim as jps

    walkable, room, exit_ = setup.polygons()
    rng = np.random.default_rng(seed)
    writer = jps.SqliteTrajectoryWriter(output_file=sqlite_path, every_nth_frame=round(1 / (setup.dt * setup.fps)))
    sim = jps.Simulation(
        model=jps.CollisionFreeSpeedModel(strength_neighbor_repulsion=8.0, range_neighbor_repulsion=0.1),
        geometry=walkable, dt=setup.dt, trajectory_writer=writer)
    exit_id = sim.add_exit_stage(exit_)
    journey_id = sim.add_journey(jps.JourneyDescription([exit_id]))
    positions = jps.distribute_by_number(polygon=room, number_of_agents=setup.n_people,
                                         distance_to_agents=setup.spacing, distance_to_polygon=0.2, seed=seed)
    for pos in positions:
        sim.add_agent(jps.CollisionFreeSpeedModelAgentParameters(
            position=pos, journey_id=journey_id, stage_id=exit_id, time_gap=setup.time_gap,
            radius=float(rng.uniform(*setup.radius)), desired_speed=float(rng.uniform(*setup.desired_speed))))
    n_steps = round(setup.duration / setup.dt)
    while sim.iteration_count() < n_steps and sim.agent_count() > 0:
        sim.iterate()
    writer.close()  # commits the last buffered frames


def read_sqlite(path: Path):
    with sqlite3.connect(path) as con:
        rows = np.asarray(con.execute("select frame, id, pos_x, pos_y from trajectory_data").fetchall())
        fps = float(con.execute("select value from metadata where key = 'fps'").fetchone()[0])
    return rows, fps


def density_in_front(setup: DemoSetup, traj) -> tuple[float, float]:
    """(mean, max) over frames of persons/m^2 in the 2 m x 1 m box in front of the door."""
    xc, y0 = setup.room_width / 2, setup.corridor_length
    inside = (np.abs(traj.x - xc) < 1.0) & (traj.y > y0) & (traj.y < y0 + 1.0)
    per_frame = np.bincount(traj.frame[inside], minlength=traj.frame.max() + 1) / 2.0
    return float(per_frame.mean()), float(per_frame.max())


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=DATA_DIR)
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args(argv)
    import jupedsim as jps

    setup = DemoSetup()
    with tempfile.TemporaryDirectory() as tmp:
        db = Path(tmp) / "demo.sqlite"
        simulate(setup, args.seed, db)
        rows, fps = read_sqlite(db)
    traj = make_trajectories(id=rows[:, 1].astype(int), frame=rows[:, 0].astype(int), x=rows[:, 2], y=rows[:, 3],
                             fps=fps)
    walkable, _, exit_ = setup.polygons()
    args.out.mkdir(parents=True, exist_ok=True)
    comment = (f"crowdflow demo scene: bottleneck evacuation simulated with JuPedSim {jps.__version__}\n"
               f"collision-free speed model, seed {args.seed}, {setup}\n"
               "regenerate: python -m crowdflow.synth.make_demo")
    write_juelich_text(traj, args.out / f"{NAME}.txt.gz", comment=comment)
    (args.out / f"{NAME}.wkt").write_text(
        "# crowdflow demo scene (metres): walkable area and exit; made by crowdflow.synth.make_demo\n"
        f"walkable: {walkable.wkt}\nexit: {exit_.wkt}\n")
    mean_d, max_d = density_in_front(setup, traj)
    size = (args.out / f"{NAME}.txt.gz").stat().st_size
    print(f"{traj.n_people} people, {traj.frame_range[1] + 1} frames at {fps:g} fps; "
          f"density in front of the door mean {mean_d:.2f}, max {max_d:.2f} persons/m^2; "
          f"{size / 1e6:.2f} MB -> {args.out}")


if __name__ == "__main__":
    main()
