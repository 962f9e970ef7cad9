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


def _canonical(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _canonical(v) for k, v in sorted(value.items())}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    if isinstance(value, float):
        if not math.isfinite(value):
            return repr(value)
        return float(repr(value))  # repr round-trips: 0.1 stays 0.1
    if isinstance(value, Path):
        return str(value)
    return value


def canonical_json(value: Any) -> str:
    """JSON with sorted keys and no whitespace: equal parameters give equal text."""
    return json.dumps(_canonical(value), sort_keys=True, separators=(",", ":"))


def hash_text(text: str) -> str:
    """xxh3-128 hex digest of a string."""
    return xxhash.xxh3_128(text.encode()).hexdigest()
