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

import typer

import crowdflow.cli as cli_pkg
from crowdflow import __version__
from crowdflow.cli._group import (ENV_DEBUG, CrowdflowGroup, check_no_repeats, debug_enabled, print_error,  # noqa: F401
                                  silence_stdout)

_NOT_COMMANDS = {"main", "options"}

# FFmpeg (inside OpenCV) writes its own complaints to stderr, e.g. "[mov,mp4,...] moov atom not found" for
# a truncated mp4, beside the one error line. OpenCV reads this at its first capture or writer, so it is set
# here, before any stage opens a video; a user's own setting wins (-8: AV_LOG_QUIET).
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")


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
