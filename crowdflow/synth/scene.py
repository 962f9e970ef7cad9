"""Scene geometry for rendering: the walkable area (obstacles as holes) and the exits, as WKT.

A geometry file holds one `name: WKT` line per shape (`#` lines are comments):

    walkable: POLYGON ((...))
    obstacle: POLYGON ((...))      # optional, any number; cut out of the walkable area
    exit: POLYGON ((...))          # optional, any number

A file holding one bare WKT polygon is the walkable area alone (JuPedSim / PedPy convention).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from crowdflow.errors import BadInput

KINDS = ("walkable", "obstacle", "exit")


@dataclass(frozen=True)
class Geometry:
    """Walkable area and exits in metres (world coordinates, y up).

    Attributes:
        walkable: shapely Polygon / MultiPolygon with obstacles as holes.
        exits: shapely polygons where people leave.
    """

    walkable: object
    exits: tuple = field(default_factory=tuple)

    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) in metres."""
        return tuple(float(v) for v in self.walkable.bounds)

    def to_text(self) -> str:
        lines = [f"walkable: {self.walkable.wkt}"] + [f"exit: {e.wkt}" for e in self.exits]
        return "\n".join(lines) + "\n"


def parse_geometry(text: str, *, source: str = "geometry") -> Geometry:
    """Parse `name: WKT` lines (or one bare WKT polygon) into a Geometry."""
    import shapely
    from shapely import wkt

    shapes: dict[str, list] = {k: [] for k in KINDS}
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.strip().startswith("#")]
    if len(lines) == 1 and ":" not in lines[0]:
        lines = [f"walkable: {lines[0]}"]
    for ln in lines:
        kind, _, body = ln.partition(":")
        kind = kind.strip().lower()
        if kind not in KINDS:
            raise BadInput(f"{source}: unknown shape '{kind}'", f"use one of {', '.join(KINDS)}")
        try:
            shapes[kind].append(wkt.loads(body.strip()))
        except Exception as exc:  # shapely raises GEOSException / WKTReadingError
            raise BadInput(f"{source}: '{kind}' is not valid WKT ({exc})", "write a POLYGON ((x y, ...))") from exc
    if not shapes["walkable"]:
        raise BadInput(f"{source} has no walkable area", "add a line `walkable: POLYGON ((...))`")
    walkable = shapely.union_all(shapes["walkable"])
    for ob in shapes["obstacle"]:
        walkable = walkable.difference(ob)
    if walkable.is_empty or walkable.area <= 0:
        raise BadInput(f"{source}: the walkable area is empty", "check the polygons")
    return Geometry(walkable=walkable, exits=tuple(shapes["exit"]))


def read_geometry(path: Path) -> Geometry:
    path = Path(path)
    if not path.is_file():
        raise BadInput(f"geometry file not found: {path}", "check the path")
    return parse_geometry(path.read_text(), source=str(path))
