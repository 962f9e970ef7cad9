"""What training reads from its fields files: the split, the default radius, the dataset's scene.

Train/validation split (`crowdflow.learn.splits`): a dataset with splits of whole files (the drill
datasets' videos, the runs of `juelich-uo`) trains on its train files and validates on its val
files; otherwise each fields file is split in time by the dataset's fractions (default 60 % / 20 %
/ 20 %: train, validation, test; the test part is left for `eval`). The split is saved in model.pt
(files by content hash, roles, frame ranges) so `eval` never scores a model on frames it was
fitted on. Same inputs and parameters: a cache hit.
"""

from __future__ import annotations

import math
from pathlib import Path

from crowdflow.errors import BadInput
from crowdflow.io import names as N
from crowdflow.io.fields import (MODEL_VARIABLES, check_cells_ever_finite, check_model_grid, check_same_units,
                                 open_fields)
from crowdflow.learn.data import moving_frames, series_from_fields
from crowdflow.learn.splits import (DEFAULT_FRACTIONS, FilePart, SplitRecord, check_one_role, files_record,
                                    time_record, velocity_digest)

FIELDS_FILE = "fields.nc"
SPLIT = DEFAULT_FRACTIONS


def split_record(paths: list[Path], *, fractions=SPLIT, roles: list[str] | None = None,
                 dataset: str = "") -> SplitRecord:
    """The split of these fields files: whole files by `roles` (one per file), else each cut in time."""
    from crowdflow.cache.hashing import hash_file

    files, opened = [], []
    for p in paths:
        ds = open_fields(p, require=MODEL_VARIABLES)
        check_model_grid(ds, p, what="train on")
        check_cells_ever_finite(ds, p.name)
        name = fields_name(p)
        files.append((name, hash_file(p), int(ds.sizes[N.DIM_TIME]), velocity_digest(ds)))
        opened.append((name, ds))
    check_same_units(opened, what="the training fields")
    if roles:
        if "train" not in roles:
            raise BadInput("the split has no training file", "put at least one file in the dataset's train split")
        return files_record(files, list(roles), dataset=dataset)
    return time_record(files, tuple(float(f) for f in fractions), dataset=dataset)


def fields_name(path: Path) -> str:
    """A fields file's name for messages: a cache entry's fields.nc as `KEY8/fields.nc`."""
    return f"{path.parent.name[:8]}/{path.name}" if path.name == FIELDS_FILE else path.name


def check_roles_apart(paths: list[Path], roles: list[str] | None) -> None:
    """Before a cache lookup: no file (by content hash) in two roles of a split of whole files (`check_one_role`,
    which `files_record` runs again on the velocities too); a model trained so before was found again."""
    from crowdflow.cache.hashing import hash_file

    if roles:
        check_one_role([(fields_name(p), hash_file(p), 0) for p in paths], list(roles))


def split_series(paths: list[Path], *, drop_frames: float, seed: int, record: SplitRecord | None = None):
    """(train, val) FieldSeries of the record's train and val parts (default: each file split in time 60/20/20)."""
    from crowdflow.cache.hashing import hash_file

    record = record or split_record(paths)
    by_sha = {hash_file(p): p for p in paths}
    tr, va = [], []
    for k, part in enumerate(record.parts):
        if part.role == "test":
            continue
        p = by_sha[part.sha]
        ds = open_fields(p).isel({N.DIM_TIME: slice(part.start, part.stop)})
        if part.role == "train":
            if part.stop - part.start < 2:
                raise BadInput(f"{p} has {part.stop - part.start} training frames: too few to train on",
                               "grid a longer video (at least 5 frames)")
            tr.append(series_from_fields(ds, label=f"{part.name}[train]", drop_frames=drop_frames, seed=seed + k))
        elif part.stop - part.start >= 2:
            va.append(series_from_fields(ds, label=f"{part.name}[val]"))
        else:  # left out, training kept no best epoch (val loss inf) and cached a model that could not be shown
            raise BadInput(f"{p} has {part.stop - part.start} validation frame(s): too few to validate on",
                           f"grid a longer video (at least {_frames_for_validation(record, part)} frames)")
    if not va:  # a split that leaves no validation part at all (3 frames): val nan, and a model cached, exit 0
        names = ", ".join(sorted({q.name for q in record.parts}))
        raise BadInput(f"the split of {names} leaves no validation frames: nothing to choose the best epoch on",
                       "grid a longer video (at least 10 frames at the default 60/20/20 split), or give a split "
                       "with a validation share")
    if not any(bool(s.velocity.any()) for s in tr):  # the series' own tensors (NaN as 0): no second read
        raise _no_motion(record, by_sha)
    return tr, va


