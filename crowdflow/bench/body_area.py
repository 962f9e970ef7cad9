"""The plan area one person's body silhouette covers, measured on rendered scenes whose people are known.

`analyze density` reads persons m-2 as the share of a cell extract's body silhouettes cover over one
person's area a (`crowdflow.datasets.BODY_AREA_M2`). This measures a on rendered scenes (a synth folder:
video.mp4, trajectories_px.csv, video.world_to_px.json): the silhouettes of the frames, as extract marks
them (`--mask auto`), gridded into cells of `cell_m`, against the persons whose positions fall in each
cell, a fitted by least squares through the origin (share = a rho, cells of every sampled frame):

    a = sum(s rho) / sum(rho^2).

The cells are large (2 m) because a person is counted in the cell of its centre while its body covers
the cells it overlaps: with the true masks of the rendered demo that spill alone gave 0.076, 0.086 and
0.088 m^2 at 0.5, 1 and 2 m cells. Run it as `python -m crowdflow.bench.body_area FOLDER ...`.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from crowdflow.errors import BadInput, CrowdflowError

CELL_M = 2.0  # m: cells large against a body, so that few bodies spill out of the cell of their centre
FRAMES = 300  # frames sampled evenly over the video


def fit_body_area(*, share: np.ndarray, density: np.ndarray) -> float:
    """m^2 per person: the least-squares a of share = a density over cells (through the origin).

    Args:
        share: [...] share of each cell the body silhouettes cover (0-1).
        density: [...] persons per m^2 of the same cells.
    """
    share, density = np.asarray(share, dtype=np.float64), np.asarray(density, dtype=np.float64)
    den = float((density * density).sum())
    if den <= 0:
        raise ValueError("no cell holds a person: the body area is undetermined")
    return float((share * density).sum() / den)


def cell_share(mask: np.ndarray, cell_px: int) -> np.ndarray:
    """[H, W] 0/1 mask -> [H // cell, W // cell] share of each whole cell it covers (partial edge cells left out)."""
    ny, nx = mask.shape[0] // cell_px, mask.shape[1] // cell_px
    a = np.asarray(mask[:ny * cell_px, :nx * cell_px], dtype=np.float32)
    return a.reshape(ny, cell_px, nx, cell_px).mean(axis=(1, 3))


def cell_density(x_px: np.ndarray, y_px: np.ndarray, *, shape: tuple[int, int], cell_px: int,
                 px_per_m: float) -> np.ndarray:
    """Persons m-2 of the cells of `cell_share`: persons whose position (px) lies in each, over its area."""
    ny, nx = shape[0] // cell_px, shape[1] // cell_px
    ix, iy = np.floor(np.asarray(x_px) / cell_px).astype(int), np.floor(np.asarray(y_px) / cell_px).astype(int)
    ok = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
    counts = np.bincount(iy[ok] * nx + ix[ok], minlength=ny * nx).reshape(ny, nx)
    return counts / (cell_px / px_per_m) ** 2


@dataclass(frozen=True)
class SceneFit:
    """A scene's measured body area (m^2 per person), from `frames` frames of `cells` cells of `cell_m`."""

    scene: str
    area_m2: float
    frames: int
    cells: int
    cell_m: float
    mask: str


def _people(path: Path, pd) -> dict:
    """frame -> its rows (x_px, y_px finite) of a trajectories_px.csv (id,frame,time_s,x_px,y_px)."""
    try:
        tr = pd.read_csv(path)
        tr = tr[np.isfinite(tr["x_px"].to_numpy(float)) & np.isfinite(tr["y_px"].to_numpy(float))]
        return {int(f): g for f, g in tr.groupby("frame")}
    except (ValueError, KeyError, TypeError, pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
        raise BadInput(f"{path} is not a trajectories file with columns frame, x_px, y_px ({type(exc).__name__})",
                       "pass a synth folder (crowdflow synth writes trajectories_px.csv)") from None


def scene_body_area(folder: Path, *, cell_m: float = CELL_M, frames: int = FRAMES) -> SceneFit:
    """The body area of a rendered scene (a synth folder), its silhouettes marked as extract marks them."""
    import pandas as pd

    from crowdflow.flow.extract import BACKGROUND_SAMPLES
    from crowdflow.flow.mask import body_of, choose_mask, coded_mask
    from crowdflow.flow.video import probe, sample_frames
    from crowdflow.io.geometry import read_transform

    folder = Path(folder)
    for name in ("video.mp4", "trajectories_px.csv", "video.world_to_px.json"):
        if not (folder / name).is_file():
            raise BadInput(f"{folder} has no {name}", "pass a synth folder (crowdflow synth writes one per scene)")
    info = probe(folder / "video.mp4")
    ppm = read_transform(folder / "video.world_to_px.json").px_per_m
    cell_px = max(1, int(round(cell_m * ppm)))
    mask, used = choose_mask("auto", sample_frames(info, n=BACKGROUND_SAMPLES))
    if mask is None:
        raise BadInput(f"{folder}/video.mp4 gives no crowd mask ({used})", "render a scene of a few seconds at least")
    people = _people(folder / "trajectories_px.csv", pd)
    last = info.n_frames - 1 if info.n_frames > 0 else max(people, default=0)  # 0: the container does not say
    wanted = set(np.linspace(0, last, frames).round().astype(int).tolist()) & set(people)
    shares, densities = [], []
    cap = cv2.VideoCapture(str(folder / "video.mp4"))
    try:
        k = 0
        while wanted and k <= max(wanted):
            ok, bgr = cap.read()
            if not ok:
                break
            if k in wanted:
                gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
                shares.append(cell_share(body_of(coded_mask(mask)(gray)), cell_px))
                p = people[k]
                densities.append(cell_density(p["x_px"].to_numpy(), p["y_px"].to_numpy(), shape=gray.shape,
                                              cell_px=cell_px, px_per_m=ppm))
            k += 1
    finally:
        cap.release()
    if not shares:
        raise BadInput(f"{folder}: no frame of the video has people in trajectories_px.csv",
                       "pass a synth folder whose trajectories are the video's")
    share, density = np.stack(shares), np.stack(densities)
    if not density.any():
        raise BadInput(f"{folder}: nobody stands in a whole {cell_m:g} m cell of the frame",
                       "pass a scene whose people stand in the frame (scene_body_area takes a smaller cell_m)")
    return SceneFit(scene=folder.name, area_m2=fit_body_area(share=share, density=density), frames=len(shares),
                    cells=int(share[0].size), cell_m=cell_m, mask=used)


def main(argv: list[str]) -> None:
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: python -m crowdflow.bench.body_area SYNTH_FOLDER ...: the m^2 per person of each scene's "
              "body silhouettes")
        raise SystemExit(0 if argv else 2)
    try:
        fits = [scene_body_area(Path(a)) for a in argv]
    except CrowdflowError as exc:
        print(f"error: {exc.line()}", file=sys.stderr)
        raise SystemExit(exc.exit_code) from None
    for f in fits:
        print(json.dumps(f.__dict__))
    print(f"mean over {len(fits)} scene(s): {np.mean([f.area_m2 for f in fits]):.4f} m^2 per person")


if __name__ == "__main__":
    main(sys.argv[1:])
