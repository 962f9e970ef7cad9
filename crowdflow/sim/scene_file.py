"""Scene files (`configs/scenes/*.toml`): geometry as WKT, spawn areas, entrances, body forces, events.

    name = "bottleneck"
    dx = 0.4                    # grid spacing (m)
    radius = 0.2                # person radius (m): mass pi r^2 at density 1
    duration = 30.0             # default run length (s)
    fps = 10                    # recorded frames per second
    [geometry]
    walkable = "POLYGON (...)"  # where people can be (holes = obstacles)
    obstacles = ["POLYGON (...)"]
    goals = ["POLYGON (...)"]   # default: the exits' areas
    [[geometry.exits]]          # people who reach an exit leave
    name = "door"               # each exit's own name (--exit NAME, the per-exit counts)
    area = "POLYGON (...)"
    door = "LINESTRING (...)"   # the opening's centre line, for --exit-width
    depth = 2.0                 # how deep the opening is (m), across the door line
    [[geometry.entrances]]      # people who join later
    area = "POLYGON (...)"
    rate = 2.0                  # persons per second
    velocity = [1.0, 0.0]
    [forces]
    body = ["goal"]             # body forces: goal, centripetal
    centre = [0.0, 0.0]         # for centripetal
    [[spawn]]                   # people present at t = 0
    area = "POLYGON (...)"
    people = 170                # or density = 5.0 (persons m-2); at most max_density(radius) over its free space
    velocity = [0.0, 0.0]
    [material]                  # hand-set parameters (scene units, density 1), overridden by --set
    eps = 1.0
    k = 0.05
    [[events]]
    time = 5.0
    kind = "repel"              # add-obstacle, remove-obstacle, repel, attract
    at = "POINT (3 4)"
    radius = 1.5
    strength = 4.0

The `[geometry]` table is read (and written) by crowdflow.io.geometry.SceneGeometry.
Every unknown key is a `BadInput` that names the file and the key and lists the valid keys.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import shapely
from shapely.geometry.base import BaseGeometry

from crowdflow import resources
from crowdflow.errors import BadInput, require_file
from crowdflow.io.geometry import SceneGeometry, TableReader
from crowdflow.io.tomlfile import read_toml
from crowdflow.mpm.scene import BODY_FORCES
from crowdflow.sim.events import EVENT_KEYS, Event, event_from_table

SCENE_DIR = Path(str(resources.builtin_folder("scenes")))  # the built-in scenes

TOP_KEYS = {"name", "description", "units", "dx", "radius", "duration", "fps", "seed", "geometry", "forces",
            "spawn", "material", "events"}
MAX_GRID_CELLS = 1e7  # cells of a scene's grid: each holds fields of every recorded frame
MAX_FPS = 1000.0  # recorded frames per second: each frame costs at least one engine step and a field
# persons m-2 of the densest crowds measured (crushes: bodies pressed closer than any model radius says); a spawn
# may be as dense as this or as discs of the scene's radius pack (`max_density`), never denser
MAX_CROWD_DENSITY = 12.0
FORCE_KEYS = {"body", "centre"}
SPAWN_KEYS = {"area", "people", "density", "velocity"}
MATERIAL_KEYS = {"eps", "k", "r_a", "r_b", "desired_speed", "goal_weight", "goal_tau", "centripetal_weight",
                 "gamma"}
# The sane range of each hand-set material value (scene units, m and s): beyond it a run only overflows or
# needs millions of substeps a frame (eps = 1e30: a CFL step of 1e-16 s). The defaults are eps = k = 1.
MATERIAL_RANGES: dict[str, tuple[float, float, str]] = {
    "eps": (0.0, 1e6, "mass s-2: a wave speed sqrt(eps) up to 1000 m s-1; crowds are near 1, stiff MPM 100"),
    "k": (0.0, 1e6, "force units; the default is 1"),
    "r_a": (0.0, 10.0, "metres"), "r_b": (0.0, 10.0, "metres"),
    "desired_speed": (0.0, 10.0, "m s-1; a sprint is 10"),
    "goal_weight": (0.0, 100.0, "the default is 0.03"),
    "goal_tau": (1e-3, 1e3, "seconds, a relaxation time; the default is 0.02"),
    "centripetal_weight": (0.0, 100.0, "the default is 1"),
    "gamma": (0.0, 2.0, "1 removes the velocity into a wall, 2 reflects it"),
}


def material_problem(key: str, value: float) -> tuple[str, str] | None:
    """(what is wrong, how to fix it) where a material value lies outside its sane range, else None."""
    lo, hi, note = MATERIAL_RANGES[key]
    if lo <= value <= hi:
        return None
    return f"is outside {lo:g} .. {hi:g}", f"give {key} from {lo:g} to {hi:g} ({note})"


@dataclass(frozen=True, kw_only=True)
class Spawn:
    """People present at t = 0 in `area`: a count or a density (persons m-2)."""

    area: BaseGeometry
    people: int | None = None
    density: float | None = None
    velocity: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True, kw_only=True)
class SceneConfig:
    """A what-if scene, in metres and seconds: its geometry and how a run of it goes.

    Attributes:
        name, description: for tables and file names.
        dx: grid spacing (m); radius: person radius (m).
        duration: default run length (s); fps: recorded frames per second; seed: random seed.
        geometry: walkable area, obstacles, exits, entrances, goals, body forces
            (crowdflow.io.geometry.SceneGeometry).
        spawn: initial crowd; material: hand-set parameter values; events: timed events.
        source: the file it came from.
    """

    name: str
    description: str = ""
    dx: float
    radius: float
    duration: float = 20.0
    fps: float = 10.0
    seed: int = 0
    geometry: SceneGeometry
    spawn: tuple[Spawn, ...] = ()
    material: dict[str, float] = field(default_factory=dict)
    events: tuple[Event, ...] = ()
    source: str = ""

    def replace(self, **changes) -> SceneConfig:
        return replace(self, **changes)

    def with_geometry(self, **changes) -> SceneConfig:
        """The scene with some of its geometry's fields changed."""
        return replace(self, geometry=self.geometry.replace(**changes))


