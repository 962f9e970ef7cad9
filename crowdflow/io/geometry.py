"""Scene geometry: the one description of where people can be, leave, head for and join.

Shapely underneath, the JuPedSim / PedPy convention: a walkable area with obstacles as holes
(and further obstacles cut out of it), exits where people leave (optionally with the door line
of the opening, for what-if widths), goals people head for (default: the exits' areas),
entrances where people join later, and the body forces the scene applies (`goal`,
`centripetal` about `centre`). Coordinates are the scene's space units: metres (world, y up)
for scene files and dataset configs, px (x right, y down) once placed through a
`WorldToPixel` transform on a video.

Three forms, each read and written here:
- WKT lines (`name: WKT` per shape, `#` comments; a bare WKT polygon is the walkable area):

      walkable: POLYGON ((...))
      obstacle: POLYGON ((...))
      exit: POLYGON ((...))

- the `[geometry]` table of a scene file (see crowdflow.sim.scene_file), `to_toml` / `from_table`;
- a dict of WKT strings (`to_dict` / `from_dict`, kept in model checkpoints).
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import shapely
from shapely import affinity
from shapely.geometry.base import BaseGeometry

from crowdflow.errors import BadInput, require_file
from crowdflow.io import names as N

AREA_KINDS = ("Polygon", "MultiPolygon")
LINE_KINDS = ("walkable", "obstacle", "exit")
WKT_WORDS = ("POLYGON", "MULTIPOLYGON", "POINT", "LINESTRING", "MULTIPOINT", "MULTILINESTRING", "GEOMETRYCOLLECTION")
EXIT_KEYS = {"name", "area", "door", "depth"}
ENTRANCE_KEYS = {"name", "area", "rate", "velocity", "start", "stop"}
GEOMETRY_KEYS = {"walkable", "obstacles", "goals", "exits", "entrances"}

Fail = Callable[[str, str], BadInput]


def _fail(message: str, hint: str) -> BadInput:
    return BadInput(message, hint)


# --- WKT ---------------------------------------------------------------------------------------

_NON_FINITE = re.compile(r"(?<![a-z])[-+]?(nan|inf|infinity)(?![a-z])", re.IGNORECASE)


def parse_wkt(text: Any, what: str, *, kinds: tuple[str, ...] | None = None, fail: Fail = _fail) -> BaseGeometry:
    """A shapely geometry from WKT text, checked: valid WKT, of one of `kinds`, non-empty and valid.

    Args:
        text: the WKT string.
        what: how the error names it (`geometry.walkable`, `--add-obstacle`).
        kinds: allowed geometry types (None: any).
        fail: fn(message, hint) -> BadInput (a reader that names its file).
    """
    if not isinstance(text, str):
        raise fail(f"{what} must be a WKT string", 'write it as "POINT (x y)" or "POLYGON ((x y, ...))"')
    finite_hint = 'give finite numbers, e.g. "POINT (3 4)"'
    if _NON_FINITE.search(text):  # before the parser, whose message for `POINT (nan)` says nothing of it
        raise fail(f"{what} {text.strip()!r} has non-finite coordinates", finite_hint)
    try:
        geom = shapely.from_wkt(text)
    except shapely.errors.GEOSException as exc:
        raise fail(f"{what} is not valid WKT ({exc})", 'write it as "POINT (x y)" or "POLYGON ((x y, ...))"') from None
    if not np.isfinite(shapely.get_coordinates(geom)).all():
        raise fail(f"{what} {text.strip()!r} has non-finite coordinates", finite_hint)
    if geom.has_z:  # POINT (3.5 4 1): the z was dropped without a word
        raise fail(f"{what} {text.strip()!r} has a z coordinate: the scene is a floor plan in x, y",
                   'give two coordinates per point, e.g. "POINT (3.5 4)"')
    if kinds is not None and geom.geom_type not in kinds:
        raise fail(f"{what} is a {geom.geom_type}, expected {' or '.join(kinds)}", "give the right kind of geometry")
    if "Polygon" in geom.geom_type and not geom.is_empty and geom.area <= 0 and shapely.make_valid(geom).area > 0:
        raise fail(f"{what} is self-intersecting: its lobes cancel to no area ({shapely.is_valid_reason(geom)})",
                   "order its corners around the outline, without crossing edges")
    if geom.is_empty or ("Polygon" in geom.geom_type and geom.area <= 0):
        raise fail(f"{what} is empty", "give a polygon with an area")
    if "Polygon" in geom.geom_type and not geom.is_valid:
        raise fail(f"{what} is not a valid polygon ({shapely.is_valid_reason(geom)})", "fix its self-intersections")
    return geom


def as_geometry(geom: BaseGeometry | str | None, what: str) -> BaseGeometry | None:
    """A shapely geometry from a geometry or WKT string (None stays None)."""
    if geom is None or isinstance(geom, BaseGeometry):
        return geom
    if isinstance(geom, str):
        return parse_wkt(geom, what)
    raise BadInput(f"{what} must be a shapely geometry or a WKT string, not {type(geom).__name__}")


# --- the world-to-pixel transform ----------------------------------------------------------------

SINGULAR_RTOL = 1e-12  # |a e - b d| at most this times the map's squared scale: no inverse, a singular map


@dataclass(frozen=True)
class WorldToPixel:
    """An affine map from world coordinates (m, y up) to a video's pixels (x right, y down).

    Attributes:
        matrix: (a, b, d, e, xoff, yoff), shapely's affine_transform order:
            x_px = a x + b y + xoff, y_px = d x + e y + yoff.
    """

    matrix: tuple[float, float, float, float, float, float]

    @classmethod
    def top_down(cls, px_per_m: float, origin: tuple[float, float]) -> WorldToPixel:
        """A top-down camera: world point `origin` = (x_left, y_top) at the image's top-left corner.

        x_px = (x - x_left) s, y_px = (y_top - y) s with s = px_per_m.
        """
        s = float(px_per_m)
        return cls((s, 0.0, 0.0, -s, -float(origin[0]) * s, float(origin[1]) * s))

    @property
    def px_per_m(self) -> float:
        """Scale (px per metre): the square root of the map's area factor."""
        a, b, d, e = self.matrix[:4]
        return math.sqrt(abs(a * e - b * d))

    def apply(self, geom: BaseGeometry) -> BaseGeometry:
        """A shapely geometry in pixels."""
        return affinity.affine_transform(geom, list(self.matrix))

    def apply_xy(self, xy: np.ndarray) -> np.ndarray:
        """[..., 2] world -> [..., 2] px."""
        a, b, d, e, xo, yo = self.matrix
        xy = np.asarray(xy, dtype=np.float64)
        return np.stack((a * xy[..., 0] + b * xy[..., 1] + xo, d * xy[..., 0] + e * xy[..., 1] + yo), axis=-1)

    def to_attr(self) -> list[float]:
        """The six numbers stored as the `world_to_px` attribute of flow.h5 / fields.nc."""
        return [float(v) for v in self.matrix]

    @classmethod
    def from_attr(cls, value: Any, *, where: str) -> WorldToPixel:
        try:
            vals = np.asarray(value, dtype=np.float64).ravel()
        except (TypeError, ValueError):  # a string or a ragged list: numpy's 'could not convert', exit 1
            vals = np.empty(0)
        if vals.size != 6 or not np.isfinite(vals).all():
            raise BadInput(f"{where}: world_to_px = {value!r} is not six finite numbers",
                           "re-create the file (crowdflow synth / extract / grid --force)")
        a, b, d, e = vals[:4]
        if not abs(a * e - b * d) > SINGULAR_RTOL * (a * a + b * b + d * d + e * e):
            raise BadInput(f"{where}: world_to_px = {vals.tolist()} is singular (a e - b d = {a * e - b * d:g}): "
                           "it maps the ground onto a line or a point, not onto the video",
                           "fit it from four or more non-collinear point pairs (metres -> video px), or let "
                           "`crowdflow datasets add --px-per-m` write a top-down one")
        return cls(tuple(float(v) for v in vals))


