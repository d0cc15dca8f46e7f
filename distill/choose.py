"""Choosing a run's checkpoint by driving (`drivekit distill choose RUN`, `drivekit teacher choose RUN`).

A distillation run keeps the weights of every K-th step with `distill train --keep-every K`
(RUN/steps/step-NNNNNN.pt). Its best.pt is the lowest validation loss, and on this benchmark the validation loss
has not predicted how a student drives closed loop. `choose_checkpoint` drives every kept checkpoint on a split
that is neither trained on nor reported (the default benchmark's `val`: seeds 500-519 of every scenario), takes
the one with the highest mean driving score (the later step on a tie), and copies it to RUN/chosen.pt, an agent
like any other (`distill:RUN/chosen.pt`).

    RUN/choice/step-NNNNNN/   that checkpoint's closed-loop episodes and summary (drivekit eval's layout)
    RUN/choice.json           the settings, every step's DS with its 95% bootstrap interval, the chosen step
    RUN/choice.png            DS against the training step, with the intervals
    RUN/chosen.pt             a copy of the chosen checkpoint

A step whose episodes are all there is not driven again, so a killed choice continues where it stopped; a
choice made with other settings (benchmark, split, episodes, step cap, rule) is refused rather than mixed in.
The split the study reports on (`eval`) is refused: a checkpoint chosen there makes that figure optimistic.

A teacher run of `drivekit teacher dagger` is chosen among the same way, by DAgger round instead of step
(`choose_teacher_round`): each round's round<r>/teacher.pt drives (alone, without the rule, by default) in
RUN/choice/round-<r>/, RUN/choice.json lists the rounds, and RUN/chosen.pt is the best round's teacher
(`teacher:RUN/chosen.pt`; RUN/teacher.pt stays the last round's).

Trainings of one recipe that differ only in their seed can drive very differently (on the study's benchmark the
same recipe's three trainings drove 30 to 75 DS), so `choose_training` chooses among them the same way, by seed
(`drivekit distill choose-training RUN...`, the study's `train.choose_seed`): OUT/seed-k/ holds seed k's
episodes, OUT/choice.json every seed's DS and the chosen seed (the lower seed on a tie), OUT/choice.png the
figure; nothing is copied, the chosen run is the agent.
"""
from __future__ import annotations

import functools
import json
import os
from pathlib import Path

from schemas.errors import DrivekitError, NotFoundError
from schemas.manifest import atomic_write_bytes

from .runs import RunFolder
from .study_summary import agent_summary, load_episode_scores

REPORTED_SPLIT = "eval"


class ChooseError(DrivekitError):
    """A checkpoint choice cannot be made: no kept checkpoints, the reported split, other settings."""


def kept_checkpoints(run: str | os.PathLike) -> list[tuple[int, Path]]:
    """(step, path) of every checkpoint a run kept (train's keep_every), by step."""
    return RunFolder(run).kept_steps()


def _complete(out: Path, episodes: int) -> bool:
    return (out / "summary.json").is_file() and len(list((out / "episodes").glob("*.json"))) == episodes


def choose_checkpoint(run: str | os.PathLike, *, benchmark: str = "default", split: str = "val", episodes: int = 27,
                      max_steps: int | None = 450, use_rule: bool = False, workers: int = 1,
                      progress: bool = True) -> dict:
    """Drive every kept checkpoint of `run` on `benchmark`/`split` and keep the best as RUN/chosen.pt; returns
    what RUN/choice.json holds."""
    # deferred: torch and the agent load only when a choice is made
    from .agent import DistillAgent

    return _choose(Path(run), kept_checkpoints, lambda path: functools.partial(DistillAgent, str(path), num_threads=1),
                   key="step", none=f"has no kept checkpoints ({RunFolder(run).steps.name}/step-*.pt); train it "
                   "with `drivekit distill train ... --keep-every K`", benchmark=benchmark, split=split,
                   episodes=episodes, max_steps=max_steps, use_rule=use_rule, workers=workers, progress=progress)


def teacher_rounds(run: str | os.PathLike) -> list[tuple[int, Path]]:
    """(round, checkpoint) of every finished DAgger round of a teacher run (`drivekit teacher dagger`), by round."""
    # deferred: the DAgger module brings the collector and the simulator with it
    from .teacher.dagger import read_rounds

    root = Path(run)
    found = [(x.round, RunFolder(root / f"round{x.round}").teacher) for x in read_rounds(root)]
    return sorted((r, p) for r, p in found if p.is_file())