def scene_path(name_or_path: str | Path) -> Path:
    """A scene file path, or a scene name looked up in configs/scenes (a user's first, see crowdflow.resources)."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    if p.suffix == ".toml" or len(p.parts) > 1:  # a path, not a name: not a file
        require_file(p, "scene file", f"pass a .toml scene or one of: {', '.join(scene_names())}")
    named = resources.find("scenes", str(name_or_path))
    if named is None:
        raise BadInput(f"unknown scene '{name_or_path}'", f"pass a .toml file or one of: {', '.join(scene_names())}")
    return Path(str(named.path))


def scene_names() -> list[str]:
    return resources.names("scenes")


def load_scene(name_or_path: str | Path) -> SceneConfig:
    """Read and check a scene file (or a named scene of configs/scenes)."""
    path = scene_path(name_or_path)
    r = TableReader(f"scene {path}")
    raw = read_toml(path, what=f"scene {path}", hint="fix the scene file")
    r.keys(raw, TOP_KEYS, "the top level")
    if raw.get("units", "m") != "m":
        raise r.fail(f"units = {raw['units']!r} is not supported", 'scenes are in metres: units = "m"')
    forces = r.keys(raw.get("forces", {}), FORCE_KEYS, "forces")
    body = forces.get("body", [])
    if not isinstance(body, list) or not all(isinstance(b, str) for b in body):
        raise r.fail(f"forces.body = {body!r} is not a list of names", 'write body = ["goal"]')
    bad = [b for b in body if b not in BODY_FORCES]
    if bad:
        raise r.fail(f"unknown body force {', '.join(map(repr, bad))}", f"valid body forces: {', '.join(BODY_FORCES)}")
    centre = r.vector(forces, "centre", "forces") if "centre" in forces else None
    geometry = SceneGeometry.from_table(raw.get("geometry", {}), reader=r, body_forces=tuple(body), centre=centre,
                                        name=str(raw.get("name", path.stem)))
    if "centripetal" in body and centre is None:
        raise r.fail("the centripetal force needs a centre", "add centre = [x, y] under [forces]")
    if "goal" in body and not geometry.goal_areas():
        raise r.fail("the goal force needs goals or exits", "add [[geometry.exits]] or geometry.goals")
    spawns = []
    for i, t in enumerate(r.table_list(raw.get("spawn", []), "spawn")):
        where = f"spawn[{i}]"
        r.keys(t, SPAWN_KEYS, where)
        if "area" not in t or ("people" in t) == ("density" in t):
            raise r.fail(f"{where} needs an area and one of people or density",
                         'add area = "POLYGON ((...))" and people = N or density = persons per m2')
        people = r.number(t, "people", where, minimum=0, whole=True)
        spawns.append(Spawn(area=r.geometry(t["area"], f"{where}.area"),
                            people=None if people is None else int(people),
                            density=r.number(t, "density", where, positive=True),
                            velocity=r.velocity(t, "velocity", where)))
    mat = r.keys(raw.get("material", {}), MATERIAL_KEYS, "material")
    material = {k: r.number(mat, k, "material", minimum=0.0) for k in mat}
    for k, v in material.items():
        bad = material_problem(k, v)
        if bad:
            raise r.fail(f"material.{k} = {v:g} {bad[0]}", bad[1])
    events = tuple(event_from_table(t, where=f"events[{i}]", fail=r.fail, valid=EVENT_KEYS)
                   for i, t in enumerate(r.table_list(raw.get("events", []), "events")))
    top = {k: raw[k] for k in ("dx", "radius", "duration", "fps", "seed") if k in raw}
    for key in ("dx", "radius"):
        if key not in top:
            raise r.fail(f"has no {key}", f"add {key} = ... (metres) at the top level")
    cfg = SceneConfig(
        name=str(raw.get("name", path.stem)), description=str(raw.get("description", "")),
        dx=r.number(top, "dx", "top level", positive=True), radius=r.number(top, "radius", "top level", positive=True),
        duration=r.number(top, "duration", "top level", default=20.0, positive=True),
        fps=r.number(top, "fps", "top level", default=10.0, positive=True),
        seed=_seed(top.get("seed", 0), r), geometry=geometry,
        spawn=tuple(spawns),
        material=material, events=events, source=str(path))
    check_consistent(cfg, r.fail)
    return cfg


def _seed(value, r) -> int:
    """The scene file's seed, in --seed's range (5e9 and 1e300 ran; read as a float it lost its last digits)."""
    from crowdflow.limits import MAX_SEED

    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= MAX_SEED:
        raise r.fail(f"seed = {value!r} is not a whole number from 0 to {MAX_SEED}", "write e.g. seed = 0")
    return value


MIN_CELLS_ACROSS = 3  # cells across the scene's narrower side: fewer, and the grid cannot hold its flow at all


def check_grid_size(cfg: SceneConfig, fail) -> None:
    """Refuse a dx so fine for the scene's extent that its grid (walkable area and exits) cannot be held, or so
    coarse that the scene spans fewer than MIN_CELLS_ACROSS cells (dx = 100 in a 5 m room put the peaks 45-145 m
    outside it); and a person's radius outside RADIUS_M_RANGE (a typo or another unit)."""
    from crowdflow.limits import RADIUS_M_RANGE

    lo, hi = RADIUS_M_RANGE
    if not lo <= cfg.radius <= hi:
        raise fail(f"radius = {cfg.radius:g} m is outside a person's sensible range of {lo:g} to {hi:g} m",
                   "give the person radius in metres, e.g. radius = 0.2")
    geoms = [cfg.geometry.walkable] + [e.area for e in cfg.geometry.exits]
    x0, y0, x1, y1 = shapely.union_all(geoms).bounds
    side = min(x1 - x0, y1 - y0)
    if side < MIN_CELLS_ACROSS * cfg.dx:
        raise fail(f"dx = {cfg.dx:g} m is too coarse for the {x1 - x0:g} x {y1 - y0:g} m scene: fewer than "
                   f"{MIN_CELLS_ACROSS} cells across it", f"give dx = {side / MIN_CELLS_ACROSS:.2g} m or finer "
                   "(crowds use 0.2 to 0.5)")
    nx, ny = (x1 - x0) / cfg.dx + 3, (y1 - y0) / cfg.dx + 3  # one cell of margin each side, as scene_grid
    if nx * ny > MAX_GRID_CELLS:
        coarse = cfg.dx * math.sqrt(nx * ny / MAX_GRID_CELLS)
        raise fail(f"dx = {cfg.dx:g} m makes a grid of {nx:.3g} x {ny:.3g} cells over the "
                   f"{x1 - x0:g} x {y1 - y0:g} m scene, more than the limit of {MAX_GRID_CELLS:.3g}",
                   f"give a coarser dx, at least {coarse:.2g} m (crowds use 0.2 to 0.5)")


