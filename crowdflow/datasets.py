"""Datasets: `configs/datasets/NAME.toml` (built in, or a user's: see crowdflow.resources), where
their files are, and a check that they are there.

A dataset names its files (videos, or trajectories for a scene rendered by `synth`: one file, or
a list of runs of one experiment), its scale (px_per_m, where known), the particle radius (px),
frame rate, prediction horizon, splits (fractions of each file's frames in time, or lists of
whole videos / runs: train on some, validate on one, test on another), body force and geometry.
Unknown keys are errors.

Files are given relative to a data root and looked for, in order, in `$CROWDFLOW_DATA`, the
source checkout's `data/` (an editable install), `./data` in the working directory and
`../shared/data` beside the checkout; `package:NAME` is a file shipped in `crowdflow/data`. `data/README.md` says where each dataset comes from.
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from crowdflow import resources
from crowdflow.errors import BadInput, require_file
from crowdflow.limits import FPS_RANGE, PX_PER_M_RANGE, RADIUS_M_RANGE, RADIUS_PX_RANGE, check_range

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

ENV_DATA = "CROWDFLOW_DATA"
PACKAGE_PREFIX = "package:"
BODY_FORCES = ("goal", "centripetal", "none")
KINDS = ("video", "trajectories")
SPLIT_NAMES = ("train", "val", "test")

_TOP_KEYS = {
    "description": str, "source": str, "url": str, "licence": str, "kind": str, "videos": list,
    "trajectories": (str, list), "traj_fps": (int, float), "unit": str, "geometry": str, "geometry_file": str,
    "px_per_m": (int, float), "particle_radius": (int, float), "fps": (int, float), "horizon": (int, float),
    "body_force": str, "goal": list, "splits": dict, "synth": dict, "dx": (int, float),
}
_SYNTH_KEYS = {"px_per_m": (int, float), "fps": (int, float), "camera": str, "dx": (int, float),
               "start": (int, float), "duration": (int, float), "margin": (int, float), "seed": int}
_REQUIRED = ("description", "kind", "particle_radius", "horizon", "splits", "body_force")


def data_roots() -> list[Path]:
    """Where dataset files are looked for, in order."""
    roots = [Path(os.environ[ENV_DATA])] if os.environ.get(ENV_DATA) else []
    checkout = resources.checkout_root()
    local = [checkout / "data"] if checkout else []
    if Path.cwd() / "data" not in local:
        local.append(Path.cwd() / "data")
    return roots + local + ([checkout.parent / "shared" / "data"] if checkout else [])


@dataclass(frozen=True)
class Splits:
    """Train / val / test: fractions of the frames (summing to 1) or lists of files (videos or runs)."""

    train: float | tuple[str, ...]
    val: float | tuple[str, ...]
    test: float | tuple[str, ...]

    @property
    def by_video(self) -> bool:
        """True where the splits are lists of whole files (videos or trajectory runs)."""
        return isinstance(self.train, tuple)

    def role_of(self, rel: str) -> str | None:
        """`train`, `val` or `test` for a file of a by-file split (None: in no split)."""
        return next((n for n in SPLIT_NAMES if rel in getattr(self, n)), None)

    def fractions(self) -> tuple[float, float, float]:
        if self.by_video:
            raise ValueError("splits are lists of videos")
        return (float(self.train), float(self.val), float(self.test))

    def describe(self) -> str:
        if self.by_video:
            runs = all(Path(f).suffix in (".txt", ".sqlite", ".gz") for f in self.train)
            return "/".join(str(len(s)) for s in (self.train, self.val, self.test)) + (" runs" if runs else " videos")
        return "/".join(f"{100 * f:.0f}" for f in self.fractions()) + " %"


@dataclass(frozen=True, kw_only=True)
class Dataset:
    """One dataset config (see configs/datasets/*.toml).

    Attributes:
        name: the config's file stem.
        kind: `video` (files are videos) or `trajectories` (a scene that `synth` renders).
        videos: video files (relative to a data root); trajectories: the (first) trajectory file;
        runs: every trajectory file (several runs of one experiment, one scene each).
        px_per_m: image scale where known (None: uncalibrated pixels).
        particle_radius: CrowdMPM particle radius (px); fps: frame rate (None: the video's).
        horizon: prediction horizon (s); splits: train / val / test.
        body_force: goal, centripetal or none; goal: [x, y] px of the goal, where given.
        geometry: WKT lines of the scene (metres, see crowdflow.io.geometry), where given.
        synth: parameters `synth` uses for a trajectory scene.
        dx: grid cell size (px) of a video dataset's fields, where given (see `grid_dx`).
        path: the config file; origin: `built-in` or the user folder it came from.
    """

    name: str
    description: str
    kind: str
    particle_radius: float
    horizon: float
    splits: Splits
    body_force: str
    source: str = ""
    url: str = ""
    licence: str = ""
    videos: tuple[str, ...] = ()
    trajectories: str | None = None
    runs: tuple[str, ...] = ()
    traj_fps: float | None = None
    unit: str | None = None
    geometry: str | None = None
    geometry_file: str | None = None
    px_per_m: float | None = None
    fps: float | None = None
    goal: tuple[float, float] | None = None
    synth: dict[str, Any] = field(default_factory=dict)
    dx: float | None = None
    path: Path | None = None
    origin: str = resources.BUILTIN

    @property
    def grid_dx(self) -> float | None:
        """The cell size (px) its fields are gridded at: `dx`, else [synth]'s (the rendered truth's cells), else
        None (grid's default, 20 px)."""
        if self.dx is not None:
            return self.dx
        return float(self.synth["dx"]) if "dx" in self.synth else None

    @property
    def files(self) -> tuple[str, ...]:
        """Every file the dataset needs."""
        out = list(self.videos) + list(self.runs)
        if self.geometry_file:
            out.append(self.geometry_file)
        return tuple(out)

    def file_path(self, rel: str) -> Path:
        """Where a file is (the first data root holding it), or where it should go if absent."""
        if rel.startswith(PACKAGE_PREFIX):
            return Path(str(resources.package_data(rel[len(PACKAGE_PREFIX):])))
        for root in data_roots():
            if (root / rel).is_file():
                return root / rel
        return expected_path(rel)

    def missing(self) -> list[str]:
        return [f for f in self.files if not self.file_path(f).is_file()]

    def geometry_text(self) -> str | None:
        """The scene geometry as `name: WKT` lines, from `geometry` or `geometry_file`."""
        if self.geometry:
            return self.geometry
        if self.geometry_file:
            return self.file_path(self.geometry_file).read_text()
        return None

    def video_paths(self) -> list[Path]:
        return [self.file_path(v) for v in self.videos]

    @property
    def sources(self) -> tuple[str, ...]:
        """The files each of which becomes one gridded video: the videos, or the trajectory runs."""
        return self.videos if self.kind == "video" else self.runs


def expected_path(rel: str) -> Path:
    """Where a missing dataset file should be put: the first data root ($CROWDFLOW_DATA or data/)."""
    return data_roots()[0] / rel


def _check_type(where: str, key: str, value: Any, kind) -> None:
    if isinstance(value, bool) or not isinstance(value, kind):
        names = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
        raise BadInput(f"{where}: '{key}' must be a {names}, not {value!r}", "fix the config")


def _check_keys(where: str, table: dict, valid: dict) -> None:
    unknown = sorted(set(table) - set(valid))
    if unknown:
        raise BadInput(f"{where}: unknown key(s) {', '.join(unknown)}", f"valid keys: {', '.join(sorted(valid))}")
    for k, v in table.items():
        _check_type(where, k, v, valid[k])


def _parse_splits(where: str, raw: dict, files: tuple[str, ...]) -> Splits:
    unknown = sorted(set(raw) - set(SPLIT_NAMES))
    missing = [s for s in SPLIT_NAMES if s not in raw]
    if unknown or missing:
        raise BadInput(f"{where}: [splits] needs exactly train, val, test"
                       + (f" (unknown: {', '.join(unknown)})" if unknown else "")
                       + (f" (missing: {', '.join(missing)})" if missing else ""),
                       "give fractions (train = 0.6) or lists of files (train = [\"a.mp4\"])")
    vals = [raw[s] for s in SPLIT_NAMES]
    if all(isinstance(v, list) for v in vals):
        lists = [tuple(str(x) for x in v) for v in vals]
        extra = sorted({x for lst in lists for x in lst} - set(files))
        if extra:
            raise BadInput(f"{where}: splits name files not in `videos` / `trajectories`: {', '.join(extra)}",
                           "list them there")
        seen = [x for lst in lists for x in lst]
        twice = sorted({x for x in seen if seen.count(x) > 1})
        if twice:
            raise BadInput(f"{where}: {', '.join(twice)} in more than one split", "put each file in one split")
        if not lists[0]:
            raise BadInput(f"{where}: the train split names no file", "list at least one file in train")
        return Splits(*lists)
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
        if any(v < 0 for v in vals) or not math.isclose(sum(vals), 1.0, abs_tol=1e-6):
            raise BadInput(f"{where}: split fractions {vals} must be >= 0 and sum to 1", "e.g. 0.6, 0.2, 0.2")
        return Splits(*(float(v) for v in vals))
    raise BadInput(f"{where}: splits must all be fractions or all lists of files", "fix [splits]")


def parse_dataset(name: str, raw: dict, *, where: str | None = None, path: Path | None = None) -> Dataset:
    """Validate a dataset table (unknown keys are a BadInput listing the valid ones)."""
    where = where or f"dataset {name}"
    _check_keys(where, raw, _TOP_KEYS)
    missing = [k for k in _REQUIRED if k not in raw]
    if missing:
        raise BadInput(f"{where}: missing key(s) {', '.join(missing)}", "add them to the config")
    if raw["kind"] not in KINDS:
        raise BadInput(f"{where}: kind '{raw['kind']}' is not one of {', '.join(KINDS)}", "fix the config")
    if raw["body_force"] not in BODY_FORCES:
        raise BadInput(f"{where}: body_force '{raw['body_force']}' is not one of {', '.join(BODY_FORCES)}",
                       "fix the config")
    videos = tuple(str(v) for v in raw.get("videos", []))
    if raw["kind"] == "video" and not videos:
        raise BadInput(f"{where}: a video dataset needs `videos`", "list its video files")
    if raw["kind"] == "trajectories" and "trajectories" not in raw:
        raise BadInput(f"{where}: a trajectories dataset needs `trajectories`", "name its trajectory file")
    if raw["kind"] == "trajectories" and "dx" in raw:  # its truth.nc and its grid would take other cells
        raise BadInput(f"{where}: a trajectories dataset's cells are its [synth] dx, not a top-level 'dx'",
                       "move dx into the [synth] table")
    for k in ("particle_radius", "horizon", "px_per_m", "fps", "traj_fps", "dx"):
        if k in raw and (isinstance(raw[k], bool) or not isinstance(raw[k], (int, float))
                         or not (math.isfinite(raw[k]) and raw[k] > 0)):
            raise BadInput(f"{where}: '{k}' must be a finite number > 0, not {raw[k]!r}", "fix the config")
    synth = dict(raw.get("synth", {}))
    _check_keys(f"{where} [synth]", synth, _SYNTH_KEYS)
    goal = raw.get("goal")
    if goal is not None and (len(goal) != 2 or not all(isinstance(g, (int, float)) for g in goal)):
        raise BadInput(f"{where}: goal must be [x, y] in px", "fix the config")
    if "geometry" in raw:
        from crowdflow.io.geometry import parse_lines

        parse_lines(raw["geometry"], source=f"{where} geometry")
    runs = _runs(where, raw.get("trajectories"))
    kw = {k: raw[k] for k in ("description", "source", "url", "licence", "kind", "unit",
                              "geometry", "geometry_file", "body_force") if k in raw}
    kw.update({k: float(raw[k]) for k in ("px_per_m", "fps", "traj_fps", "dx") if k in raw})
    return Dataset(name=name, videos=videos, runs=runs, trajectories=runs[0] if runs else None,
                   particle_radius=float(raw["particle_radius"]),
                   horizon=float(raw["horizon"]), splits=_parse_splits(where, raw["splits"], videos + runs),
                   goal=tuple(goal) if goal is not None else None, synth=synth, path=path, **kw)


def _runs(where: str, value) -> tuple[str, ...]:
    """`trajectories`: one file or a list of runs -> the runs."""
    if value is None:
        return ()
    runs = (value,) if isinstance(value, str) else tuple(value)
    if not runs or not all(isinstance(r, str) and r for r in runs):
        raise BadInput(f"{where}: trajectories must be a file or a list of files", "fix the config")
    if len(set(runs)) != len(runs):
        raise BadInput(f"{where}: trajectories lists a file twice", "list each run once")
    return runs


def dataset_names() -> list[str]:
    return resources.names("datasets")


def load_dataset(name: str) -> Dataset:
    """The dataset config `configs/datasets/NAME.toml` (a user's folder first, see crowdflow.resources)."""
    entry = resources.find("datasets", name)
    if entry is None:
        raise BadInput(f"unknown dataset '{name}'", f"use one of: {', '.join(dataset_names())} "
                                                    "(see `crowdflow datasets`)")
    path = entry.path
    ds = parse_dataset(name, _read_config(entry), where=str(path), path=Path(str(path)))
    if not entry.builtin:
        check_goal_geometry(str(path), ds)
    return replace(ds, origin=entry.origin)


def _read_config(entry: resources.Resource) -> dict:
    """A dataset config's TOML table; a file that is not UTF-8 text or not TOML is a BadInput naming it."""
    from crowdflow.io.tomlfile import read_toml

    return read_toml(entry.path, what=f"dataset '{entry.name}' config {entry.path}", hint="fix or remove the config")


def check_goal_geometry(where: str, ds: Dataset) -> None:
    """The rule of `datasets add --body-force goal` for a user's hand-written config: the goal force needs a
    geometry with an exit to head for (without one, training would drop the force silently)."""
    if ds.body_force != "goal" or ds.geometry_file:  # a geometry file's exits are checked where it is read
        return
    if ds.geometry:
        from crowdflow.io.geometry import parse_lines

        if parse_lines(ds.geometry, source=f"{where} geometry").exits:
            return
    raise BadInput(f'{where}: body_force = "goal" needs a geometry with an exit to head for',
                   'add a geometry with an `exit: POLYGON ((...))` line, or set body_force = "none"')


def require_dataset(name: str) -> Dataset:
    """The dataset, with all its files present; else a BadInput naming the first missing file,
    where to put it and where it comes from."""
    ds = load_dataset(name)
    missing = ds.missing()
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        origin = f" from {ds.url or ds.source}" if (ds.url or ds.source) else ""
        raise BadInput(f"dataset '{name}' is missing {missing[0]}{more}",
                       f"put it at {expected_path(missing[0])}{origin} (data/README.md of the crowdflow source says "
                       "more)")
    return ds


@dataclass(frozen=True)
class DatasetStatus:
    dataset: Dataset
    present: int
    total: int


@dataclass(frozen=True)
class BrokenDataset:
    """A config that does not load: its name, the folder it came from and the one line saying why."""

    name: str
    origin: str
    problem: str


def list_datasets() -> list[DatasetStatus | BrokenDataset]:
    """Every dataset with how many of its files are present, by name; a config that does not load is listed as
    a BrokenDataset (one broken file of a user's hides none of the others)."""
    out: list[DatasetStatus | BrokenDataset] = []
    for name, entry in resources.entries("datasets").items():
        try:
            ds = load_dataset(name)
        except BadInput as exc:
            out.append(BrokenDataset(name, entry.origin, exc.line()))
            continue
        out.append(DatasetStatus(ds, len(ds.files) - len(ds.missing()), len(ds.files)))
    return out


# --- a user's own video as a dataset (`crowdflow datasets add`) -----------------------------------

_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
RESERVED_NAMES = ("add",)  # the subcommands of `crowdflow datasets`: no dataset can be shown by such a name
DEFAULT_RADIUS_M = 0.2  # a body's radius (m)
# m^2 per person: the area extract's body silhouettes cover per person seen from above, persons = their area / this.
# Measured (`python -m crowdflow.bench.body_area`) on rendered scenes other than the bottleneck density is tested on:
# the demo (clean 0.0872, CCTV 0.0848) and the Juelich corridor run with the 1.20 m exit (0.0797), mean 0.0839. It
# was 0.09, the rendered bodies' own plan area (an ellipse over shoulder breadth 0.44 m and chest depth 0.26 m,
# crowdflow.synth.render.Body): in a crowd the bodies hide parts of one another, and the true masks gave 0.0878
# per person on those scenes
BODY_AREA_M2 = 0.084
DEFAULT_RADIUS_PX = 10.0  # where the scale is unknown (as `train` without one)
DEFAULT_CELL_M = 0.5  # the grid's cell on the ground (m), as grid's default with --px-per-m
DEFAULT_CELL_PX = 20.0  # where the scale is unknown (grid's default --dx)


def user_dataset_path(name: str) -> Path:
    """Where `datasets add` writes the config of `name`: the user config folder's datasets/NAME.toml."""
    return resources.user_config_dir() / "datasets" / f"{name}{resources.SUFFIX}"


def _positive(value: float | None, what: str, example: str) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
        raise BadInput(f"{what} {value!r} must be a number > 0", f"e.g. {what} {example}")
    return float(value)


@dataclass(frozen=True, kw_only=True)
class NewVideoDataset:
    """A dataset of a user's own videos, as `crowdflow datasets add` writes it.

    Attributes:
        name: the dataset's name (letters, digits, `_.-`; not a built-in one).
        videos: the video files (absolute paths are written).
        fps: frame rate where the user gives it (None: the video's own).
        px_per_m: image scale (None: uncalibrated px).
        particle_radius: px (None: 0.2 m at px_per_m, else 10 px).
        dx: grid cell size in px (None: 0.5 m at px_per_m, else 20 px; see `cell_px`).
        horizon: prediction horizon (s); body_force: goal, centripetal or none.
        geometry: the scene as `name: WKT` lines in metres (x right, y up), placed on the video by the
            world-to-pixel transform beside it (`datasets add` writes a top-down one at px_per_m with
            the origin at the video's bottom-left corner), or None.
        description: free text (default: the videos' names).
    """

    name: str
    videos: tuple[Path, ...]
    fps: float | None = None
    px_per_m: float | None = None
    particle_radius: float | None = None
    dx: float | None = None
    horizon: float = 2.0
    body_force: str = "none"
    geometry: str | None = None
    description: str = ""

    def __post_init__(self) -> None:
        if self.name in RESERVED_NAMES:
            raise BadInput(f"dataset name '{self.name}' is reserved: `crowdflow datasets {self.name}` is a command, "
                           "not a dataset", "pick another name (e.g. mine, concourse-2024)")
        if not _NAME_RE.match(self.name):
            raise BadInput(f"dataset name '{self.name}' is not a plain name",
                           "use letters, digits, '_', '.' or '-' (e.g. mine, concourse-2024)")
        if self.name.lower().endswith(".toml"):  # it wrote NAME.toml.toml
            raise BadInput(f"dataset name '{self.name}' ends in .toml", f"give the name alone, e.g. {self.name[:-5]}")
        if self.name in resources.builtin_names("datasets"):
            raise BadInput(f"dataset name '{self.name}' is a built-in dataset",
                           "pick another name (see `crowdflow datasets`)")
        if not self.videos:
            raise BadInput("a dataset needs a video", "pass --video clip.mp4")
        for v in self.videos:
            require_file(v, "video", "pass an existing video file to --video")
        if _positive(self.fps, "--fps", "25") is not None:
            check_range("--fps", self.fps, FPS_RANGE, unit="frames per second", hint="give the video's frame rate")
        _positive(self.px_per_m, "--px-per-m", "40")
        _positive(self.particle_radius, "--radius", "8 (px)")
        _positive(self.dx, "--dx", "6 (px)")
        if self.dx is not None and self.dx < 1.0:  # a cell under a pixel holds none (grid's --dx is m once calibrated)
            at = f" ({self.dx / self.px_per_m:.3g} m at {self.px_per_m:g} px/m)" if self.px_per_m else ""
            cell = f"; 0.5 m cells are --dx {0.5 * self.px_per_m:g}, or leave --dx out" if self.px_per_m else ""
            raise BadInput(f"--dx {self.dx:g} px{at} is smaller than a pixel of the video: datasets add's --dx is in "
                           "px", f"give the cell in px of the video{cell}")
        _positive(self.horizon, "--horizon", "2")
        self._check_scale()
        if self.body_force not in BODY_FORCES:
            raise BadInput(f"--body-force '{self.body_force}' is not one of {', '.join(BODY_FORCES)}",
                           "pass goal, centripetal or none")
        if self.body_force == "goal" and self.geometry is None:
            raise BadInput("--body-force goal needs a scene with an exit",
                           "pass --scene scene.wkt with an `exit: POLYGON ((...))` line")

    def _check_scale(self) -> None:
        """The scale and the radius within what a camera and a person can be (`crowdflow.limits`)."""
        ppm, r = self.px_per_m, self.particle_radius
        if ppm is not None:
            check_range("--px-per-m", ppm, PX_PER_M_RANGE, unit="px per m",
                        hint="give the camera's pixels per metre, e.g. --px-per-m 40 (a 0.4 m wide body 16 px wide)")
        if r is not None:
            check_range("--radius", r, RADIUS_PX_RANGE, unit="px", hint="give a person's radius in video px, e.g. "
                                                                        "--radius 8 (0.2 m at 40 px per m)")
        if r is not None and ppm is not None:
            check_range(f"--radius {r:g} px at {ppm:g} px per m: a person's radius of", r / ppm, RADIUS_M_RANGE,
                        unit="m", hint=f"give about 0.2 m in px, e.g. --radius {DEFAULT_RADIUS_M * ppm:.3g}, "
                                       "or fix --px-per-m")

    @property
    def radius_px(self) -> float:
        if self.particle_radius is not None:
            return float(self.particle_radius)
        return DEFAULT_RADIUS_M * self.px_per_m if self.px_per_m else DEFAULT_RADIUS_PX

    @property
    def cell_px(self) -> float:
        """The grid cell (px) train and eval grid its videos at: --dx, else 0.5 m at the scale, else 20 px.

        grid's own default is 20 px whatever the scale: 1.7 m cells at 12 px/m, a 5 x 5 grid of an 84 px video
        that eval, cutting 3 boundary cells, could not score."""
        if self.dx is not None:
            return float(self.dx)
        return DEFAULT_CELL_M * self.px_per_m if self.px_per_m else DEFAULT_CELL_PX

    def to_toml(self) -> str:
        """The config text (keys of configs/datasets/*.toml; strings as TOML basic strings)."""
        q = json.dumps  # a JSON string is a TOML basic string
        videos = [str(Path(v).resolve()) for v in self.videos]
        lines = [f"# {self.name}: a user's video dataset, written by `crowdflow datasets add`",
                 f"description = {q(self.description or 'your video: ' + ', '.join(Path(v).name for v in videos))}",
                 f"source = {q('crowdflow datasets add')}",
                 'kind = "video"',
                 f"videos = [{', '.join(q(v) for v in videos)}]",
                 f"particle_radius = {self.radius_px:g}  # px",
                 f"dx = {self.cell_px:g}  # px, the grid's cells" + (
                     f" ({self.cell_px / self.px_per_m:g} m)" if self.px_per_m else ""),
                 f"horizon = {self.horizon:g}  # s",
                 f"body_force = {q(self.body_force)}"]
        if self.px_per_m is not None:
            lines.append(f"px_per_m = {self.px_per_m:g}")
        if self.fps is not None:
            lines.append(f"fps = {self.fps:g}")
        if self.geometry is not None:
            lines.append(f"geometry = {q(self.geometry.strip())}  # metres, y up; on the video by its world_to_px.json")
        lines += ["", "[splits]  # fractions of each video's frames, in time order",
                  "train = 0.6", "val = 0.2", "test = 0.2", ""]
        return "\n".join(lines)


def check_new_dataset(new: NewVideoDataset, *, replace_existing: bool = False) -> str:
    """The config's text, checked to load; BadInput where a config of that name is there already (unless
    replace_existing)."""
    path = user_dataset_path(new.name)
    if path.exists() and not replace_existing:
        raise BadInput(f"dataset '{new.name}' exists already ({path})",
                       "pass --replace to overwrite it, or pick another name")
    text = new.to_toml()
    parse_dataset(new.name, tomllib.loads(text), where=f"dataset {new.name}")  # what is written loads
    return text


def write_user_dataset(new: NewVideoDataset, *, replace_existing: bool = False) -> Dataset:
    """Write the config into the user config folder (atomically) and return it as loaded.

    BadInput where a config of that name is there already (unless replace_existing) or the folder
    cannot be written."""
    path = user_dataset_path(new.name)
    text = check_new_dataset(new, replace_existing=replace_existing)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    except OSError as exc:
        raise BadInput(f"cannot write {path} ({exc.strerror or exc})",
                       f"set ${resources.ENV_CONFIG_DIR} to a folder you can write") from None
    entry = resources.find("datasets", new.name)
    if entry is None or Path(str(entry.path)).resolve() != path.resolve():
        where = "another config folder" if entry is None else str(entry.path)
        raise BadInput(f"dataset '{new.name}' written to {path} is shadowed by {where}",
                       "remove that file, or pick another name")
    return load_dataset(new.name)
