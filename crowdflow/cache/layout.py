"""How the store names what it writes under a cache root, so that nothing else is taken for its own.

    <root>/<stage>/<key[:2]>/<key>/manifest.json   an entry (its outputs beside the manifest)
    <root>/<stage>/<key[:2]>/<key>.lock            a key's lock (removed on release)
    <root>/<stage>/<key[:2]>/<key>.work/           a stage's partial results (segments)
    <root>/<stage>/<key[:2]>/.tmp-<key8>-<pid>-... an entry being written

A key is lowercase hex (32 digits); anything named otherwise is not the cache's.
"""

from __future__ import annotations

from pathlib import Path

MANIFEST = "manifest.json"
WORK_SUFFIX = ".work"
TMP_PREFIX = ".tmp-"
HEX = frozenset("0123456789abcdef")
KEY_LENGTH = 32  # hex digits of a key (xxh3-128, `crowdflow.cache.hashing`): a shorter hex name is a user's


def is_prefix(name: str) -> bool:
    """Whether a folder name is one of the store's `<key[:2]>/` folders."""
    return len(name) == 2 and set(name) <= HEX


def is_key(name: str, prefix: str) -> bool:
    """Whether `name` is a cache key as the store files it under `<stage>/<prefix>/` (32 hex digits, starting with
    prefix): `docs/ab/abc/manifest.json` of a web project is not an entry."""
    return is_prefix(prefix) and len(name) == KEY_LENGTH and name.startswith(prefix) and set(name) <= HEX


def is_temporary(path: Path) -> bool:
    """Whether a name is one `Store.tempdir` gives (`.tmp-<key8>-...`, 8 hex digits)."""
    rest = path.name[len(TMP_PREFIX):]
    return path.name.startswith(TMP_PREFIX) and len(rest) > 9 and set(rest[:8]) <= HEX and rest[8] == "-"