def packing_density(radius: float) -> float:
    """Persons m-2 of discs of `radius` packed hexagonally, the densest packing there is: 1 / (2 sqrt(3) r^2)."""
    return 1.0 / (2.0 * math.sqrt(3.0) * radius**2)


def max_density(radius: float) -> float:
    """The most persons m-2 that can stand anywhere: discs of `radius` packed, or the densest real crowds."""
    return max(packing_density(radius), MAX_CROWD_DENSITY)


def per_m2(density: float) -> str:
    """A density for a message: `11111` or `7.2` (persons/m^2)."""
    return f"{density:.0f}" if density >= 99.5 else f"{density:.2g}"


def crowding_problem(density: float, radius: float) -> str | None:
    """Why `density` persons m-2 cannot stand anywhere (above `max_density` at that radius), else None."""
    limit = max_density(radius)
    if density <= limit:
        return None
    return (f"more than the {per_m2(limit)} persons/m^2 that can stand there (bodies of {radius:g} m radius pack "
            f"{per_m2(packing_density(radius))}, the densest real crowds {MAX_CROWD_DENSITY:g})")


def check_spawns(cfg: SceneConfig, walk: BaseGeometry, fail, *, crowding: bool = True) -> None:
    """Every spawn has free space (its area inside the walkable area, less the obstacles) and, with `crowding`,
    asks for no more people than can stand there (`check_crowding`); also for a scene the what-if edits changed
    (without `crowding` where --people or --density replace the spawns' own counts)."""
    for i, s in enumerate(cfg.spawn):
        if s.area.intersection(walk).area <= 0:
            raise fail(f"spawn[{i}].area lies outside the walkable area (or under an obstacle)",
                       "move it inside geometry.walkable, or the obstacle off it")
    if crowding:
        check_crowding(cfg, walk, fail)


