"""`crowdflow`: the top-level command. Each verb lives in its own module of this package.

Modules are discovered: every module here with a `register(app)` function adds its commands,
in the order of their `ORDER` (the pipeline's order). Domain errors (`CrowdflowError`) become one
line on stderr and an exit code here, at the boundary, never a traceback.
"""

from __future__ import annotations

import importlib
import pkgutil
import sys

import typer
from typer.core import TyperGroup

import crowdflow.cli as cli_pkg
from crowdflow import __version__
from crowdflow.errors import CrowdflowError
from crowdflow.ui import err_console

_NOT_COMMANDS = {"main", "options"}


class CrowdflowGroup(TyperGroup):
    """Turns domain errors raised by any subcommand into one line and an exit code."""

    def list_commands(self, ctx: typer.Context) -> list[str]:
        return list(self.commands)  # registration order = pipeline order

    def invoke(self, ctx: typer.Context):
        try:
            return super().invoke(ctx)
        except CrowdflowError as exc:
            err_console.print(f"[bold red]error:[/] {exc.line()}", soft_wrap=True)
            raise typer.Exit(exc.exit_code) from None
        except KeyboardInterrupt:
            err_console.print("[bold red]interrupted[/]: nothing was written to the cache")
            raise typer.Exit(130) from None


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
                                       help="Show the version and exit.")) -> None:
    """crowdflow: dense-crowd dynamics from video."""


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
    sys.exit(app())


if __name__ == "__main__":
    main()
