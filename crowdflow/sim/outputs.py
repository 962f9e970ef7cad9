"""What a run writes: trajectories (PeTrack text, read by PedPy), people.csv (positions, velocities and
stress per person and frame), fields.nc with density and stress, the walkable geometry as WKT, a
stress map, an MP4 of the people coloured by stress, summary.json.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import shapely
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from crowdflow.analysis.density import DANGER_DENSITY
from crowdflow.analysis.render import Mp4Writer, write_png
from crowdflow.analysis.stress import STRESS_UNITS
from crowdflow.io import names as N
from crowdflow.io.fields import make_fields, write_fields
from crowdflow.io.trajectories import make_trajectories, write_juelich_text
from crowdflow.io.grid import GridSpec
from crowdflow.sim.run import SimRecord
from crowdflow.sim.scene_file import SceneConfig

TRAJECTORIES = "trajectories.txt"
FIELDS = "fields.nc"
GEOMETRY = "geometry.wkt"
STRESS_MAP = "stress.png"
VIDEO = "simulate.mp4"
SUMMARY = "summary.json"
PEOPLE = "people.csv"


@dataclass(frozen=True, kw_only=True)
class ExitFlow:
    """People out through one exit: count, first and last leaving time (s), flow (persons s-1), and the
    peak crowd-material stress near it."""

    name: str
    width: float | None
    people: int
    first: float | None
    last: float | None
    flow: float | None
    peak_stress_near: float | None = None
    per_second: tuple[int, ...] = ()  # people out in each second of the run (the N-t curve's steps)


def exit_flows(rec: SimRecord, cfg: SceneConfig, grid: GridSpec) -> list[ExitFlow]:
    """Per exit: how many left, the flow (n - 1) / (last - first) (the N-t method of bottleneck
    studies), and the peak grid stress within the exit's opening depth + 1 m of its area."""
    out = []
    gx, gy = np.meshgrid(grid.x_centres(), grid.y_centres())
    stress = np.asarray(rec.stress_grid)
    for k, e in enumerate(cfg.geometry.exits):
        times = np.sort(rec.left_time[rec.exit_of == k])
        n = len(times)
        flow = (n - 1) / (times[-1] - times[0]) if n > 1 and times[-1] > times[0] else None
        near = shapely.distance(shapely.points(gx, gy), e.area) <= e.depth + 1.0
        t_end = float(rec.time[-1])
        per_second = np.histogram(times, bins=np.arange(0.0, math.ceil(t_end) + 1.0))[0] if t_end > 0 else []
        out.append(ExitFlow(name=e.name, width=e.width, people=n, first=float(times[0]) if n else None,
                            last=float(times[-1]) if n else None, flow=flow,
                            peak_stress_near=float(stress[:, near].max()) if near.any() else None,
                            per_second=tuple(int(c) for c in per_second)))
    return out


def peak_of(values: np.ndarray, grid: GridSpec, times: np.ndarray) -> dict:
    """The peak of a [T, ny, nx] field: value, where (cell centre) and when; where and when None if it is
    nowhere above 0 (a field of zeros has no peak: its first cell may lie outside the scene)."""
    flat = int(np.nanargmax(values))
    t, j, i = np.unravel_index(flat, values.shape)
    value = float(values.reshape(-1)[flat])
    if not value > 0:
        return {"value": value, "x": None, "y": None, "time": None}
    return {"value": value, "x": float(grid.x_centres()[i]), "y": float(grid.y_centres()[j]), "time": float(times[t])}


