"""What kind of file a path holds, from its first bytes, before a library is handed it.

netCDF4 and HDF5 libraries crash (segfault) or raise obscure errors on files of another kind, so
every reader asks here first: `require_kind(path, "fields")` raises a BadInput that names what
the file is and what was expected. Kinds: `empty`, `hdf5` (netCDF-4 is HDF5), `netcdf3`, `zip`
(torch checkpoints), `pickle`, `sqlite`, `png`, `video` (MP4 / MOV, AVI, Matroska / WebM, MPEG-TS, FLV),
`text`, `other`.
"""

from __future__ import annotations

import codecs
from pathlib import Path

from crowdflow.errors import BadInput

_HDF5 = b"\x89HDF\r\n\x1a\n"
_MAGIC = [
    (b"CDF\x01", "netcdf3"), (b"CDF\x02", "netcdf3"), (b"CDF\x05", "netcdf3"),
    (b"PK\x03\x04", "zip"), (b"SQLite format 3\x00", "sqlite"), (b"\x89PNG", "png"),
]
_HEAD = 4099  # bytes read: 4 KiB and the 3 a UTF-8 character may carry past it
_HDF5_OFFSETS = (0, 512, 1024, 2048)  # the superblock may follow a user block of 512 * 2^k bytes
_FROM_VIDEO = {"flow": "run `crowdflow extract {path}` first (its optical flow is the flow.h5)",
               "fields": "run `crowdflow extract {path}` and then `crowdflow grid` (its velocity fields are the "
                         "fields.nc)"}

_EXPECT = {
    "fields": ("a readable netCDF file (fields.nc)", ("hdf5", "netcdf3"), "pass a fields.nc written by `crowdflow grid`"),
    "flow": ("an HDF5 file (flow.h5)", ("hdf5",), "pass a flow.h5 written by `crowdflow extract`"),
    "model": ("a readable model checkpoint (model.pt)", ("zip", "pickle"), "pass a model.pt written by `crowdflow train`"),
}


def _is_video(head: bytes) -> bool:
    """Whether the first bytes are those of a common video container (a video given where a stage's file was
    asked for, the first thing a new user types: `crowdflow grid video.mp4`)."""
    return (head[4:8] == b"ftyp"  # ISO base media: MP4, MOV, M4V, 3GP
            or (head[:4] == b"RIFF" and head[8:12] == b"AVI ") or head[:4] == b"\x1a\x45\xdf\xa3"  # AVI, Matroska
            or head[:3] == b"FLV" or (len(head) > 376 and head[0] == head[188] == head[376] == 0x47))  # FLV, MPEG-TS


def sniff(path: Path) -> str:
    """The kind of file at path, from its first bytes (see the module docstring)."""
    with open(path, "rb") as f:
        head = f.read(_HEAD + 1)  # one byte more: whether the file goes on past what is decoded
    if not head:
        return "empty"
    for off in _HDF5_OFFSETS:
        if head[off:off + 8] == _HDF5:
            return "hdf5"
    for magic, kind in _MAGIC:
        if head.startswith(magic):
            return kind
    if _is_video(head):
        return "video"
    if head[:1] == b"\x80" and head[1:2] in (b"\x02", b"\x03", b"\x04", b"\x05"):
        return "pickle"
    try:  # incremental: a character cut by the 4096-byte read is no decoding error
        codecs.getincrementaldecoder("utf-8")().decode(head[:_HEAD], final=len(head) <= _HEAD)
        return "text"
    except UnicodeDecodeError:
        return "other"


def describe_kind(kind: str) -> str:
    return {"empty": "an empty (zero-byte) file", "hdf5": "an HDF5 / netCDF-4 file", "netcdf3": "a netCDF-3 file",
            "zip": "a zip archive (a torch checkpoint?)", "pickle": "a Python pickle", "sqlite": "an SQLite database",
            "png": "a PNG image", "video": "a video", "text": "a text file",
            "other": "a binary file of an unknown kind"}.get(kind, kind)


def require_kind(path: Path, expected: str) -> str:
    """The file's kind, or a BadInput where it cannot be `expected` (`fields`, `flow`, `model`)."""
    path = Path(path)
    what, kinds, hint = _EXPECT[expected]
    try:
        kind = sniff(path)
    except OSError as exc:
        raise BadInput(f"cannot read {path} ({exc.strerror})", "check the path and its permissions") from exc
    if kind not in kinds:
        if kind == "video" and expected in _FROM_VIDEO:
            hint = _FROM_VIDEO[expected].format(path=path)
        raise BadInput(f"{path} is {describe_kind(kind)}, not {what}", hint)
    return kind


def hdf5_layout(path: Path) -> tuple[set[str], bool]:
    """The names of an HDF5 file's root datasets, and whether it looks like netCDF-4 (h5py, read only).

    Raises BadInput where HDF5 cannot open it (a truncated or damaged file).
    """
    import h5py

    try:
        with h5py.File(path, "r") as h5:
            names = {k for k, v in h5.items() if isinstance(v, h5py.Dataset)}
            is_nc = "_NCProperties" in h5.attrs or any("DIMENSION_LIST" in h5[k].attrs or "CLASS" in h5[k].attrs
                                                       for k in names)
    except Exception as exc:  # h5py raises OSError, RuntimeError, KeyError on damaged metadata
        raise BadInput(f"{path} is a damaged or truncated HDF5 file ({str(exc).split('(')[0].strip()})",
                       "write it again, or pass another file") from exc
    return names, is_nc


def check_fields_file(path: Path, require: tuple[str, ...] = ()) -> None:
    """BadInput unless path can be a netCDF fields file holding the `require`d variables.

    A flow.h5 (HDF5 with a `flow` dataset and no netCDF dimensions) is named as such: netCDF4 would
    crash on it.
    """
    kind = require_kind(path, "fields")
    if kind != "hdf5":
        return
    names, is_nc = hdf5_layout(path)
    if "flow" in names and not is_nc:
        raise BadInput(f"{path} is a flow.h5 (optical flow), not a fields.nc",
                       "grid it first: `crowdflow grid` turns a flow.h5 into fields.nc")
    if not is_nc:
        raise BadInput(f"{path} is an HDF5 file without netCDF dimensions, not a fields.nc",
                       "pass a fields.nc written by `crowdflow grid` (dims time, y, x; variables u, v)")
    missing = [v for v in require if v not in names]
    if missing:
        raise BadInput(f"{path} has no variable(s) {', '.join(missing)}",
                       "pass a fields.nc written by `crowdflow grid` (dims time, y, x; variables u, v)")
