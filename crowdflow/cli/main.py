"""`crowdflow`: the top-level command. Each verb lives in its own module of this package.

Modules are discovered: every module here with a `register(app)` function adds its commands,
in the order of their `ORDER` (the pipeline's order). Domain errors (`CrowdflowError`) become one
line on stderr and an exit code here, at the boundary, never a traceback.
"""

from __future__ import annotations

import importlib
import os
import pkgutil
import sys
import traceback

import typer
from rich.markup import escape
from typer.core import TyperGroup
from typer.exceptions import TyperException

import crowdflow.cli as cli_pkg
from crowdflow import __version__
from crowdflow.errors import CrowdflowError, from_unexpected
from crowdflow.ui import err_console

_NOT_COMMANDS = {"main", "options"}

# FFmpeg (inside OpenCV) writes its own complaints to stderr, e.g. "[mov,mp4,...] moov atom not found" for
# a truncated mp4, beside the one error line. OpenCV reads this at its first capture or writer, so it is set
# here, before any stage opens a video; a user's own setting wins (-8: AV_LOG_QUIET).
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")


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

    def invoke(self, ctx: typer.Context):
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
        except KeyboardInterrupt:
            err_console.print("[bold red]interrupted[/]: the entries finished so far are in the cache, none "
                              "half-written; run the same command again to go on", soft_wrap=True)
            raise typer.Exit(130) from None
        except BaseException as exc:  # noqa: BLE001 - the boundary: never a bare traceback
            if not isinstance(exc, Exception) and not isinstance(exc, MemoryError):
                raise
            err = from_unexpected(exc, ctx.invoked_subcommand or "crowdflow")
            if debug_enabled():
                traceback.print_exception(exc, file=sys.stderr)
            print_error(err.line())
            raise typer.Exit(err.exit_code) from None


app = typer.Typer(
    cls=CrowdflowGroup,
    name="crowdflow",
    help="Understand extremely dense crowds from video: optical flow, velocity fields, and CrowdMPM, "
    "a learned Material Point Method of the crowd.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"crowdflow {__version__}")
        raise typer.Exit()


@app.callback()
def _root(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                       help="Show the version and exit."),
          debug: bool = typer.Option(False, "--debug", help="Show the traceback of an unexpected error "
                                     "(also CROWDFLOW_DEBUG=1).")) -> None:
    """crowdflow: dense-crowd dynamics from video."""
    if debug:
        os.environ[ENV_DEBUG] = "1"


def _register_all() -> None:
    mods = []
    for info in pkgutil.iter_modules(cli_pkg.__path__):
        if info.name in _NOT_COMMANDS or info.name.startswith("_"):
            continue
        mod = importlib.import_module(f"{cli_pkg.__name__}.{info.name}")
        if hasattr(mod, "register"):
            mods.append(mod)
    for mod in sorted(mods, key=lambda m: (getattr(m, "ORDER", 100), m.__name__)):
        mod.register(app)


_register_all()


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


def main() -> None:
    """Console-script entry point."""
    try:
        code = app()
    except SystemExit as exc:
        code = exc.code
    except BrokenPipeError:
        code = 1
        silence_stdout()
    try:
        sys.stdout.flush()
    except BrokenPipeError:  # the output was cut off after the command had finished
        silence_stdout()
        code = 1
    sys.exit(code)


if __name__ == "__main__":
    main()