def summarise(rec: SimRecord, cfg: SceneConfig, grid: GridSpec, *, people: int, entering: int) -> dict:
    times = np.asarray(rec.time)
    density = np.asarray(rec.density)
    stress = np.asarray(rec.stress_grid)
    alive_end = int(np.asarray(rec.alive[-1]).sum())
    left = int(np.isfinite(rec.left_time).sum())
    return {
        "scene": cfg.name, "description": cfg.description,
        "exit_widths": {e.name: e.width for e in cfg.geometry.exits}, "people": people, "entering": entering, "left": left, "in_scene_at_end": alive_end,
        "left_elsewhere": int((rec.exit_of == -2).sum()),
        "exits": [asdict(f) for f in exit_flows(rec, cfg, grid)],
        "peak_density": peak_of(density, grid, times), "peak_stress": peak_of(stress, grid, times),
        "density_over_5_s": float((density.max(axis=(1, 2)) > DANGER_DENSITY).sum() / max(cfg.fps, 1e-9)),
        "steps": rec.steps, "step_seconds": rec.seconds,
        "steps_per_s": rec.steps / rec.seconds if rec.seconds > 0 else None,
        "ms_per_step": 1e3 * rec.seconds / rec.steps if rec.steps else None,
        "frames": len(times), "duration": float(times[-1] - times[0]),
        "stress_units": STRESS_UNITS,
    }


def write_trajectories(rec: SimRecord, path: Path, fps: float, comment: str) -> None:
    """PeTrack text: one row per person and frame while in the scene (PedPy: `load_trajectory`)."""
    alive = np.asarray(rec.alive)
    t_idx, p_idx = np.nonzero(alive)
    if len(t_idx) == 0:
        path.write_text(f"# framerate: {fps:g} fps\n# id frame x/m y/m z/m\n")
        return
    x = np.asarray(rec.x)
    traj = make_trajectories(id=p_idx + 1, frame=t_idx, x=x[t_idx, p_idx, 0].astype(np.float64),
                             y=x[t_idx, p_idx, 1].astype(np.float64), fps=fps, frame_step=1)
    write_juelich_text(traj, path, comment=comment)


def write_people(rec: SimRecord, path: Path) -> None:
    """people.csv: id, frame, time (s), x, y (m), vx, vy (m s-1), stress (the crowd material's, per person)."""
    alive = np.asarray(rec.alive)
    t_idx, p_idx = np.nonzero(alive)
    x, v, st = np.asarray(rec.x), np.asarray(rec.v), np.asarray(rec.stress)
    table = np.column_stack((p_idx + 1, t_idx, np.asarray(rec.time)[t_idx], x[t_idx, p_idx], v[t_idx, p_idx],
                             st[t_idx, p_idx]))
    np.savetxt(path, table, delimiter=",", header=f"id,frame,time,x,y,vx,vy,stress_{STRESS_UNITS.replace(' ', '_')}",
               comments="", fmt=("%d", "%d", "%.3f", "%.4f", "%.4f", "%.4f", "%.4f", "%.5g"))


def scene_title(cfg: SceneConfig) -> str:
    """What a run's maps and files are titled with: the scene's name and its description as edited."""
    return f"{cfg.name}: {cfg.description}" if cfg.description else cfg.name


def write_fields_nc(rec: SimRecord, cfg: SceneConfig, grid: GridSpec, path: Path, params: dict) -> None:
    times = np.asarray(rec.time, dtype=np.float64)
    ds = make_fields(grid=grid, time=times, fps=cfg.fps, space_units="m", source=f"crowdflow simulate {cfg.name}",
                     params=params, mask="people", attrs={N.ATTR_TITLE: scene_title(cfg), N.ATTR_Y_AXIS: "up"},
                     u=np.asarray(rec.u), v=np.asarray(rec.v_grid),
                     mass=np.asarray(rec.mass), density=np.asarray(rec.density))
    ds[N.VAR_STRESS] = ((N.DIM_TIME, N.DIM_Y, N.DIM_X), np.asarray(rec.stress_grid, dtype=np.float32),
                        {"long_name": "crowd-material stress (2D pressure, volume-weighted)", "units": STRESS_UNITS})
    write_fields(ds, path)


MAP_PAD = 0.3  # m around the scene in a drawn frame
ROW_BYTES = {TRAJECTORIES: 32.0, PEOPLE: 56.0}  # bytes of one person-frame row (measured 28 and 44-48)
FRAME_RATIOS = {STRESS_MAP: 4.0, VIDEO: 20.0}  # raw RGB bytes of a drawn frame per byte written (measured
# on the bottleneck: PNG 9.3 with 300 people, 23 with 20; MP4 per frame 25 with 300 people, 190 with 20)


