"""CLI commands: eval (closed loop on a benchmark split)."""
from __future__ import annotations

from typing import List, Optional

import typer

from cli.common import console, echo_json, err_console, handle_errors, show_progress
from schemas.errors import disk_full, is_disk_full

JSON_HELP = "print the summary as one JSON document (schema: docs/cli.md); the log goes to stderr"


def register(app: typer.Typer) -> None:
    # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
    from distill.agents import AGENT_HELP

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
        json_out: bool = typer.Option(False, "--json", help=JSON_HELP),
    ) -> None:
        """Drive agents closed-loop and report route completion, infraction score and driving score."""
        # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
        from pathlib import Path

        from distill.agents import agent_factory
        from distill.evaluate import evaluate_policy, markdown_table, rich_table

        results = []
        try:
            for spec in agent:
                factory, name = agent_factory(spec)
                sub = Path(out) / f"{name.replace(':', '_').replace('/', '_')}{'' if rule else '-norule'}"
                results.append(evaluate_policy(factory, benchmark, split, use_rule=rule, workers=workers,
                                               episodes=episodes, max_steps=max_steps, out_dir=sub,
                                               progress=show_progress(quiet), agent_name=name, videos=videos))
            Path(out).mkdir(parents=True, exist_ok=True)
            (Path(out) / "results.md").write_text(markdown_table(results))
        except OSError as e:
            if not is_disk_full(e):
                raise
            import json as json_

            def whole(p: Path) -> bool:
                try:
                    return p.suffix != ".json" or bool(json_.loads(p.read_text()))
                except ValueError:
                    return False
            for p in list(Path(out).rglob("*")):  # a file the full disk cut short is not a result
                if p.is_file() and (p.stat().st_size == 0 or not whole(p)):
                    p.unlink()
            kept = list(Path(out).glob("*/episodes/*.json"))
            raise disk_full("eval", e, f"kept {len(kept)} whole per-episode result(s) under {out}/ "
                            f"({len(results)} agent(s) finished; files cut short were removed)") from None
        if json_out:
            echo_json({"out": out, "benchmark": benchmark, "split": split,
                       "agents": [{**r.to_dict(), "videos": r.videos} for r in results]})
            if any(r.failures for r in results):
                raise typer.Exit(1)
            return
        console.print(rich_table(results))
        for r in results:
            for v in r.videos:
                same = "" if v["same_as_eval"] else f" [yellow](drove differently: eval {v['eval_outcome']})[/]"
                console.print(f"video {v['path']}: {r.agent}, {v['outcome']}, RC {100 * v['route_completion']:.0f}%"
                              f"{same}", highlight=False)
        console.print(f"per-episode JSON and summaries under {out}/, table in {out}/results.md")
        if any(r.failures for r in results):
            for r in results:
                for f in r.failures[:5]:
                    console.print(f"[yellow]failed:[/] {r.agent}: {f}", highlight=False)
            raise typer.Exit(1)


def capped_note(out) -> str | None:
    """Why success can read 0 in a study table: the experiment caps episodes (from <out>/experiment.json)."""
    import json
    from pathlib import Path

    try:
        cap = json.loads((Path(out) / "experiment.json").read_text()).get("eval", {}).get("max_steps")
    except (OSError, ValueError):
        return None
    if not cap:
        return None
    return (f"Episodes are capped at {cap} policy steps ({cap / 10:.0f} s at 10 Hz) to keep this short. An "
            "episode still driving at the cap ends as a timeout, which is not a success: `success` can be 0 for "
            "every row, the expert's included, while RC (the share of the route driven) is high.")