def check_crowding(cfg: SceneConfig, walk: BaseGeometry, fail) -> None:
    """Refuse a spawn that asks for more people than fit in its free space (spawn area minus obstacles)."""
    for i, s in enumerate(cfg.spawn):
        area = s.area.intersection(walk).area
        if s.density is not None:
            problem = crowding_problem(s.density, cfg.radius)
            if problem:
                raise fail(f"spawn[{i}] asks for density = {s.density:g} persons/m^2, {problem}", "lower density")
            continue
        problem = crowding_problem((s.people or 0) / area, cfg.radius)
        if problem:
            raise fail(f"spawn[{i}] asks for {s.people} people in {area:.3g} m^2 ({per_m2(s.people / area)} "
                       f"persons/m^2), {problem}", "lower people or enlarge the area")


def check_exit_names(geo: SceneGeometry, fail) -> None:
    """Refuse two exits of one name: `--exit NAME` and the per-exit counts could not tell them apart."""
    seen: set[str] = set()
    for e in geo.exits:
        if e.name in seen:
            raise fail(f"two exits are named '{e.name}'", "give each exit its own name")
        seen.add(e.name)


def check_consistent(cfg: SceneConfig, fail) -> None:
    """A frame rate that can be run; spawn areas, entrances and exits must touch the walkable area; spawns no
    denser than people can stand; exits of distinct names."""
    if cfg.fps > MAX_FPS:
        raise fail(f"fps = {cfg.fps:g} is above the limit of {MAX_FPS:g} frames per second",
                   f"give fps up to {MAX_FPS:g}, e.g. fps = 10")
    check_grid_size(cfg, fail)
    geo = cfg.geometry
    walk = geo.walkable_area()
    if walk.is_empty:
        raise fail("the obstacles cover the whole walkable area", "shrink or remove obstacles")
    check_spawns(cfg, walk, fail)
    for i, e in enumerate(geo.entrances):
        if e.area.intersection(walk).area <= 0:
            raise fail(f"geometry.entrances[{i}] lies outside the walkable area", "move it inside geometry.walkable")
    for e in geo.exits:
        if not e.area.buffer(cfg.dx).intersects(walk):
            raise fail(f"exit '{e.name}' does not touch the walkable area", "move it to the walkable area's edge")
    check_exit_names(geo, fail)