def transform_path(video) -> Path:
    """The file beside a video holding its world-to-pixel transform (synth writes it; a user may)."""
    video = Path(video)
    return video.with_name(video.stem + N.WORLD_TO_PX_SUFFIX)


def write_transform(video, t: WorldToPixel) -> Path:
    path = transform_path(video)
    path.write_text(json.dumps({N.ATTR_WORLD_TO_PX: t.to_attr()}) + "\n")
    return path


def read_transform(path) -> WorldToPixel:
    """The transform of a `*.world_to_px.json` file."""
    path = Path(path)
    fix = 'write {"world_to_px": [a, b, d, e, xoff, yoff]} or remove the file'
    try:
        doc = json.loads(path.read_text())
    except IsADirectoryError:
        raise BadInput(f"{path} is a folder, where the video's world_to_px transform goes", fix) from None
    except (OSError, ValueError) as exc:
        raise BadInput(f"{path} holds no world_to_px transform ({exc})", fix) from None
    if not isinstance(doc, dict) or N.ATTR_WORLD_TO_PX not in doc:
        raise BadInput(f"{path} holds no world_to_px transform (no \"{N.ATTR_WORLD_TO_PX}\" key in a JSON object)", fix)
    value = doc[N.ATTR_WORLD_TO_PX]
    return WorldToPixel.from_attr(value, where=str(path))


