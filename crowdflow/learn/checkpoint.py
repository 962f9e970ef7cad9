"""model.pt: a trained CrowdMPM variant with everything needed to use it and to resume training.

Holds the variant's name and full config, the data scales (particle radius, velocity scale, space
units), the dataset and its scene (walls, exits, body force in the grid's units; the goal force's
desired-speed field), the grid it was trained on, the split it was trained with (files by content
hash, roles and frame ranges: `crowdflow.learn.splits.SplitRecord`), the versions, the weights of
the best epoch and (for `--resume`) the last epoch's weights, optimiser state and history. Loading
a checkpoint of another variant than the one asked for is a BadInput that names both.

The networks are convolutions over particles and cells, so a model applies to fields of any size
and origin in the same space units (`model(grid)`, `check_units`); fields in other units are a
BadInput.
"""

from __future__ import annotations

import math
import os
import platform
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from crowdflow import __version__
from crowdflow.errors import BadInput, require_file
from crowdflow.learn.closure import Closure, ClosureBands, output_map_from_dict
from crowdflow.learn.correction import Correction
from crowdflow.learn.model import CrowdMPM, DataScales
from crowdflow.io.geometry import SceneGeometry
from crowdflow.learn.variants import Variant, variant_from_dict
from crowdflow.io.grid import GridSpec

FORMAT = "crowdflow-model"
FORMAT_VERSION = 1


@dataclass
class Checkpoint:
    """Attributes:
        variant: the model variant (config included).
        scales: the data scales.
        grid: the grid trained on.
        dataset: dataset name or the fields' labels.
        scene: the dataset's scene trained with (predict and eval rebuild it), or None (none).
        desired_speed: [ny][nx] the goal force's desired speed field on `grid` (scenes with `goal`), or None.
        weights: state_dict of the best epoch.
        last: state_dict, optimiser and scheduler of the last epoch (for resume), or None.
        epoch: last finished epoch (0-based; -1 before training).
        best_epoch, best_val: epoch and validation loss of `weights`.
        history: per-epoch records (train loss, val loss, val Errvel, seconds, stage).
        train_params: the training parameters (seed, epochs, ...).
        versions: crowdflow, torch, python.
        split: the split trained with (`SplitRecord.to_dict()`), or None (checkpoints before it was saved).
        px_per_m: the training fields' image scale where they had one (px fields), else None.
        correction: the start innovation's factors fitted on the validation frames
            (`crowdflow.learn.correction.Correction.to_dict()`), or None (none: the people's field alone).
    """

    variant: Variant
    scales: DataScales
    grid: GridSpec
    dataset: str
    weights: dict
    scene: SceneGeometry | None = None
    desired_speed: list | None = None
    last: dict | None = None
    epoch: int = -1
    best_epoch: int = -1
    best_val: float = float("inf")
    history: list = field(default_factory=list)
    train_params: dict = field(default_factory=dict)
    versions: dict = field(default_factory=dict)
    split: dict | None = None
    px_per_m: float | None = None
    correction: dict | None = None
    label: str = field(default="the model", compare=False)  # how errors name it: `the model PATH` once loaded

    @property
    def innovation(self) -> Correction | Closure | ClosureBands | None:
        """The fitted map from the people's field to the forecast (linear correction or closure network), or None."""
        return output_map_from_dict(self.correction)

    def model(self, grid: GridSpec | None = None) -> CrowdMPM:
        """The model with the best weights, to run on `grid` (default: the training grid)."""
        m = CrowdMPM(self.variant, self.scales)
        load_weights(m, self.weights)
        if self.desired_speed is not None:
            grid = grid or self.grid
            m.set_desired_speed(grid, self.desired_speed if same_grid(grid, self.grid) else
                                resample_cells(np.asarray(self.desired_speed, dtype=float), self.grid, grid))
        m.eval()
        return m

    def split_record(self):
        """The split trained with, or None."""
        from crowdflow.learn.splits import SplitRecord

        return SplitRecord.from_dict(self.split)

    def check_units(self, space_units: str, px_per_m: float | None = None, *, where: str = "the fields") -> None:
        """BadInput where fields in `space_units` (and image scale) are not in the units trained on."""
        mine = self.scales.space_units
        if space_units != mine:
            raise BadInput(f"{self.label} was trained on fields in {mine}, {where} are in {space_units}",
                           f"grid {where} in {mine} (the same units and scale as the training fields)")
        if mine == "px" and self.px_per_m and px_per_m and abs(px_per_m / self.px_per_m - 1.0) > 0.01:
            raise BadInput(f"{self.label} was trained on fields at {self.px_per_m:g} px per m, {where} are at "
                           f"{px_per_m:g} px per m", "render or calibrate them at the training scale")

    def check_fields(self, attrs, *, where: str = "the fields") -> None:
        """BadInput where fields (their attributes) are not in the units and image scale (`px_per_m`, else the scale
        of `world_to_px`, which is what grid writes) trained on; their grid may differ."""
        from crowdflow.io import names as N
        from crowdflow.io.geometry import own_px_per_m

        self.check_units(str(attrs.get(N.ATTR_SPACE_UNITS, "px")), own_px_per_m(attrs)[0], where=where)

    def check(self, *, variant: str | None = None, grid: GridSpec | None = None, where: str = "checkpoint") -> None:
        """BadInput if this is not a checkpoint of `variant` or not on `grid`."""
        if variant is not None and variant != self.variant.name:
            raise BadInput(f"{where} is a '{self.variant.name}' model, not '{variant}'",
                           f"pass --model {self.variant.name} or train a '{variant}' model")
        if grid is not None and not same_grid(grid, self.grid):
            raise BadInput(f"{where} was trained on grid {describe(self.grid)}, the fields are on {describe(grid)}",
                           "grid the video with the model's --dx and region, or train on these fields")


