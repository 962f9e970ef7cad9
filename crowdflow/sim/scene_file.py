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
    name = "door"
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
    people = 170                # or density = 5.0 (persons m-2)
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

Every unknown key is a `BadInput` that names the file and the key and lists the valid keys.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import shapely
from shapely.geometry.base import BaseGeometry

from crowdflow import resources
from crowdflow.errors import BadInput
from crowdflow.sim.events import EVENT_KEYS, Event, event_from_table

SCENE_DIR = Path(str(resources.builtin_folder("scenes")))  # the built-in scenes

TOP_KEYS = {"name", "description", "units", "dx", "radius", "duration", "fps", "seed", "geometry", "forces",
            "spawn", "material", "events"}
GEOMETRY_KEYS = {"walkable", "obstacles", "goals", "exits", "entrances"}
EXIT_KEYS = {"name", "area", "door", "depth"}
ENTRANCE_KEYS = {"name", "area", "rate", "velocity", "start", "stop"}
FORCE_KEYS = {"body", "centre"}
SPAWN_KEYS = {"area", "people", "density", "velocity"}
MATERIAL_KEYS = {"eps", "k", "r_a", "r_b", "desired_speed", "goal_weight", "goal_tau", "centripetal_weight",
                 "gamma"}


@dataclass(frozen=True, kw_only=True)
class Exit:
    """An exit: people whose cell lies in `area` leave.

    Attributes:
        name: shown in the people-out table.
        area: polygon.
        door: the opening's centre line (for --exit-width), or None.
        depth: depth of the opening across the door line (m).
    """

    name: str
    area: BaseGeometry
    door: BaseGeometry | None = None
    depth: float = 1.0

    @property
    def width(self) -> float | None:
        return None if self.door is None else float(self.door.length)


@dataclass(frozen=True, kw_only=True)
class Entrance:
    """People joining at `rate` persons s-1 between `start` and `stop` (s), at random spots of `area`."""

    name: str
    area: BaseGeometry
    rate: float
    velocity: tuple[float, float] = (0.0, 0.0)
    start: float = 0.0
    stop: float = math.inf


@dataclass(frozen=True, kw_only=True)
class Spawn:
    """People present at t = 0 in `area`: a count or a density (persons m-2)."""

    area: BaseGeometry
    people: int | None = None
    density: float | None = None
    velocity: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True, kw_only=True)