# --- the scene geometry ----------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class Exit:
    """An exit: people whose cell lies in `area` leave.

    Attributes:
        name: shown in the people-out table.
        area: polygon.
        door: the opening's centre line (for what-if widths), or None.
        depth: depth of the opening across the door line (space units).
    """

    name: str
    area: BaseGeometry
    door: BaseGeometry | None = None
    depth: float = 1.0

    @property
    def width(self) -> float | None:
        return None if self.door is None else float(self.door.length)

    def mapped(self, fn: Callable[[BaseGeometry], BaseGeometry], scale: float = 1.0) -> Exit:
        return Exit(name=self.name, area=fn(self.area), door=None if self.door is None else fn(self.door),
                    depth=self.depth * scale)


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
class SceneGeometry:
    """The static scene: walkable area, obstacles, exits, goals, entrances and body forces.

    Attributes:
        walkable: walkable area as given (its holes are obstacles too).
        obstacles: further polygons removed from it (see `walkable_area`).
        exits, entrances: see the classes.
        goals: polygons people head for; empty = the exits' areas (`goal_areas`).
        body_forces: body-force terms (`goal`, `centripetal`).
        centre: (x, y) of the centripetal force, or None.
        name: where it came from (a dataset or scene name), for messages.
    """

    walkable: BaseGeometry
    obstacles: tuple[BaseGeometry, ...] = ()
    exits: tuple[Exit, ...] = ()
    goals: tuple[BaseGeometry, ...] = ()
    entrances: tuple[Entrance, ...] = ()
    body_forces: tuple[str, ...] = ()
    centre: tuple[float, float] | None = None
    name: str = ""

    def replace(self, **changes) -> SceneGeometry:
        return replace(self, **changes)

    def walkable_area(self, extra_obstacles: tuple[BaseGeometry, ...] = ()) -> BaseGeometry:
        """The walkable area minus every obstacle."""
        obst = list(self.obstacles) + list(extra_obstacles)
        return self.walkable.difference(shapely.union_all(obst)) if obst else self.walkable

    def goal_areas(self) -> tuple[BaseGeometry, ...]:
        return self.goals or tuple(e.area for e in self.exits)

    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the walkable area."""
        return tuple(float(v) for v in self.walkable.bounds)

    def mapped(self, fn: Callable[[BaseGeometry], BaseGeometry], *, scale: float = 1.0) -> SceneGeometry:
        """Every shape through fn (lengths such as exit depths times `scale`); the centre too."""
        centre = None
        if self.centre is not None:
            c = fn(shapely.Point(self.centre))
            centre = (float(c.x), float(c.y))
        return replace(self, walkable=fn(self.walkable), obstacles=tuple(fn(o) for o in self.obstacles),
                       exits=tuple(e.mapped(fn, scale) for e in self.exits), goals=tuple(fn(g) for g in self.goals),
                       entrances=tuple(replace(e, area=fn(e.area)) for e in self.entrances), centre=centre)

    def transformed(self, t: WorldToPixel) -> SceneGeometry:
        """The geometry in a video's pixels (exit depths scaled by px_per_m)."""
        return self.mapped(t.apply, scale=t.px_per_m)

    # --- WKT lines -------------------------------------------------------------------------------
    def to_text(self) -> str:
        """`name: WKT` lines (walkable, obstacles, exits), read back by `parse_lines`."""
        lines = ([f"walkable: {self.walkable.wkt}"] + [f"obstacle: {o.wkt}" for o in self.obstacles]
                 + [f"exit: {e.area.wkt}" for e in self.exits])
        return "\n".join(lines) + "\n"

    # --- dict of WKT (checkpoints) -----------------------------------------------------------------
    def to_dict(self) -> dict:
        return {"walkable": self.walkable.wkt, "obstacles": [o.wkt for o in self.obstacles],
                "exits": [{"name": e.name, "area": e.area.wkt, "door": None if e.door is None else e.door.wkt,
                           "depth": e.depth} for e in self.exits],
                "goals": [g.wkt for g in self.goals],
                "entrances": [{"name": e.name, "area": e.area.wkt, "rate": e.rate, "velocity": list(e.velocity),
                               "start": e.start, "stop": e.stop if math.isfinite(e.stop) else None}
                              for e in self.entrances],
                "body_forces": list(self.body_forces),
                "centre": None if self.centre is None else list(self.centre), "name": self.name}

    @classmethod
    def from_dict(cls, d: dict | None) -> SceneGeometry | None:
        """Read `to_dict`'s form; also the older form with exits as bare WKT and `dataset` for the name."""
        if not d:
            return None

        def exit_of(i: int, e) -> Exit:
            if isinstance(e, str):
                return Exit(name=f"exit{i}", area=shapely.from_wkt(e))
            return Exit(name=e["name"], area=shapely.from_wkt(e["area"]),
                        door=None if e.get("door") is None else shapely.from_wkt(e["door"]), depth=float(e["depth"]))

        return cls(walkable=shapely.from_wkt(d["walkable"]),
                   obstacles=tuple(shapely.from_wkt(o) for o in d.get("obstacles", ())),
                   exits=tuple(exit_of(i, e) for i, e in enumerate(d.get("exits", ()))),
                   goals=tuple(shapely.from_wkt(g) for g in d.get("goals", ())),
                   entrances=tuple(Entrance(name=e["name"], area=shapely.from_wkt(e["area"]), rate=float(e["rate"]),
                                            velocity=tuple(float(v) for v in e["velocity"]), start=float(e["start"]),
                                            stop=math.inf if e["stop"] is None else float(e["stop"]))
                                   for e in d.get("entrances", ())),
                   body_forces=tuple(d.get("body_forces", ())),
                   centre=None if d.get("centre") is None else tuple(float(c) for c in d["centre"]),
                   name=d.get("name", d.get("dataset", "")))

    # --- TOML ------------------------------------------------------------------------------------
    def to_toml(self) -> str:
        """The `[geometry]` table of a scene file (read back by `from_table`)."""
        def q(g) -> str:
            return '"' + g.wkt + '"'
        out = ["[geometry]", f"walkable = {q(self.walkable)}"]
        if self.obstacles:
            out.append(f"obstacles = [{', '.join(q(o) for o in self.obstacles)}]")
        if self.goals:
            out.append(f"goals = [{', '.join(q(g) for g in self.goals)}]")
        for e in self.exits:
            out += ["", "[[geometry.exits]]", f'name = "{e.name}"', f"area = {q(e.area)}", f"depth = {e.depth!r}"]
            if e.door is not None:
                out.append(f"door = {q(e.door)}")
        for e in self.entrances:
            out += ["", "[[geometry.entrances]]", f'name = "{e.name}"', f"area = {q(e.area)}", f"rate = {e.rate!r}",
                    f"velocity = [{e.velocity[0]!r}, {e.velocity[1]!r}]", f"start = {e.start!r}"]
            if math.isfinite(e.stop):
                out.append(f"stop = {e.stop!r}")
        return "\n".join(out) + "\n"

    @classmethod
    def from_table(cls, geo: Any, *, reader: TableReader | None = None, **rest) -> SceneGeometry:
        """The geometry of a scene file's `[geometry]` table (rest: body_forces, centre, name)."""
        r = reader or TableReader("geometry")
        r.keys(geo, GEOMETRY_KEYS, "geometry")
        if "walkable" not in geo:
            raise r.fail("geometry has no walkable area", 'add walkable = "POLYGON ((...))" under [geometry]')
        exits = []
        for i, t in enumerate(r.table_list(geo.get("exits", []), "geometry.exits")):
            where = f"geometry.exits[{i}]"
            r.keys(t, EXIT_KEYS, where)
            if "area" not in t:
                raise r.fail(f"{where} has no area", 'add area = "POLYGON ((...))"')
            door = r.geometry(t["door"], f"{where}.door", kinds=("LineString",)) if "door" in t else None
            exits.append(Exit(name=str(t.get("name", f"exit{i}")), area=r.geometry(t["area"], f"{where}.area"),
                              door=door, depth=r.number(t, "depth", where, default=1.0, positive=True)))
        entrances = []
        for i, t in enumerate(r.table_list(geo.get("entrances", []), "geometry.entrances")):
            where = f"geometry.entrances[{i}]"
            r.keys(t, ENTRANCE_KEYS, where)
            if "area" not in t or "rate" not in t:
                raise r.fail(f"{where} needs an area and a rate",
                             'add area = "POLYGON ((...))" and rate = persons per s')
            entrances.append(Entrance(name=str(t.get("name", f"entrance{i}")),
                                      area=r.geometry(t["area"], f"{where}.area"),
                                      rate=r.number(t, "rate", where, positive=True),
                                      velocity=r.velocity(t, "velocity", where),
                                      start=r.number(t, "start", where, default=0.0, minimum=0.0),
                                      stop=r.number(t, "stop", where, default=math.inf)))
        walkable = r.geometry(geo["walkable"], "geometry.walkable")
        obstacles = r.geometry_list(geo.get("obstacles", []), "geometry.obstacles")
        floor = walkable.difference(shapely.union_all(obstacles)) if obstacles else walkable
        for i, e in enumerate(exits):  # a door off the floor plan was accepted and reported with a made-up width
            if e.door is not None:
                check_door(e.door, floor, where=f"geometry.exits[{i}].door", fail=r.fail)
        return cls(walkable=walkable, obstacles=obstacles,
                   goals=r.geometry_list(geo.get("goals", []), "geometry.goals"),
                   exits=tuple(exits), entrances=tuple(entrances), **rest)