def figure_inches(cfg: SceneConfig, walkable, *, width_px: int = 900) -> tuple[float, float]:
    """(width, height) in inches (100 dpi) of a drawn frame of the scene: width_px wide."""
    x0, y0, x1, y1 = shapely.union_all([walkable] + [e.area for e in cfg.geometry.exits]).bounds
    aspect = (y1 - y0 + 2 * MAP_PAD) / (x1 - x0 + 2 * MAP_PAD)
    w = width_px / 100
    return w, max(2.5, w * aspect * 0.85 + 0.5)


def output_bytes(cfg: SceneConfig, grid: GridSpec, *, frames: int, people: int, video: bool) -> float:
    """Bytes a run of `frames` recorded frames and at most `people` people will write: fields.nc
    (u, v, mass, density, stress float32 per cell and frame), trajectories.txt and people.csv (a row
    per person and frame), stress.png and with `video` simulate.mp4 (the drawn frames at the measured
    FRAME_RATIOS); geometry.wkt and summary.json are small."""
    total = frames * (5 * 4.0 * grid.n_cells + 16.0) + frames * people * sum(ROW_BYTES.values())
    w, h = figure_inches(cfg, cfg.geometry.walkable)
    raw = 3.0 * (w * 100) * (h * 100)
    return total + raw / FRAME_RATIOS[STRESS_MAP] + (frames * raw / FRAME_RATIOS[VIDEO] if video else 0.0)


