"""CLI commands: eval (closed loop on a benchmark split)."""
from __future__ import annotations

from typing import List, Optional

import typer

from cli.common import console, handle_errors


def register(app: typer.Typer) -> None:
    from cli.agents import AGENT_HELP

    register_study(app)

    @app.command("eval")
    @handle_errors
    def eval_cmd(
        agent: List[str] = typer.Option(..., "--agent", help=AGENT_HELP + "; repeat to compare agents"),
        benchmark: str = typer.Option("default", help="benchmark name (configs/benchmarks/NAME.yaml)"),
        split: str = typer.Option("eval", help="benchmark split (held-out seeds)"),
        rule: bool = typer.Option(True, "--rule/--no-rule", help="apply the safety rule on the agent's action"),
        workers: int = typer.Option(1, min=1, help="simulator processes"),
        episodes: Optional[int] = typer.Option(None, min=1, help="episodes (default: the split's pairs once)"),
        max_steps: Optional[int] = typer.Option(None, min=1, help="cap on policy steps per episode"),
        out: str = typer.Option("runs/eval", help="folder for per-episode JSON and the summary"),
        quiet: bool = typer.Option(False, help="no progress bar"),
        videos: int = typer.Option(0, min=0, help="also write the first K episodes of each agent as mp4"),
    ) -> None:
        """Drive agents closed-loop and report route completion, infraction score and driving score."""
        from pathlib import Path

        from cli.agents import agent_factory
        from distill.evaluate import evaluate_policy, markdown_table, rich_table

        results = []
        for spec in agent:
            factory, name = agent_factory(spec)
            sub = Path(out) / f"{name.replace(':', '_').replace('/', '_')}{'' if rule else '-norule'}"
            results.append(evaluate_policy(factory, benchmark, split, use_rule=rule, workers=workers,
                                           episodes=episodes, max_steps=max_steps, out_dir=sub, progress=not quiet,
                                           agent_name=name, videos=videos))
        console.print(rich_table(results))
        for r in results:
            for v in r.videos:
                same = "" if v["same_as_eval"] else f" [yellow](drove differently: eval {v['eval_outcome']})[/]"
                console.print(f"video {v['path']}: {r.agent}, {v['outcome']}, RC {100 * v['route_completion']:.0f}%"
                              f"{same}", highlight=False)
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / "results.md").write_text(markdown_table(results))
        console.print(f"per-episode JSON and summaries under {out}/, table in {out}/results.md")
        if any(r.failures for r in results):
            for r in results:
                for f in r.failures[:5]:
                    console.print(f"[yellow]failed:[/] {r.agent}: {f}", highlight=False)
            raise typer.Exit(1)


def _print_study(r) -> None:
    from pathlib import Path

    lines = [f"done in {r.seconds / 60:.1f} min",
             "  datasets:   " + ", ".join(f"{k} {v}" for k, v in r.datasets.items()),
             f"  teacher:    {r.teacher}  (curves {r.teacher}.curves.png)"]
    for name, run in r.runs.items():
        lines.append(f"  agent {name}: {run}  (checkpoints last.pt/best.pt, curves {run}/curves/)")
    if r.preview:
        lines.append(f"  preview:    {r.preview}")
    for row in r.rows:
        for v in row.get("videos", []):
            lines.append(f"  video:      {v}  ({row['agent']} driving, closed loop)")
    lines += [f"  frame grid: {r.out}/frame.png", f"  results:    {r.results_md}", "", Path(r.results_md).read_text()]
    typer.echo("\n".join(lines))  # plain echo: paths must not be wrapped


def register_study(app: typer.Typer) -> None:
    @app.command()
    @handle_errors
    def demo(out: str = typer.Option("demo-out", help="folder for everything the demo writes"),
             scale: float = typer.Option(1.0, min=0.01, help="multiply episode counts and training steps"),
             workers: Optional[int] = typer.Option(None, min=1, help="simulator processes"),
             quiet: bool = typer.Option(False, help="no progress bars")) -> None:
        """The main job end to end at tiny size: expert data, teacher, distillation data (Zarr + MCAP),
        DriveAdapter training, closed-loop evaluation; prints where everything is."""
        from distill.pipeline import run_study
        _print_study(run_study("demo", out, scale=scale, workers=workers, progress=not quiet))

    @app.command()
    @handle_errors
    def study(out: str = typer.Option("runs/study", help="folder for everything the study writes"),
              experiment: str = typer.Option("study", help="configs/experiments/NAME.yaml or a YAML path"),
              scale: float = typer.Option(1.0, min=0.01, help="multiply episode counts and training steps (bigger machines)"),
              workers: Optional[int] = typer.Option(None, min=1, help="simulator processes"),
              quiet: bool = typer.Option(False, help="no progress bars")) -> None:
        """The paper's Tables 1, 4 and 5 on our benchmark: every agent trained and evaluated closed loop."""
        from distill.pipeline import run_study
        _print_study(run_study(experiment, out, scale=scale, workers=workers, progress=not quiet))