DOOR_END_TOLERANCE = 0.1  # of the door's length (at least DOOR_END_MIN_M): how far its ends may lie from a wall
DOOR_END_MIN_M = 0.1


def check_door(door: BaseGeometry, floor: BaseGeometry, *, where: str, fail) -> None:
    """BadInput where an exit's door line spans no opening: a point (its width was reported as 0 m), off the
    walkable area, or with an end far from a wall (a door drawn in the room moved the resized exit off the floor,
    and nobody could leave)."""
    fix = "draw the door from wall to wall across the exit's opening, on the walkable area"
    if door.length <= 0:
        raise fail(f"{where} has no length (its two points coincide)", fix)
    if not door.intersects(floor):
        raise fail(f"{where} lies outside the walkable area", fix)
    walls = floor.boundary
    ends = [shapely.Point(door.coords[0]), shapely.Point(door.coords[-1])]
    off = [p.distance(walls) for p in ends]
    if max(off) > max(DOOR_END_TOLERANCE * door.length, DOOR_END_MIN_M):
        raise fail(f"{where} spans no opening: its ends lie {off[0]:.3g} m and {off[1]:.3g} m from the nearest wall",
                   fix)


_AREA_EXAMPLE = {"exit": ", the area people leave through", "obstacle": " (a pillar: a small square around it)"}


