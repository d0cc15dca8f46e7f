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


def _refuse(root: Path, split: str) -> None:
    if split == REPORTED_SPLIT:
        raise ChooseError(f"refusing to choose on the {REPORTED_SPLIT!r} split: a checkpoint chosen on the "
                          "episodes a figure is reported on makes that figure optimistic; choose on 'val'")
    if not root.is_dir():
        raise NotFoundError(f"run folder {root} not found")


def _choose(root: Path, find, policy, *, key: str, none: str, benchmark: str, split: str, episodes: int,
            max_steps: int | None, use_rule: bool, workers: int, progress: bool) -> dict:
    """Drive each (n, checkpoint) that `find(root)` lists (`policy(path)`: its policy factory; `none`: the refusal
    when it lists nothing) unless its episodes are all in ROOT/choice/<key>-n/, record each in ROOT/choice.json as
    it finishes, copy the best to ROOT/chosen.pt. `key`: what n counts ("step" of a training run, "round" of a
    teacher's DAgger)."""
    # deferred: the simulator, torch and the agent load only when a choice is made
    from .evaluate import evaluate_policy

    _refuse(root, split)
    candidates = find(root)
    if not candidates:
        raise ChooseError(f"{root} {none}")
    plural = f"{key}s"
    settings = {"benchmark": benchmark, "split": split, "episodes": episodes, "max_steps": max_steps,
                "use_rule": use_rule}
    record = root / "choice.json"
    if record.is_file():
        before = json.loads(record.read_text()).get("settings")
        if before != settings:
            diff = sorted(k for k in settings if (before or {}).get(k) != settings[k])
            raise ChooseError(f"{record} holds a choice made with other settings (differs in {', '.join(diff)}); "
                              f"choose with the same ones or remove {record} and {root / 'choice'}")
    rows = []
    for n, path in candidates:
        out = root / "choice" / (f"step-{n:06d}" if key == "step" else f"{key}-{n}")
        if not _complete(out, episodes):
            evaluate_policy(policy(path), benchmark, split, use_rule=use_rule, workers=workers, episodes=episodes,
                            max_steps=max_steps, out_dir=out, progress=progress, agent_name=f"{key} {n}")
        s = agent_summary(load_episode_scores(out))
        rows.append({key: n, "checkpoint": str(path.relative_to(root)), "episodes": s["episodes"],
                     "driving_score": s["driving_score"], "route_completion": s["route_completion"],
                     "successes": s["successes"], "collisions": s["collisions"], "off_road": s["off_road"],
                     "stuck": s["stuck"]})
        # written after every one: a killed choice keeps what it measured (and is refused with other settings)
        atomic_write_bytes(record, json.dumps({"settings": settings, plural: rows, "chosen": None},
                                              indent=2).encode())
    best = max(rows, key=lambda r: (r["driving_score"]["mean"], r[key]))
    chosen = root / "chosen.pt"
    atomic_write_bytes(chosen, (root / best["checkpoint"]).read_bytes())
    result = {"settings": settings, plural: rows, "chosen": {key: best[key], "checkpoint": best["checkpoint"],
                                                             "path": chosen.name}}
    atomic_write_bytes(record, json.dumps(result, indent=2).encode())
    plot_choice(result, root / "choice.png", title=root.name)
    return result


def plot_choice(result: dict, path: Path, title: str = "") -> None:
    """DS (per cent) against the training step, 95% intervals as error bars, the chosen step marked."""
    # deferred: matplotlib is imported only to draw
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    key = "round" if "rounds" in result else "step"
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
    ax.set_xlabel("training step" if key == "step" else "DAgger round")
    if key == "round":
        ax.set_xticks(x)
    ax.set_ylabel(f"DS on {s['benchmark']}/{s['split']} (%)")
    ax.set_title(f"{title} ({steps[0]['episodes']} episodes per {key}, 95% CI)" if steps else title, fontsize=9)
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
