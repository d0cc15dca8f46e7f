"""CLI commands: sim (preview an expert episode)."""
from __future__ import annotations

from typing import Optional

import typer

from cli.common import console, handle_errors


def register(app: typer.Typer) -> None:
    sim = typer.Typer(help="The simulator: scenarios, benchmarks, previews.", no_args_is_help=True)
    app.add_typer(sim, name="sim")

    @sim.command()
    @handle_errors
    def preview(scenario: str = typer.Option("intersection-left", help="scenario name (configs/scenarios)"),
                seed: int = typer.Option(3, help="simulator seed"),
                out: str = typer.Option("preview.mp4", "-o", "--out", help="output .mp4 (or .png with --png)"),
                png: bool = typer.Option(False, "--png", help="write one frame grid as PNG instead of a video"),
                max_steps: Optional[int] = typer.Option(None, min=1, help="cap on policy steps"),
                every: int = typer.Option(1, min=1, help="render every K-th policy step")) -> None:
        """Drive the expert on one scenario: cameras, LiDAR top view and BEV side by side."""
        from datatools.inspect.preview import preview_episode

        r = preview_episode(scenario, seed, out, png=png, max_steps=max_steps, every=every)
        console.print(f"{r['path']}: {r['frames']} frames, outcome {r['outcome']}, "
                      f"route completion {100 * r['route_completion']:.0f}%")

    @sim.command("scenarios")
    @handle_errors
    def scenarios() -> None:
        """List the scenario configs."""
        from datatools.sim.scenarios import list_scenarios

        for s in list_scenarios():
            console.print(s)