def parse_lines(text: str, *, source: str = "geometry") -> SceneGeometry:
    """`name: WKT` lines (or one bare WKT polygon) -> SceneGeometry (walkable = union minus obstacles). A `#` starts
    a comment, on a line of its own or after a shape (no WKT holds one)."""
    shapes: dict[str, list] = {k: [] for k in LINE_KINDS}
    lines = [ln.split("#", 1)[0].strip() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln]
    if len(lines) == 1 and ":" not in lines[0]:
        lines = [f"walkable: {lines[0]}"]
    for ln in lines:
        kind, _, body = ln.partition(":")
        kind = kind.strip().lower()
        if kind not in LINE_KINDS:
            if kind.split("(")[0].strip().upper() in WKT_WORDS:  # several bare WKT lines: which is the walkable?
                raise BadInput(f"{source}: the line '{ln[:40]}' is a WKT shape without a name",
                               f"begin each line with its kind, e.g. `walkable: {ln[:24]}...` "
                               f"({', '.join(LINE_KINDS)})")
            raise BadInput(f"{source}: unknown shape '{kind}'", f"use one of {', '.join(LINE_KINDS)}")
        shape = parse_wkt(body.strip(), f"{source}: '{kind}'")
        if shape.geom_type not in AREA_KINDS:  # an exit LINESTRING crashed synth's rasteriser, and leaves no one
            raise BadInput(f"{source}: '{kind}' is a {shape.geom_type}; each line of a geometry file is an area",
                           f"draw the {kind} as a POLYGON ((...)){_AREA_EXAMPLE.get(kind, '')}")
        check_extent(shape, f"{source}: '{kind}'")
        shapes[kind].append(shape)
    if not shapes["walkable"]:
        raise BadInput(f"{source} has no walkable area", "add a line `walkable: POLYGON ((...))`")
    walkable = floor = shapely.union_all(shapes["walkable"])
    # an obstacle elsewhere (another place, other units) was dropped without a word
    _check_on(floor, shapes["obstacle"], "obstacle", source, "or delete the line")
    for ob in shapes["obstacle"]:
        walkable = walkable.difference(ob)
    if walkable.is_empty or walkable.area <= 0:
        raise BadInput(f"{source}: the walkable area is empty", "check the polygons")
    # the goal force pulled everyone towards an exit elsewhere, across the walls
    _check_on(walkable, shapes["exit"], "exit", source, "an exit is a part of the walkable area")
    return SceneGeometry(walkable=walkable, exits=tuple(Exit(name=f"exit{i}", area=e)
                                                        for i, e in enumerate(shapes["exit"])))


