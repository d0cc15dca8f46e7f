"""What the student sees while a car drives: its BEV segmentation against the simulator's ground truth, closed loop.

Open loop (distill/openloop.py) scores the student on stored frames, the states the teacher + rule drove into.
Closed loop the student meets the states its own driving makes. This probe rides along in any episode:

    driver          self: the distillation agent drives, sensor-only, exactly as in `drivekit eval`
                    AGENT: another agent drives (expert, teacher:PATH, distill:RUN) and the student only watches
    every step      the agent's segmentation, sigmoid(seg_logits) > 0.5, from the sensors it sees, against
                    to_segmentation(the live ground-truth BEV) in the run's layout
    per episode     per seg class intersection / union / ground-truth pixels summed over the episode's steps
    IoU             pixels summed over steps and episodes (as eval-open sums over frames); mIoU over the classes
                    the ground truth holds; per family and per outcome (success against the rest) as well

The agent never sees the ground truth: the probe hands it sensor_only(obs), what the evaluation hands it, and
reads obs.bev itself only to score. With `--driver self` the episodes are the evaluation's own (same seeds, same
agent, same actions), so their outcomes match `drivekit eval --agent distill:RUN` with the same rule setting.

    drivekit distill eval-bev RUN [--driver self|AGENT] [--rule/--no-rule] [--episodes N] [--out DIR]
        writes DIR/closed_loop_bev.json and DIR/closed_loop_bev.md
"""
from __future__ import annotations

import functools
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from datatools.bev import to_segmentation
from datatools.collect import CollectConfig, drive, plan_episodes
from datatools.sim.benchmarks import load_benchmark
from datatools.sim.policy import Observation, PolicyOutput, sensor_only
from schemas.config_loader import ConfigError
from schemas.errors import DrivekitError
from schemas.manifest import atomic_write_bytes

from .agent import DistillAgent
from .agents import agent_factory
from .evaluate import EVAL_STORE_EVERY

SELF = "self"


class BevProbe:
    """A Policy: `driver` drives (None: the distillation agent itself), the agent predicts its BEV every step and
    the probe scores it against obs.bev. Privileged only to read the ground truth; the agent gets sensor_only(obs)."""

    privileged = True
    needs_sensors = True

    def __init__(self, run, driver: str | None = None, num_threads: int | None = 1):
        self.agent = DistillAgent(run, num_threads=num_threads)
        if self.agent.config.target != "bev":
            raise ConfigError(f"{self.agent.path}: recipe {self.agent.config.name!r} predicts no BEV (target "
                                f"{self.agent.config.target}), so there is nothing to score; eval-bev needs a "
                                "`target: bev` recipe")
        self.layout = self.agent.layout
        self.classes = [c.name for c in self.layout.seg_classes()]
        self.driver = None if driver in (None, SELF) else agent_factory(driver)[0]()
        self.name = self.agent.name if self.driver is None else f"{self.driver.name} (watched by {self.agent.name})"
        self.schema_config = self.agent.schema.config
        self._zero()

    def _zero(self) -> None:
        k = len(self.classes)
        self.inter, self.union, self.target = (np.zeros(k, np.int64) for _ in range(3))
        self.steps = 0

    def reset(self, seed: int) -> None:
        self.agent.reset(seed)
        if self.driver is not None:
            self.driver.reset(seed)
        self._zero()

    def act(self, obs: Observation) -> PolicyOutput:
        seen = sensor_only(obs)
        out = self.agent.act(seen)  # every step, so the agent's sensor history is the one it would have driving
        if obs.bev is None:
            raise DrivekitError("eval-bev: the simulator gave no ground-truth BEV to score against")
        pred = (self.agent.last_seg_logits[0].sigmoid() > 0.5).numpy()
        truth = to_segmentation(np.asarray(obs.bev), self.layout)
        if pred.shape != truth.shape:
            raise DrivekitError(f"eval-bev: the student's segmentation is {pred.shape}, the ground truth "
                                f"{truth.shape}; the run's BEV layout must be the simulator's")
        self.inter += (pred & truth).reshape(len(self.classes), -1).sum(1)
        self.union += (pred | truth).reshape(len(self.classes), -1).sum(1)
        self.target += truth.reshape(len(self.classes), -1).sum(1)
        self.steps += 1
        if self.driver is None:
            return out
        return self.driver.act(obs if self.driver.privileged else seen)

    def episode_extras(self) -> dict:
        """Read by the episode runner at the end of an episode (merged into its record)."""
        return {"bev_inter": self.inter.tolist(), "bev_union": self.union.tolist(),
                "bev_target": self.target.tolist(), "bev_steps": self.steps}


