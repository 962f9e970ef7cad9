"""Values derived once from an immutable object (a scene, a parameter set) and reused every step.

A scene never changes and a rollout keeps its parameters, so tensors made from them (the wall
lookup's constants, the repulsion's reach) are made once per object, not once per step. Keyed by
the object's identity, held only while the object lives (a weak reference), and never stored on
the object itself (its fields stay what they were).
"""

from __future__ import annotations

import weakref
from typing import Callable, TypeVar

T = TypeVar("T")

_MEMO: dict[tuple[int, str], tuple[weakref.ref, object]] = {}


def once_per(obj: object, name: str, make: Callable[[], T]) -> T:
    """make(), computed once for (obj, name) while obj lives."""
    key = (id(obj), name)
    hit = _MEMO.get(key)
    if hit is not None and hit[0]() is obj:
        return hit[1]
    value = make()
    _MEMO[key] = (weakref.ref(obj, lambda _, k=key: _MEMO.pop(k, None)), value)
    return value
