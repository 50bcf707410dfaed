"""The `oscd` command line (typer).

Each command group lives in its own module under `flows/commands/` and registers
itself here. Every error a user can cause — an `OscdError`, or a usage error (unknown
command or option, missing argument) — is printed as one line and the process exits
with status 2, never with a traceback.
"""

from __future__ import annotations

import importlib
import logging
import os
import sys
from importlib import metadata

import click
import typer

from oscd_core.errors import OscdError

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="oscd: online scene change detection on 3D Gaussian Splatting.")
bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks: each prints a table and writes JSON.")
app.add_typer(bench_app, name="bench")

# Command modules, each with a `register(app, bench_app)` function.
COMMAND_MODULES = [
    "flows.commands.reconstruct",
    "flows.commands.bench_raster",
    "flows.commands.synth",
    "flows.commands.pose",
    "flows.commands.detect",
    "flows.commands.update",
    "flows.commands.campaign",
    "flows.commands.view",
    "flows.commands.ops",
]

for _name in COMMAND_MODULES:
    importlib.import_module(_name).register(app, bench_app)


def _version() -> str:
    try:
        return metadata.version("oscd")
    except metadata.PackageNotFoundError:
        return "unknown (not installed)"


def _print_version(value: bool) -> None:
    if value:
        typer.echo(f"oscd {_version()}")
        raise typer.Exit()


@app.callback()
def _root(version: bool = typer.Option(False, "--version", is_eager=True, callback=_print_version,
                                       help="print the version and exit")) -> None:
    """oscd: online scene change detection on 3D Gaussian Splatting."""


def _click_errors() -> tuple[type, ...]:
    """The usage-error classes: click's, and the copy of click that typer ≥ 0.2x vendors."""
    classes: list[type] = [click.ClickException]
    try:
        from typer._click.exceptions import ClickException as TyperClickException
        classes.append(TyperClickException)
    except ImportError:
        pass
    return tuple(classes)


def _abort_errors() -> tuple[type, ...]:
    classes: list[type] = [click.exceptions.Abort, typer.Abort]
    try:
        from typer._click.exceptions import Abort as TyperAbort
        classes.append(TyperAbort)
    except ImportError:
        pass
    return tuple(classes)


def _setup_logging() -> None:
    level = os.environ.get("OSCD_LOG_LEVEL", "INFO").upper()
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        datefmt="%H:%M:%S")


def main() -> None:
    """Console-script entry point."""
    from oscd_core.runtime import tune_allocator

    _setup_logging()
    tune_allocator()
    try:
        code = app(standalone_mode=False)
    except OscdError as exc:
        typer.secho(f"error: {exc}", err=True, fg=typer.colors.RED)
        sys.exit(2)
    except _abort_errors():
        typer.secho("aborted", err=True)
        sys.exit(130)
    except _click_errors() as exc:   # usage errors: unknown command/option, missing argument
        if type(exc).__name__ == "NoArgsIsHelpError":
            exc.show()
            sys.exit(exc.exit_code)
        typer.secho(f"error: {exc.format_message()} (see oscd --help)", err=True, fg=typer.colors.RED)
        sys.exit(2 if getattr(exc, "exit_code", 2) else 0)
    if isinstance(code, int) and code:
        sys.exit(code)


if __name__ == "__main__":
    main()
