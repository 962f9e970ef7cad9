"""The command group every `crowdflow` verb runs under: one line and an exit code for every error, never a
traceback, and no option that takes one value given twice."""

from __future__ import annotations

import os
import signal
import sys
import traceback

import typer
from rich.markup import escape
from typer.core import TyperGroup
from typer.exceptions import TyperException

from crowdflow.errors import (INTERRUPTED, BadInput, CrowdflowError, from_unexpected, interrupt_word,
                              terminate_as_interrupt)
from crowdflow.ui import err_console

ENV_DEBUG = "CROWDFLOW_DEBUG"
_PASS_THROUGH = (typer.Exit, typer.Abort, TyperException, SystemExit)  # usage errors keep exit 2


def debug_enabled() -> bool:
    """`--debug` or CROWDFLOW_DEBUG=1: show the traceback of an unexpected error."""
    return os.environ.get(ENV_DEBUG, "").strip().lower() not in ("", "0", "false", "no")


def print_error(line: str) -> None:
    """The one `error:` line on stderr; the text is escaped, so `[n, H, W, 2]` prints as written."""
    line = " ".join(line.split())  # one line even where a library's message carries newlines
    err_console.print(f"[bold red]error:[/] {escape(line)}", soft_wrap=True)


class CrowdflowGroup(TyperGroup):
    """Turns every error raised by any subcommand into one line and an exit code.

    Domain errors keep their exit code (2 bad input, 1 computation); a full disk or failed write is
    exit 2; anything unexpected is exit 1 with one line naming the stage and the exception (the
    traceback only with --debug). Click's own usage errors pass through (exit 2).
    """

    def list_commands(self, ctx: typer.Context) -> list[str]:
        return list(self.commands)  # registration order = pipeline order

    def resolve_command(self, ctx: typer.Context, args: list[str]):
        name, cmd, rest = super().resolve_command(ctx, args)
        if cmd is not None:
            check_no_repeats(cmd, rest)  # its BadInput becomes the one line in `invoke`, which resolves commands
        return name, cmd, rest

    def make_context(self, info_name, args, parent=None, **extra):
        """The context, its options parsed; a Ctrl-C or SIGTERM while they are (before `invoke`) is one line and
        the shell's code: typer turned it into a silent exit 130, SIGTERM's too."""
        try:
            return super().make_context(info_name, args, parent=parent, **extra)
        except KeyboardInterrupt as exc:
            word, code = interrupt_word(exc)
            err_console.print(f"[bold red]{word}[/] while crowdflow read its options: nothing was run; run the "
                              "command again", soft_wrap=True)
            raise typer.Exit(code) from None

    def invoke(self, ctx: typer.Context):
        before = terminate_as_interrupt()
        try:
            return super().invoke(ctx)
        except _PASS_THROUGH:
            raise
        except BrokenPipeError:
            silence_stdout()  # the reader (`| head`) has gone: nothing is wrong, stop quietly
            raise typer.Exit(1) from None
        except CrowdflowError as exc:
            print_error(exc.line())
            raise typer.Exit(exc.exit_code) from None
        except KeyboardInterrupt as exc:
            word, code = interrupt_word(exc)
            err_console.print(f"[bold red]{word}[/]: {INTERRUPTED}", soft_wrap=True)
            raise typer.Exit(code) from None
        except BaseException as exc:  # noqa: BLE001 - the boundary: never a bare traceback
            if not isinstance(exc, Exception) and not isinstance(exc, MemoryError):
                raise
            name = ctx.invoked_subcommand or "crowdflow"
            if ctx.parent is not None:  # a nested group (bench, cache): "bench engine", not "engine"
                name = f"{ctx.info_name} {name}"
            err = from_unexpected(exc, name)
            if debug_enabled():
                traceback.print_exception(exc, file=sys.stderr)
            print_error(err.line())
            raise typer.Exit(err.exit_code) from None
        finally:
            if before is not None:
                signal.signal(signal.SIGTERM, before)


def check_no_repeats(cmd, args: list[str]) -> None:
    """BadInput where an option that takes one value is given twice (click keeps the last one silently:
    `grid --dx 0.5 ... --dx 1` gridded at 1). Options that take a list (`--model A --model B`) and flags may
    repeat. For a group (`bench`, `cache`), its own options before its subcommand; the subcommand's are checked
    when the group resolves it. `-oX` counts as `-o`; the value after an option is never taken for one."""
    if "--help" in args:
        return
    commands = getattr(cmd, "commands", None)  # a group (typer carries a click of its own: duck-typed)
    single, takes_value = {}, set()
    for param in cmd.params:
        if getattr(param, "param_type_name", "") != "option":
            continue
        names = (*param.opts, *param.secondary_opts)
        if not (getattr(param, "is_flag", False) or getattr(param, "count", False)):
            takes_value.update(names)
            if not param.multiple:
                single.update({n: param for n in names})
    seen: dict[str, list[str]] = {}
    skip = False
    for token in args:
        if skip:  # the value of the option before: not an option, whatever it looks like
            skip = False
            continue
        if token == "--" or (commands is not None and token in commands):
            break
        if token.startswith("--"):
            opt, attached = token.split("=", 1)[0], "=" in token
        elif token.startswith("-") and len(token) > 2 and token[:2] in takes_value:
            opt, attached = token[:2], True  # -oX
        else:
            opt, attached = token, False
        if opt in single:
            seen.setdefault(single[opt].name, []).append(opt)
        skip = opt in takes_value and not attached
    for name, used in seen.items():
        if len(used) > 1:
            shown = " and ".join(dict.fromkeys(used))
            raise BadInput(f"{shown} given {len(used)} times; it takes one value (the last would win silently)",
                           f"give {used[0]} once")


def silence_stdout() -> None:
    """Point stdout at /dev/null after a broken pipe, so the interpreter's last flush cannot fail.

    The recipe of the Python docs (signal module, "Note on SIGPIPE"): `crowdflow ... | head`
    ends quietly with exit code 1 instead of a BrokenPipeError traceback.
    """
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):  # stdout already closed or not a real file
        pass