def choose_teacher_round(run: str | os.PathLike, *, benchmark: str = "default", split: str = "val",
                         episodes: int = 27, max_steps: int | None = 450, use_rule: bool = False, workers: int = 1,
                         progress: bool = True) -> dict:
    """Drive every DAgger round's teacher of `run` on `benchmark`/`split` (alone by default) and keep the best as
    RUN/chosen.pt (a teacher checkpoint like RUN/teacher.pt, the last round's); returns what RUN/choice.json holds."""
    # deferred: torch and the teacher load only when a choice is made
    from .teacher.policy import TeacherPolicy

    return _choose(Path(run), teacher_rounds, lambda path: functools.partial(TeacherPolicy, str(path)), key="round",
                   none="has no finished DAgger round (rounds.json with round*/teacher.pt); make one with "
                   "`drivekit teacher dagger`", benchmark=benchmark, split=split, episodes=episodes,
                   max_steps=max_steps, use_rule=use_rule, workers=workers, progress=progress)


def _refuse_reported(split: str, what: str = "checkpoint") -> None:
    if split == REPORTED_SPLIT:
        raise ChooseError(f"refusing to choose on the {REPORTED_SPLIT!r} split: a {what} chosen on the "
                          "episodes a figure is reported on makes that figure optimistic; choose on 'val'")


def _refuse(root: Path, split: str) -> None:
    _refuse_reported(split)
    if not root.is_dir():
        raise NotFoundError(f"run folder {root} not found")


def _settings_checked(record: Path, settings: dict, again: str) -> dict:
    """The choice record in `record` ({} when there is none), refused when made with other settings than
    `settings` (`again`: what to remove to start over)."""
    if not record.is_file():
        return {}
    made = json.loads(record.read_text())
    before = made.get("settings")
    if before != settings:
        diff = sorted(k for k in settings if (before or {}).get(k) != settings[k])
        raise ChooseError(f"{record} holds a choice made with other settings (differs in {', '.join(diff)}); "
                          f"choose with the same ones or remove {again}")
    return made


def _drive_each(candidates, *, key: str, folder, record: Path, settings: dict, benchmark: str, split: str,
                episodes: int, max_steps: int | None, use_rule: bool, workers: int, progress: bool) -> list[dict]:
    """Drive each candidate (n, policy factory, fields of its row) into folder(n) unless its episodes are all there,
    and record every candidate's DS, RC, outcomes in `record` as it finishes (a killed choice keeps what it
    measured); returns the rows."""
    # deferred: the simulator, torch and the agent load only when a choice is made
    from .evaluate import evaluate_policy

    rows = []
    for n, factory, fields in candidates:
        out = folder(n)
        if not _complete(out, episodes):
            evaluate_policy(factory, benchmark, split, use_rule=use_rule, workers=workers, episodes=episodes,
                            max_steps=max_steps, out_dir=out, progress=progress, agent_name=f"{key} {n}")
        s = agent_summary(load_episode_scores(out))
        rows.append({key: n, **fields, "episodes": s["episodes"],
                     "driving_score": s["driving_score"], "route_completion": s["route_completion"],
                     "successes": s["successes"], "collisions": s["collisions"], "off_road": s["off_road"],
                     "stuck": s["stuck"]})
        atomic_write_bytes(record, json.dumps({"settings": settings, f"{key}s": rows, "chosen": None},
                                              indent=2).encode())
    return rows


def _choose(root: Path, find, policy, *, key: str, none: str, benchmark: str, split: str, episodes: int,
            max_steps: int | None, use_rule: bool, workers: int, progress: bool) -> dict:
    """Drive each (n, checkpoint) that `find(root)` lists (`policy(path)`: its policy factory; `none`: the refusal
    when it lists nothing) unless its episodes are all in ROOT/choice/<key>-n/, record each in ROOT/choice.json as
    it finishes, copy the best to ROOT/chosen.pt. `key`: what n counts ("step" of a training run, "round" of a
    teacher's DAgger)."""
    _refuse(root, split)
    candidates = find(root)
    if not candidates:
        raise ChooseError(f"{root} {none}")
    plural = f"{key}s"
    settings = {"benchmark": benchmark, "split": split, "episodes": episodes, "max_steps": max_steps,
                "use_rule": use_rule}
    record = root / "choice.json"
    _settings_checked(record, settings, f"{record} and {root / 'choice'}")
    rows = _drive_each([(n, policy(path), {"checkpoint": str(path.relative_to(root))}) for n, path in candidates],
                       key=key, folder=lambda n: root / "choice" / (f"step-{n:06d}" if key == "step" else f"{key}-{n}"),
                       record=record, settings=settings, benchmark=benchmark, split=split, episodes=episodes,
                       max_steps=max_steps, use_rule=use_rule, workers=workers, progress=progress)
    best = max(rows, key=lambda r: (r["driving_score"]["mean"], r[key]))
    chosen = root / "chosen.pt"
    atomic_write_bytes(chosen, (root / best["checkpoint"]).read_bytes())
    result = {"settings": settings, plural: rows, "chosen": {key: best[key], "checkpoint": best["checkpoint"],
                                                             "path": chosen.name}}
    atomic_write_bytes(record, json.dumps(result, indent=2).encode())
    plot_choice(result, root / "choice.png", title=root.name)
    return result