class SceneRenderer:
    """Walls, obstacles and exits drawn once; people as discs coloured by their stress, per frame."""

    def __init__(self, cfg: SceneConfig, walkable, *, vmax: float, width_px: int = 900) -> None:
        x0, y0, x1, y1 = shapely.union_all([walkable] + [e.area for e in cfg.geometry.exits]).bounds
        pad = MAP_PAD
        self.fig = Figure(figsize=figure_inches(cfg, walkable, width_px=width_px), dpi=100)
        FigureCanvasAgg(self.fig)
        self.ax = self.fig.add_subplot(1, 1, 1)
        self.ax.set_xlim(x0 - pad, x1 + pad)
        self.ax.set_ylim(y0 - pad, y1 + pad)  # the scene's floor plan: y up
        self.ax.set_aspect("equal")
        self.ax.set_xlabel("x (m)")
        self.ax.set_ylabel("y (m, up)")
        self.walls = []
        self.draw_walls(walkable)
        for e in cfg.geometry.exits:
            ex, ey = e.area.exterior.xy
            self.ax.fill(ex, ey, color="#2ca02c", alpha=0.35, zorder=1)
        self.norm = Normalize(0.0, vmax if vmax > 0 else 1.0)
        self.people = self.ax.scatter([], [], s=[], c=[], cmap="inferno", norm=self.norm, zorder=3,
                                      edgecolors="none")
        cb = self.fig.colorbar(self.people, ax=self.ax, fraction=0.04, pad=0.02)
        cb.set_label(f"stress ({STRESS_UNITS})")
        self.ax.set_title(scene_title(cfg), fontsize=10)
        self.fig.tight_layout()
        self.radius = cfg.radius
        self.background = None  # the figure without people and title, drawn once (blitting)

    def draw_walls(self, walkable) -> None:
        self.background = None
        for artist in self.walls:
            artist.remove()
        self.walls = []
        polys = getattr(walkable, "geoms", [walkable])
        for p in polys:
            for ring in [p.exterior, *p.interiors]:
                xs, ys = ring.xy
                self.walls += self.ax.plot(xs, ys, color="#333333", lw=2, zorder=2)

    def frame(self, x: np.ndarray, stress: np.ndarray, title: str) -> np.ndarray:
        self.people.set_offsets(x if len(x) else np.zeros((0, 2)))
        self.people.set_array(stress)
        # marker size in points^2 of a disc of the person's radius
        ppm = self.ax.transData.transform([(1, 0)])[0][0] - self.ax.transData.transform([(0, 0)])[0][0]
        self.people.set_sizes(np.full(len(x), (2 * self.radius * ppm * 72 / self.fig.dpi) ** 2))
        canvas = self.fig.canvas
        if self.background is None:
            self.people.set_visible(False)
            canvas.draw()
            self.background = canvas.copy_from_bbox(self.fig.bbox)
            self.people.set_visible(True)
        canvas.restore_region(self.background)
        self.ax.draw_artist(self.people)
        rgb = np.ascontiguousarray(np.asarray(canvas.buffer_rgba())[..., :3])
        # bottom left, under the axes: at the top it ran over the axes' title (the scene as edited)
        cv2.putText(rgb, title, (12, rgb.shape[0] - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (20, 20, 20), 1, cv2.LINE_AA)
        return rgb


def write_video_and_map(rec: SimRecord, cfg: SceneConfig, out_dir: Path, *, video: bool) -> None:
    """stress.png at the frame of peak stress; simulate.mp4 of every frame when video."""
    stress = [s[a] for s, a in zip(rec.stress, rec.alive)]
    vmax = float(np.percentile(np.concatenate(stress), 99)) if any(len(s) for s in stress) else 1.0
    walls = list(rec.walls)
    r = SceneRenderer(cfg, walls[0][1], vmax=vmax)
    peak_t = int(np.argmax([s.max() if len(s) else -math.inf for s in stress]))
    writer = Mp4Writer(out_dir / VIDEO, cfg.fps) if video else None
    try:
        w_idx = 0
        for k, t in enumerate(rec.time):
            while w_idx + 1 < len(walls) and walls[w_idx + 1][0] <= t + 1e-9:
                w_idx += 1
                r.draw_walls(walls[w_idx][1])
            if writer is None and k != peak_t:
                continue
            a = rec.alive[k]
            rgb = r.frame(rec.x[k][a], rec.stress[k][a], f"{cfg.name}   t = {t:.2f} s   in scene {int(a.sum())}")
            if k == peak_t:
                write_png(out_dir / STRESS_MAP, rgb)
            if writer is not None:
                writer.write(rgb)
    finally:
        if writer is not None:
            writer.close()


SUMMARY_DIGITS = 6  # significant digits of summary.json's numbers: 0.1 mm of a 100 m scene


def rounded(value: Any, digits: int = SUMMARY_DIGITS) -> Any:
    """`value` with every float in it (nested dicts and lists) to `digits` significant digits, for the summary as
    written: the run's float arithmetic wrote an exit 2 m wide as 1.9999999999999964 and 6 s as 5.9999999999999885
    (the simulation and its other files keep every digit)."""
    if isinstance(value, dict):
        return {k: rounded(v, digits) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [rounded(v, digits) for v in value]
    if isinstance(value, (float, np.floating)) and math.isfinite(value):
        return float(f"{float(value):.{digits}g}")
    return value


def write_outputs(rec: SimRecord, cfg: SceneConfig, grid: GridSpec, out_dir: Path, *, params: dict,
                  people: int, entering: int, video: bool) -> dict:
    """Every output file of a run into out_dir; returns the summary."""
    out_dir = Path(out_dir)
    summary = summarise(rec, cfg, grid, people=people, entering=entering)
    write_trajectories(rec, out_dir / TRAJECTORIES, cfg.fps, comment=f"crowdflow simulate {cfg.name}")
    write_people(rec, out_dir / PEOPLE)
    write_fields_nc(rec, cfg, grid, out_dir / FIELDS, params)
    walk = rec.walls[-1][1]
    lines = [f"# crowdflow simulate {cfg.name} (metres); walkable area at the end of the run",
             f"walkable: {walk.wkt}"]
    for e in cfg.geometry.exits:  # the name on a comment line: a scene file's line is `exit: WKT` (`parse_lines`)
        lines += [f"# exit {e.name}" if e.name else "# exit", f"exit: {e.area.wkt}"]
    (out_dir / GEOMETRY).write_text("\n".join(lines) + "\n")
    write_video_and_map(rec, cfg, out_dir, video=video)
    text = json.dumps(rounded(summary), indent=2, default=float)  # numpy scalars as plain numbers
    (out_dir / SUMMARY).write_text(text)
    return json.loads(text)
