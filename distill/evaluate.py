"""Closed-loop evaluation of any Policy on a named benchmark split (held-out seeds).

Sensor-only agents (privileged=False) get `datatools.collect.sensor_only(obs)`: no BEV, no scene state, no
privileged sensor field. Metrics are distill/metrics.py's (CARLA leaderboard definitions adapted).
Writes per-episode JSON, summary.json and summary.md into `out_dir`.
"""
from __future__ import annotations

import contextlib
import json
from dataclasses import dataclass, field
from pathlib import Path

from schemas import FrameSchemaConfig
from datatools.collect import CollectConfig, drive, plan_episodes
from datatools.sim.benchmarks import load_benchmark
from distill.metrics import EpisodeScore, infractions_of, summarize
from datatools.inspect.preview import preview_episode

EVAL_STORE_EVERY = 10 ** 9  # nothing is stored in closed-loop evaluation: only the first frame is assembled


@dataclass
class EvalResult:
    agent: str
    benchmark: str
    split: str
    use_rule: bool
    summary: dict
    per_family: dict
    episodes: list[EpisodeScore] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)
    out_dir: str | None = None
    videos: list[dict] = field(default_factory=list)  # {path, episode_id, outcome, same_as_eval, ...}
    agent_sha256: str | None = None  # the checkpoint the agent drove with (a trained agent; None for the expert)

    def to_dict(self) -> dict:
        return {"agent": self.agent, "agent_sha256": self.agent_sha256, "benchmark": self.benchmark,
                "split": self.split, "use_rule": self.use_rule, "summary": self.summary,
                "per_family": self.per_family, "failures": self.failures, "videos": [v["path"] for v in self.videos]}


def _family(scenario: str) -> str:
    return scenario.split("-")[0]


def evaluate_policy(policy_factory, benchmark: str, split: str = "eval", *, use_rule: bool = True, workers: int = 1,
                    episodes: int | None = None, max_steps: int | None = None, out_dir=None, progress: bool = True,
                    agent_name: str | None = None, videos: int = 0) -> EvalResult:
    """Closed loop on `benchmark`/`split`; videos=K also writes the first K episodes as mp4 into
    out_dir/videos (each episode driven again in this process from the same seed, and checked to end
    with the same outcome as in the evaluation)."""
    probe = policy_factory()
    name = agent_name or getattr(probe, "name", "agent")
    sha = getattr(probe, "sha256", None)
    schema_cfg = getattr(probe, "schema_config", None)
    if schema_cfg is None and getattr(probe, "schema", None) is not None:
        schema_cfg = probe.schema.config  # a sensor-only agent drives with the sensors it was trained on
    if schema_cfg is None and getattr(probe, "layout", None) is not None:
        schema_cfg = FrameSchemaConfig(bev_layout=probe.layout.name)  # a privileged net reads its own BEV layout
    schema_cfg = schema_cfg or FrameSchemaConfig()
    schema_cfg = schema_cfg.with_(taps=())
    cfg = CollectConfig(store_every=EVAL_STORE_EVERY, max_steps=max_steps, use_rule=use_rule,
                        sensors=bool(getattr(probe, "needs_sensors", not probe.privileged)), schema=schema_cfg)
    del probe
    bench = load_benchmark(benchmark)  # a name or a YAML path; episode ids (file names) use its name
    plans = plan_episodes(bench.split(split), episodes, prefix=f"{bench.name}-{split}-")
    s = drive(plans, cfg, policy_factory, root=None, workers=workers, progress=progress, label=f"eval {name}")
    scores = [EpisodeScore(e["episode_id"], e["scenario"], e["seed"], e["outcome"], float(e["route_completion"]),
                           infractions_of(e["outcome"], e.get("collided_with", "vehicle")),
                           float(e.get("rule_fired_frac", 0.0)), int(e["num_steps"]))
              for e in sorted(s.episodes, key=lambda e: e["episode_id"])]
    fams = sorted({_family(x.scenario) for x in scores})
    per_family = {f: summarize([x for x in scores if _family(x.scenario) == f]) for f in fams}
    res = EvalResult(name, benchmark, split, use_rule, summarize(scores), per_family, scores, s.failures,
                     str(out_dir) if out_dir else None, agent_sha256=sha)
    if out_dir is not None:
        write_eval(res, Path(out_dir))
        if videos > 0:
            res.videos = record_videos(policy_factory, cfg, plans[:videos], scores, Path(out_dir) / "videos")
            (Path(out_dir) / "videos" / "videos.json").write_text(json.dumps(res.videos, indent=2))
    return res


