"""Model only what a scene needs: pick the simplest variant whose validation Errvel is near the best.

`crowdflow train --select` trains the ablation ladder and calls `select_variant` with each
variant's validation Errvel: the simplest variant (earliest in `LADDER`, then fewest parameters)
whose error is within `tolerance` (2 %) of the best is kept, and the table it decided from is
returned with a one-line reason.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from crowdflow.errors import BadInput, NumericalError

LADDER = ("fluid", "fluid-learned", "crowd", "crowd-active", "full")  # simplest first (supp. table 4)
TOLERANCE = 0.02


@dataclass(frozen=True)
class Candidate:
    """One row of the decision table.

    Attributes:
        name: the variant; rank: its place in the order of simplicity (0 = simplest).
        n_params: learned parameters (None when unknown); val_errvel: validation Errvel.
        excess: val_errvel / best - 1 (NaN for a failed variant); within: excess <= tolerance.
    """

    name: str
    rank: int
    n_params: int | None
    val_errvel: float
    excess: float
    within: bool


@dataclass(frozen=True)
class Selection:
    """The chosen variant, the best-scoring one, the table (simplest first) and why."""

    chosen: str
    best: str
    tolerance: float
    table: tuple[Candidate, ...]
    reason: str

    def to_dict(self) -> dict:
        return {"chosen": self.chosen, "best": self.best, "tolerance": self.tolerance, "reason": self.reason,
                "table": [c.__dict__ for c in self.table]}


def simplicity_order(names: Sequence[str], n_params: Mapping[str, int] | None = None) -> list[str]:
    """Ladder variants in ladder order, then any other by parameter count, then name."""
    n_params = n_params or {}

    def key(n: str):
        return (LADDER.index(n) if n in LADDER else len(LADDER), n_params.get(n, math.inf), n)
    return sorted(names, key=key)


def select_variant(val_errvel: Mapping[str, float], *, n_params: Mapping[str, int] | None = None,
                   tolerance: float = TOLERANCE) -> Selection:
    """The simplest variant whose validation Errvel is within `tolerance` of the best.

    Args:
        val_errvel: variant name -> validation Errvel (NaN / inf for a variant that failed).
        n_params: variant name -> learned parameters (breaks ties outside the ladder; shown).
        tolerance: relative margin (0.02 = 2 %).
    """
    if not val_errvel:
        raise BadInput("no variant to select from", "train at least one variant of the ladder")
    if not 0 <= tolerance < 1:
        raise BadInput(f"selection tolerance {tolerance:g} must be in [0, 1)", "the default is 0.02 (2 %)")
    finite = {n: float(e) for n, e in val_errvel.items() if e is not None and math.isfinite(e) and e >= 0}
    if not finite:
        raise NumericalError("every variant's validation Errvel is non-finite, so none can be selected",
                             "check the training logs; try fewer substeps or a smaller learning rate")
    best = min(finite, key=lambda n: (finite[n], simplicity_order(list(finite), n_params).index(n)))
    b = finite[best]
    order = simplicity_order(list(val_errvel), n_params)
    table = []
    for rank, name in enumerate(order):
        e = finite.get(name, math.nan)
        excess = (e / b - 1.0) if b > 0 else (0.0 if e == 0 else math.inf)
        within = math.isfinite(e) and excess <= tolerance + 1e-12
        table.append(Candidate(name=name, rank=rank, n_params=(n_params or {}).get(name), val_errvel=e,
                               excess=excess if math.isfinite(e) else math.nan, within=within))
    chosen = next(c for c in table if c.within)
    if chosen.name == best:
        reason = (f"{best} has the lowest validation Errvel ({b:.4g}) and no simpler variant is within "
                  f"{100 * tolerance:g} % of it")
    else:
        reason = (f"{chosen.name} is within {100 * tolerance:g} % of the best ({best}, {b:.4g}): "
                  f"{chosen.val_errvel:.4g}, {excess_text(chosen.excess, tolerance)}, and simpler")
    return Selection(chosen=chosen.name, best=best, tolerance=tolerance, table=tuple(table), reason=reason)


def excess_text(excess: float, tolerance: float) -> str:
    """`+2.02 %`: the excess over the best with as many decimals (one at least) as it takes to fall on the same side
    of the tolerance as the value does. 3.29 against 3.225 (+2.016 %) showed as +2.0 % beside `within: no`."""
    pct, limit = 100 * excess, 100 * tolerance
    within = excess <= tolerance + 1e-12  # as select_variant decides
    for digits in range(1, 7):
        shown = round(pct, digits)
        if (shown <= limit) == within:
            break
    return f"{pct:+.{digits}f} %"


def render_selection(sel: Selection):
    """The decision table as a rich Table (the chosen row marked)."""
    from rich.table import Table

    t = Table(title=f"--select: simplest variant within {100 * sel.tolerance:g} % of the best validation Errvel",
              title_justify="left")
    for col in ("variant", "params", "val Errvel", "vs best", "within", ""):
        t.add_column(col, justify="left" if col in ("variant", "") else "right")
    for c in sel.table:
        mark = "[bold green]chosen[/]" if c.name == sel.chosen else ("best" if c.name == sel.best else "")
        t.add_row(c.name, "-" if c.n_params is None else f"{c.n_params:,}",
                  "failed" if math.isnan(c.val_errvel) else f"{c.val_errvel:.4g}",
                  "-" if math.isnan(c.excess) else excess_text(c.excess, sel.tolerance), "yes" if c.within else "no",
                  mark)
    return t