def _check_on(area: BaseGeometry, shapes: list, kind: str, source: str, also: str) -> None:
    """BadInput naming the first of a WKT file's shapes of `kind` that does not touch `area` (the walkable area)."""
    for k, shape in enumerate(shapes):
        if not shape.intersects(area):
            bounds = "(" + ", ".join(f"{v:.4g}" for v in area.bounds) + ")"
            raise BadInput(f"{source}: {kind} {k + 1} lies outside the walkable area {bounds}",
                           f"fix its coordinates (the walkable area's units), {also}")


MAX_PERSON_SPEED = 12.0  # m s-1: a sprinter's top speed; a spawn's or an entrance's people start slower
MAX_COORDINATE = 1e9  # m: far beyond any survey grid (UTM northings reach 1e7); 1e308 overflowed shapely's areas


def check_extent(shape: BaseGeometry, where: str) -> None:
    """BadInput for coordinates that are not finite or beyond MAX_COORDINATE metres."""
    bounds = np.asarray(shape.bounds, dtype=float)
    if not np.isfinite(bounds).all() or np.abs(bounds).max() > MAX_COORDINATE:
        raise BadInput(f"{where} has coordinates up to {np.abs(bounds).max():g}: not metres of a scene",
                       f"write its coordinates in metres (within {MAX_COORDINATE:g})")


