"""`drivekit`: collect, inspect, validate, convert and repair datasets; train and evaluate."""
from __future__ import annotations

import typer

app = typer.Typer(
    name="drivekit",
    help="Teacher-student driving datasets (Zarr v3 / MCAP) and DriveAdapter distillation on highway-env.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)


@app.callback()
def _root() -> None:
    """drivekit: collect, inspect, validate, convert and repair datasets; train and evaluate."""


@app.command()
def version() -> None:
    """Print the drivekit version and the schema versions it reads."""
    from importlib.metadata import version as _v
    from schemas import FRAME_SCHEMA_VERSION
    from schemas.manifest import MANIFEST_VERSION
    typer.echo(f"drivekit {_v('drivekit')} (frame schema v{FRAME_SCHEMA_VERSION}, manifest v{MANIFEST_VERSION})")


# Each module registers its own commands; they import the library lazily so `drivekit --help` is fast.
from cli import dataset_cmds, sim_cmds, collect_cmds, teacher_cmds, distill_cmds, eval_cmds  # noqa: E402

for _mod in (dataset_cmds, sim_cmds, collect_cmds, teacher_cmds, distill_cmds, eval_cmds):
    _mod.register(app)
from cli import export_cmds; export_cmds.register(app)  # noqa: E402,E702  (viewers and exports)


if __name__ == "__main__":
    app()
