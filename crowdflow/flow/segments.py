"""Long videos in segments: the plan, the segment files in a work folder, the disk-space estimate.

A video's kept frame pairs are numbered by their first frame's place j in the chosen window
(0-based, j = 0, every, 2 every, ...). Segment i holds the pairs with i S <= j < (i + 1) S,
S = `frames` of the plan (a multiple of `every`, so no segment is empty). Each segment is a
small flow.h5 of its own, written under a temporary name and renamed into place once complete,
so a segment file that exists is finished; it is checked (its index and pair count) before it
is trusted. A killed run leaves its finished segments in the work folder and the next run
computes only the rest; `join_flow_files` copies their compressed chunks into one flow.h5.

Everything here is a pure function of (video, parameters, segment index), so a distributed
runner can hand segments out as tasks and join them afterwards.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from crowdflow.errors import BadInput
from crowdflow.io import names as N
from crowdflow.io.codecs import get_codec

SEGMENT_PREFIX = "segment-"
PLAN_FILE = "segments.json"
MASK_FILE = "mask.npz"  # the sampled crowd mask of a run, kept for its resumed segments
ATTR_SEGMENT = "segment"  # flow.h5 attribute of a segment file: its index
ATTR_SEGMENT_PAIRS = "segment_pairs"  # and its pair count, checked before the file is trusted
MASK_RATIO = 10.0  # expected compression of a 0/1 crowd mask (measured 20-60 on vtest.avi and renders)


@dataclass(frozen=True)
class SegmentPlan:
    """How a window of a video is cut.

    Attributes:
        frames: S, window frames per segment (a multiple of `every`).
        seconds: the segment length asked for (s).
    """

    frames: int
    seconds: float

    @classmethod
    def make(cls, seconds: float, fps: float, every: int) -> SegmentPlan:
        """S = seconds x fps frames (25 fps where the container gives none), rounded up to a multiple of every."""
        per = max(1, round(seconds * (fps if fps > 0 else 25.0)))
        return cls(frames=every * math.ceil(per / every), seconds=float(seconds))

    def index(self, j: int) -> int:
        """The segment of the pair whose first frame is window frame j."""
        return j // self.frames

    def to_json(self) -> str:
        return json.dumps({"frames": self.frames, "seconds": self.seconds}, sort_keys=True)


def planned_seconds(work: Path) -> float | None:
    """The segment length (s) of the plan in a work folder, None where there is none (or unreadable)."""
    try:
        return float(json.loads((Path(work) / PLAN_FILE).read_text())["seconds"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def segment_path(work: Path, i: int) -> Path:
    return Path(work) / f"{SEGMENT_PREFIX}{i:06d}.h5"


def temporary_path(final: Path) -> Path:
    """Where a segment is written before it is complete (renamed to `final` when it is)."""
    return final.with_name(f".tmp-{os.getpid()}-{final.name}")


def segment_ok(path: Path, i: int) -> bool:
    """Whether a segment file is complete: readable, its index i, as many pairs as it says."""
    try:
        with h5py.File(path, "r") as f:
            n = int(f.attrs.get(ATTR_SEGMENT_PAIRS, -1))
            return (int(f.attrs.get(ATTR_SEGMENT, -1)) == i and n > 0 and f[N.H5_FLOW].shape[0] == n
                    and f[N.H5_TIME].shape == (n,) and f[N.H5_DT].shape == (n,))
    except (OSError, KeyError, ValueError):
        return False


def open_work(work: Path, plan: SegmentPlan, *, temporaries: bool = True) -> dict[int, Path]:
    """The finished segments in a work folder, {index: path}; a folder of another plan is emptied.

    Temporary files of killed writers (temporaries=False: left, for segment tasks that may be
    writing them now to sweep under their locks) and segments that fail `segment_ok` are removed.
    """
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    plan_file = work / PLAN_FILE
    if plan_file.is_file() and plan_file.read_text() != plan.to_json():
        for p in work.iterdir():
            p.unlink() if p.is_file() else shutil.rmtree(p, ignore_errors=True)
    if not plan_file.is_file():
        tmp = work / f".tmp-{os.getpid()}-{PLAN_FILE}"
        tmp.write_text(plan.to_json())
        os.replace(tmp, plan_file)
    done: dict[int, Path] = {}
    for p in sorted(work.glob(f".tmp-*-{SEGMENT_PREFIX}*.h5")) if temporaries else []:
        p.unlink(missing_ok=True)
    for p in sorted(work.glob(f"{SEGMENT_PREFIX}*.h5")):
        stem = p.stem[len(SEGMENT_PREFIX):]
        if stem.isdigit() and segment_ok(p, int(stem)):
            done[int(stem)] = p
        else:
            p.unlink(missing_ok=True)
    return done


def save_mask(work: Path, mask, used: str) -> None:
    """Keep a sampled crowd mask and its description (sampling it decodes the whole window), so a
    resumed run masks its segments as the first run did; masks without state are not kept."""
    from crowdflow.flow.mask import mask_state

    state = mask_state(mask)
    if state is None:
        return
    tmp = Path(work) / f".tmp-{os.getpid()}-{MASK_FILE}"
    with open(tmp, "wb") as fh:
        np.savez(fh, used=np.asarray(used), **state)
    os.replace(tmp, Path(work) / MASK_FILE)


def load_mask(work: Path | None, *, threshold: float):
    """(mask, description) kept by `save_mask`, or None (none kept, or unreadable: then sampled again)."""
    from crowdflow.flow.mask import mask_from_state

    p = None if work is None else Path(work) / MASK_FILE
    if p is None or not p.is_file():
        return None
    try:
        with np.load(p) as z:
            state = {k: z[k] for k in z.files if k != "used"}
            used = str(z["used"])
        return mask_from_state(state, threshold=threshold), used
    except (OSError, ValueError, KeyError):
        p.unlink(missing_ok=True)
        return None


def expected_bytes(pairs: int, height: int, width: int, *, codec: str, with_mask: bool) -> float:
    """Bytes on disk of `pairs` flow frames [H, W, 2] float16 (+ masks) at the codec's expected ratio."""
    per = height * width * 2 * 2 / get_codec(codec).expected_ratio
    if with_mask:
        per += height * width / MASK_RATIO
    return pairs * per


def check_space(folder: Path, need: float, *, what: str) -> None:
    """Fail early where the filesystem of `folder` has less free space than `need` bytes (x a margin)."""
    from crowdflow.limits import check_disk

    check_disk(folder, need, what=what, keep_work=True,
               hint="free space, pass --cache-dir on a larger disk, or extract less "
                    "(--duration, --every 2, --scale 0.5, --codec blosc-zstd)")
