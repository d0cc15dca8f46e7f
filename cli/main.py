"""`drivekit`: collect, inspect, validate, convert and repair datasets; train and evaluate."""
from __future__ import annotations

from typing import Optional

import typer

from schemas.errors import EXIT_CODES
from schemas import FRAME_SCHEMA_VERSION
from schemas.manifest import MANIFEST_VERSION
from cli.common import setup_logging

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


def main() -> None:
    """The `drivekit` entry point: run the command, then leave without the native teardown race.

    pyarrow's CPU and I/O thread pools (C++ std::threads, started by the first parquet read) are destroyed by
    C++ static destructors after Python has finalized; a pool worker still joinable then makes libstdc++ call
    std::terminate ("terminate called without an active exception", exit 134), intermittently and more often
    on a loaded machine. So every exit path, success or error, runs Python's own exit handlers (zarr's event
    loop, multiprocessing, temp files), flushes stdout/stderr and ends the process with os._exit: the exit
    code is the command's, and no native destructor runs against a live thread."""
    import atexit
    import os
    import sys

    try:
        app()
        code = 0
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        if not isinstance(e.code, (int, type(None))):
            print(e.code, file=sys.stderr)
    except KeyboardInterrupt:
        code = 130
    try:
        import threading
        getattr(threading, "_shutdown", lambda: None)()  # join non-daemon threads, as interpreter exit would
        atexit._run_exitfuncs()
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except Exception:
                pass
        os._exit(code)


if __name__ == "__main__":
    main()
