"""`crowdflow ... | head`: a reader that goes away ends the run quietly, never in a traceback."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

_MAIN = "from crowdflow.cli.main import main; main()"
# A verb that writes with plain print (not rich): the boundary must not call the lost reader an error.
_PRINTS = """
import sys
from crowdflow.cli.main import app, main
@app.command("spam")
def spam():
    for i in range(200000):
        print(f"line {i}")
sys.argv = ["crowdflow", "spam"]
main()
"""


def _fake_cache(root: Path, n: int) -> None:
    for i in range(n):
        key = hashlib.sha256(str(i).encode()).hexdigest()
        entry = root / "grid" / key[:2] / key
        entry.mkdir(parents=True)
        (entry / "manifest.json").write_text(json.dumps({"outputs": {}, "label": f"video{i}.mp4", "created": i}))


def _into_closed_pipe(args: list[str]) -> tuple[int, str]:
    """Run with stdout into a pipe whose reader has already gone (what `| head -1` leaves)."""
    p = subprocess.Popen([sys.executable, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()
    err = p.stderr.read().decode()
    return p.wait(timeout=120), err


@pytest.mark.parametrize("case", ["cache-list", "datasets", "print", "version"])
def test_a_lost_reader_ends_quietly(tmp_path, case):
    if case == "cache-list":
        _fake_cache(tmp_path / "c", 400)
        args = ["-c", f"import sys; sys.argv = ['crowdflow', 'cache', 'list', '--cache-dir', '{tmp_path / 'c'}']; "
                + _MAIN]
    elif case == "datasets":
        args = ["-c", "import sys; sys.argv = ['crowdflow', 'datasets']; " + _MAIN]
    elif case == "version":
        args = ["-c", "import sys; sys.argv = ['crowdflow', '--version']; " + _MAIN]
    else:
        args = ["-c", _PRINTS]
    rc, err = _into_closed_pipe(args)
    assert "Traceback" not in err and "BrokenPipe" not in err and "error:" not in err, err
    assert "Exception ignored" not in err, err
    assert rc == 1  # as Python itself on EPIPE, and the output was cut short


def test_head_reads_the_first_line_and_nothing_else_is_said(tmp_path):
    _fake_cache(tmp_path / "c", 2000)
    cmd = (f"{sys.executable} -c \"import sys; sys.argv = ['crowdflow', 'cache', 'list', '--cache-dir', "
           f"'{tmp_path / 'c'}']; {_MAIN}\" | head -1")
    r = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.count("\n") == 1 and "cache" in r.stdout
    assert r.stderr == "", r.stderr
