"""CLI commands: distill (train a student + adapters on a featurized dataset; evaluate it open loop)."""
from __future__ import annotations

from typing import Optional

import typer

from cli.common import (ChoiceBenchmark, ChoiceMaxSteps, ChoiceQuiet, ChoiceRule, ChoiceSplit, ChoiceWorkers,
                        console, handle_errors, print_choice,
                        print_training_choice, show_progress, training_seeds)


def register(app: typer.Typer) -> None:
    distill = typer.Typer(help="Distillation: train a sensor-only student + adapters against a frozen teacher.",
                          no_args_is_help=True)
    app.add_typer(distill, name="distill")

    @distill.command("train")
    @handle_errors
    def train_cmd(
        config: str = typer.Argument(..., help="distillation recipe: a shipped name (driveadapter, bc_student, ...; see configs/distill) or a YAML path"),
        data: str = typer.Option(..., "--data", help="dataset root with teacher features"),
        teacher: str = typer.Option(..., "--teacher", help="the teacher checkpoint that featurized it (PATH.pt or a teacher run folder)"),
        out: str = typer.Option(..., "--out", help="run folder: checkpoints, metrics.jsonl, curves/"),
        epochs: Optional[int] = typer.Option(None, min=1, help="epochs (default: the config's)"),
        max_steps: Optional[int] = typer.Option(None, "--max-steps", min=1, help="stop after this many steps in all"),
        resume: bool = typer.Option(False, help="continue the run in --out from its last checkpoint"),
        batch_size: Optional[int] = typer.Option(None, "--batch-size", min=1, help="global batch (default: the config's)"),
        workers: int = typer.Option(2, min=0, help="data loader worker processes per training process"),
        val_fraction: float = typer.Option(0.1, "--val-fraction", min=0.0, max=0.9, help="share of episodes held out for validation"),
        eval_every: Optional[int] = typer.Option(None, "--eval-every", min=1, help="validate every N steps (default: epoch)"),
        keep_every: Optional[int] = typer.Option(None, "--keep-every", min=1,
                                                 help="also keep the weights of every N-th step and of the last as "
                                                 "OUT/steps/step-NNNNNN.pt (drive any with --agent distill:PATH)"),
        trim: bool = typer.Option(True, "--trim/--no-trim",
                                  help="train on outcome-trimmed frames (docs/reference.md#episode-trimming)"),
        ema_decay: Optional[float] = typer.Option(None, "--ema-decay",
                                                  help="keep a moving average of the weights with this decay "
                                                  "(the recipe's optim.ema_decay; 0: off): it is what validation "
                                                  "scores and the checkpoints drive"),
        device: str = typer.Option("cpu", help="cpu or cuda"),
        threads: Optional[int] = typer.Option(None, min=1, help="torch threads per process (default: torch's own)"),
        quiet: bool = typer.Option(False, help="no progress bar"),
        nan: str = typer.Option("stop", "--nan", help="a batch holding NaN/inf: stop (exit 9, naming the field and "
                                "the episode) or skip it (no update; counted in the summary)"),
    ) -> None:
        """Train CONFIG on --data with the frozen --teacher; under torchrun, every process trains a share."""
        # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
        from distill.config import DistillConfig
        from distill.train import train

        if max_steps is not None and max_steps < 1:
            raise typer.BadParameter("must be >= 1", param_hint="--max-steps")
        if not 0.0 <= val_fraction < 1.0:
            raise typer.BadParameter("must be in [0, 1)", param_hint="--val-fraction")
        if nan not in ("stop", "skip"):
            raise typer.BadParameter(f"must be stop or skip, not {nan!r}", param_hint="--nan")
        cfg = DistillConfig.from_yaml(config)
        if ema_decay is not None:
            d = cfg.to_dict()
            cfg = DistillConfig.from_dict({**d, "optim": {**d["optim"], "ema_decay": ema_decay}},
                                          source=f"{config} with --ema-decay {ema_decay}")
        s = train(cfg, data, teacher, out, epochs=epochs, max_steps=max_steps,
                  resume=resume, workers=workers, batch_size=batch_size, val_fraction=val_fraction,
                  eval_every=eval_every, keep_every=keep_every, trimmed=trim, device=device, threads=threads,
                  progress=show_progress(quiet), nonfinite=nan)
        import os

        if os.environ.get("RANK", "0") != "0":
            return
        val = f", validation {s.last_val['total']:.4g}" if s.last_val else ""
        loss = f"{s.last_train['total']:.4g}" if "total" in s.last_train else "none (no batch was trained on)"
        console.print(f"trained {s.step} steps ({s.steps_per_epoch}/epoch, {s.world_size} process(es)) into {out}: "
                      f"loss {loss}{val}; {s.samples_per_s:.1f} samples/s, "
                      f"{100 * s.data_wait_share:.1f}% of step time waiting for data", highlight=False)
        if s.skipped_batches or s.skipped_val_batches:
            console.print(f"skipped {s.skipped_batches} training and {s.skipped_val_batches} validation batch(es) "
                          f"holding NaN/inf (--nan skip); the first: {s.first_skip}", highlight=False, soft_wrap=True)

    @distill.command("dagger")
    @handle_errors
    def dagger_cmd(
        data: str = typer.Option(..., "--data", help="distillation dataset root to add the episodes to"),
        student: str = typer.Option(..., "--student", help="the trained student that drives (a run folder or .pt)"),
        teacher: str = typer.Option(..., "--teacher", help="the teacher that labelled --data (PATH.pt or a teacher run folder)"),
        episodes: int = typer.Option(36, min=1, help="train-split episodes to add"),
        teacher_prob: float = typer.Option(0.3, "--teacher-prob", min=0.0, max=1.0,
                                           help="per-step probability that the teacher + rule drive instead of the student"),
        prefix: str = typer.Option("sdagger-", help="episode id prefix (a second round needs another)"),
        benchmark: str = typer.Option("default", help="benchmark whose train split is driven"),
        max_steps: Optional[int] = typer.Option(None, "--max-steps", min=1,
                                                help="cap on policy steps per episode (default: the dataset's own)"),
        workers: int = typer.Option(2, min=1, help="simulator processes"),
        quiet: bool = typer.Option(False, help="no progress bar"),
    ) -> None:
        """One DAgger round for a student: it drives (mixed with the teacher + rule), the teacher labels every stored
        state, the episodes join --data; train on --data again afterwards (docs/design.md#distillation-recipe)."""
        # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
        from distill.student_dagger import collect_student_dagger

        s = collect_student_dagger(data, student, teacher, episodes=episodes, teacher_prob=teacher_prob,
                                   benchmark=benchmark, workers=workers, prefix=prefix, max_steps=max_steps,
                                   progress=show_progress(quiet))
        console.print(f"student DAgger: {s.done} episode(s) added to {data} ({s.skipped} already there, "
                      f"{s.failed} failed; outcomes {s.outcomes}) in {s.seconds:.0f} s", highlight=False)

    @distill.command("eval-bev")
    @handle_errors
    def eval_bev_cmd(
        run: str = typer.Argument(..., help="run folder of `drivekit distill train` (its best.pt) or a checkpoint"),
        driver: str = typer.Option("self", help="who drives: self (the run's agent, sensor-only) or an agent "
                                   "spec (expert, teacher:PATH, distill:RUN) while the run's student watches"),
        benchmark: str = typer.Option("default", help="benchmark name (configs/benchmarks/NAME.yaml)"),
        split: str = typer.Option("eval", help="benchmark split (held-out seeds)"),
        rule: bool = typer.Option(False, "--rule/--no-rule", help="apply the safety rule on the driver's action"),
        workers: int = typer.Option(1, min=1, help="simulator processes"),
        episodes: Optional[int] = typer.Option(None, min=1, help="episodes (default: the split's pairs once)"),
        max_steps: Optional[int] = typer.Option(None, min=1, help="cap on policy steps per episode"),
        out: Optional[str] = typer.Option(None, "--out", help="folder for closed_loop_bev.json and .md"),
        quiet: bool = typer.Option(False, help="no progress bar"),
    ) -> None:
        """Closed loop: the student's BEV segmentation against the live ground truth, every step, per class."""
        # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
        from distill.closed_loop_bev import evaluate_closed_loop_bev, markdown

        res = evaluate_closed_loop_bev(run, driver=driver, benchmark=benchmark, split=split, use_rule=rule,
                                       episodes=episodes, max_steps=max_steps, workers=workers, out=out,
                                       progress=show_progress(quiet))
        console.print(markdown(res), highlight=False, soft_wrap=True, markup=False)
        if res.files:
            console.print(f"wrote {', '.join(res.files)}", highlight=False, soft_wrap=True)

    @distill.command("choose")
    @handle_errors
    def choose_cmd(
        run: str = typer.Argument(..., help="run folder of `drivekit distill train --keep-every K`"),
        benchmark: ChoiceBenchmark = "default",
        split: ChoiceSplit = "val",
        episodes: int = typer.Option(27, min=1, help="episodes per kept checkpoint"),
        max_steps: ChoiceMaxSteps = 450,
        rule: ChoiceRule = False,
        workers: ChoiceWorkers = 1,
        quiet: ChoiceQuiet = False,
    ) -> None:
        """Drive every kept checkpoint of RUN closed loop and copy the best (mean DS) to RUN/chosen.pt."""
        # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
        from distill.choose import choose_checkpoint

        res = choose_checkpoint(run, benchmark=benchmark, split=split, episodes=episodes, max_steps=max_steps,
                                use_rule=rule, workers=workers, progress=show_progress(quiet))
        print_choice(res, run, "step", "distill")

    @distill.command("choose-training")
    @handle_errors
    def choose_training_cmd(
        runs: list[str] = typer.Argument(..., help="run folders (or checkpoints) of one recipe, seed 0 first: "
                                         "RUN's position is its seed unless given as SEED=RUN"),
        out: str = typer.Option(..., "--out", help="folder for each seed's episodes, choice.json and choice.png"),
        benchmark: ChoiceBenchmark = "default",
        split: ChoiceSplit = "val",
        episodes: int = typer.Option(18, min=1, help="episodes per training"),
        max_steps: ChoiceMaxSteps = 450,
        rule: ChoiceRule = False,
        workers: ChoiceWorkers = 1,
        quiet: ChoiceQuiet = False,
    ) -> None:
        """Drive each training closed loop on the same episodes and name the best (mean DS; the lower seed on a tie)."""
        # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
        from distill.choose import choose_training

        by_seed = training_seeds(runs)
        res = choose_training(out, by_seed, benchmark=benchmark, split=split, episodes=episodes, max_steps=max_steps,
                              use_rule=rule, workers=workers, progress=show_progress(quiet))
        print_training_choice(res, out)

    @distill.command("bypass-adapters")
    @handle_errors
    def bypass_adapters_cmd(
        run: str = typer.Argument(..., help="run folder of `drivekit distill train` (its best.pt) or a checkpoint"),
        adapters: str = typer.Option(..., "--adapters", help="all | conv (cnn0..cnn5) | 1d (latent, policy_head) | a comma list of taps"),
        out: str = typer.Option(..., "--out", help="folder for the new best.pt (drive it as distill:OUT)"),
    ) -> None:
        """Copy RUN's checkpoint with some adapters set to the identity, to drive the trained model without them."""
        # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
        from distill.checkpoint import bypass_adapters

        path, taps = bypass_adapters(run, adapters, out)
        console.print(f"wrote {path}: the adapters after {', '.join(taps)} pass their input unchanged; drive it with "
                      f"`drivekit eval --agent distill:{out}`", highlight=False, soft_wrap=True)

    @distill.command("eval-open")
    @handle_errors
    def eval_open_cmd(
        run: str = typer.Argument(..., help="run folder of `drivekit distill train` (its best.pt) or a checkpoint"),
        data: str = typer.Option(..., "--data", help="dataset root featurized by the run's teacher"),
        out: Optional[str] = typer.Option(None, "--out", help="folder for openloop.json and openloop.md"),
        batch_size: int = typer.Option(16, "--batch-size", min=1, help="frames per forward pass"),
        workers: int = typer.Option(0, min=0, help="data loader worker processes"),
        all_episodes: bool = typer.Option(False, "--all-episodes",
                                          help="every episode of --data (default: the run's validation episodes)"),
        trim: bool = typer.Option(True, "--trim/--no-trim", help="outcome-trimmed frames, as training reads them"),
        device: str = typer.Option("cpu", help="cpu or cuda"),
        quiet: bool = typer.Option(False, help="no progress bar"),
    ) -> None:
        """Open loop on stored frames: per-tap alignment error, action error and BEV mIoU, split by rule override."""
        # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
        from distill.openloop import evaluate_open_loop, rich_table

        episodes = None
        if all_episodes:
            # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
            from datatools.store import open_dataset

            episodes = open_dataset(data).episodes["episode_id"].to_pylist()
        res = evaluate_open_loop(run, data, episodes=episodes, batch_size=batch_size, workers=workers,
                                 device=device, progress=show_progress(quiet), trimmed=trim, out=out)
        console.print(rich_table(res))
        bev = (res.groups.get("all") or {}).get("bev")
        if bev:
            console.print("BEV IoU per class (all frames): " + ", ".join(
                f"{c} {'n/a' if v is None else f'{v:.3f}'}" for c, v in bev["iou"].items()), highlight=False,
                soft_wrap=True)
            if bev["absent"]:
                console.print(f"mIoU averages the {len(bev['iou']) - len(bev['absent'])} class(es) present in the "
                              f"ground truth; n/a: never in it", highlight=False, soft_wrap=True)
        if res.bev_note:
            console.print(f"BEV mIoU: none ({res.bev_note})", highlight=False)
        if res.taps_not_stored:
            console.print(f"no teacher feature stored for tap(s) {', '.join(res.taps_not_stored)}", highlight=False)
        if out is not None:
            console.print(f"wrote {', '.join(res.files)}", highlight=False, soft_wrap=True)
