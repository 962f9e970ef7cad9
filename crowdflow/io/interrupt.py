"""Ctrl-C held off while a library holds a lock it would wait on again in its own clean-up.

A KeyboardInterrupt raised inside xarray's netCDF write, while its HDF5 lock is held, sends the
write's `close()` to wait on that same lock: one Ctrl-C during `crowdflow grid` hung the process
for good. Inside `deferred_interrupt()` a SIGINT is noted instead of raised, and raised as the
KeyboardInterrupt it was once the block is left, so the caller's clean-up (the temporary file, the
cache's lock) runs as for any other interrupt. Outside the main thread, where no signal handler can
be set, it does nothing.
"""

from __future__ import annotations

import contextlib
import signal
import threading


@contextlib.contextmanager
def deferred_interrupt():
    """Run the block with SIGINT deferred to its end (see the module docstring)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    before = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, before)
    if caught:
        raise KeyboardInterrupt
