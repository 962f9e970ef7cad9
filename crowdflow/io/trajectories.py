"""Head trajectories: read the Juelich / PeTrack text format and JuPedSim sqlite, write the text.

A `Trajectories` holds one row per (person, frame), sorted by (id, frame): ids, frames, positions
and velocities as flat arrays. Velocities are PedPy's: central differences over +-`frame_step`
frames, the window shrinking near the ends of a trajectory (PedPy's `BORDER_ADAPTIVE`), one-sided
on a trajectory's first and last frame so that every row has one.

Text format (PeTrack, the Juelich experiments, PedPy's demo data): columns `id frame x y [z]`,
`#` comment lines; a `# framerate: 25 fps` line gives the frame rate and `x/m` / `x/cm` (or
`in m` / `in cm`) in a comment the unit. A file without them needs `fps` and `unit`
explicitly. Files ending `.gz` are read and written gzip-compressed.

Trajectories in image pixels are written as CSV with named columns (`id,frame,time_s,x_px,y_px`,
`write_pixel_csv`), never in the text format: a metre reader (PedPy's text loader with a default
unit) would take a pixel text file for metres, while it refuses this CSV.
"""

from __future__ import annotations

import contextlib
import gzip
import io
import math
import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from crowdflow.errors import BadInput, require_file

UNITS = {"m": 1.0, "cm": 0.01}
DEFAULT_FRAME_STEP = 5  # +-5 frames = 0.4 s at 25 fps, PedPy's usual window
SQLITE_SUFFIXES = (".sqlite", ".sqlite3", ".db")