def _print_study(r) -> None:
    from pathlib import Path

    lines = [f"done in {r.seconds / 60:.1f} min"]
    reused = getattr(r, "reused", [])
    if reused:
        lines.append(f"reused {len(reused)} stage(s) already done in {r.out} (another --out, or deleting them, "
                     "redoes them):")
        lines += [f"  - {x}" for x in reused]
    lines += [
             "  datasets:   " + ", ".join(f"{k} {v}" for k, v in r.datasets.items()),
             f"  teacher:    {r.teacher}  (curves {Path(r.teacher).parent}/curves/)"]
    for name, run in r.runs.items():
        lines.append(f"  agent {name}: {run}  (checkpoints last.pt/best.pt, curves {run}/curves/)")
    if r.preview:
        lines.append(f"  preview:    {r.preview}")
    for row in r.rows:
        for v in row.get("videos", []):
            lines.append(f"  video:      {v}  ({row['agent']} driving, closed loop)")
    lines += [f"  frame grid: {r.out}/frame.png", f"  results:    {r.results_md}"]
    if r.study:
        lines.append(f"  intervals:  {r.study['results']}  (summary {r.study['summary']}, plot {r.study['plot']})")
    lines += ["", Path(r.study["results"]).read_text() if r.study else Path(r.results_md).read_text()]
    note = capped_note(r.out)
    if note:
        lines.append(note)
    typer.echo("\n".join(lines))  # plain echo: paths must not be wrapped


def register_study(app: typer.Typer) -> None:
    @app.command()
    @handle_errors
    def demo(out: str = typer.Option("demo-out", help="folder for everything the demo writes"),
             scale: float = typer.Option(1.0, min=0.01, help="multiply episode counts and training steps"),
             workers: Optional[int] = typer.Option(None, min=1, help="simulator processes"),
             quiet: bool = typer.Option(False, help="no progress bars"),
             json_out: bool = typer.Option(False, "--json", help=JSON_HELP)) -> None:
        """The main job end to end at tiny size: expert data, teacher, distillation data (Zarr + MCAP),
        DriveAdapter training, closed-loop evaluation; prints where everything is."""
        _run_study("demo", out, scale, workers, quiet, json_out)

    @app.command()
    @handle_errors
    def study(out: str = typer.Option("runs/study", help="folder for everything the study writes"),
              experiment: str = typer.Option("study", help="configs/experiments/NAME.yaml or a YAML path"),
              scale: float = typer.Option(1.0, min=0.01, help="multiply episode counts and training steps (bigger machines)"),
              workers: Optional[int] = typer.Option(None, min=1, help="simulator processes"),
              results: Optional[str] = typer.Option(None, help="also write summary.json, results.md and ds.png "
                                                    "here (e.g. results/study, to commit)"),
              seeds: Optional[int] = typer.Option(None, min=1, help="train every student row this many times "
                                                  "(seeds 0..N-1; overrides the experiment's train.seeds)"),
              quiet: bool = typer.Option(False, help="no progress bars"),
              json_out: bool = typer.Option(False, "--json", help=JSON_HELP)) -> None:
        """The paper's Tables 1, 4 and 5 on our benchmark: every agent trained and evaluated closed loop, with
        95% bootstrap intervals and paired deltas (OUT/study/summary.json, results.md, ds.png).

        Run again into the same OUT, it continues where it stopped: it keeps the teacher, the distillation data,
        the trained agents and the evaluated rows this experiment would make, and refuses (exit 2) any that
        another experiment, scale or teacher made."""
        _run_study(experiment, out, scale, workers, quiet, json_out, results, seeds)


def _run_study(experiment: str, out: str, scale: float, workers, quiet: bool, json_out: bool,
               results: Optional[str] = None, seeds: Optional[int] = None) -> None:
    # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
    from dataclasses import asdict

    from distill.pipeline import load_experiment, run_study

    if seeds is not None:
        experiment = load_experiment(experiment)
        experiment["train"]["seeds"] = seeds

    # with --json, stdout holds the JSON alone: the stage log goes to stderr
    log = (lambda s: err_console.print(s, highlight=False, soft_wrap=True)) if json_out else print
    r = run_study(experiment, out, scale=scale, workers=workers, progress=show_progress(quiet), log=log,
                  results_dir=results)
    if json_out:
        echo_json(asdict(r))
    else:
        _print_study(r)