def read_lines(path) -> SceneGeometry:
    """A WKT-lines geometry file."""
    path = require_file(path, "geometry file", "check the path")
    return parse_lines(read_text(path, what="a text file of WKT lines"), source=str(path))


def read_text(path: Path, *, what: str) -> str:
    """A scene or geometry file's text (UTF-8); a binary file or an unreadable one is a BadInput naming it."""
    try:
        return Path(path).read_text(encoding="utf-8-sig")  # a byte-order mark (Windows editors) is no shape name
    except UnicodeDecodeError:
        raise BadInput(f"{path} is not {what} (it holds bytes that are not UTF-8 text)",
                       "pass the scene as `name: WKT` lines in a text file") from None
    except OSError as exc:
        raise BadInput(f"cannot read {path} ({exc.strerror})", "check the path and its permissions") from None


# --- checked reading of TOML tables ----------------------------------------------------------------

class TableReader:
    """Checks the tables of one TOML file, naming the file and the key in every error."""

    def __init__(self, label: str) -> None:
        self.label = label

    def fail(self, message: str, hint: str) -> BadInput:
        return BadInput(f"{self.label}: {message}", hint)

    def keys(self, table: Any, valid: set[str], where: str) -> dict:
        if not isinstance(table, dict):
            raise self.fail(f"{where} must be a table", f"write it as [{where}] with keys {', '.join(sorted(valid))}")
        unknown = sorted(set(table) - valid)
        if unknown:
            raise self.fail(f"unknown key{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))} in {where}",
                            f"valid keys: {', '.join(sorted(valid))}")
        return table

    def number(self, table: dict, key: str, where: str, *, default=None, positive: bool = False,
               minimum: float | None = None, whole: bool = False) -> float | None:
        if key not in table:
            return default
        val = table[key]
        if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(float(val)):
            raise self.fail(f"{where}.{key} = {val!r} is not a number", f"write {key} as a number")
        if whole and float(val) != int(val):
            raise self.fail(f"{where}.{key} = {val!r} is not a whole number",
                            f"write {key} as a count, e.g. {int(val)}")
        if positive and not float(val) > 0:
            raise self.fail(f"{where}.{key} = {val} must be > 0", f"give a positive {key}")
        if minimum is not None and float(val) < minimum:
            raise self.fail(f"{where}.{key} = {val} must be >= {minimum:g}", f"give {key} >= {minimum:g}")
        return float(val)

    def geometry(self, value: Any, where: str, *, kinds: tuple[str, ...] = AREA_KINDS) -> BaseGeometry:
        return parse_wkt(value, where, kinds=kinds, fail=self.fail)

    def vector(self, table: dict, key: str, where: str) -> tuple[float, float]:
        val = table.get(key, [0.0, 0.0])
        if (not isinstance(val, list) or len(val) != 2
                or not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in val)):
            raise self.fail(f"{where}.{key} = {val!r} is not a pair of numbers", f"write {key} = [x, y]")
        if not all(math.isfinite(float(c)) for c in val):
            raise self.fail(f"{where}.{key} = {val!r} is not a pair of finite numbers", f"write {key} = [x, y]")
        return float(val[0]), float(val[1])

    def velocity(self, table: dict, key: str, where: str) -> tuple[float, float]:
        """A person's velocity (m s-1): a pair of numbers no faster than MAX_PERSON_SPEED (1e30 stopped the run
        only at its first step, with a message on the stable step that named no spawn)."""
        vx, vy = self.vector(table, key, where)
        if math.hypot(vx, vy) > MAX_PERSON_SPEED:
            raise self.fail(f"{where}.{key} = [{vx:g}, {vy:g}] m/s is faster than anyone walks or runs "
                            f"(at most {MAX_PERSON_SPEED:g} m/s)", f"give {key} in m/s, e.g. [1.3, 0]")
        return vx, vy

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


