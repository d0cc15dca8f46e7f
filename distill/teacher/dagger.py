"""DAgger for the Roach teacher: the teacher drives, the rule-based expert labels, the aggregate retrains.

    round 0   the expert drives `expert_episodes` train-split episodes (rule on, BEV-only frames);
              behaviour cloning from scratch                                        -> round0/teacher.pt
    round r   a mixture drives `dagger_episodes` new train-split episodes: at every step the expert with
              probability expert_prob * expert_prob_decay^(r-1), else the round r-1 teacher (rule on);
              the expert labels every stored state (action.expert, action.has_expert); retrain on all
              rounds' data, warm-started from round r-1                              -> round<r>/teacher.pt
    after every round: closed-loop driving figures of the teacher, without and with the safety rule, on
    an even spread of the benchmark's eval split (held-out seeds).

Everything lands under one run folder; a killed run resumes where it stopped (collection skips stored
episodes, training resumes from its state, finished rounds are skipped).
"""
from __future__ import annotations

import functools
import json
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import yaml

from datatools.collect import CollectConfig, collect, plan_episodes
from datatools.sim.benchmarks import load_benchmark
from datatools.sim.expert import RuleBasedExpert
from datatools.store import open_dataset
from schemas import FrameSchemaConfig
from schemas.manifest import atomic_write_bytes

from ..runs import RunFolder, plot_curves, read_metrics
from .config import TeacherTrainConfig
from .policy import TeacherPolicy
from .train import train_teacher
from distill.evaluate import evaluate_policy


class MixturePolicy:
    """DAgger's beta-mixture: each step the expert drives with probability `expert_prob`, else the teacher."""

    privileged = True

    def __init__(self, teacher_path: str, expert_prob: float):
        self.teacher = TeacherPolicy(teacher_path, taps=())
        self.expert = RuleBasedExpert()
        self.expert_prob = float(expert_prob)
        self.name = f"dagger({self.expert_prob:.2f}):{self.teacher.name}"
        self.rng = np.random.default_rng(0)

    def reset(self, seed: int) -> None:
        self.teacher.reset(seed)
        self.expert.reset(seed)
        self.rng = np.random.default_rng([seed, 11])

    def act(self, obs):
        if self.expert_prob > 0 and self.rng.random() < self.expert_prob:
            return self.expert.act(obs)
        return self.teacher.act(obs)


def teacher_data_config(cfg: TeacherTrainConfig, label_with_expert: bool) -> CollectConfig:
    """BEV-only frames (no cameras, no LiDAR returns, no taps) with the rule on: what teacher training reads."""
    schema = FrameSchemaConfig(cameras=(), lidar_max_points=1, taps=(), bev_layout=cfg.bev_layout)
    return CollectConfig(store_every=cfg.store_every, max_steps=cfg.max_episode_steps,
                         label_with_expert=label_with_expert, use_rule=True, sensors=False, schema=schema)


def warm_start_config(cfg: TeacherTrainConfig) -> TeacherTrainConfig:
    """The recipe of a DAgger retrain: the previous teacher's weights move less (dagger_lr, no warmup).

    Measured on 36 eval episodes, retraining round 1+2 data: warm start at lr 3e-4 for 2 epochs DS 49.6 alone /
    69.5 with the rule, from scratch for 4 epochs 48.2 / 63.2, the BC teacher it started from 45.3 / 64.2;
    a warm start at the BC lr (1e-3 with warmup) for 1 epoch fell to 37.8 / 47.7 (18 episodes)."""
    if cfg.dagger_lr is None:
        return cfg
    return replace(cfg, optim=replace(cfg.optim, lr=cfg.dagger_lr, warmup_steps=0))


