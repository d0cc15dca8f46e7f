"""CLI commands: `teacher train`, `teacher dagger` (behaviour cloning + DAgger of the Roach teacher) and `featurize`."""
from __future__ import annotations

from typing import List, Optional

import typer

from cli.common import (ChoiceBenchmark, ChoiceMaxSteps, ChoiceQuiet, ChoiceRule, ChoiceSplit, ChoiceWorkers,
                        console, handle_errors, print_choice,
                        show_progress)

teacher_app = typer.Typer(help="Train the privileged Roach teacher: behaviour cloning of the expert, DAgger.",
                          no_args_is_help=True)


def _config(path: Optional[str]):
    # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
    from distill.teacher.config import TeacherTrainConfig

    return TeacherTrainConfig.from_yaml(path)


def _figures(summary: dict | None, rule: bool) -> str:
    if not summary:
        return "-"
    keys = ("driving_score", "route_completion", "collision_rate") + (("rule_fired_frac",) if rule else ())
    return " / ".join(f"{100 * summary[k]:.1f}" for k in keys)


@teacher_app.command("train")
@handle_errors
def train(
    data: List[str] = typer.Option(..., "--data", help="dataset root with expert actions (repeat for several)"),
    out: str = typer.Option(..., "--out", help="run folder: OUT/teacher.pt, OUT/last.pt (resume), metrics.jsonl, curves/"),
    config: Optional[str] = typer.Option(None, "--config", help="teacher recipe: a shipped name (configs/teacher) or a YAML path (default: default)"),
    epochs: Optional[int] = typer.Option(None, "--epochs", min=1, help="epochs (default: the recipe's)"),
    init: Optional[str] = typer.Option(None, "--init", help="start from this teacher checkpoint (warm start)"),
    resume: bool = typer.Option(True, "--resume/--no-resume", help="continue from OUT/last.pt when it exists"),
    max_steps: Optional[int] = typer.Option(None, "--max-steps", min=1, help="stop after this many optimizer steps"),
    threads: Optional[int] = typer.Option(None, "--threads", min=1, help="torch CPU threads"),
    quiet: bool = typer.Option(False, "--quiet", help="no progress bar"),
) -> None:
    """Behaviour cloning of the expert on privileged BEV + measurements (resumable)."""
    # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
    from distill.teacher.train import train_teacher

    r = train_teacher(data, out, _config(config), epochs=epochs, init_from=init, resume=resume, max_steps=max_steps,
                      progress=show_progress(quiet), num_threads=threads)
    state = "finished" if r.finished else f"stopped at step {r.steps} (run again to resume)"
    console.print(f"teacher {state}: {r.checkpoint} (sha256 {r.sha256[:12]}), {r.steps} steps, "
                  f"{r.train_frames} train / {r.val_frames} validation frames, {r.seconds:.0f} s", highlight=False)
    val = r.validation
    if val:
        console.print("validation: " + ", ".join(f"{k} {v:.4f}" for k, v in val.items()), highlight=False)
    console.print(f"metrics {r.metrics}\ncurves  {r.curves}", highlight=False)