class SceneConfig:
    """A what-if scene, in metres and seconds.

    Attributes:
        name, description: for tables and file names.
        dx: grid spacing (m); radius: person radius (m).
        duration: default run length (s); fps: recorded frames per second; seed: random seed.
        walkable: walkable area as given (its holes are obstacles too).
        obstacles: further polygons removed from the walkable area (see `walkable_now`).
        exits, entrances, goals: see the classes; goals default to the exits' areas.
        body_forces: body-force terms (`goal`, `centripetal`); centre: of the centripetal force.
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
    walkable: BaseGeometry
    obstacles: tuple[BaseGeometry, ...] = ()
    exits: tuple[Exit, ...] = ()
    entrances: tuple[Entrance, ...] = ()
    goals: tuple[BaseGeometry, ...] = ()
    body_forces: tuple[str, ...] = ()
    centre: tuple[float, float] | None = None
    spawn: tuple[Spawn, ...] = ()
    material: dict[str, float] = field(default_factory=dict)
    events: tuple[Event, ...] = ()
    source: str = ""

    def replace(self, **changes) -> SceneConfig:
        return replace(self, **changes)

    def walkable_now(self, extra_obstacles: tuple[BaseGeometry, ...] = ()) -> BaseGeometry:
        """The walkable area minus every obstacle."""
        obst = list(self.obstacles) + list(extra_obstacles)
        return self.walkable.difference(shapely.union_all(obst)) if obst else self.walkable

    def goal_areas(self) -> tuple[BaseGeometry, ...]:
        return self.goals or tuple(e.area for e in self.exits)


class _Reader:
    """Reads one scene file, naming the file and the key in every error."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def fail(self, message: str, hint: str) -> BadInput:
        return BadInput(f"scene {self.path}: {message}", hint)

    def keys(self, table: Any, valid: set[str], where: str) -> dict:
        if not isinstance(table, dict):
            raise self.fail(f"{where} must be a table", f"write it as [{where}] with keys {', '.join(sorted(valid))}")
        unknown = sorted(set(table) - valid)
        if unknown:
            raise self.fail(f"unknown key{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))} in {where}",
                            f"valid keys: {', '.join(sorted(valid))}")
        return table

    def number(self, table: dict, key: str, where: str, *, default=None, positive: bool = False,
               minimum: float | None = None) -> float | None:
        if key not in table:
            if default is None:
                return None
            return default
        val = table[key]
        if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(float(val)):
            raise self.fail(f"{where}.{key} = {val!r} is not a number", f"write {key} as a number")
        if positive and not float(val) > 0:
            raise self.fail(f"{where}.{key} = {val} must be > 0", f"give a positive {key}")
        if minimum is not None and float(val) < minimum:
            raise self.fail(f"{where}.{key} = {val} must be >= {minimum:g}", f"give {key} >= {minimum:g}")
        return float(val)

    def geometry(self, value: Any, where: str, *, kinds: tuple[str, ...] = ("Polygon", "MultiPolygon")) -> BaseGeometry:
        if not isinstance(value, str):
            raise self.fail(f"{where} must be a WKT string", 'write it as "POLYGON ((x y, ...))"')
        try:
            geom = shapely.from_wkt(value)
        except shapely.errors.GEOSException as exc:
            raise self.fail(f"{where} is not valid WKT ({exc})", 'write it as "POLYGON ((x y, ...))"') from None
        if geom.geom_type not in kinds:
            raise self.fail(f"{where} is a {geom.geom_type}, expected {' or '.join(kinds)}",
                            "give the right kind of geometry")
        if geom.is_empty or ("Polygon" in geom.geom_type and geom.area <= 0):
            raise self.fail(f"{where} is empty", "give a polygon with an area")
        if not geom.is_valid:
            raise self.fail(f"{where} is not a valid polygon ({shapely.is_valid_reason(geom)})",
                            "fix its self-intersections")
        return geom

    def vector(self, table: dict, key: str, where: str) -> tuple[float, float]:
        val = table.get(key, [0.0, 0.0])
        if (not isinstance(val, list) or len(val) != 2
                or not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in val)):
            raise self.fail(f"{where}.{key} = {val!r} is not a pair of numbers", f"write {key} = [x, y]")
        return float(val[0]), float(val[1])

    def table_list(self, value: Any, where: str) -> list[dict]:
        if isinstance(value, dict):
            return [value]
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            raise self.fail(f"{where} must be a list of tables", f"write each as [[{where}]]")
        return value

    def geometry_list(self, value: Any, where: str) -> tuple[BaseGeometry, ...]:
        if isinstance(value, str):
            value = [value]
        if not isinstance(value, list):
            raise self.fail(f"{where} must be a list of WKT strings", f'write {where} = ["POLYGON ((...))"]')
        return tuple(self.geometry(v, f"{where}[{i}]") for i, v in enumerate(value))