def choose_training(out: str | os.PathLike, runs: dict[int, str | os.PathLike], *, benchmark: str = "default",
                    split: str = "val", episodes: int = 18, max_steps: int | None = 450, use_rule: bool = False,
                    workers: int = 1, progress: bool = True) -> dict:
    """Choose among trainings of one recipe ({seed: run folder or checkpoint}) by driving: each drives `episodes`
    episodes of `split` (alone by default) in OUT/seed-k/, the highest mean DS wins (the lower seed on a tie), and
    OUT/choice.json holds every seed's DS with its 95% interval, the checkpoint's sha256 and the chosen seed
    (OUT/choice.png draws them). A seed whose episodes are all there is not driven again; a record of other
    settings, or of a seed whose weights have changed since, is refused rather than mixed in."""
    # deferred: torch and the agent load only when a choice is made
    from .agent import DistillAgent
    from .checkpoint import agent_sha256

    root = Path(out)
    _refuse_reported(split, "training")
    runs = {int(seed): run for seed, run in runs.items()}
    if not runs:
        raise ChooseError(f"no training to choose among for {root}")
    for seed, run in runs.items():
        if not Path(run).exists():
            raise NotFoundError(f"training run {run} (seed {seed}) not found")
    root.mkdir(parents=True, exist_ok=True)
    settings = {"benchmark": benchmark, "split": split, "episodes": episodes, "max_steps": max_steps,
                "use_rule": use_rule}
    record = root / "choice.json"
    made = _settings_checked(record, settings, str(root))
    shas = {seed: agent_sha256(run) for seed, run in runs.items()}
    for r in made.get("seeds", []):
        seed = r["seed"]
        if seed in shas and r.get("sha256") != shas[seed]:
            raise ChooseError(f"{record}: seed {seed} was driven with other weights than {runs[seed]} holds now; "
                              f"remove {root / f'seed-{seed}'} and {record} to drive it again")
    rows = _drive_each([(seed, functools.partial(DistillAgent, str(run), num_threads=1),
                         {"run": str(run), "sha256": shas[seed]}) for seed, run in sorted(runs.items())],
                       key="seed", folder=lambda n: root / f"seed-{n}", record=record, settings=settings,
                       benchmark=benchmark, split=split, episodes=episodes, max_steps=max_steps, use_rule=use_rule,
                       workers=workers, progress=progress)
    best = max(rows, key=lambda r: (r["driving_score"]["mean"], -r["seed"]))
    result = {"settings": settings, "seeds": rows, "chosen": {"seed": best["seed"], "run": best["run"]}}
    atomic_write_bytes(record, json.dumps(result, indent=2).encode())
    plot_choice(result, root / "choice.png", title=root.name)
    return result


def plot_choice(result: dict, path: Path, title: str = "") -> None:
    """DS (per cent) against the training step, 95% intervals as error bars, the chosen step marked."""
    # deferred: matplotlib is imported only to draw
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    key = "round" if "rounds" in result else "seed" if "seeds" in result else "step"
    steps = result[f"{key}s"]
    x = [r[key] for r in steps]
    y = [100 * r["driving_score"]["mean"] for r in steps]
    lo = [100 * (r["driving_score"]["mean"] - r["driving_score"]["ci95"][0]) for r in steps]
    hi = [100 * (r["driving_score"]["ci95"][1] - r["driving_score"]["mean"]) for r in steps]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.errorbar(x, y, yerr=[lo, hi], marker="o", capsize=3)
    if result.get("chosen"):
        c = next(r for r in steps if r[key] == result["chosen"][key])
        ax.plot([c[key]], [100 * c["driving_score"]["mean"]], marker="*", markersize=14, color="tab:red",
                linestyle="none", label=f"chosen: {key} {c[key]}")
        ax.legend(loc="best")
    s = result["settings"]
    ax.set_xlabel({"step": "training step", "round": "DAgger round", "seed": "training seed"}[key])
    if key != "step":
        ax.set_xticks(x)
    ax.set_ylabel(f"DS on {s['benchmark']}/{s['split']} (%)")
    ax.set_title(f"{title} ({steps[0]['episodes']} episodes per {key}, 95% CI)" if steps else title, fontsize=9)
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
