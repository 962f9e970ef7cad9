"""Ctrl-C (and a prefetch child's SIGTERM) held off while a library holds a lock its own clean-up waits on.

A KeyboardInterrupt raised inside xarray's netCDF write, while its HDF5 lock is held, sends the
write's `close()` to wait on that same lock: one Ctrl-C during `crowdflow grid` hung the process
for good. Inside `deferred_interrupt()` a SIGINT or SIGTERM whose handler is Python's (the default
KeyboardInterrupt, or a handler of ours such as a prefetch child's SystemExit) is noted and handed
to that handler once the block is left, so the caller's clean-up (the temporary file, the cache's
lock) runs as for any other interrupt. A second Ctrl-C inside the block is handed on at once (the
user insists). Signals that are ignored or handled outside Python are left alone, as is a block
inside another, and a block outside the main thread, where no handler can be set.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading

_DEFERRED = (signal.SIGINT, signal.SIGTERM)
_active = threading.local()


@contextlib.contextmanager
def deferred_interrupt():
    """Run the block with SIGINT and SIGTERM deferred to its end (see the module docstring)."""
    if threading.current_thread() is not threading.main_thread() or getattr(_active, "on", False):
        yield
        return
    before = {s: signal.getsignal(s) for s in _DEFERRED}
    mine = [s for s, h in before.items() if callable(h)]  # SIG_IGN, SIG_DFL and C handlers (None) stay as they are
    caught: list[int] = []

    def note(signum, frame):
        caught.append(signum)
        if caught.count(signal.SIGINT) == 1 and signum == signal.SIGINT:
            print("finishing the file being written; press Ctrl-C again to stop at once", file=sys.stderr)
        elif signum == signal.SIGINT:  # the second Ctrl-C: hand it on now
            signal.signal(signal.SIGINT, before[signal.SIGINT])
            before[signal.SIGINT](signum, frame)

    for s in mine:
        signal.signal(s, note)
    _active.on = True
    try:
        yield
    finally:
        _active.on = False
        for s in mine:
            signal.signal(s, before[s])
    for s in dict.fromkeys(caught):  # each signal once, to the handler it had
        before[s](s, None)
