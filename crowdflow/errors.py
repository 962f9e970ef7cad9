"""Domain errors. Raised anywhere, turned into one line and an exit code only at the CLI boundary."""

from __future__ import annotations

import errno
import signal
import threading
from pathlib import Path


class CrowdflowError(Exception):
    """A problem the user can fix: the message names it, the hint says how.

    Args:
        message: what is wrong, naming the file, option or value.
        hint: what to do about it (optional).
        exit_code: 2 for bad input (the default), 1 for a failure while computing.
        keep_work: a rerun can go on from the stage's finished segments (a full disk, a lost
            segment): the cache keeps its work folder instead of dropping it with the error.
    """

    def __init__(self, message: str, hint: str | None = None, *, exit_code: int = 2, keep_work: bool = False) -> None:
        self.message = message
        self.hint = hint
        self.exit_code = exit_code
        self.keep_work = keep_work
        super().__init__(self.line())

    def line(self) -> str:
        """The one line shown to the user."""
        return f"{self.message}; {self.hint}" if self.hint else self.message


class BadInput(CrowdflowError):
    """An input file, option or config that cannot be used (exit code 2)."""


class NumericalError(CrowdflowError):
    """A computation went non-finite or out of range (exit code 1)."""

    def __init__(self, message: str, hint: str | None = None) -> None:
        super().__init__(message, hint, exit_code=1)


def require_file(path: str | Path, what: str, hint: str) -> Path:
    """The path of an input file, else a BadInput: `WHAT not found: PATH` (hint: how to get one), or
    `WHAT PATH is a folder, not a file` where a folder was given instead of the file."""
    path = Path(path)
    if path.is_dir():
        raise BadInput(f"{what} {path} is a folder, not a file", "give the path of the file itself, not of a folder")
    if path.exists() and not path.is_file():  # /dev/null was "not found"
        raise BadInput(f"{what} {path} is a device, pipe or socket, not a file", "give the path of a regular file")
    if not path.is_file():
        raise BadInput(f"{what} not found: {path}", hint)
    return path


_DISK_FULL = {errno.ENOSPC, errno.EDQUOT}


def _oserror_in_chain(exc: BaseException) -> OSError | None:
    """The first OSError with an errno in exc's cause / context chain (h5py, netCDF4 and torch wrap them)."""
    seen = set()
    cur: BaseException | None = exc
    while cur is not None and id(cur) not in seen:
        seen.add(id(cur))
        if isinstance(cur, OSError) and cur.errno is not None:
            return cur
        cur = cur.__cause__ or cur.__context__
    return None


def _mentions_disk_full(exc: BaseException) -> bool:
    text = str(exc).lower()
    return "no space left" in text or "errno 28" in text or "errno = 28" in text or "disk quota" in text


def from_unexpected(exc: BaseException, stage: str) -> CrowdflowError:
    """The one line for an exception no stage turned into a CrowdflowError.

    A full disk (ENOSPC, EDQUOT, also as wrapped by h5py / netCDF4 / torch) and other failed writes
    are exit 2 with what to do; MemoryError says how to ask for less; anything else is exit 1 and
    names the stage and the exception.
    """
    os_exc = _oserror_in_chain(exc)
    where = f" writing {os_exc.filename}" if os_exc is not None and os_exc.filename else ""
    if (os_exc is not None and os_exc.errno in _DISK_FULL) or _mentions_disk_full(exc):
        return CrowdflowError(f"{stage}: no space left on device{where}",
                              "free space or choose another --cache-dir / -o")
    if os_exc is not None:
        return CrowdflowError(f"{stage}: {os_exc.strerror or os_exc}{where or ' (operating-system error)'}",
                              "check the path and its permissions, or choose another --cache-dir / -o")
    if isinstance(exc, MemoryError):
        return CrowdflowError(f"{stage}: out of memory",
                              "ask for less (a coarser --dx, a shorter horizon or duration, fewer people)",
                              exit_code=1)
    name = type(exc).__name__
    detail = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return CrowdflowError(f"{stage} failed unexpectedly: {name}" + (f": {detail}" if detail else ""),
                          "report this: `crowdflow --debug ...` (or CROWDFLOW_DEBUG=1) shows the traceback",
                          exit_code=1)


INTERRUPTED = ("the stages finished so far are in the cache, none half-written; run the same command again to go "
               "on from them (extract, grid and analyze resume after their last finished segment, a stage cut short "
               "elsewhere starts over)")


class Terminated(KeyboardInterrupt):
    """SIGTERM (`timeout`, a scheduler, `docker stop`) as an interrupt: the same clean-up as Ctrl-C runs (the
    cache's lock and work folder, the temporary files), where the default action killed the process and left them."""


def _raise_terminated(signum, frame) -> None:
    raise Terminated


def terminate_as_interrupt():
    """Make SIGTERM raise `Terminated` (main thread, default action only): the old handler to put back, or None
    where it was left alone (another thread, or a handler already set, such as the entry point's)."""
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGTERM) != signal.SIG_DFL:
        return None
    return signal.signal(signal.SIGTERM, _raise_terminated)


def interrupt_word(exc: KeyboardInterrupt) -> tuple[str, int]:
    """("terminated", 143) for SIGTERM's `Terminated`, else ("interrupted", 130): the shell's codes of the signals."""
    return ("terminated", 143) if isinstance(exc, Terminated) else ("interrupted", 130)
