"""CLI commands for viewers and other tools: foxglove-layout, export (rerun, lerobot)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from cli.common import console, handle_errors


def register(app: typer.Typer) -> None:
    @app.command("foxglove-layout")
    @handle_errors
    def foxglove_layout(out: Path = typer.Option(Path("layout.json"), "--out", "-o", help="layout JSON to write"),
                        root: Optional[str] = typer.Option(None, "--root",
                                                           help="build it for this dataset's cameras instead of "
                                                                "the shipped default-sensor layout")) -> None:
        """Write a Foxglove layout for drivekit MCAP shards (Layouts > Import from file)."""
        from datatools.store.mcap_layout import SHIPPED_LAYOUT, dumps, foxglove_layout as build

        if root is None:
            text = SHIPPED_LAYOUT.read_text()
        else:
            from datatools.store import open_dataset
            text = dumps(build(open_dataset(root).schema))
        out.write_text(text)
        console.print(f"wrote {out}", highlight=False, soft_wrap=True)