def resample_cells(values: np.ndarray, src: GridSpec, dst: GridSpec, *, fill: float | None = None) -> np.ndarray:
    """[src.ny, src.nx] cell values -> [dst.ny, dst.nx]: the src cell under each dst cell centre;
    outside src, `fill` (default: the mean of src's non-zero cells; units as given)."""
    xs = dst.x0 + (np.arange(dst.nx) + 0.5) * dst.dx
    ys = dst.y0 + (np.arange(dst.ny) + 0.5) * dst.dx
    i = np.floor((ys - src.y0) / src.dx).astype(int)
    j = np.floor((xs - src.x0) / src.dx).astype(int)
    inside = ((i >= 0) & (i < src.ny))[:, None] & ((j >= 0) & (j < src.nx))[None, :]
    if fill is None:
        nonzero = values[values > 0]
        fill = float(nonzero.mean()) if nonzero.size else 0.0
    picked = values[np.clip(i, 0, src.ny - 1)[:, None], np.clip(j, 0, src.nx - 1)[None, :]]
    return np.where(inside, picked, fill)


def same_grid(a: GridSpec, b: GridSpec, tol: float = 1e-6) -> bool:
    return (a.nx, a.ny) == (b.nx, b.ny) and all(abs(x - y) <= tol * max(1.0, abs(x))
                                                for x, y in ((a.dx, b.dx), (a.x0, b.x0), (a.y0, b.y0)))


def describe(g: GridSpec) -> str:
    return f"{g.nx} x {g.ny} cells of {g.dx:g} at ({g.x0:g}, {g.y0:g})"