@dataclass(frozen=True)
class Trajectories:
    """Trajectories of people, one row per (person, frame), sorted by (id, frame).

    Attributes:
        id: [N] int64 person id.
        frame: [N] int64 frame index.
        x, y: [N] float64 position (`units`: m, or px once in image coordinates).
        vx, vy: [N] float64 velocity (`units` per second).
        fps: frames per second.
        units: "m" or "px".
    """

    id: np.ndarray
    frame: np.ndarray
    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    fps: float
    units: str = "m"

    @property
    def time(self) -> np.ndarray:
        """[N] s."""
        return self.frame / self.fps

    @property
    def n_people(self) -> int:
        return int(np.unique(self.id).size)

    @property
    def frame_range(self) -> tuple[int, int]:
        """(first, last) frame index, inclusive."""
        return int(self.frame.min()), int(self.frame.max())

    def at_frame(self, f: int) -> np.ndarray:
        """Row indices of the people present at frame f (sorted by id)."""
        return np.flatnonzero(self.frame == f)

    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of all positions."""
        return float(self.x.min()), float(self.y.min()), float(self.x.max()), float(self.y.max())


def make_trajectories(*, id: np.ndarray, frame: np.ndarray, x: np.ndarray, y: np.ndarray, fps: float,
                      units: str = "m", frame_step: int = DEFAULT_FRAME_STEP) -> Trajectories:
    """Sort rows by (id, frame), check them and compute velocities (PedPy's central differences)."""
    if not (np.isfinite(fps) and fps > 0):
        raise BadInput(f"frame rate {fps} is not a positive number", "pass --fps > 0")
    id = np.asarray(id, dtype=np.int64)
    frame = np.asarray(frame, dtype=np.int64)
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if id.size == 0:
        raise BadInput("the trajectories hold no rows", "pass a file with at least one person")
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise BadInput("the trajectories hold non-finite positions", "remove the NaN / inf rows")
    order = np.lexsort((frame, id))
    id, frame, x, y = id[order], frame[order], x[order], y[order]
    dup = (np.diff(id) == 0) & (np.diff(frame) == 0)
    if dup.any():
        i = int(np.flatnonzero(dup)[0])
        raise BadInput(f"person {id[i]} appears twice in frame {frame[i]}", "one row per person and frame")
    vx, vy = central_velocity(id=id, frame=frame, x=x, y=y, fps=fps, frame_step=frame_step)
    return Trajectories(id=id, frame=frame, x=x, y=y, vx=vx, vy=vy, fps=float(fps), units=units)


def central_velocity(*, id: np.ndarray, frame: np.ndarray, x: np.ndarray, y: np.ndarray, fps: float,
                     frame_step: int = DEFAULT_FRAME_STEP) -> tuple[np.ndarray, np.ndarray]:
    """Velocities by central differences over +-frame_step rows of each person (PedPy's smoothing).

    Rows must be sorted by (id, frame). The window is min(frame_step, rows to the trajectory's
    start, rows to its end) on both sides (PedPy `BORDER_ADAPTIVE`); where that is 0 (a
    trajectory's first or last row) the difference is one-sided over up to frame_step rows.
    A person seen in one frame has zero velocity. Divides by the true frame difference, so
    gaps in a trajectory do not bias the speed.

    Returns:
        vx, vy: [N] (position units) per second.
    """
    if frame_step < 1:
        raise BadInput(f"frame_step={frame_step} must be >= 1", "use a window of at least one frame")
    n = id.size
    idx = np.arange(n)
    new = np.r_[True, id[1:] != id[:-1]]
    start = np.maximum.accumulate(np.where(new, idx, 0))
    last = np.r_[id[1:] != id[:-1], True]
    end = np.minimum.accumulate(np.where(last, idx, n - 1)[::-1])[::-1]
    before, after = idx - start, end - idx
    w = np.minimum(frame_step, np.minimum(before, after))
    back = np.where(w > 0, w, np.minimum(frame_step, before))
    fwd = np.where(w > 0, w, np.minimum(frame_step, after))
    i0, i1 = idx - back, idx + fwd
    dframes = (frame[i1] - frame[i0]).astype(np.float64)
    moving = dframes > 0
    denom = np.where(moving, dframes, 1.0) / fps
    vx = np.where(moving, (x[i1] - x[i0]) / denom, 0.0)
    vy = np.where(moving, (y[i1] - y[i0]) / denom, 0.0)
    return vx, vy


# --- reading -------------------------------------------------------------------------------


def _open_text(path: Path) -> io.TextIOBase:
    if path.suffix == ".gz":
        return io.TextIOWrapper(gzip.open(path, "rb"), encoding="utf-8-sig")
    return open(path, encoding="utf-8-sig")


_FRAMERATE = re.compile(r"framerate\s*(?:[:=]\s*(\S*)|\s([-+.,\d]\S*))")  # `framerate: V`, or a number after it


def _framerate_value(line: str, path: Path, number: int) -> float | None:
    """The frame rate a header line gives (None where the line states none); BadInput where it is not one
    positive number: `FILE line N: framerate '2,5' is not a positive number`."""
    m = _FRAMERATE.search(line.lower())
    if m is None:
        return None
    raw = (m.group(1) if m.group(1) is not None else m.group(2)).removesuffix("fps")
    try:
        fps = float(raw)
    except ValueError:
        fps = math.nan
    if not (math.isfinite(fps) and fps > 0):
        comma = re.fullmatch(r"\d+,\d+", raw)
        hint = f"use a dot: {raw.replace(',', '.')}" if comma else "write it as `# framerate: 25 fps`"
        raise BadInput(f"{path} line {number}: framerate '{raw}' is not a positive number", hint)
    return fps


def parse_header(lines: list[str], path: Path = Path("the file")) -> tuple[float | None, str | None]:
    """Frame rate and unit from the leading `#` comment lines of a PeTrack file (None where absent); a framerate
    that is not a positive number, or two that disagree, is a BadInput naming the line(s)."""
    fps = unit = None
    first = 0
    for number, line in enumerate(lines, start=1):
        low = line.lower()
        value = _framerate_value(line, path, number) if "framerate" in low else None
        if value is not None and fps is not None and value != fps:
            raise BadInput(f"{path} lines {first} and {number}: framerate {fps:g} and {value:g} disagree",
                           "keep the one framerate line that is right")
        if value is not None and fps is None:
            fps, first = value, number
        if "x/cm" in low or "in cm" in low:
            unit = "cm"
        elif re.search(r"x/m\b", low) or re.search(r"\bin m\b", low):
            unit = "m"
        elif (said := re.match(r"#\s*units?\s*[:=]\s*(cm|m)\b", low)):  # `# unit: m`
            unit = said.group(1)
    return fps, unit


HEADER_HINTS = {"frame rate": ("`# framerate` line", "a `# framerate: 25` line"),  # (what is missing, the fix)
                "unit": ("`x/m`, `x/cm` or `# unit:` line", "a `# id frame x/m y/m z/m` (or x/cm) line")}


def _resolve(name: str, parsed, given, path: Path, option: str | None):
    """The header's value, else the option's; option None: the command has no such option (simulate
    --start-from), and the fix is a header line."""
    if parsed is None and given is None:
        missing, line = HEADER_HINTS[name]
        fix = f"pass {option}" if option else f"add {line} to its header"
        raise BadInput(f"{path} does not say its {name} (its header has no {missing})", fix)
    if parsed is not None and given is not None and parsed != given:
        raise BadInput(f"{path} says {name} {parsed} but {option} {given} was given",
                       f"drop {option} or correct the file's header")
    return parsed if parsed is not None else given


TEXT_HINT = ("pass a PeTrack text file with rows `id frame x y z` (synth writes trajectories_m.txt), or a JuPedSim "
             "sqlite file")


def check_is_text(path: Path) -> None:
    """BadInput naming a file of another kind given as trajectory text (a fields.nc, a model.pt, a video): the
    text reader said only "'utf-8' codec can't decode byte 0x89". A .gz is read as it unpacks."""
    from crowdflow.io.kinds import describe_kind, sniff

    if path.suffix.lower() == ".gz":
        return
    try:
        kind = sniff(path)
    except OSError:
        return  # the reader says why
    if kind == "other":
        raise BadInput(f"{path} is not UTF-8 text (a binary file, or text in another encoding), not a trajectory "
                       "text file", TEXT_HINT + "; save a text file as UTF-8")
    if kind not in ("text", "empty"):
        raise BadInput(f"{path} is {describe_kind(kind)}, not a trajectory text file", TEXT_HINT)


def read_juelich_text(path: Path, *, fps: float | None = None, unit: str | None = None,
                      frame_step: int = DEFAULT_FRAME_STEP, fps_option: str | None = "--fps",
                      unit_option: str | None = "--unit") -> Trajectories:
    """Read a PeTrack / Juelich text file (`id frame x y [z]`, optional `.gz`), positions in metres.

    fps_option names the caller's option for the frame rate in error messages.
    """
    import pandas as pd

    path = Path(path)
    if unit is not None and unit not in UNITS:
        raise BadInput(f"unknown unit '{unit}'", f"pass --unit {' or '.join(UNITS)}")
    check_is_text(path)
    try:
        with _open_text(path) as f:
            header, line = [], ""
            for line in f:
                if not line.startswith("#"):
                    break
                header.append(line)
        if PIXEL_COLUMNS[3] in line.strip().split(","):
            raise BadInput(f"{path} holds trajectories in image pixels ({', '.join(PIXEL_COLUMNS[3:])}), not metres",
                           "pass the trajectories in metres (synth writes trajectories_m.txt beside it)")
        with _open_text(path) as f:
            df = pd.read_csv(f, comment="#", sep=r"\s+", header=None, engine="c")
    except (OSError, UnicodeDecodeError, EOFError, ValueError) as exc:
        if isinstance(exc, pd.errors.EmptyDataError):
            raise BadInput(f"{path} holds no trajectory rows", "pass a file with rows `id frame x y z`") from exc
        why = " ".join(str(exc).replace("Error tokenizing data. C error: ", "").split())  # pandas ends it in \n
        raise BadInput(f"cannot read trajectories from {path} ({why})",
                       "pass a PeTrack text file with columns `id frame x y z`") from exc
    parsed_fps, parsed_unit = parse_header(header, path)
    fps = float(_resolve("frame rate", parsed_fps, fps, path, fps_option))
    unit = _resolve("unit", parsed_unit, unit, path, unit_option)
    if df.shape[1] < 4:
        raise BadInput(f"{path} has {df.shape[1]} columns, expected `id frame x y [z]`",
                       "pass a PeTrack text file")
    try:
        cols = df.iloc[:, :4].to_numpy(dtype=np.float64)
    except ValueError as exc:
        raise BadInput(f"{path} has non-numeric values in `id frame x y`", "pass a PeTrack text file") from exc
    if not np.isfinite(cols).all():
        raise BadInput(f"{path} has missing or non-finite values in `id frame x y`", "remove those rows")
    for k, name in ((0, "id"), (1, "frame")):  # 1.5 became 1 (then "person 1 appears twice"); 2^63 wrapped around
        bad = np.flatnonzero((cols[:, k] != np.round(cols[:, k])) | (np.abs(cols[:, k]) >= 2.0**63))
        if bad.size:
            raise BadInput(f"{path}: row {bad[0] + 1} of the data has {name} {df.iloc[bad[0], k]}, not a whole number "
                           "below 2^63", "give whole-number person ids and frame numbers")
    scale = UNITS[unit]
    return make_trajectories(id=cols[:, 0].astype(np.int64), frame=cols[:, 1].astype(np.int64),
                             x=cols[:, 2] * scale, y=cols[:, 3] * scale, fps=fps, frame_step=frame_step)


JUPEDSIM_HINT = "pass a sqlite file written by JuPedSim's SqliteTrajectoryWriter"


def check_sqlite_intact(path: Path) -> None:
    """BadInput where a .sqlite file is empty or not a readable SQLite database (truncated, overwritten): the
    cause PedPy's loader hides behind `no 'trajectory_data' table`. Runs SQLite's quick_check (reads the file)."""
    import sqlite3

    if Path(path).stat().st_size == 0:
        raise BadInput(f"{path} is empty (0 bytes), not a JuPedSim database", JUPEDSIM_HINT)
    try:
        with contextlib.closing(sqlite3.connect(f"file:{Path(path).resolve()}?mode=ro", uri=True)) as db:
            result = db.execute("PRAGMA quick_check").fetchone()
        why = None if result and result[0] == "ok" else str(result[0] if result else "no answer")
    except sqlite3.Error as exc:
        why = str(exc)
    if why is not None:
        raise BadInput(f"{path} is damaged: not a readable SQLite database ({why})",
                       "copy the file again from where JuPedSim wrote it, or run the simulation again")


def _said(exc: Exception) -> str:
    """PedPy's message, its "does not not contain" mended."""
    return str(exc).replace("does not not", "does not")


def read_jupedsim_sqlite(path: Path, *, frame_step: int = DEFAULT_FRAME_STEP) -> Trajectories:
    """Read a JuPedSim sqlite trajectory file (via PedPy's loader), positions in metres."""
    import pedpy

    try:
        td = pedpy.load_trajectory_from_jupedsim_sqlite(trajectory_file=Path(path))
    except Exception as exc:  # PedPy raises LoadTrajectoryError, sqlite3 DatabaseError...
        check_sqlite_intact(path)
        raise BadInput(f"cannot read JuPedSim trajectories from {path} ({_said(exc)})", JUPEDSIM_HINT) from exc
    fps = float(td.frame_rate)
    if not (math.isfinite(fps) and fps > 0):
        raise BadInput(f"{path}: its frame rate is broken (fps = {fps:g} in its metadata table, not a number > 0)",
                       "write the file again with JuPedSim, or set its metadata fps to the simulation's rate")
    d = td.data
    return make_trajectories(id=d["id"].to_numpy(), frame=d["frame"].to_numpy(), x=d["x"].to_numpy(),
                             y=d["y"].to_numpy(), fps=fps, frame_step=frame_step)


def read_jupedsim_geometry(path: Path) -> str:
    """The walkable area of a JuPedSim sqlite file as WKT."""
    import pedpy

    try:
        return pedpy.load_walkable_area_from_jupedsim_sqlite(trajectory_file=Path(path)).polygon.wkt
    except Exception as exc:
        raise BadInput(f"cannot read the geometry of {path} ({_said(exc)})", "pass a JuPedSim sqlite file") from exc


def read_trajectories(path: Path, *, fps: float | None = None, unit: str | None = None,
                      frame_step: int = DEFAULT_FRAME_STEP, fps_option: str | None = "--fps",
                      unit_option: str | None = "--unit") -> Trajectories:
    """Read trajectories from a PeTrack text file (`.txt`, `.txt.gz`, ...) or a JuPedSim sqlite file (options:
    the caller's options for what the header may not say, None where it has none)."""
    path = require_file(path, "trajectory file", "check the path")
    if path.suffix.lower() in SQLITE_SUFFIXES or is_sqlite(path):
        return read_jupedsim_sqlite(path, frame_step=frame_step)
    return read_juelich_text(path, fps=fps, unit=unit, frame_step=frame_step, fps_option=fps_option,
                             unit_option=unit_option)


def is_sqlite(path: Path) -> bool:
    """Whether a file is an SQLite database (by its magic bytes)."""
    with open(path, "rb") as f:
        return f.read(16) == b"SQLite format 3\x00"


# --- writing and transforming -------------------------------------------------------------


def write_juelich_text(traj: Trajectories, path: Path, *, z: float | np.ndarray = 1.76,
                       comment: str = "") -> None:
    """Write the PeTrack text format (`# framerate`, `# id frame x/UNIT y/UNIT z/UNIT`); `.gz` compresses."""
    path = Path(path)
    unit = traj.units
    zc = np.broadcast_to(np.asarray(z, dtype=np.float64), traj.x.shape)
    lines = [f"# {c}" for c in comment.splitlines()] if comment else []
    lines += [f"# framerate: {traj.fps:g} fps", f"# id frame x/{unit} y/{unit} z/{unit}"]
    body = np.column_stack((traj.id, traj.frame, traj.x, traj.y, zc))
    buf = io.StringIO()
    np.savetxt(buf, body, fmt=("%d", "%d", "%.5f", "%.5f", "%.3f"), delimiter="\t",
               header="\n".join(lines), comments="")
    text = buf.getvalue().encode()
    if path.suffix == ".gz":
        with gzip.GzipFile(path, "wb", compresslevel=9, mtime=0) as f:
            f.write(text)
    else:
        path.write_bytes(text)


def to_image(traj: Trajectories, *, px_per_m: float, origin: tuple[float, float]) -> Trajectories:
    """Metres (y up) to image pixels (x right, y down) for a top-down camera.

    x_px = (x - x_left) px_per_m, y_px = (y_top - y) px_per_m, where origin = (x_left, y_top) in
    metres is the world point at the image's top-left corner.
    """
    if traj.units != "m":
        raise ValueError(f"trajectories are in {traj.units}, not m")
    x_left, y_top = origin
    s = float(px_per_m)
    return replace(traj, x=(traj.x - x_left) * s, y=(y_top - traj.y) * s, vx=traj.vx * s, vy=-traj.vy * s,
                   units="px")


PIXEL_COLUMNS = ("id", "frame", "time_s", "x_px", "y_px")


def write_pixel_csv(traj: Trajectories, path: Path) -> None:
    """Trajectories in image pixels (x right, y down) as CSV with the columns `PIXEL_COLUMNS`.

    The unit is in every column name, so no reader can mistake the positions for metres.
    """
    if traj.units != "px":
        raise ValueError(f"trajectories are in {traj.units}, not px")
    body = np.column_stack((traj.id, traj.frame, traj.time, traj.x, traj.y))
    buf = io.StringIO()
    np.savetxt(buf, body, fmt=("%d", "%d", "%.6g", "%.3f", "%.3f"), delimiter=",", header=",".join(PIXEL_COLUMNS),
               comments="")
    Path(path).write_text(buf.getvalue())
