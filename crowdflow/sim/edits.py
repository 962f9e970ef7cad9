"""What-if edits of a scene's geometry: a wider (or narrower) exit, an added obstacle.

Exit width: an exit with a `door` (the opening's centre line) and a `depth` is resized about the
door's centre along the door line. The opening is the rectangle door x depth; the new walkable
area is (walkable + new opening) - (old opening - new opening), so walls move to the new
edges, and the exit's area is stretched along the door line by new / old width.
"""

from __future__ import annotations

import math

import numpy as np
from shapely import affinity
from shapely.geometry import Polygon
from shapely.geometry.base import BaseGeometry

from crowdflow.errors import BadInput
from crowdflow.io.geometry import Exit, parse_wkt
from crowdflow.sim.scene_file import SceneConfig


def opening(door: BaseGeometry, width: float, depth: float) -> Polygon:
    """The rectangle of an opening: `width` along the door line, `depth` across it, centred on it."""
    (x0, y0), (x1, y1) = np.asarray(door.coords)[[0, -1]]
    c = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
    u = np.array([x1 - x0, y1 - y0]) / math.hypot(x1 - x0, y1 - y0)
    n = np.array([-u[1], u[0]])
    hw, hd = width / 2, depth / 2
    corners = [c + su * hw * u + sn * hd * n for su, sn in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    return Polygon(corners)


def stretch_along(geom: BaseGeometry, door: BaseGeometry, factor: float) -> BaseGeometry:
    """Scale a geometry by `factor` along the door line, about the door's centre."""
    (x0, y0), (x1, y1) = np.asarray(door.coords)[[0, -1]]
    angle = math.degrees(math.atan2(y1 - y0, x1 - x0))
    c = ((x0 + x1) / 2, (y0 + y1) / 2)
    g = affinity.rotate(geom, -angle, origin=c)
    g = affinity.scale(g, xfact=factor, yfact=1.0, origin=c)
    return affinity.rotate(g, angle, origin=c)


def resize_exit(ex: Exit, walkable: BaseGeometry, width: float) -> tuple[Exit, BaseGeometry]:
    """The exit at `width` (m) and the walkable area with its opening resized."""
    old = ex.width
    old_open = opening(ex.door, old, ex.depth)
    new_open = opening(ex.door, width, ex.depth)
    walk = walkable.union(new_open).difference(old_open.difference(new_open))
    door = stretch_along(ex.door, ex.door, width / old)
    area = stretch_along(ex.area, ex.door, width / old)
    return Exit(name=ex.name, area=area, door=door, depth=ex.depth), walk


def with_exit_width(cfg: SceneConfig, width: float, *, name: str | None = None) -> SceneConfig:
    """The scene with its exit (the named one, or every exit with a door) `width` metres wide."""
    if not (width > 0 and math.isfinite(width)):
        raise BadInput(f"--exit-width {width} must be a positive width in metres", "e.g. --exit-width 2m")
    geo = cfg.geometry
    check_exit_name(cfg, name)
    doors = [e for e in geo.exits if e.door is not None and (name is None or e.name == name)]
    if not doors:
        names = ", ".join(e.name for e in geo.exits if e.door is not None) or "none"
        what = f"no exit named '{name}' with a door" if name else "no exit with a door line"
        raise BadInput(f"scene {cfg.name} has {what} to resize (exits with doors: {names})",
                       "add door = \"LINESTRING (...)\" and depth to the exit in the scene file")
    for e in doors:
        span = _wall_span(geo.walkable, e.door)
        if width > span + 1e-9:
            raise BadInput(f"--exit-width {width:g} m is wider than the {span:.3g} m wall of exit {e.name}",
                           f"give a width up to {span:.3g} m")
    walk, exits = geo.walkable, []
    for e in geo.exits:
        if e in doors:
            e, walk = resize_exit(e, walk, width)
        exits.append(e)
    if walk.geom_type != "Polygon":
        walk = max(getattr(walk, "geoms", [walk]), key=lambda g: g.area)
    return cfg.with_geometry(walkable=walk, exits=tuple(exits))


def unchanged_width(cfg: SceneConfig, width: float, *, name: str | None = None) -> str | None:
    """A line to say where --exit-width is the width every exit it resizes has already (the run is the unedited
    scene's, which a sweep of widths may mean); else None."""
    doors = [e for e in cfg.geometry.exits if e.door is not None and (name is None or e.name == name)]
    if doors and all(math.isclose(width, e.width, rel_tol=1e-9, abs_tol=1e-9) for e in doors):
        said = ", ".join(f"{e.name} {e.width:g} m" for e in doors)
        return f"--exit-width {width:g} m is the width the exit has already ({said}): the run is the unedited scene's"
    return None


def check_exit_name(cfg: SceneConfig, name: str | None) -> None:
    """BadInput where `--exit NAME` names no exit of the scene (None: every exit, nothing to check)."""
    names = [e.name for e in cfg.geometry.exits]
    if name is not None and name not in names:
        listed = ", ".join(repr(n) for n in names) or "none"
        raise BadInput(f"--exit '{name}': scene {cfg.name} has no exit of that name (its exits: {listed})",
                       "pass one of its exit names, or leave --exit out to resize every exit with a door")


DEFAULT_PILLAR_RADIUS = 0.5  # m: a point obstacle's radius where --radius is not given


def point_obstacles(wkts: list[str] | tuple[str, ...] | None, radius: float | None) -> tuple[tuple[str, float], ...]:
    """(WKT, radius m) of each `--add-obstacle`; `--radius` is checked, and refused where no obstacle is a point
    (it sized none, and keyed a run of its own)."""
    if radius is not None:
        if not (math.isfinite(radius) and radius > 0):
            raise BadInput(f"--radius {radius:g} must be a positive length in metres", "e.g. --radius 0.5")
        if not wkts:
            raise BadInput("--radius sizes the pillars of --add-obstacle \"POINT (x y)\", and no obstacle is added",
                           "add --add-obstacle \"POINT (x y)\", or leave --radius out")
        if not any(parse_wkt(w, "--add-obstacle").geom_type == "Point" for w in wkts):  # a polygon keeps its shape
            raise BadInput("--radius sizes the pillars of --add-obstacle \"POINT (x y)\", and every obstacle added is "
                           "a polygon", "leave --radius out, or add a POINT obstacle")
    r = DEFAULT_PILLAR_RADIUS if radius is None else float(radius)
    return tuple((str(w), r) for w in (wkts or ()))


def _wall_span(walkable: BaseGeometry, door: BaseGeometry) -> float:
    """The walkable area's extent (m) along the door line's direction: the widest a door can be."""
    xy = np.asarray(door.coords, dtype=float)
    d = xy[-1] - xy[0]
    d = d / max(float(np.hypot(*d)), 1e-12)
    pts = np.asarray(walkable.envelope.exterior.coords if walkable.geom_type != "Polygon"
                     else walkable.exterior.coords, dtype=float)
    proj = pts @ d
    return float(proj.max() - proj.min())


def parse_length(text: str | float) -> float:
    """`2m`, `2 m`, `2.5`, `50cm` -> metres."""
    if isinstance(text, (int, float)):
        return float(text)
    s = str(text).strip().lower().replace(" ", "")
    scale = 1.0
    if s.endswith("cm"):
        s, scale = s[:-2], 0.01
    elif s.endswith("m"):
        s = s[:-1]
    try:
        return float(s) * scale
    except ValueError:
        raise BadInput(f"'{text}' is not a length", "write it as 2m, 1.5 or 80cm") from None


def with_obstacle(cfg: SceneConfig, geom: BaseGeometry | str, *, radius: float = 0.5) -> SceneConfig:
    """The scene with one more obstacle: a polygon, or a point (a pillar) of `radius` metres."""
    g = parse_wkt(geom, "--add-obstacle") if isinstance(geom, str) else geom
    walk = cfg.geometry.walkable_area()
    if g.geom_type == "Point":
        if not (radius > 0 and math.isfinite(radius)):
            raise BadInput(f"--radius {radius} must be a positive length in metres", "e.g. --radius 0.5")
        x0, y0, x1, y1 = walk.bounds
        span = math.hypot(x1 - x0, y1 - y0)
        if radius > span:  # 1e308 leaked shapely's buffer warnings before the line
            raise BadInput(f"--radius {radius:g} m is wider than scene {cfg.name} ({span:.3g} m corner to corner)",
                           "give the pillar's radius in metres, e.g. --radius 0.5")
        g = g.buffer(radius)
    if g.geom_type not in ("Polygon", "MultiPolygon") or g.area <= 0:
        raise BadInput(f"--add-obstacle must be a POINT or a POLYGON, not a {g.geom_type}",
                       'write it as "POINT (x y)" with --radius, or "POLYGON ((...))"')
    if g.intersection(walk).area <= 0:  # the bounds alone read as if a point inside them were outside; and one
        # that only shares the outer wall's edge (or touches it) took no floor: the run was the unedited one
        raise BadInput(f"the obstacle at {g.centroid.x:.3g}, {g.centroid.y:.3g} touches none of the walkable area "
                       f"(its floor lies within x {walk.bounds[0]:.3g} to {walk.bounds[2]:.3g}, y {walk.bounds[1]:.3g}"
                       f" to {walk.bounds[3]:.3g}, walls and holes excluded)", "place it on the scene's floor")
    if walk.difference(g).is_empty:
        raise BadInput("the obstacle covers the whole walkable area", "make it smaller")
    return cfg.with_geometry(obstacles=cfg.geometry.obstacles + (g,))
