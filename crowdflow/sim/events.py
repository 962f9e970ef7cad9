"""Timed events of a what-if run: obstacles added or removed, a repulsive point, an attraction.

- `add-obstacle` / `remove-obstacle` at `time`: the scene is rasterised again (walls, normals),
  people inside a new obstacle are pushed out by the wall projection of the next step.
- `repel` from `time` (an explosion, a fire): everyone within `radius` of `at` accelerates away
  from it, a = strength (1 - d / radius) (m s-2), until `until`.
- `attract` from `time` (an evacuation call): everyone (within `radius`, default everywhere)
  relaxes towards walking at `speed` towards `at`, a = strength (speed e - v) / 1 s.

On the command line: `--event "repel@5 POINT (3 4) radius=1.5 strength=4"`, i.e.
`KIND@TIME WKT [key=value ...]`. The accelerations of the active events are applied to the
particles' velocities before each frame's steps (operator splitting of an external body force).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import torch
from shapely.geometry.base import BaseGeometry

from crowdflow.durations import parse_duration
from crowdflow.errors import BadInput
from crowdflow.io.geometry import parse_wkt

KINDS = ("add-obstacle", "remove-obstacle", "repel", "attract")
EVENT_KEYS = {"time", "kind", "at", "radius", "strength", "speed", "until"}
# the options each kind reads (an obstacle is added or removed once and stays so; speed is attract's)
KIND_KEYS = {"add-obstacle": {"radius"}, "remove-obstacle": {"radius"}, "repel": {"radius", "strength", "until"},
             "attract": {"radius", "strength", "speed", "until"}}


@dataclass(frozen=True, kw_only=True)
class Event:
    """One timed event.

    Attributes:
        time: s, when it starts; until: s, when it stops (repel / attract; inf = never).
        kind: one of KINDS.
        at: geometry (a point, or a polygon for an obstacle); an obstacle point is buffered by radius.
        radius: m (obstacle radius, or the reach of repel / attract; inf = everywhere).
        strength: m s-2 (repel) or 1 (attract: fraction of the gap to the wanted velocity per second).
        speed: m s-1 wanted by attract.
    """

    time: float
    kind: str
    at: BaseGeometry
    radius: float = 0.5
    strength: float = 3.0
    speed: float = 1.5
    until: float = math.inf

    @property
    def obstacle(self) -> BaseGeometry:
        """The obstacle polygon of an add / remove event."""
        return self.at.buffer(self.radius) if self.at.geom_type == "Point" else self.at

    @property
    def is_force(self) -> bool:
        return self.kind in ("repel", "attract")

    def active(self, t: float) -> bool:
        return self.time <= t < self.until


MAX_PUSH = 1e3  # m s-2 (a repel's strength) or m s-1 (attract's speed): beyond it no crowd, only overflow


def _check(ev: Event, fail) -> Event:
    if ev.kind not in KINDS:
        raise fail(f"unknown event kind '{ev.kind}'", f"valid kinds: {', '.join(KINDS)}")
    if ev.time < 0 or not math.isfinite(ev.time):
        raise fail(f"event time {ev.time} must be >= 0", "give the time in seconds from the start")
    if not ev.radius > 0:
        raise fail(f"event radius {ev.radius} must be > 0", "give radius in metres")
    if ev.is_force and ev.at.geom_type != "Point":
        raise fail(f"a {ev.kind} event acts from a point, not a {ev.at.geom_type}", 'give at = "POINT (x y)"')
    if ev.until <= ev.time:
        raise fail(f"event until={ev.until} is not after its time {ev.time}", "give until > time")
    for name in ("strength", "speed"):
        value = getattr(ev, name)
        if not (math.isfinite(value) and abs(value) <= MAX_PUSH):
            raise fail(f"{name}={value} is not a number of at most {MAX_PUSH:g}", f"e.g. {name}=3")
    if ev.is_force and not ev.strength > 0:  # a repel of -5 pulled, an attract of -1 drove people off their speed
        other = "an attract" if ev.kind == "repel" else "a repel"
        raise fail(f"a {ev.kind} event's strength={ev.strength:g} must be > 0",
                   f"e.g. strength=3; to move people the other way use {other} event")
    if ev.kind == "attract" and ev.speed < 0:
        raise fail(f"an attract event's speed={ev.speed:g} must be >= 0 (m s-1 towards its point)",
                   "e.g. speed=1.3; to send people away use a repel event")
    if ev.at.is_empty or not all(math.isfinite(c) for c in ev.at.bounds):
        raise fail(f"the event's place {ev.at.wkt} is not a finite point or shape", 'give at = "POINT (x y)" in metres')
    if ev.kind in ("add-obstacle", "remove-obstacle") and ev.at.geom_type not in ("Point", "Polygon", "MultiPolygon"):
        raise fail(f"an obstacle is a POINT (with a radius) or a POLYGON, not a {ev.at.geom_type}",
                   'give at = "POLYGON ((...))" or "POINT (x y)" with radius')
    return ev


def event_from_table(t: dict, *, where: str, fail, valid: set[str] = EVENT_KEYS) -> Event:
    """An Event from a scene file's [[events]] table (`fail(message, hint)` makes the error)."""
    if not isinstance(t, dict):
        raise fail(f"{where} must be a table", "write it as [[events]]")
    unknown = sorted(set(t) - valid)
    if unknown:
        raise fail(f"unknown key {', '.join(map(repr, unknown))} in {where}", f"valid keys: {', '.join(sorted(valid))}")
    for key in ("time", "kind", "at"):
        if key not in t:
            raise fail(f"{where} has no {key}", "an event needs time, kind and at")
    kind = str(t["kind"])
    named = "" if where == "event" else f"{where}: "  # the command line's --event names itself
    article = "an" if kind[0:1] in "aeiou" else "a"
    unused = sorted(set(t) - {"time", "kind", "at"} - KIND_KEYS.get(kind, EVENT_KEYS))
    if unused:  # they were accepted and changed nothing (an obstacle's until= never removed it)
        uses = ", ".join(sorted(KIND_KEYS[kind]))
        hint = f"drop {', '.join(unused)}" + ("; to take the obstacle away, add a remove-obstacle event at that time"
                                                if kind == "add-obstacle" and "until" in unused else "")
        raise fail(f"{named}{article} {kind} event does not use {', '.join(unused)} (it takes {uses})", hint)
    at = parse_wkt(str(t["at"]), f"{where}.at", fail=fail)
    if "radius" in t and kind in ("add-obstacle", "remove-obstacle") and at.geom_type != "Point":
        # a polygon keeps its own shape: the radius changed nothing and keyed a run of its own
        raise fail(f"{named}{article} {kind} event of a {at.geom_type} does not use radius (it sizes a POINT "
                   "obstacle, a pillar)", "drop radius, or give a POINT")
    nums = {}
    for key in ("time", "radius", "strength", "speed", "until"):
        if key in t:
            val = t[key]
            if isinstance(val, bool) or not isinstance(val, (int, float)):
                raise fail(f"{where}.{key} = {val!r} is not a number", f"write {key} as a number")
            nums[key] = float(val)
    if "radius" not in nums and str(t["kind"]) in ("repel", "attract"):
        nums["radius"] = 1.5 if t["kind"] == "repel" else math.inf
    return _check(Event(kind=str(t["kind"]), at=at, **nums), lambda m, h: fail(f"{where}: {m}", h))


