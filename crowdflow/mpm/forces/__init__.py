"""Force terms behind a name registry: the scene / model config lists the terms it uses.

Each term is one module with a function `contribution(ctx) -> Contribution`; a term that is not
listed is never called (it costs nothing). An unknown name is a `BadInput` that lists the valid
ones (jax-cfd's forcings, in spirit).

    stress       weakly compressible crowd stress G_p (eq. 8-9)
    repulsion    exponential resistance -k log(d) with the traction projection (eq. 10-11)
    goal         goal attraction m (v_d e_pg - v) / tau (sec. 3.5)
    centripetal  m |v|^2 / r towards the scene's centre (sec. 3.5)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from crowdflow.errors import BadInput
from crowdflow.mpm.forces.base import Contribution, ForceContext, force_context


@dataclass(frozen=True)
class Term:
    """A registered force term.

    Attributes:
        name: the name configs use.
        kind: `material` (model config) or `body` (scene).
        contribution: fn(ctx) -> Contribution.
        summary: one line for listings.
    """

    name: str
    kind: str
    contribution: Callable[[ForceContext], Contribution]
    summary: str


def _registry() -> dict[str, Term]:
    from crowdflow.mpm.forces import centripetal, goal, repulsion, stress
    terms = [
        Term("stress", "material", stress.contribution, "weakly compressible crowd stress (eq. 8-9)"),
        Term("repulsion", "material", repulsion.contribution,
             "exponential resistance with traction projection (eq. 10-11)"),
        Term("goal", "body", goal.contribution, "goal attraction (sec. 3.5)"),
        Term("centripetal", "body", centripetal.contribution, "centripetal force around a centre (sec. 3.5)"),
    ]
    return {t.name: t for t in terms}


_TERMS: dict[str, Term] | None = None


def registry() -> dict[str, Term]:
    """name -> Term, in the order the step evaluates them (stress before repulsion)."""
    global _TERMS
    if _TERMS is None:
        _TERMS = _registry()
    return _TERMS


def valid_names() -> list[str]:
    return list(registry())


def check_terms(names) -> tuple[str, ...]:
    """The names as a tuple, or BadInput naming the unknown one(s) and listing the valid ones."""
    names = tuple(names)
    reg = registry()
    bad = [n for n in names if n not in reg]
    if bad:
        raise BadInput(f"unknown force term {', '.join(repr(b) for b in bad)}",
                       f"valid terms: {', '.join(reg)}")
    return names


def terms_in_order(names) -> list[Term]:
    """The registered terms named, once each, in registry order."""
    wanted = set(check_terms(names))
    return [t for n, t in registry().items() if n in wanted]


__all__ = ["Contribution", "ForceContext", "force_context", "Term", "check_terms", "registry", "terms_in_order", "valid_names"]
