"""CLI commands for viewers and other tools: foxglove-layout, export (rerun, lerobot)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from cli.common import console, fail, handle_errors


def register(app: typer.Typer) -> None:
    @app.command("foxglove-layout")
    @handle_errors
    def foxglove_layout(out: Path = typer.Option(Path("layout.json"), "--out", "-o", help="layout JSON to write"),
                        root: Optional[str] = typer.Option(None, "--root",
                                                           help="build it for this dataset's cameras instead of "
                                                                "the shipped default-sensor layout")) -> None:
        """Write a Foxglove layout for drivekit MCAP shards (Layouts > Import from file)."""
        # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
        from datatools.store.mcap.layout import SHIPPED_LAYOUT, dumps, foxglove_layout as build

        if root is None:
            text = SHIPPED_LAYOUT.read_text()
        else:
            # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
            from datatools.store import open_dataset
            text = dumps(build(open_dataset(root).schema))
        out.write_text(text)
        console.print(f"wrote {out}", highlight=False, soft_wrap=True)

    @app.command()
    @handle_errors
    def export(root: str = typer.Argument(..., help="dataset root"),
               to: str = typer.Option(..., "--to", help="rerun (a .rrd recording) or lerobot (a LeRobot v3 dataset)"),
               out: Optional[Path] = typer.Option(None, "--out", "-o", help="the .rrd to write (--to rerun)"),
               dst: Optional[Path] = typer.Argument(None, help="destination folder (--to lerobot)"),
               episode: Optional[list[str]] = typer.Option(None, "--episode", "-e",
                                                           help="only these episodes (repeatable)"),
               repo_id: str = typer.Option("drivekit/export", "--repo-id", help="LeRobot repo id to record"),
               overwrite: bool = typer.Option(False, "--overwrite", help="replace an existing destination")) -> None:
        """Export a dataset for Rerun (`--to rerun -o drive.rrd`, needs the rerun extra) or LeRobot
        (`--to lerobot DST`)."""
        if to == "rerun":
            if out is None or dst is not None:
                fail("--to rerun writes one file: give it with -o drive.rrd (and no DST)", 2)
            # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
            from datatools.export.to_rerun import export_rerun
            r = export_rerun(root, out, episodes=episode, overwrite=overwrite)
            where = out
        elif to == "lerobot":
            if dst is None or out is not None:
                fail("--to lerobot writes a folder: give it as DST (drivekit export ROOT --to lerobot DST)", 2)
            # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
            from datatools.export.to_lerobot import export_lerobot
            r = export_lerobot(root, dst, repo_id=repo_id, episodes=episode, overwrite=overwrite)
            where = dst
        else:
            fail(f"unknown export target {to!r}; known: rerun, lerobot", 2)
        console.print(f"wrote {where} ({r['episodes']} episodes, {r['frames']} frames)", highlight=False,
                      soft_wrap=True)