_CLI = re.compile(r"^\s*(?P<kind>[a-z-]+)\s*@\s*(?P<time>[0-9.eE+-]+\s*(?:ms|min|s)?)\s+(?P<rest>.+)$")
_BARE = re.compile(r"^\s*[a-z-]+\s*@\s*[0-9.eE+-]+\s*(?:ms|min|s)?\s*$")
_TIMES = ("until",)  # event options that are times: 10s, 500ms, 2min or seconds


def parse_event(text: str) -> Event:
    """An Event from `KIND@TIME WKT [key=value ...]`, e.g. `repel@5 POINT (3 4) radius=1.5 strength=4`."""
    hint = 'write --event "KIND@TIME WKT [radius=R strength=S speed=V until=T]", e.g. "repel@5 POINT (3 4) radius=1.5"'
    m = _CLI.match(text)
    if not m:
        bare = _BARE.match(text)
        if bare:  # KIND@TIME alone
            raise BadInput(f"the event '{text}' has no place: a WKT geometry must follow the time", hint)
        raise BadInput(f"cannot read the event '{text}'", hint)
    rest = m["rest"]
    close = rest.rfind(")")
    if close < 0:
        raise BadInput(f"the event '{text}' has no WKT geometry", hint)
    wkt, opts = rest[: close + 1], rest[close + 1:].split()
    table: dict = {"kind": m["kind"], "at": wkt}
    table["time"] = parse_duration(m["time"], what=f"the time of --event '{text}'", zero=True)
    try:
        for kv in opts:
            key, _, val = kv.partition("=")
            if key in table:  # radius=1 radius=2: the last won silently
                raise BadInput(f"--event '{text}' gives {key} twice", "give each key once")
            table[key] = (parse_duration(val, what=f"{key} of --event '{text}'", zero=True) if key in _TIMES
                          else float(val.rstrip("sm")))
    except ValueError:
        raise BadInput(f"the event '{text}' has a value that is not a number", hint) from None

    def fail(message: str, h: str) -> BadInput:
        return BadInput(f"--event '{text}': {message}", h)
    return event_from_table(table, where="event", fail=fail)


def event_acceleration(x: torch.Tensor, v: torch.Tensor, events: tuple[Event, ...], t: float) -> torch.Tensor | None:
    """[N, 2] acceleration (m s-2) of the repel / attract events active at time t, None when none is."""
    acc = None
    for ev in events:
        if not (ev.is_force and ev.active(t)):
            continue
        p = torch.tensor([ev.at.x, ev.at.y], dtype=x.dtype, device=x.device)
        away = x - p
        d = away.norm(dim=-1, keepdim=True)
        e = away / d.clamp_min(1e-6)
        if ev.kind == "repel":
            a = ev.strength * torch.clamp(1.0 - d / ev.radius, min=0.0) * e
        else:
            reach = (d <= ev.radius).to(x.dtype)
            a = reach * ev.strength * (-ev.speed * e - v)
        acc = a if acc is None else acc + a
    return acc
