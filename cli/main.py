"""`drivekit`: collect, inspect, validate, convert and repair datasets; train and evaluate."""
from __future__ import annotations

from typing import Optional

import typer

from schemas.errors import EXIT_CODES

EXIT_HELP = "Exit codes: " + "; ".join(f"{code} {what}" for code, what in EXIT_CODES.items()) + "."

app = typer.Typer(
    name="drivekit",
    help="Teacher-student driving datasets (Zarr v3 / MCAP) and DriveAdapter distillation on highway-env.",
    epilog=EXIT_HELP,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=True,
)


def version_text() -> str:
    from importlib.metadata import PackageNotFoundError, version as _v

    from schemas import FRAME_SCHEMA_VERSION
    from schemas.manifest import MANIFEST_VERSION

    try:
        v = _v("drivekit")
    except PackageNotFoundError:  # a bare checkout on PYTHONPATH, not installed
        v = "unknown (not installed)"
    return f"drivekit {v} (frame schema v{FRAME_SCHEMA_VERSION}, manifest v{MANIFEST_VERSION})"


def _print_version(value: bool) -> None:
    if value:
        typer.echo(version_text())
        raise typer.Exit(0)


@app.callback()
def _root(
    version: Optional[bool] = typer.Option(None, "--version", callback=_print_version, is_eager=True,
                                           help="print the drivekit version and the schema versions it reads"),
    verbose: int = typer.Option(0, "--verbose", "-v", count=True,
                                help="show the library's log on stderr: -v steps, -vv debug"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="errors only: no warnings, no progress bars"),
) -> None:
    """drivekit: collect, inspect, validate, convert and repair datasets; train and evaluate.

    Every command that reports something takes --json (one JSON document on stdout; schemas in docs/cli.md).
    Output to a pipe or a file is never cut to the terminal's width.
    """
    from cli.common import setup_logging

    setup_logging(-1 if quiet else verbose)


@app.command()
def version() -> None:
    """Print the drivekit version and the schema versions it reads (same as --version)."""
    typer.echo(version_text())


# Each module registers its own commands; they import the library lazily so `drivekit --help` is fast.
from cli import dataset_cmds, sim_cmds, collect_cmds, teacher_cmds, distill_cmds, eval_cmds  # noqa: E402

for _mod in (dataset_cmds, sim_cmds, collect_cmds, teacher_cmds, distill_cmds, eval_cmds):
    _mod.register(app)
from cli import export_cmds; export_cmds.register(app)  # noqa: E402,E702  (viewers and exports)


if __name__ == "__main__":
    app()
