"""Train / validation / test splits of a dataset's frames or files, and the record of one.

Two kinds of split:

- `time`: each fields file is cut in time into contiguous train, validation and test parts
  (fractions, e.g. 0.6 / 0.2 / 0.2): the split of a single video;
- `files`: whole files (videos, or runs of one experiment) are each train, validation or test:
  a dataset's own splits, e.g. the drill datasets' 4 / 2 / 2 videos.

`SplitRecord` says which file (by content hash) took which frames in which role; `train` saves it
in model.pt and `eval` reads it back so that a model is never scored on frames it was fitted on
(its training or validation frames).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from crowdflow.errors import BadInput

ROLES = ("train", "val", "test")
DEFAULT_FRACTIONS = (0.6, 0.2, 0.2)


def split_frames(n: int, fractions: tuple[float, float, float]) -> tuple[slice, slice, slice]:
    """Split n frames in time into contiguous train, validation and test parts.

    Args:
        n: number of frames.
        fractions: (train, val, test) shares, summing to 1 (e.g. (0.6, 0.2, 0.2)).

    Returns:
        three slices along time, in order, covering 0..n.
    """
    f = np.asarray(fractions, dtype=float)
    if f.shape != (3,) or (f < 0).any() or abs(f.sum() - 1.0) > 1e-6:
        raise BadInput(f"split fractions {tuple(fractions)} must be three non-negative shares summing to 1")
    a = int(round(n * f[0]))
    b = int(round(n * (f[0] + f[1])))
    return slice(0, a), slice(a, b), slice(b, n)


@dataclass(frozen=True)
class FilePart:
    """The frames [start, stop) of one fields file in one role.

    Attributes:
        name: the file's name (for messages); sha: its content hash (identity across paths).
        role: train, val or test; start, stop: frame indices along its time axis.
    """

    name: str
    sha: str
    role: str
    start: int
    stop: int
    data: str = field(default="", compare=False)  # `velocity_digest` of the file ("" in records before it)

    def to_dict(self) -> dict:
        d = {"name": self.name, "sha": self.sha, "role": self.role, "frames": [self.start, self.stop]}
        return {**d, "data": self.data} if self.data else d

    @classmethod
    def from_dict(cls, d: dict) -> FilePart:
        return cls(name=str(d["name"]), sha=str(d["sha"]), role=str(d["role"]), start=int(d["frames"][0]),
                   stop=int(d["frames"][1]), data=str(d.get("data", "")))


def velocity_digest(ds) -> str:
    """A hash of a fields Dataset's u and v as float32: the same velocities whatever the file's bytes (its
    attributes, float64, another time axis), so a re-saved copy of training fields is known as such."""
    from crowdflow.cache.hashing import hash_chunks
    from crowdflow.io import names as N

    def chunks():
        for name in (N.VAR_U, N.VAR_V):
            da = ds[name]
            yield str(da.shape).encode()
            for t in range(0, da.shape[0], 64):  # 64 frames at a time (the same bytes): no copy of the whole
                a = np.ascontiguousarray(da.isel({da.dims[0]: slice(t, t + 64)}).values, dtype=np.float32)
                yield np.where(np.isfinite(a), a, np.float32(np.nan)).tobytes()
    return hash_chunks(chunks())


@dataclass(frozen=True)
class SplitRecord:
    """Which frames of which files a model was trained and validated on (saved in model.pt).

    Attributes:
        kind: `time` (each file cut in time by `fractions`) or `files` (whole files per role).
        parts: every (file, role, frame range) used, test parts included where known.
        fractions: the time fractions (kind `time`), else None.
        dataset: the dataset whose splits these are ("" for plain files).
    """

    kind: str
    parts: tuple[FilePart, ...]
    fractions: tuple[float, float, float] | None = None
    dataset: str = ""

    def to_dict(self) -> dict:
        return {"kind": self.kind, "dataset": self.dataset,
                "fractions": None if self.fractions is None else list(self.fractions),
                "parts": [p.to_dict() for p in self.parts]}

    @classmethod
    def from_dict(cls, d: dict | None) -> SplitRecord | None:
        if not d:
            return None
        fr = d.get("fractions")
        return cls(kind=str(d["kind"]), parts=tuple(FilePart.from_dict(p) for p in d.get("parts", [])),
                   fractions=None if fr is None else tuple(float(x) for x in fr), dataset=str(d.get("dataset", "")))

    def fitted(self, sha: str, data: str = "") -> list[FilePart]:
        """The train and validation parts of the file with this content hash (or these velocities, `data`)."""
        return [p for p in self.parts if (p.sha == sha or (data and p.data == data)) and p.role in ("train", "val")]

    def describe(self) -> str:
        by = {r: [p for p in self.parts if p.role == r] for r in ROLES}
        if self.kind == "time":
            return (f"{len({p.sha for p in self.parts})} file(s) split in time "
                    + "/".join(f"{100 * f:.0f}" for f in (self.fractions or ())) + " %")
        return ", ".join(f"{r} " + "+".join(p.name for p in by[r]) for r in ROLES if by[r])


def time_record(files: list[tuple], fractions: tuple[float, float, float], dataset: str = "") -> SplitRecord:
    """Each (name, sha, n_frames[, velocity digest]) cut in time by `fractions`."""
    parts = []
    for name, sha, n, *data in files:
        for role, sl in zip(ROLES, split_frames(n, fractions)):
            if sl.stop > sl.start:
                parts.append(FilePart(name, sha, role, sl.start, sl.stop, *data))
    return SplitRecord(kind="time", parts=tuple(parts), fractions=tuple(fractions), dataset=dataset)


def files_record(files: list[tuple], roles: list[str], dataset: str = "") -> SplitRecord:
    """Whole files (name, sha, n_frames[, velocity digest]), each in its role."""
    bad = sorted(set(roles) - set(ROLES))
    if bad or len(roles) != len(files):
        raise BadInput(f"split roles {roles} must be one of {', '.join(ROLES)} per file", "fix the split")
    check_one_role(files, roles)
    parts = tuple(FilePart(name, sha, role, 0, n, *data) for (name, sha, n, *data), role in zip(files, roles))
    return SplitRecord(kind="files", parts=parts, dataset=dataset)


def check_one_role(files: list[tuple], roles: list[str]) -> None:
    """BadInput where one file (its content hash, or its velocities: a re-saved copy) takes two roles: training
    chose its best epoch on its own training frames (a pipeline's fields = [a, a], roles = ["train", "val"], exit 0),
    and eval would score a model on them."""
    seen: dict[str, tuple[str, str]] = {}
    for (name, sha, _n, *data), role in zip(files, roles):
        for key in (sha, *(d for d in data if d)):
            other, was = seen.setdefault(key, (name, role))
            if was != role:
                what = f"{name} is" if other == name else f"{other} ({was}) and {name} ({role}) hold the same fields:"
                raise BadInput(f"{what} both a {was} and a {role} file of the split",
                               "give each role fields of its own (another video or run), or leave roles out to split "
                               "each file in time")


def overlap(a: tuple[int, int], b: tuple[int, int]) -> bool:
    """Whether frame ranges [a0, a1) and [b0, b1) share a frame."""
    return max(a[0], b[0]) < min(a[1], b[1])


def check_not_fitted(record: SplitRecord | None, sha: str, frames: tuple[int, int], *, model: str,
                     fields: str | Path, data: str = "") -> None:
    """BadInput where frames [start, stop) of the file `sha` (or of the velocities `data`, a `velocity_digest`)
    were a model's training or validation frames.

    A model scored on frames it was fitted on reports an error it would not have on new data; a copy of the
    training file with one attribute changed was scored so, exit 0.
    """
    if record is None:
        return
    for p in record.fitted(sha, data):
        if overlap((p.start, p.stop), frames):
            own = ""
            if record.kind == "time" and record.fractions is not None:
                own = f"; the model's own split is --split {','.join(f'{f:g}' for f in record.fractions)}"
            seen = Path(fields).name if p.sha == sha else f"{p.name}, whose velocities {Path(fields).name} holds"
            raise BadInput(f"model {model} was {'trained' if p.role == 'train' else 'validated'} on frames "
                           f"{p.start}..{p.stop - 1} of {seen}, and the test frames "
                           f"{frames[0]}..{frames[1] - 1} include some of them",
                           "test it on frames it has not seen: a --split whose test part starts after them"
                           f"{own}, or another video")