def scene_path(name_or_path: str | Path) -> Path:
    """A scene file path, or a scene name looked up in configs/scenes (a user's first, see crowdflow.resources)."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    if p.suffix == ".toml" or len(p.parts) > 1:
        raise BadInput(f"scene file not found: {p}", f"pass a .toml scene or one of: {', '.join(scene_names())}")
    named = resources.find("scenes", str(name_or_path))
    if named is None:
        raise BadInput(f"unknown scene '{name_or_path}'", f"pass a .toml file or one of: {', '.join(scene_names())}")
    return Path(str(named.path))


def scene_names() -> list[str]:
    return resources.names("scenes")


def load_scene(name_or_path: str | Path) -> SceneConfig:
    """Read and check a scene file (or a named scene of configs/scenes)."""
    path = scene_path(name_or_path)
    r = _Reader(path)
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise r.fail(f"is not valid TOML ({exc})", "fix the syntax") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise r.fail(f"cannot be read ({exc})", "check the file") from None
    r.keys(raw, TOP_KEYS, "the top level")
    if raw.get("units", "m") != "m":
        raise r.fail(f"units = {raw['units']!r} is not supported", 'scenes are in metres: units = "m"')
    geo = r.keys(raw.get("geometry", {}), GEOMETRY_KEYS, "geometry")
    if "walkable" not in geo:
        raise r.fail("geometry has no walkable area", 'add walkable = "POLYGON ((...))" under [geometry]')
    walkable = r.geometry(geo["walkable"], "geometry.walkable")
    obstacles = r.geometry_list(geo.get("obstacles", []), "geometry.obstacles")
    goals = r.geometry_list(geo.get("goals", []), "geometry.goals")
    exits = []
    for i, t in enumerate(r.table_list(geo.get("exits", []), "geometry.exits")):
        where = f"geometry.exits[{i}]"
        r.keys(t, EXIT_KEYS, where)
        if "area" not in t:
            raise r.fail(f"{where} has no area", 'add area = "POLYGON ((...))"')
        door = r.geometry(t["door"], f"{where}.door", kinds=("LineString",)) if "door" in t else None
        exits.append(Exit(name=str(t.get("name", f"exit{i}")), area=r.geometry(t["area"], f"{where}.area"), door=door,
                          depth=r.number(t, "depth", where, default=1.0, positive=True)))
    entrances = []
    for i, t in enumerate(r.table_list(geo.get("entrances", []), "geometry.entrances")):
        where = f"geometry.entrances[{i}]"
        r.keys(t, ENTRANCE_KEYS, where)
        if "area" not in t or "rate" not in t:
            raise r.fail(f"{where} needs an area and a rate", 'add area = "POLYGON ((...))" and rate = persons per s')
        entrances.append(Entrance(name=str(t.get("name", f"entrance{i}")), area=r.geometry(t["area"], f"{where}.area"),
                                  rate=r.number(t, "rate", where, positive=True), velocity=r.vector(t, "velocity", where),
                                  start=r.number(t, "start", where, default=0.0, minimum=0.0),
                                  stop=r.number(t, "stop", where, default=math.inf)))
    forces = r.keys(raw.get("forces", {}), FORCE_KEYS, "forces")
    body = forces.get("body", [])
    if not isinstance(body, list) or not all(isinstance(b, str) for b in body):
        raise r.fail(f"forces.body = {body!r} is not a list of names", 'write body = ["goal"]')
    from crowdflow.mpm.forces import registry
    valid_body = [n for n, t in registry().items() if t.kind == "body"]
    bad = [b for b in body if b not in valid_body]
    if bad:
        raise r.fail(f"unknown body force {', '.join(map(repr, bad))}", f"valid body forces: {', '.join(valid_body)}")
    centre = r.vector(forces, "centre", "forces") if "centre" in forces else None
    if "centripetal" in body and centre is None:
        raise r.fail("the centripetal force needs a centre", "add centre = [x, y] under [forces]")
    if "goal" in body and not goals and not exits:
        raise r.fail("the goal force needs goals or exits", "add [[geometry.exits]] or geometry.goals")
    spawns = []
    for i, t in enumerate(r.table_list(raw.get("spawn", []), "spawn")):
        where = f"spawn[{i}]"
        r.keys(t, SPAWN_KEYS, where)
        if "area" not in t or ("people" in t) == ("density" in t):
            raise r.fail(f"{where} needs an area and one of people or density",
                         'add area = "POLYGON ((...))" and people = N or density = persons per m2')
        people = r.number(t, "people", where, minimum=0)
        spawns.append(Spawn(area=r.geometry(t["area"], f"{where}.area"),
                            people=None if people is None else int(people),
                            density=r.number(t, "density", where, positive=True),
                            velocity=r.vector(t, "velocity", where)))
    mat = r.keys(raw.get("material", {}), MATERIAL_KEYS, "material")
    material = {k: r.number(mat, k, "material", minimum=0.0) for k in mat}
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
        seed=int(r.number(top, "seed", "top level", default=0.0)), walkable=walkable, obstacles=obstacles,
        exits=tuple(exits), entrances=tuple(entrances), goals=goals, body_forces=tuple(body), centre=centre,
        spawn=tuple(spawns), material=material, events=events, source=str(path))
    check_consistent(cfg, r.fail)
    return cfg


def check_consistent(cfg: SceneConfig, fail) -> None:
    """Spawn areas, entrances and exits must touch the walkable area."""
    walk = cfg.walkable_now()
    if walk.is_empty:
        raise fail("the obstacles cover the whole walkable area", "shrink or remove obstacles")
    for i, s in enumerate(cfg.spawn):
        if s.area.intersection(walk).area <= 0:
            raise fail(f"spawn[{i}].area lies outside the walkable area", "move it inside geometry.walkable")
    for i, e in enumerate(cfg.entrances):
        if e.area.intersection(walk).area <= 0:
            raise fail(f"geometry.entrances[{i}] lies outside the walkable area", "move it inside geometry.walkable")
    for e in cfg.exits:
        if not e.area.buffer(cfg.dx).intersects(walk):
            raise fail(f"exit '{e.name}' does not touch the walkable area", "move it to the walkable area's edge")
