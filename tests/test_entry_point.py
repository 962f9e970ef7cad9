"""The console script's entry point (`crowdflow.__main__`): a Ctrl-C or SIGTERM while the command line loads
is one line and the shell's exit code, not the traceback of the import it cut short."""

from __future__ import annotations

import signal
import subprocess
import sys

import pytest

# The command line's import held open at a known point, so that the signal lands inside it for certain.
_SLOW_LOAD = """
import importlib.abc, sys, time
class Hold(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name == "crowdflow.cli.analyze":  # one verb's module, imported while crowdflow.cli.main loads
            print("loading", flush=True)
            time.sleep(60)
        return None
sys.meta_path.insert(0, Hold())
sys.argv = ["crowdflow", "--version"]
from crowdflow.__main__ import main
main()
"""


def _start() -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", _SLOW_LOAD], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert p.stdout.readline().strip() == "loading"
    return p


@pytest.mark.parametrize("sig, code, word", [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")])
def test_a_signal_while_the_command_line_loads_is_one_line(sig, code, word):
    p = _start()
    p.send_signal(sig)
    _, err = p.communicate(timeout=60)
    assert p.returncode == code, err
    assert err.strip() == f"{word} while crowdflow was loading: nothing was run; run the command again"


def test_an_interrupt_outside_a_command_but_after_loading_says_where_the_work_stands(monkeypatch, capsys):
    import crowdflow.__main__ as entry
    import crowdflow.cli.main as cli

    def parsing_cut_short():  # typer reading the signature of a verb, before the command's own work starts
        raise KeyboardInterrupt
    monkeypatch.setattr(cli, "main", parsing_cut_short)
    with pytest.raises(SystemExit) as stop:
        entry.main()
    assert stop.value.code == 130
    assert capsys.readouterr().err.startswith("interrupted: the stages finished so far are in the cache")


def test_python_dash_m_runs_the_command_line():
    r = subprocess.run([sys.executable, "-m", "crowdflow", "--version"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.startswith("crowdflow "), r.stderr


@pytest.mark.parametrize("code, word", [(130, "interrupted"), (143, "terminated")])
def test_a_signal_while_the_options_are_parsed_is_one_line(monkeypatch, capsys, code, word):
    """typer turned a KeyboardInterrupt while it parsed the options into a silent exit 130, SIGTERM's too
    (review, helper-75)."""
    import sys as system

    from typer.core import TyperGroup

    import crowdflow.__main__ as entry
    from crowdflow.errors import Terminated

    def cut_short(self, ctx, args):
        raise Terminated if code == 143 else KeyboardInterrupt
    monkeypatch.setattr(TyperGroup, "parse_args", cut_short)
    monkeypatch.setattr(system, "argv", ["crowdflow", "cache", "list"])
    with pytest.raises(SystemExit) as stop:
        entry.main()
    assert stop.value.code == code
    assert " ".join(capsys.readouterr().err.split()) == (f"{word} while crowdflow read its options: nothing was run; "
                                                          "run the command again")