def _frames_for_validation(record: SplitRecord, part: FilePart) -> int:
    """The fewest frames of part's video whose validation share holds 2 frames (a clip) at the same fractions."""
    total = max(q.stop for q in record.parts if q.sha == part.sha)
    share = max(part.stop - part.start, 0.5) / max(total, 1)  # a part of no frame: about half a frame's share
    return max(5, math.ceil(2 / share))


def _no_motion(record: SplitRecord, by_sha: dict[str, Path]) -> BadInput:
    """The training frames have no motion: name them, and where in the files' other parts motion is."""
    train = [q for q in record.parts if q.role == "train"]
    where = ", ".join(f"{_frames(q.start, q.stop - 1)} of {q.name}" for q in train)
    moving = [_moving_in(q, by_sha[q.sha]) for q in record.parts if q.role != "train" and q.sha in
              {t.sha for t in train}]
    others = "; ".join(m for m in moving if m)
    return BadInput(f"the training {where} have no valid velocity (every u, v is 0 or missing"
                    + (f"; only {others}, has one)" if others else "), nor does any other frame"),
                    "train on fields whose training frames show a moving crowd")


def _moving_in(part: FilePart, path: Path) -> str:
    """`frames a..b, in the val split` where the part's frames move, else ''."""
    idx = moving_frames(open_fields(path).isel({N.DIM_TIME: slice(part.start, part.stop)})) + part.start
    return f"{_frames(int(idx[0]), int(idx[-1]))}, in the {part.role} split" if len(idx) else ""


def _frames(first: int, last: int) -> str:
    return f"frame {first}" if first == last else f"frames {first}..{last}"


def dataset_split(name: str, n_fields: int) -> tuple[tuple[float, float, float], list[str] | None]:
    """A dataset's own split for its `n_fields` gridded files (in `Dataset.sources` order):
    (time fractions, roles per file or None)."""
    if not name:
        return SPLIT, None
    from crowdflow.datasets import load_dataset
    ds = load_dataset(name)
    if not ds.splits.by_video:
        return ds.splits.fractions(), None
    if n_fields != len(ds.sources):
        raise BadInput(f"dataset '{name}' splits {len(ds.sources)} files into train / val / test, "
                       f"but train was given {n_fields} fields files",
                       f"train with --dataset {name} alone (its files in order), or pass --fields without --dataset")
    return SPLIT, [ds.splits.role_of(s) or "test" for s in ds.sources]


def default_radius(paths: list[Path]) -> float:
    """Without --radius: 0.2 m in metres, else 0.2 m at the fields' own scale (their px_per_m, else their camera's
    world_to_px: grid writes only that, and 10 px stood for 0.5 m at 20 px/m), else 10 px."""
    from crowdflow.io.geometry import own_px_per_m

    ds = open_fields(paths[0])  # a foreign grid's space units come from its coordinates
    if ds.attrs.get(N.ATTR_SPACE_UNITS) == "m":
        return 0.2
    ppm, _ = own_px_per_m(ds.attrs)
    return 0.2 * ppm if ppm else 10.0


def scene_of_dataset(name: str, paths: list[Path]):
    """The dataset's scene (walls, exits, body force) in the fields' units; None without a dataset or geometry.

    Every fields file must take the same placement (BadInput where the walls cannot be placed).
    """
    if not name:
        return None
    from crowdflow.learn.scene import dataset_scene
    specs, scales = [], []
    for path in paths:
        ds = open_fields(path)
        specs.append(dataset_scene(name, ds, where=f"fields {path.name}"))
        scales.append(ds.attrs.get(N.ATTR_PX_PER_M))
    odd = next((k for k in range(1, len(specs)) if specs[k] != specs[0]), None)
    if odd is not None:  # name the two files, and their scales where those differ
        a, b = paths[0], paths[odd]
        differ = scales[0] != scales[odd] and None not in (scales[0], scales[odd])
        scale = f" ({float(scales[0]):g} and {float(scales[odd]):g} px/m)" if differ else ""
        raise BadInput(f"{a} and {b} place the geometry of dataset '{name}' differently{scale}",
                       "grid every fields file of the dataset on one frame, scale and units, or train without "
                       "--dataset")
    return specs[0]