def save_checkpoint(ck: Checkpoint, path: Path) -> None:
    """Write model.pt atomically (temporary file, then os.replace)."""
    path = Path(path)
    data = {
        "format": FORMAT, "format_version": FORMAT_VERSION,
        "variant": ck.variant.to_dict(), "scales": asdict(ck.scales), "grid": ck.grid.to_dict(),
        "dataset": ck.dataset, "scene": None if ck.scene is None else ck.scene.to_dict(),
        "desired_speed": ck.desired_speed, "weights": ck.weights, "last": ck.last, "epoch": ck.epoch,
        "best_epoch": ck.best_epoch, "best_val": ck.best_val, "history": ck.history,
        "train_params": ck.train_params, "split": ck.split, "px_per_m": ck.px_per_m,
        "correction": ck.correction,
        "versions": ck.versions or {"crowdflow": __version__, "torch": torch.__version__,
                                    "python": platform.python_version()},
    }
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        torch.save(data, tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def load_checkpoint(path: Path, *, variant: str | None = None, grid: GridSpec | None = None) -> Checkpoint:
    """Read model.pt; BadInput for a missing or foreign file, another variant or another grid."""
    path = require_file(path, "model checkpoint", "train one with `crowdflow train`")
    from crowdflow.io.kinds import require_kind

    require_kind(path, "model")
    try:
        data: dict[str, Any] = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # pickle, zip and torch errors alike
        raise BadInput(f"{path} is not a readable model checkpoint ({type(exc).__name__})",
                       "pass a model.pt written by `crowdflow train`") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise BadInput(f"{path} is not a crowdflow model checkpoint", "pass a model.pt written by `crowdflow train`")
    if data.get("format_version", 0) > FORMAT_VERSION:
        raise BadInput(f"{path} was written by a newer crowdflow (format {data['format_version']})",
                       "upgrade crowdflow")
    try:
        ck = _from_dict(data, path)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise BadInput(f"{path} is a crowdflow checkpoint with a missing or damaged field ({type(exc).__name__}: "
                       f"{exc})", "train the model again with `crowdflow train`") from None
    except BadInput as exc:  # the grid's own check (dx = 0): named without the file, or a fix
        raise BadInput(f"{path} is a crowdflow checkpoint with a damaged grid ({exc.message})",
                       "train the model again with `crowdflow train`") from None
    ck.check(variant=variant, grid=grid, where=str(path))
    return ck


def _from_dict(data: dict[str, Any], path: Path) -> Checkpoint:
    output_map_from_dict(data.get("correction"))  # a damaged one fails here, with the other fields
    for key in ("radius", "velocity_scale", "frame_dt"):  # a NaN scale was blamed on eps at the first step
        value = data["scales"].get(key, 1.0)
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ValueError(f"scales.{key} = {value!r} is not a positive number")
    return Checkpoint(variant=variant_from_dict(data["variant"], where=f"{path.name} variant"),
                    scales=DataScales(**data["scales"]), grid=GridSpec(**data["grid"]), dataset=data["dataset"],
                    scene=SceneGeometry.from_dict(data.get("scene")),
                    desired_speed=data.get("desired_speed"), weights=data["weights"], last=data.get("last"),
                    epoch=data["epoch"],
                    best_epoch=data["best_epoch"], best_val=data["best_val"], history=data["history"],
                    train_params=data.get("train_params", {}), versions=data.get("versions", {}),
                    split=data.get("split"), px_per_m=data.get("px_per_m"),
                    correction=data.get("correction"), label=f"the model {path}")


def load_weights(model: CrowdMPM, weights: dict) -> None:
    """Load a state dict; one saved before the goal relaxation was learned keeps its fixed rate and speed."""
    from crowdflow.learn.model import GOAL_PARAMETERS

    hint = "retrain it with `crowdflow train` (the file is damaged or from another version)"
    own = model.state_dict()
    for key, value in weights.items():  # load_state_dict raises a RuntimeError of many lines for these
        if not isinstance(value, torch.Tensor):
            raise BadInput(f"the model file's weight {key} is a {type(value).__name__}, not a tensor", hint)
        if key in own and tuple(value.shape) != tuple(own[key].shape):
            raise BadInput(f"the model file's weights do not fit its variant {model.variant.name!r} ({key} is "
                           f"{' x '.join(map(str, value.shape)) or 'a number'}, expected "
                           f"{' x '.join(map(str, own[key].shape)) or 'a number'})", hint)
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise BadInput(f"the model file's weight {key} holds non-finite values", hint)
    missing, unexpected = model.load_state_dict(weights, strict=False)
    bad = [k for k in missing if k not in GOAL_PARAMETERS]
    if bad or unexpected:
        raise BadInput(f"the model file's weights do not fit its variant {model.variant.name!r} "
                       f"(missing {bad[:3]}, unexpected {list(unexpected)[:3]})", hint)
