"""The README's commands, as a user types them, through real subprocesses."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "crowdflow.cli.main"]


def _readme_block() -> list[str]:
    text = (REPO / "README.md").read_text()
    block = re.search(r"## Set up, run, test.*?```bash\n(.*?)```", text, re.S).group(1)
    return [line.split("#")[0].strip() for line in block.strip().splitlines()]


def test_ci_runs_exactly_the_readme_set_up_and_test_commands():
    setup, demo, tests = _readme_block()
    ci = (REPO / ".ci" / "run").read_text()
    for part in setup.split("&&"):
        assert part.strip() in ci
    assert tests in ci and demo == ".venv/bin/crowdflow demo"


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "CROWDFLOW_CACHE": str(cwd / "cache")}
    return subprocess.run(CLI + args, cwd=cwd, env=env, capture_output=True, text=True, timeout=900)


MINI = """
[[stage]]
name = "synth"
scene = "demo"
start = 10.0
duration = 3.0

[[stage]]
name = "extract"

[[stage]]
name = "grid"

[[stage]]
name = "train"
model = "fluid"
epochs = 1
radius = 8

[[stage]]
name = "predict"
start = 1.0
horizon = "0.5s"
trials = 1

[[stage]]
name = "eval"
horizon = "0.5s"
trials = 1
baselines = "persistence,mean-field"
"""


def test_a_short_demo_chain_runs_end_to_end_then_is_all_cache_hits(tmp_path):
    (tmp_path / "mini.toml").write_text(MINI)
    first = _run(["run", "mini.toml"], tmp_path)
    assert first.returncode == 0, first.stdout + first.stderr
    for stage in ("synth", "extract", "grid", "train", "predict", "eval"):
        assert re.search(rf"^{stage}\s+computed", first.stdout, re.M), (stage, first.stdout)
    assert "persistence" in first.stdout and "fluid" in first.stdout  # the eval table
    second = _run(["run", "mini.toml"], tmp_path)
    assert second.returncode == 0 and "6 stage(s), 6 cached, 0 computed" in second.stdout


@pytest.mark.slow
def test_crowdflow_demo_runs_from_nothing(tmp_path):
    r = _run(["demo"], tmp_path)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "0 cached" in r.stdout and "full" in r.stdout