@teacher_app.command("dagger")
@handle_errors
def dagger(
    out: str = typer.Option(..., "--out", help="run folder (data, checkpoints, curves, figures)"),
    rounds: Optional[int] = typer.Option(None, "--rounds", min=0, help="DAgger rounds after the BC round (default: recipe)"),
    episodes_per_round: Optional[int] = typer.Option(None, "--episodes-per-round", min=1, help="episodes per DAgger round"),
    expert_episodes: Optional[int] = typer.Option(None, "--expert-episodes", min=1, help="expert episodes of round 0"),
    epochs: Optional[int] = typer.Option(None, "--epochs", min=1, help="epochs of every round's training"),
    benchmark: str = typer.Option("default", "--benchmark", help="benchmark whose train split is driven"),
    eval_episodes: int = typer.Option(18, "--eval-episodes", min=0,
                                      help="eval-split episodes (spread over scenarios) per round's figures; 0: none"),
    config: Optional[str] = typer.Option(None, "--config", help="teacher recipe: a shipped name or a YAML path"),
    workers: int = typer.Option(2, "--workers", min=1, help="simulator processes"),
    quiet: bool = typer.Option(False, "--quiet", help="no progress bars"),
) -> None:
    """From scratch: expert data (BEV-only), behaviour cloning, then DAgger rounds; prints per-round figures."""
    # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
    from pathlib import Path

    from rich.table import Table

    from distill.teacher.dagger import run_dagger

    log = (lambda s: None) if quiet else (lambda s: console.print(s, highlight=False))
    results = run_dagger(out, _config(config), rounds=rounds, episodes_per_round=episodes_per_round,
                         expert_episodes=expert_episodes, epochs=epochs, benchmark=benchmark, workers=workers,
                         eval_episodes=eval_episodes or None, progress=show_progress(quiet), log=log)
    t = Table(title=f"teacher DAgger: {out} (closed loop on {eval_episodes} {benchmark} eval episodes)")
    for c in ("round", "expert p", "episodes", "frames", "teacher: DS / RC / collisions",
              "teacher + rule: DS / RC / collisions / rule share"):
        t.add_column(c, justify="right")
    for r in results:
        d, dr = r.driving.get("teacher"), r.driving.get("teacher+rule")
        t.add_row(str(r.round), f"{r.expert_prob:.2f}", str(r.episodes), str(r.frames), _figures(d, False),
                  _figures(dr, True))
    console.print(t)
    final = Path(out) / "teacher.pt"
    console.print(f"checkpoint {final}\ncurves     {Path(out) / 'curves'}/ (per round: {out}/round*/curves/)\n"
                  f"figures    {out}/rounds.json, {out}/round*/eval-*/summary.md", highlight=False)


@teacher_app.command("choose")
@handle_errors
def choose_cmd(
    run: str = typer.Argument(..., help="teacher run folder of `drivekit teacher dagger` (its rounds.json)"),
    benchmark: ChoiceBenchmark = "default",
    split: ChoiceSplit = "val",
    episodes: int = typer.Option(27, min=1, help="episodes per DAgger round"),
    max_steps: ChoiceMaxSteps = 450,
    rule: ChoiceRule = False,
    workers: ChoiceWorkers = 1,
    quiet: ChoiceQuiet = False,
) -> None:
    """Drive every DAgger round's teacher of RUN closed loop and copy the best (mean DS) to RUN/chosen.pt."""
    # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
    from distill.choose import choose_teacher_round

    res = choose_teacher_round(run, benchmark=benchmark, split=split, episodes=episodes, max_steps=max_steps,
                               use_rule=rule, workers=workers, progress=show_progress(quiet))
    print_choice(res, run, "round", "teacher")


def register(app: typer.Typer) -> None:
    app.add_typer(teacher_app, name="teacher")

    @app.command()
    @handle_errors
    def featurize(
        root: str = typer.Argument(..., help="dataset root whose teacher features to recompute"),
        teacher: str = typer.Option(..., "--teacher", help="teacher checkpoint (PATH.pt or a teacher run folder)"),
        out: Optional[str] = typer.Option(None, "--out", help="new dataset root (default: ROOT-teacher-<sha12>)"),
        batch: int = typer.Option(64, "--batch", min=1, help="frames per teacher forward pass"),
        threads: Optional[int] = typer.Option(None, "--threads", min=1, help="torch CPU threads"),
        quiet: bool = typer.Option(False, "--quiet", help="no progress bar"),
    ) -> None:
        """Recompute the teacher taps + alpha/beta/value of a dataset with another teacher, into a new root."""
        # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
        from distill.teacher.featurize import featurize as run

        rep = run(root, teacher, out, batch=batch, progress=show_progress(quiet), num_threads=threads)
        console.print(rep.summary(), highlight=False)
