"""`crowdflow` and `python -m crowdflow`: the console script's entry point.

Loading the command line (typer, every verb's module, numpy) and parsing its options take a few tenths of a
second before a command's own work starts (`crowdflow.cli._group`, which turns an interrupt into one line);
a Ctrl-C or SIGTERM then came out as a traceback of the import or of typer's parsing it cut short, or as no
line at all. Here it is one line and exit 130 (143 for SIGTERM) too.
"""

from __future__ import annotations

import importlib
import signal
import sys

APP = "crowdflow.cli.main"  # the command line proper, imported under the guard


def main() -> None:
    """Import the command line and run it; an interrupt outside a command's work is one line, not a traceback."""
    before, loaded = None, False
    try:
        from crowdflow.errors import terminate_as_interrupt

        before = terminate_as_interrupt()  # held through the command: it leaves a handler it finds set alone
        run = importlib.import_module(APP).main
        loaded = True
        run()
    except KeyboardInterrupt as exc:
        from crowdflow.errors import INTERRUPTED, interrupt_word

        word, code = interrupt_word(exc)
        sys.stderr.write(f"{word}: {INTERRUPTED}\n" if loaded else
                         f"{word} while crowdflow was loading: nothing was run; run the command again\n")
        sys.exit(code)
    finally:
        if before is not None:
            signal.signal(signal.SIGTERM, before)


if __name__ == "__main__":
    main()
