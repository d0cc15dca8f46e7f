"""DAgger for a trained student: the student drives, the frozen teacher + rule label every stored state.

Distillation data is driven by the teacher + rule, so a student trains only on the teacher's own states; once
it drifts (a late brake, a wide turn) it is where its data never went. One round of DAgger (Ross et al., 2011)
adds `episodes` train-split episodes to the dataset, driven by a per-step mixture:

    with probability teacher_prob   the teacher + rule drive (the distillation data's own policy)
    otherwise                       the student drives, its action applied as it is (no rule)

and every stored frame holds the teacher's labels at the state the mixture reached: its taps, Beta parameters,
action, and the rule's verdict on the teacher's action (`rule_override`, the alignment mask), the same fields a
teacher + rule frame holds, so training reads them unchanged. In these frames `action.final` is the teacher +
rule action (the label); the action the mixture applied is not stored. The episodes are named
`<prefix><scenario>-s<seed>` and the manifest records the run (collector.policy "student-dagger", the student's
checkpoint and sha256, teacher_prob).

The collection config (frame schema, store rate, step cap, rule) is the dataset's own, read from its manifest,
so the new episodes are the same kind of frames as the old ones.
"""
from __future__ import annotations

import functools
from dataclasses import replace
from pathlib import Path

import numpy as np

from datatools.collect import CollectConfig, CollectSummary, collect, plan_episodes
from datatools.sim.benchmarks import load_benchmark
from datatools.sim.policy import Observation, PolicyOutput, sensor_only
from datatools.store.location import DatasetLocation
from schemas import FrameSchemaConfig
from schemas.errors import DrivekitError, NotFoundError
from schemas.manifest import DatasetManifest

from .agent import DistillAgent
from .checkpoint import agent_sha256
from .teacher.checkpoint import check_teacher_matches
from .teacher.policy import TeacherPolicy


class StudentDAggerPolicy:
    """The labelling teacher (privileged, every tap) and the driving student in one collector policy: `act`
    returns the teacher's output, with `applied_native` set to the student's action on the steps it drives."""

    privileged = True
    needs_sensors = True  # the student reads its sensors at every step, stored or not

    def __init__(self, teacher_path: str, student_run: str, teacher_prob: float, num_threads: int | None = 1):
        self.teacher = TeacherPolicy(teacher_path, num_threads=num_threads)
        self.student = DistillAgent(student_run, num_threads=num_threads)
        self.teacher_prob = float(teacher_prob)
        self.name = f"student-dagger({self.teacher_prob:.2f}):{self.student.name}"
        self.rng = np.random.default_rng(0)

    def reset(self, seed: int) -> None:
        self.teacher.reset(seed)
        self.student.reset(seed)
        self.rng = np.random.default_rng([seed, 13])

    def act(self, obs: Observation) -> PolicyOutput:
        out = self.teacher.act(obs)
        # the student acts at every step, driving or not, so its sensor history stays whole
        student = self.student.act(sensor_only(obs))
        if not (self.teacher_prob > 0 and self.rng.random() < self.teacher_prob):
            out.applied_native = np.asarray(student.native, np.float32)
        return out


def dataset_collect_config(m: DatasetManifest, root: str | Path) -> CollectConfig:
    """The CollectConfig the dataset at `root` (manifest `m`) was collected with."""
    c = dict(m.collector or {})
    try:
        schema = FrameSchemaConfig.from_dict(c["schema"])
        cfg = CollectConfig(store_every=int(c["store_every"]), max_steps=c.get("max_steps"),
                            use_rule=bool(c.get("use_rule", True)), sensors=bool(c.get("sensors", True)),
                            schema=schema)
    except (KeyError, TypeError, ValueError) as e:
        raise DrivekitError(f"{root}: its manifest records no usable collection config ({e}); student DAgger "
                            "adds episodes only to a dataset drivekit collected") from None
    if not cfg.sensors or not schema.taps:
        raise DrivekitError(f"{root} holds no sensors or no teacher taps: it is teacher data, not distillation data")
    return cfg


def collect_student_dagger(data_root: str | Path, student_run: str | Path, teacher: str | Path, *, episodes: int,
                           teacher_prob: float = 0.3, benchmark: str = "default", workers: int = 1,
                           prefix: str = "sdagger-", max_steps: int | None = None,
                           progress: bool = True) -> CollectSummary:
    """Add `episodes` train-split episodes driven by the student/teacher mixture to `data_root` (resumable:
    a killed run continues, stored episodes are kept). `max_steps`: a step cap (default: the dataset's own)."""
    if not 0.0 <= teacher_prob <= 1.0:
        raise DrivekitError(f"teacher_prob must be in [0, 1], got {teacher_prob}")
    if not Path(student_run).exists():
        raise NotFoundError(f"student checkpoint {student_run} not found")
    manifest = DatasetLocation(data_root).read_manifest()
    cfg = dataset_collect_config(manifest, data_root)
    if max_steps is not None:
        cfg = replace(cfg, max_steps=int(max_steps))
    sha = check_teacher_matches(teacher, data_root)  # the same check as training: the dataset's own teacher labels
    student_sha = agent_sha256(student_run)
    plans = plan_episodes(load_benchmark(benchmark).split("train"), episodes, prefix=prefix)
    factory = functools.partial(StudentDAggerPolicy, str(teacher), str(student_run), teacher_prob)
    return collect(str(data_root), plans, cfg, factory, workers=workers, resume=True, append=True, progress=progress,
                   manifest_extra={"teacher_sha256": sha, "teacher": {"path": str(teacher), "sha256": sha},
                                   "sim": {"benchmark": benchmark, "split": "train"},
                                   "collector": {"policy": "student-dagger", "teacher_prob": teacher_prob,
                                                 "student": {"path": str(student_run), "sha256": student_sha}}})


def student_dagger_runs(data_root: str | Path) -> list[dict]:
    """Every student-DAgger collect run into `data_root`, from its manifest: {"student": sha256, "teacher_prob": p}."""
    runs = (DatasetLocation(data_root).read_manifest().collector or {}).get("runs", [])
    return [{"student": c["student"]["sha256"], "teacher_prob": float(c.get("teacher_prob", 0.0))}
            for c in (r.get("collector") or {} for r in runs) if c.get("policy") == "student-dagger"]