def _iou(classes: list[str], episodes: list[dict]) -> dict | None:
    if not episodes:
        return None
    inter, union, target = (np.sum([e[k] for e in episodes], axis=0) for k in ("bev_inter", "bev_union", "bev_target"))
    iou = {c: (int(i) / int(u) if t else None) for c, i, u, t in zip(classes, inter, union, target)}
    present = [v for v in iou.values() if v is not None]
    return {"episodes": len(episodes), "steps": int(sum(e["bev_steps"] for e in episodes)),
            "miou": float(np.mean(present)) if present else None, "iou": iou}


@dataclass
class ClosedLoopBev:
    run: str
    driver: str
    benchmark: str
    split: str
    use_rule: bool
    classes: list
    overall: dict
    per_family: dict
    per_outcome: dict
    episodes: list = field(default_factory=list)
    failures: list = field(default_factory=list)
    files: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("run", "driver", "benchmark", "split", "use_rule", "classes", "overall",
                                              "per_family", "per_outcome", "episodes", "failures")}


def evaluate_closed_loop_bev(run, *, driver: str = SELF, benchmark: str = "default", split: str = "eval",
                             use_rule: bool = False, episodes: int | None = None, max_steps: int | None = None,
                             workers: int = 1, out=None, progress: bool = True) -> ClosedLoopBev:
    probe = BevProbe(run, driver)  # refuses a recipe without a BEV, or an unknown driver, before any episode
    classes, name, schema_cfg = probe.classes, probe.name, probe.schema_config.with_(taps=())
    del probe
    cfg = CollectConfig(store_every=EVAL_STORE_EVERY, max_steps=max_steps, use_rule=use_rule, sensors=True,
                        schema=schema_cfg)
    bench = load_benchmark(benchmark)
    # the evaluation's episode ids and seeds, so `--driver self` drives `drivekit eval`'s episodes
    plans = plan_episodes(bench.split(split), episodes, prefix=f"{bench.name}-{split}-")
    s = drive(plans, cfg, functools.partial(BevProbe, str(run), driver), root=None, workers=workers,
              progress=progress, label=f"eval-bev {name}")
    eps = sorted(s.episodes, key=lambda e: e["episode_id"])
    fam = lambda e: e["scenario"].split("-")[0]  # noqa: E731
    res = ClosedLoopBev(
        str(run), name, bench.name, split, use_rule, classes, _iou(classes, eps),
        {f: _iou(classes, [e for e in eps if fam(e) == f]) for f in sorted({fam(e) for e in eps})},
        {"success": _iou(classes, [e for e in eps if e["outcome"] == "success"]),
         "other": _iou(classes, [e for e in eps if e["outcome"] != "success"])},
        [{k: e[k] for k in ("episode_id", "scenario", "seed", "outcome", "route_completion", "num_steps",
                            "bev_inter", "bev_union", "bev_target", "bev_steps")} for e in eps], s.failures)
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(out / "closed_loop_bev.json", json.dumps(res.to_dict(), indent=2).encode())
        atomic_write_bytes(out / "closed_loop_bev.md", markdown(res).encode())
        res.files = [str(out / "closed_loop_bev.json"), str(out / "closed_loop_bev.md")]
    return res


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def markdown(res: ClosedLoopBev) -> str:
    groups = [("all", res.overall)] + [(f, g) for f, g in res.per_family.items()] + \
             [(f"outcome {k}", g) for k, g in res.per_outcome.items() if g]
    shown = [c for c in res.classes if res.overall and res.overall["iou"][c] is not None]
    absent = [c for c in res.classes if c not in shown]
    lines = [f"# The student's BEV in closed loop: {res.driver}",
             "", f"`{res.run}` on `{res.benchmark}`/{res.split}, rule {'on' if res.use_rule else 'off'}; IoU of "
             "sigmoid(seg) > 0.5 against the live ground truth, pixels summed over every step; mIoU over the classes "
             "the ground truth holds (n/a: not in this group's ground truth).", "",
             "| group | episodes | steps | mIoU | " + " | ".join(shown) + " |",
             "|---|---:|---:|---:|" + "---:|" * len(shown)]
    for label, g in groups:
        if g is None:
            continue
        lines.append(f"| {label} | {g['episodes']} | {g['steps']} | {_fmt(g['miou'])} | "
                     + " | ".join(_fmt(g["iou"][c]) for c in shown) + " |")
    if absent:
        lines += ["", f"Never in the ground truth of these episodes: {', '.join(absent)}."]
    if res.failures:
        lines += ["", f"{len(res.failures)} episode(s) failed: " + "; ".join(res.failures[:5])]
    return "\n".join(lines) + "\n"


__all__ = ["BevProbe", "ClosedLoopBev", "evaluate_closed_loop_bev", "markdown", "SELF"]
