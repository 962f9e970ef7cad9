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
