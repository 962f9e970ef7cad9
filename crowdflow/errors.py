"""Domain errors. Raised anywhere, turned into one line and an exit code only at the CLI boundary."""

from __future__ import annotations


class CrowdflowError(Exception):
    """A problem the user can fix: the message names it, the hint says how.

    Args:
        message: what is wrong, naming the file, option or value.
        hint: what to do about it (optional).
        exit_code: 2 for bad input (the default), 1 for a failure while computing.
    """

    def __init__(self, message: str, hint: str | None = None, *, exit_code: int = 2) -> None:
        self.message = message
        self.hint = hint
        self.exit_code = exit_code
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
