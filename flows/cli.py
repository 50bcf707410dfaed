"""The `oscd` command line (typer).

Each command group lives in its own module under `flows/commands/` and registers
itself here. Every error a user can cause is an `OscdError`: it is printed as one
line and the process exits with status 2, never with a traceback.
"""

from __future__ import annotations

import importlib
import logging
import os
import sys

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
    "flows.commands.campaign",
    "flows.commands.view",
]

for _name in COMMAND_MODULES:
    try:
        _mod = importlib.import_module(_name)
    except ModuleNotFoundError as exc:  # a command module not written yet
        if exc.name != _name:
            raise
        continue
    _mod.register(app, bench_app)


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
        app(standalone_mode=False)
    except OscdError as exc:
        typer.secho(f"error: {exc}", err=True, fg=typer.colors.RED)
        sys.exit(2)
    except typer.Abort:
        typer.secho("aborted", err=True)
        sys.exit(130)
    except Exception as exc:  # click usage errors arrive as ClickException
        import click

        if isinstance(exc, click.ClickException):
            exc.show()
            sys.exit(exc.exit_code)
        raise


if __name__ == "__main__":
    main()