def own_px_per_m(attrs) -> tuple[float | None, str]:
    """The pixel scale (px per metre) a fields file carries and where it came from: its `px_per_m`, else the
    scale of its `world_to_px`; (None, "") where it has neither (or a broken one)."""
    ppm, source = attrs.get(N.ATTR_PX_PER_M), f"the fields' {N.ATTR_PX_PER_M}"
    if not ppm and N.ATTR_WORLD_TO_PX in attrs:
        m = np.asarray(attrs[N.ATTR_WORLD_TO_PX], dtype=float).ravel()
        if m.size == 6:
            ppm, source = WorldToPixel(tuple(m)).px_per_m, f"the fields' {N.ATTR_WORLD_TO_PX}"
    if not ppm or not math.isfinite(float(ppm)) or float(ppm) <= 0:
        return None, ""
    return float(ppm), source


PIXEL_SCENE_RANGE = (0.5, 2.0)  # a placed scene spanning this many times px_per_m views across looks written in px
PIXEL_SCENE_MIN_SCALE = 10.0  # px per m: below, a plan a few views across would fall in that range


def check_not_in_pixels(walk, view, px_per_m: float | None, *, what: str, view_name: str,
                        extent: tuple[float, float] | None = None) -> None:
    """BadInput where a scene read as metres looks written in pixels (walls traced on a video frame): placed, its
    walkable area holds the whole view (`view`, a shapely box in the same units) with no wall in it, and spans
    about `px_per_m` times the frame (`extent` (w, h) in those units, default the view's) along both axes
    (PIXEL_SCENE_RANGE): a scene in px is scaled along both. Such a scene passed every overlap check, and its far
    exits drove the goal force (eval Errvel 13.9 against 3.68 with the scene in metres). Nothing to tell without a
    scale, or at a wide camera's few px per m (PIXEL_SCENE_MIN_SCALE)."""
    if px_per_m is None or not px_per_m >= PIXEL_SCENE_MIN_SCALE or view.area <= 0 or not walk.contains(view):
        return
    (sx0, sy0, sx1, sy1), (vx0, vy0, vx1, vy1) = walk.bounds, view.bounds
    w, h = extent if extent is not None else (vx1 - vx0, vy1 - vy0)
    ratio = min((sx1 - sx0) / max(w, vx1 - vx0), (sy1 - sy0) / max(h, vy1 - vy0))
    lo, hi = PIXEL_SCENE_RANGE
    if lo * px_per_m <= ratio <= hi * px_per_m:
        raise BadInput(f"{what} spans {ratio:.3g} times {view_name} across, with none of its walls in it, about the "
                       f"{px_per_m:g} px per m of the video: its coordinates look like pixels",
                       f"write the scene in metres (its coordinates / {px_per_m:g}); a plan far larger than the view: "
                       "crop it to the camera's surroundings")


def own_metres_per_unit(attrs) -> float | None:
    """Metres per space unit of a fields file from its own attributes: 1 in metres, 1 / `own_px_per_m` in px."""
    if str(attrs.get(N.ATTR_SPACE_UNITS, "px")) == "m":
        return 1.0
    ppm, _ = own_px_per_m(attrs)
    return None if ppm is None else 1.0 / ppm
