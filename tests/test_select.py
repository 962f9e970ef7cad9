"""`train --select`: the simplest variant within 2 % of the best validation Errvel."""

from __future__ import annotations

import math

import pytest

from crowdflow.errors import BadInput, NumericalError
from crowdflow.evaluate.select import render_selection, select_variant


def test_picks_the_simpler_variant_when_two_score_alike():
    sel = select_variant({"full": 0.1000, "crowd-active": 0.1010, "crowd": 0.1019, "fluid": 0.2})
    assert sel.best == "full"
    assert sel.chosen == "crowd"  # 1.9 % above the best, and simpler than crowd-active
    assert "within 2 % of the best (full" in sel.reason
    assert [c.name for c in sel.table] == ["fluid", "crowd", "crowd-active", "full"]


def test_keeps_the_best_when_nothing_simpler_is_close():
    sel = select_variant({"full": 0.100, "crowd-active": 0.103, "fluid": 0.5})
    assert sel.chosen == "full" == sel.best
    assert "no simpler variant" in sel.reason


def test_tolerance_edge_is_inclusive():
    assert select_variant({"full": 1.0, "crowd": 1.02}).chosen == "crowd"
    assert select_variant({"full": 1.0, "crowd": 1.0201}).chosen == "full"


def test_failed_variants_are_shown_but_never_chosen():
    sel = select_variant({"fluid": math.nan, "crowd": 0.3, "full": 0.31})
    assert sel.chosen == "crowd"
    assert math.isnan(sel.table[0].val_errvel) and not sel.table[0].within
    with pytest.raises(NumericalError, match="non-finite"):
        select_variant({"fluid": math.inf, "full": math.nan})


def test_unknown_variants_order_by_parameters():
    sel = select_variant({"big": 1.0, "small": 1.01}, n_params={"big": 10_000, "small": 10})
    assert sel.chosen == "small"


def test_table_renders_and_empty_is_bad_input():
    from rich.console import Console

    con = Console(record=True, width=120)
    con.print(render_selection(select_variant({"full": 1.0, "crowd": 1.01}, n_params={"full": 5, "crowd": 3})))
    text = con.export_text()
    assert "chosen" in text and "+1.0 %" in text
    with pytest.raises(BadInput):
        select_variant({})


def test_the_table_shows_enough_decimals_to_agree_with_its_verdict():
    """3.29 against 3.225 is +2.016 %: the table said +2.0 % beside `within: no` and 'no simpler variant is within
    2 %'."""
    from rich.console import Console

    sel = select_variant({"crowd": 3.29, "full": 3.225})
    assert sel.chosen == "full" and "no simpler variant is within 2 %" in sel.reason
    con = Console(record=True, width=120)
    con.print(render_selection(sel))
    row = next(ln for ln in con.export_text().splitlines() if "crowd" in ln)
    assert "+2.02 %" in row and "no" in row.split("%")[1]
    assert "+1.0 %" in select_variant({"crowd": 1.01, "full": 1.0}).reason  # one decimal where that agrees
