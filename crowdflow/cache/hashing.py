"""Hashes for cache keys: file content (xxhash), canonical JSON of parameters."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import xxhash

_CHUNK = 1 << 22


def hash_file(path: Path) -> str:
    """xxh3-128 hex digest of a file's bytes (its content, not its path or mtime)."""
    h = xxhash.xxh3_128()
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


_EDGE = 1 << 16
_FULL_BELOW = 32 << 20
_SAMPLES = 64


def fast_hash(path: Path) -> str:
    """A cheap fingerprint checked on every cache hit: xxh3-64 of the size and the bytes.

    Files up to 32 MiB are hashed whole (milliseconds from the page cache); larger ones by their
    first and last 64 KiB and 64 evenly spaced 64 KiB blocks, which catches truncation, a file
    replaced by another and damage to headers (HDF5 superblock, zip directory) and most of the
    body. `cache verify` re-hashes every byte.
    """
    size = Path(path).stat().st_size
    h = xxhash.xxh3_64(str(size).encode())
    with open(path, "rb") as f:
        if size <= _FULL_BELOW:
            while chunk := f.read(_CHUNK):
                h.update(chunk)
            return h.hexdigest()
        step = (size - _EDGE) // (_SAMPLES + 1)
        for off in [0, *(step * i for i in range(1, _SAMPLES + 1)), size - _EDGE]:
            f.seek(off)
            h.update(f.read(_EDGE))
    return h.hexdigest()


def _canonical(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _canonical(v) for k, v in sorted(value.items())}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    if isinstance(value, float):
        if not math.isfinite(value):
            return repr(value)
        if value == 0:  # -0.0 (--roi=-0,0,...) is the same parameter as 0.0, and keyed its own entry
            return 0.0
        return float(repr(value))  # repr round-trips: 0.1 stays 0.1
    if isinstance(value, Path):
        return str(value)
    return value


def canonical_json(value: Any) -> str:
    """JSON with sorted keys and no whitespace: equal parameters give equal text."""
    return json.dumps(_canonical(value), sort_keys=True, separators=(",", ":"))


def hash_chunks(chunks) -> str:
    """xxh3-128 hex digest of a sequence of bytes-like chunks, as of their concatenation (arrays hashed a slice at a
    time, without a copy of the whole)."""
    h = xxhash.xxh3_128()
    for c in chunks:
        h.update(c)
    return h.hexdigest()


def hash_text(text: str) -> str:
    """xxh3-128 hex digest of a string."""
    return xxhash.xxh3_128(text.encode()).hexdigest()
