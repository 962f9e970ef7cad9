"""`crowdflow train --select`: the whole ladder trained, the simplest near-best variant kept."""

from __future__ import annotations

from typer.testing import CliRunner

from crowdflow.cli.main import app
from crowdflow.io.fields import write_fields
from crowdflow.learn.checkpoint import load_checkpoint
from crowdflow.evaluate.select import LADDER
from tests.test_train import drifting_blob


def test_select_trains_the_ladder_and_keeps_the_chosen_variant(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write_fields(drifting_blob(24), tmp_path / "f.nc")
    args = ["train", "--fields", "f.nc", "--select", "--epochs", "1", "--radius", "0.3", "--clip", "0.3s",
            "--clips-per-epoch", "1", "-o", "chosen.pt"]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "--select keeps" in r.output
    for name in LADDER:
        assert name in r.output
    sizes = [ln.split()[1].rstrip(":") for ln in r.output.splitlines() if "parameters (the paper" in ln]
    assert sizes == list(LADDER), sizes  # each rung's size before it trains (it said full's alone, first)
    chosen = r.output.split("--select keeps")[1].split()[0]
    assert chosen in LADDER
    assert load_checkpoint(tmp_path / "chosen.pt").variant.name == chosen