def record_videos(policy_factory, cfg, plans, scores, out: Path) -> list[dict]:
    """Each plan driven again (same seed, same config) and written as out/<episode_id>.mp4, at 10 fps."""

    import sys

    by_id = {x.episode_id: x for x in scores}
    made = []
    # one thread, as in the evaluation's worker processes (other thread counts round differently); torch only
    # if an agent already loaded it (this module does not import it, so the expert's evaluation never does)
    threads = contextlib.nullcontext()
    if "torch" in sys.modules:
        # deferred: distill.runs imports torch, which this module must not load for the expert's evaluation
        from distill.runs import torch_threads
        threads = torch_threads(1)
    with threads:
        for plan in plans:
            r = preview_episode(plan.scenario, plan.seed, out / f"{plan.episode_id}.mp4", policy=policy_factory(),
                                cfg=cfg, episode_id=plan.episode_id, every=1)
            ev = by_id.get(plan.episode_id)
            diff = abs(ev.route_completion - r["route_completion"]) if ev else None
            # a float-rounding difference in a network's output may move the car by centimetres, not the outcome
            r.update(episode_id=plan.episode_id, eval_outcome=ev.outcome if ev else None,
                     eval_route_completion=ev.route_completion if ev else None,
                     same_as_eval=bool(ev and ev.outcome == r["outcome"] and diff < 0.01))
            made.append(r)
    return made


def write_eval(res: EvalResult, out: Path) -> None:
    (out / "episodes").mkdir(parents=True, exist_ok=True)
    for e in res.episodes:
        (out / "episodes" / f"{e.episode_id}.json").write_text(json.dumps(e.to_dict(), indent=2))
    (out / "summary.json").write_text(json.dumps(res.to_dict(), indent=2))
    (out / "summary.md").write_text(markdown_table([res]))


COLUMNS = [("driving_score", "DS"), ("route_completion", "RC"), ("infraction_score", "IS"),
           ("collision_rate", "collisions"), ("success_rate", "success"), ("rule_fired_frac", "rule share")]


def markdown_table(results: list[EvalResult], title_col: str = "agent") -> str:
    head = f"| {title_col} | rule | episodes | " + " | ".join(c for _, c in COLUMNS) + " |"
    sep = "|" + "---|" * (3 + len(COLUMNS))
    rows = [head, sep]
    for r in results:
        m = r.summary
        rows.append(f"| {r.agent} | {'yes' if r.use_rule else 'no'} | {m['episodes']} | "
                    + " | ".join(f"{100 * m[k]:.1f}" for k, _ in COLUMNS) + " |")
    return "\n".join(rows) + "\n\n(all figures in per cent, means over episodes; DS = RC x IS per episode)\n"


def rich_table(results: list[EvalResult]):
    from rich.table import Table

    t = Table(title=f"closed loop: {results[0].benchmark}/{results[0].split}" if results else "closed loop")
    for c in ["agent", "rule", "episodes"] + [c for _, c in COLUMNS]:
        t.add_column(c, justify="left" if c == "agent" else "right")
    for r in results:
        m = r.summary
        t.add_row(r.agent, "yes" if r.use_rule else "no", str(m["episodes"]), *(f"{100 * m[k]:.1f}" for k, _ in COLUMNS))
    return t
