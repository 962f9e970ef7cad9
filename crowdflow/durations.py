"""The one reader of durations and times: `10s`, `500ms`, `2min`, `1.5` (seconds), `0.5 s`.

Every option and config value that is a time (`--horizon`, `--start`, `--duration`, `--clip`,
`--times`, event times, a pipeline's `horizon = "2s"`) goes through `parse_duration`. A number
(int or float, e.g. from TOML) is seconds. Anything that is not a finite duration of the allowed
sign (`inf`, `nan`, `1e400`, a negative time, a word) or longer than `LONGEST` is a `BadInput` naming the option.
"""

from __future__ import annotations

import math
import re

from crowdflow.errors import BadInput

UNITS = {"ms": 1e-3, "s": 1.0, "sec": 1.0, "min": 60.0}
EXAMPLE = "write e.g. 10s, 500ms, 2min or 1.5 (seconds)"
LONGEST = 1e8  # s, about three years: no video, forecast or budget spans more (1e308 s overflowed frame counts)
_TEXT = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*(ms|sec|min|s)?\s*$")


def _in_seconds(text: str, unit: str) -> float:
    """The number `text` in `unit` as seconds, in decimal arithmetic: 700 * 1e-3 is 0.7000000000000001 and 0.03 * 60
    is 1.7999999999999998, so `700ms` and `0.7s`, `0.03min` and `1.8s` keyed two cache entries each."""
    import decimal

    try:
        return float(decimal.Decimal(text) * decimal.Decimal(str(UNITS[unit])))
    except (decimal.InvalidOperation, OverflowError):
        return float(text) * UNITS[unit]


def parse_duration(text: str | float | int, *, what: str = "duration", zero: bool = False) -> float:
    """`text` in seconds.

    Args:
        text: `10s`, `500ms`, `2min`, `1.5`, or a number of seconds.
        what: the option or key, for the message (`--horizon`).
        zero: allow 0 (a start time); otherwise the duration must be > 0.

    Returns:
        seconds, finite, > 0 (>= 0 with `zero`).
    """
    if isinstance(text, bool):
        raise BadInput(f"{what} {text!r} is not a duration", EXAMPLE)
    if isinstance(text, (int, float)):
        seconds = float(text)
    else:
        m = _TEXT.match(str(text).lower())
        if not m:
            raise BadInput(f"{what} {text!r} is not a duration", EXAMPLE)
        seconds = _in_seconds(m.group(1), m.group(2) or "s")
    if not math.isfinite(seconds):
        raise BadInput(f"{what} {text!r} is not a finite duration", EXAMPLE)
    if seconds < 0 or (seconds == 0 and not zero):
        bound = ">= 0" if zero else "> 0"
        raise BadInput(f"{what} {text!r} must be {bound} seconds", EXAMPLE)
    if seconds > LONGEST:
        raise BadInput(f"{what} {text!r} is {seconds:.3g} s, longer than any recording ({LONGEST:g} s is three years)",
                       EXAMPLE)
    return seconds


def optional_duration(text: str | float | None, *, what: str, zero: bool = False) -> float | None:
    """`parse_duration`, with None (not given) passed through."""
    return None if text is None else parse_duration(text, what=what, zero=zero)
