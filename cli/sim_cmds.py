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
                out: str = typer.Option("preview.mp4", "-o", "--out", help="output .mp4, or .png for one frame"),
                png: bool = typer.Option(False, "--png", help="write one frame (the middle one) as PNG instead of a "
                                                              "video; implied by an --out ending in .png"),
                max_steps: Optional[int] = typer.Option(None, min=1, help="cap on policy steps"),
                every: int = typer.Option(1, min=1, help="render every K-th policy step")) -> None:
        """Drive the expert on one scenario: cameras, LiDAR top view and BEV side by side."""
        # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
        from datatools.inspect.preview import preview_episode

        png = png or out.lower().endswith(".png")
        r = preview_episode(scenario, seed, out, png=png, max_steps=max_steps, every=every)
        what = (f"one frame (the middle one of {r['frames']} driven)" if png
                else f"a video of {r['frames']} frames")
        console.print(f"wrote {r['path']}: {what}; outcome {r['outcome']}, "
                      f"route driven {100 * r['route_completion']:.0f}%", highlight=False, soft_wrap=True)

    @sim.command("scenarios")
    @handle_errors
    def scenarios() -> None:
        """List the scenario configs."""
        # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
        from datatools.sim.scenarios import list_scenarios

        for s in list_scenarios():
            console.print(s)
