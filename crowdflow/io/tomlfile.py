"""Reading a TOML config file (a dataset, model variant, scene or pipeline) as one checked step.

Every config reader goes through `read_toml`, so a file that is not UTF-8 text, not TOML or not
readable is one line naming it and what to do, never a UnicodeDecodeError.
"""

from __future__ import annotations

from typing import Any, Protocol

try:
    import tomllib
except ModuleNotFoundError:  # Python < 3.11
    import tomli as tomllib  # type: ignore[no-redef]

from crowdflow.errors import BadInput


class Readable(Protocol):
    def read_bytes(self) -> bytes: ...


def read_toml(source: Readable, *, what: str, hint: str = "fix or remove the file") -> dict[str, Any]:
    """The TOML table of `source` (a Path, or a packaged resource); what: how errors name it, e.g.
    `dataset config /x/mine.toml`."""
    try:
        raw = source.read_bytes()
    except OSError as exc:
        raise BadInput(f"cannot read {what} ({exc.strerror or exc})", "check the file and its permissions") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise BadInput(f"{what} is not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start})", hint) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise BadInput(f"{what} is not valid TOML ({exc})", hint) from None