def spread_pairs(pairs: list[tuple[str, int]], count: int, start: int = 0) -> list[tuple[str, int]]:
    """`count` pairs taken evenly across scenarios, the k-th seed of each scenario from `start` on (cycling)."""
    by_scenario: dict[str, list[tuple[str, int]]] = {}
    for p in pairs:
        by_scenario.setdefault(p[0], []).append(p)
    names = list(by_scenario)
    out = []
    for k in range(count):
        seeds = by_scenario[names[k % len(names)]]
        out.append(seeds[(start + k // len(names)) % len(seeds)])
    return out


def write_subset_benchmark(path: Path, benchmark: str, split: str, episodes: int) -> str:
    """A benchmark YAML holding an even spread of `episodes` pairs of `benchmark`'s `split` (for quick figures)."""
    pairs = spread_pairs(load_benchmark(benchmark).split(split), episodes)
    by: dict[str, list[int]] = {}
    for s, seed in pairs:
        by.setdefault(s, []).append(int(seed))
    doc = {"name": f"{benchmark}-{split}-{episodes}", "description": f"{episodes} episodes spread over {benchmark}/{split}",
           "splits": {split: [{"scenario": s, "seeds": seeds} for s, seeds in by.items()]}}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return str(path)


def evaluate_teacher(checkpoint: str, benchmark: str, split: str = "eval", *, episodes: int | None = None,
                     use_rule: bool = True, workers: int = 1, out_dir=None, progress: bool = True,
                     subset_dir: Path | None = None) -> dict:
    """Closed-loop summary of a teacher checkpoint (distill.evaluate); `episodes`: an even spread of the split."""

    bench = benchmark
    if episodes is not None:
        where = Path(subset_dir or out_dir or ".") / f"{benchmark}-{split}-{episodes}.yaml"
        bench = write_subset_benchmark(where, benchmark, split, episodes)
    res = evaluate_policy(functools.partial(TeacherPolicy, str(checkpoint)), bench, split, use_rule=use_rule,
                          workers=workers, out_dir=out_dir, progress=progress)
    return {**res.summary, "per_family": res.per_family, "failures": res.failures}


@dataclass
class RoundResult:
    round: int
    data_root: str
    checkpoint: str
    sha256: str
    expert_prob: float
    episodes: int
    frames: int
    collect_seconds: float
    train_seconds: float
    driving: dict = field(default_factory=dict)  # {"teacher": summary, "teacher+rule": summary}
    final_val: dict = field(default_factory=dict)


def run_dagger(out_dir, cfg: TeacherTrainConfig | None = None, *, rounds: int | None = None,
               episodes_per_round: int | None = None, expert_episodes: int | None = None, epochs: int | None = None,
               benchmark: str = "default", workers: int = 1, eval_episodes: int | None = 18,
               progress: bool = True, log=print) -> list[RoundResult]:
    """The whole recipe from scratch into `out_dir`; returns one RoundResult per round (also in rounds.json)."""
    cfg = cfg or TeacherTrainConfig.from_yaml()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rounds = cfg.dagger_rounds if rounds is None else rounds
    per_round = cfg.dagger_episodes if episodes_per_round is None else episodes_per_round
    n_expert = cfg.expert_episodes if expert_episodes is None else expert_episodes
    RunFolder(out).write_config(cfg.to_dict())
    train_pairs = load_benchmark(benchmark).split("train")
    n_scen = len({s for s, _ in train_pairs})
    results: list[RoundResult] = read_rounds(out)
    roots: list[str] = []
    seed_cursor = 0  # each round drives seeds no earlier round drove
    prev_ckpt = None
    for r in range(rounds + 1):
        n = n_expert if r == 0 else per_round
        root = out / "data" / f"round{r}"
        round_run = RunFolder(out / f"round{r}")  # the round's training run; its eval-*/ figures beside
        ckpt = round_run.teacher
        roots.append(str(root))
        pairs = spread_pairs(train_pairs, n, start=seed_cursor)
        seed_cursor += -(-n // n_scen)
        done = next((x for x in results if x.round == r and Path(x.checkpoint).exists()), None)
        if done is not None:
            prev_ckpt = done.checkpoint
            log(f"round {r}: done earlier ({done.checkpoint})")
            continue
        p = cfg.expert_prob_at(r)
        t0 = time.perf_counter()
        if r == 0:
            factory, expert_factory = functools.partial(RuleBasedExpert), None
        else:
            factory = functools.partial(MixturePolicy, str(prev_ckpt), p)
            expert_factory = functools.partial(RuleBasedExpert)
        summary = collect(str(root), plan_episodes(pairs, prefix=f"r{r}-"), teacher_data_config(cfg, r > 0), factory,
                          workers=workers, resume=True, expert_factory=expert_factory, progress=progress,
                          manifest_extra={"sim": {"benchmark": benchmark, "split": "train"},
                                          "collector": {"policy": "expert" if r == 0 else "dagger",
                                                        "dagger_round": r, "expert_prob": p}})
        t_collect = time.perf_counter() - t0
        log(f"round {r}: collected {summary.done} episodes ({summary.frames} frames) into {root} "
            f"in {t_collect:.0f} s; outcomes {summary.outcomes}")
        round_epochs = epochs or (cfg.epochs if r == 0 else (cfg.dagger_epochs or cfg.epochs))
        tr = train_teacher(roots, round_run.root, cfg if r == 0 else warm_start_config(cfg), epochs=round_epochs,
                           init_from=prev_ckpt, progress=progress)
        log(f"round {r}: trained {tr.steps} steps in {tr.seconds:.0f} s -> {ckpt} "
            f"(validation {', '.join(f'{k} {v:.3f}' for k, v in tr.validation.items())})")
        driving = {}
        if eval_episodes:
            for name, rule in (("teacher", False), ("teacher+rule", True)):
                driving[name] = evaluate_teacher(str(ckpt), benchmark, "eval", episodes=eval_episodes,
                                                 use_rule=rule, workers=workers, progress=progress,
                                                 out_dir=out / f"round{r}" / f"eval-{name}",
                                                 subset_dir=out)
            log(f"round {r}: " + "; ".join(f"{k}: DS {100 * v['driving_score']:.1f} RC {100 * v['route_completion']:.1f} "
                                           f"collisions {100 * v['collision_rate']:.1f}% rule {100 * v['rule_fired_frac']:.1f}%"
                                           for k, v in driving.items()))
        stored = open_dataset(str(root))
        res = RoundResult(r, str(root), str(ckpt), tr.sha256, p, stored.episodes.num_rows, len(stored),
                          t_collect, tr.seconds, driving, tr.final)
        results = [x for x in results if x.round != r] + [res]
        _write_rounds(out, results)
        prev_ckpt = str(ckpt)
    final = RunFolder(out)
    shutil.copyfile(prev_ckpt, final.teacher)
    results = sorted(results, key=lambda x: x.round)
    write_round_curves([RunFolder(Path(x.checkpoint).parent) for x in results], final)
    return results


def write_round_curves(rounds: list[RunFolder], final: RunFolder) -> None:
    """Every round's metrics in the whole run's metrics.jsonl (steps counted on across rounds), plotted."""
    lines, offset = [], 0
    for r, run in enumerate(rounds):
        recs = read_metrics(run.metrics)
        for rec in recs:
            lines.append(json.dumps({**rec, "round": r, "round_step": rec["step"], "step": rec["step"] + offset}))
        offset += max((rec["step"] for rec in recs), default=0)
    atomic_write_bytes(final.metrics, ("\n".join(lines) + "\n").encode())
    plot_curves(final.metrics, final.curves)


def read_rounds(out: Path) -> list[RoundResult]:
    """The finished rounds a DAgger run folder records (OUT/rounds.json), none for a run that has none yet."""
    p = out / "rounds.json"
    if not p.exists():
        return []
    return [RoundResult(**d) for d in json.loads(p.read_text())]


def _write_rounds(out: Path, results: list[RoundResult]) -> None:
    data = json.dumps([asdict(x) for x in sorted(results, key=lambda x: x.round)], indent=2)
    atomic_write_bytes(out / "rounds.json", data.encode())
