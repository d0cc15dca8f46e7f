"""The whole study in one call: expert data -> teacher (BC + DAgger) -> distillation data (teacher + rule) ->
every agent trained -> closed-loop evaluation -> a results table shaped like the paper's Tables 1, 4 and 5.

`drivekit demo` runs configs/experiments/demo.yaml (minutes); `drivekit study` runs study.yaml (about an
hour on 2 cores). `scale` multiplies every episode count and training-step count. Each step skips work whose
output already exists, so a killed run continues where it stopped.
"""
from __future__ import annotations

import functools
import json
import math
import os
import shutil
import threading
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from datatools.collect import CollectConfig, collect, exit_with_parent, plan_episodes
from datatools.inspect.preview import preview_episode
from datatools.inspect.render import render_frame_grid, save_png
from datatools.sim.benchmarks import load_benchmark
from datatools.store import open_dataset
from datatools.store.convert import convert_dataset
from datatools.store.location import DatasetLocation
from distill.agents import agent_factory, agent_spec_sha256  # the same agent specs as `drivekit eval`
from distill.checkpoint import agent_sha256, load_checkpoint
from distill.choose import choose_checkpoint, choose_teacher_round, choose_training, kept_checkpoints, teacher_rounds
from distill.config import DistillConfig
from distill.evaluate import EvalResult, evaluate_policy, markdown_table
from distill.student_dagger import collect_student_dagger, student_dagger_runs
from distill.study_summary import SDAGGER_ROW, build_summary, load_episode_scores, seed_suffix, write_results
from distill.teacher.checkpoint import checkpoint_sha256
from distill.teacher.config import TeacherTrainConfig
from distill.teacher.dagger import run_dagger
from distill.teacher.policy import TeacherPolicy
from distill.train import train
from schemas import ALL_TAPS, FrameSchemaConfig, default_cameras
from schemas.config_loader import ConfigError, build, differing_keys, load_yaml_with_base, merge
from schemas.errors import DrivekitError
from schemas.manifest import atomic_write_bytes
from schemas.paths import configs_dir

# Rows of the results table, in the paper's order (Tables 1, 4, 5)
ROW_NAMES = {
    "expert": "Expert (rule-based, privileged)",
    "teacher": "Teacher (Roach net, privileged)",
    "teacher+rule": "Teacher + Rule",
    "bc_student": "BC student",
    "student_frozen_teacher": "Student + frozen teacher",
    "driveadapter": "DriveAdapter",
    "wo_feature_alignment": "w/o feature alignment",
    "wo_mask": "w/o mask",
    "wo_action_loss": "w/o action loss",
    "adapters_early": "adapters at the early stage",
    "adapters_late": "adapters at the late stage",
    "wo_raw_bev_feature": "w/o raw BEV feature",
    "unfrozen_teacher": "unfrozen teacher",
    "driveadapter+rule": "DriveAdapter + Rule",
    "driveadapter_uniform": "DriveAdapter, uniform batches",
    "driveadapter_teacher_target": "DriveAdapter, teacher's target on override frames",
    "driveadapter_no_prev_action": "DriveAdapter, no previous-action input",
    "adapters_late_identity": "adapters at the late stage, identity init",
}


def row_name(row: str) -> str:
    """The display name of a results row (`NAME+sdaggerK`: NAME's recipe after K student-DAgger rounds; `ROW+rule`:
    ROW with the rule on top)."""
    if row not in ROW_NAMES and row.endswith("+rule"):
        return f"{row_name(row[:-len('+rule')])} + Rule"
    m = SDAGGER_ROW.match(row)
    if m:
        k = int(m["round"])
        return f"{row_name(m['base'])} + student DAgger ({k} round{'s' if k > 1 else ''})"
    return ROW_NAMES.get(row, row)


def _refuse_unknown_keys(section: str, d: dict, known: set, name: str) -> None:
    """One line naming the keys of experiment `name`'s `section` that no stage reads."""
    stray = set(d) - known
    if stray:
        raise ConfigError(f"experiment {name!r}: {section} has unknown key(s) {', '.join(sorted(stray))} "
                          f"(known: {', '.join(sorted(known))})")


def student_dagger_section(sd: dict, agents: list, name: str) -> dict:
    """The experiment's `student_dagger:` section, checked: agents (trained agents of this experiment that drive
    and are trained again), episodes per round, teacher_prob, rounds."""
    _refuse_unknown_keys("student_dagger", sd, {"agents", "episodes", "teacher_prob", "rounds"}, name)
    try:
        out = {"agents": [str(a) for a in sd.get("agents") or []], "episodes": int(sd.get("episodes", 36)),
               "teacher_prob": float(sd.get("teacher_prob", 0.3)), "rounds": int(sd.get("rounds", 1))}
    except (TypeError, ValueError) as e:
        raise ConfigError(f"experiment {name!r}: student_dagger: {e}") from None
    missing = [a for a in out["agents"] if a not in agents]
    if not out["agents"] or missing:
        raise ConfigError(f"experiment {name!r}: student_dagger.agents must name agents of the experiment"
                          + (f" ({', '.join(missing)} is not one)" if missing else ""))
    if out["episodes"] < 1 or out["rounds"] < 1 or not 0.0 <= out["teacher_prob"] <= 1.0:
        raise ConfigError(f"experiment {name!r}: student_dagger needs episodes >= 1, rounds >= 1 and teacher_prob "
                          f"in [0, 1] (got {out['episodes']}, {out['rounds']}, {out['teacher_prob']})")
    return out


def eval_pairs_section(pairs, exp: "ExperimentConfig") -> list[list[str]]:
    """The experiment's `eval.pairs:` ([[A, B], ...]), checked: each pair two different rows this experiment
    evaluates (an agent, a reference agent, NAME+rule of agents_with_rule, NAME+sdaggerK of student_dagger). The
    summary gets A minus B per episode for each, beside the deltas against DriveAdapter."""
    ev, sd = exp.eval, exp.student_dagger or {}
    sdagger = [f"{a}+sdagger{k}" for a in sd.get("agents", []) for k in range(1, int(sd.get("rounds", 1)) + 1)]
    rows = (list(ev.get("reference_agents") or []) + list(exp.agents) + sdagger
            + [f"{a}+rule" for a in ev.get("agents_with_rule") or []])
    if not isinstance(pairs, list):
        raise ConfigError(f"experiment {exp.name!r}: eval.pairs must be a list of [A, B] row pairs")
    out = []
    for p in pairs:
        if not (isinstance(p, (list, tuple)) and len(p) == 2 and all(isinstance(x, str) for x in p) and p[0] != p[1]):
            raise ConfigError(f"experiment {exp.name!r}: eval.pairs entry {p!r} is not a pair [A, B] of two rows")
        unknown = [x for x in p if x not in rows]
        if unknown:
            raise ConfigError(f"experiment {exp.name!r}: eval.pairs names {', '.join(unknown)}, not a row this "
                              f"experiment evaluates (rows: {', '.join(rows)})")
        out.append([p[0], p[1]])
    return out


def shared_student_section(ss: dict, agents: list, name: str) -> dict:
    """The experiment's `train.shared_student:` section, checked: agent (an agent of this experiment whose student
    the others share; trained first) and max_steps (its own run's length)."""
    _refuse_unknown_keys("train.shared_student", ss, {"agent", "max_steps"}, name)
    if ss.get("agent") not in agents:
        raise ConfigError(f"experiment {name!r}: train.shared_student.agent must name an agent of the experiment "
                          f"(got {ss.get('agent')!r})")
    try:
        steps = int(ss.get("max_steps", 0))
    except (TypeError, ValueError):
        steps = 0
    if steps < 1:
        raise ConfigError(f"experiment {name!r}: train.shared_student.max_steps must be an integer >= 1 "
                          f"(got {ss.get('max_steps')!r})")
    return {"agent": str(ss["agent"]), "max_steps": steps}


def _choice_section(c: dict, section: str, counts: tuple[str, ...], what: str, name: str, eval_split: str) -> dict:
    """A checked choice section (`section`: train.choose or teacher.choose): its `counts` integers >= 1 and the
    split to choose on (default val), never the split the study reports on."""
    _refuse_unknown_keys(section, c, {*counts, "split"}, name)
    out = {"split": str(c.get("split", "val"))}
    for key in counts:
        v = c.get(key)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ConfigError(f"experiment {name!r}: {section}.{key} must be an integer >= 1 (got {v!r})")
        out[key] = v
    if out["split"] == eval_split:
        raise ConfigError(f"experiment {name!r}: {section}.split is {eval_split!r}, the split the study reports "
                          f"on; a {what} chosen there makes the table optimistic (use val)")
    return out


def choose_section(c: dict, name: str, eval_split: str) -> dict:
    """The experiment's `train.choose:` section, checked: every study run keeps `checkpoints` evenly spaced
    checkpoints (its last among them), each is driven on `episodes` episodes of `split` (default val), and the
    row is evaluated with the best (distill/choose.py). The split the study reports on is refused."""
    return _choice_section(c, "train.choose", ("checkpoints", "episodes"), "checkpoint", name, eval_split)


def choose_seed_section(c: dict, name: str, eval_split: str, seeds: int | None = None) -> dict:
    """The experiment's `train.choose_seed:` section, checked: every training of a student row (train.seeds, at
    least 2, checked when `seeds` is given: the study's `--seeds` sets it after loading) drives `episodes`
    episodes of `split` (default val) alone, and the row is evaluated with the best one only (distill/choose.py
    choose_training). The split the study reports on is refused."""
    out = _choice_section(c, "train.choose_seed", ("episodes",), "training", name, eval_split)
    if seeds is not None and seeds < 2:
        raise ConfigError(f"experiment {name!r}: train.choose_seed needs train.seeds >= 2 (got {seeds}): there is "
                          "no training to choose among")
    return out


def teacher_choose_section(c: dict, name: str, eval_split: str) -> dict:
    """The experiment's `teacher.choose:` section, checked: after the DAgger rounds every round's teacher drives
    alone on `episodes` episodes of `split` (default val) and the best round is the study's teacher
    (distill/choose.py). The split the study reports on is refused."""
    return _choice_section(c, "teacher.choose", ("episodes",), "teacher", name, eval_split)


def seeds_of(tr: dict, name: str) -> int:
    """The experiment's `train.seeds`, checked: how many trainings of every student row the study makes (seeds 0 to
    N - 1, each its own run, every one evaluated on the same episodes); default 1."""
    v = tr.get("seeds", 1)
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ConfigError(f"experiment {name!r}: train.seeds must be an integer >= 1 (got {v!r})")
    return v



def keep_every(steps: int, checkpoints: int) -> int:
    """The keep_every that gives a run of `steps` about `checkpoints` evenly spaced kept checkpoints, the last
    among them (train keeps the last step too)."""
    return max(1, -(-steps // checkpoints))


@dataclass
class ExperimentConfig:
    """configs/experiments/<name>.yaml: what the study runs. Each section is handed to the stage that reads it
    (teacher: any teacher recipe field, over configs/teacher/default.yaml; distill_data: the distillation
    collection; train: every agent's recipe overrides and run knobs; eval: the closed-loop evaluation; preview:
    one video)."""

    name: str
    benchmark: str = "default"
    agents: list = field(default_factory=list)
    teacher: dict = field(default_factory=dict)
    distill_data: dict = field(default_factory=dict)
    train: dict = field(default_factory=dict)
    eval: dict = field(default_factory=dict)
    preview: dict | None = None
    student_dagger: dict = field(default_factory=dict)
    workers: int = 1
    bev_layout: str = "roach15"
    description: str = ""
    note: str = ""

    def __post_init__(self):
        for section in ("teacher", "distill_data", "train", "eval"):
            if not getattr(self, section):
                raise ConfigError(f"experiment {self.name!r}: the {section} section is missing or empty")
        if not self.agents:
            raise ConfigError(f"experiment {self.name!r}: agents lists no recipe to train")
        stray = set(self.train.get("per_agent") or {}) - set(self.agents)
        if stray:
            raise ConfigError(f"experiment {self.name!r}: train.per_agent names {', '.join(sorted(stray))}, "
                              f"not in agents")
        distill_noise(self.distill_data)  # refused at load, before any work
        if self.train.get("shared_student"):
            self.train["shared_student"] = shared_student_section(self.train["shared_student"], self.agents, self.name)
        if self.student_dagger:
            self.student_dagger = student_dagger_section(self.student_dagger, self.agents, self.name)
        self.train["seeds"] = seeds_of(self.train, self.name)
        if self.train.get("choose"):
            self.train["choose"] = choose_section(self.train["choose"], self.name, self.eval.get("split", "eval"))
        if self.train.get("choose_seed"):
            self.train["choose_seed"] = choose_seed_section(self.train["choose_seed"], self.name,
                                                            self.eval.get("split", "eval"))
        if self.eval.get("pairs") is not None:
            self.eval["pairs"] = eval_pairs_section(self.eval["pairs"], self)
        if self.teacher.get("choose"):
            self.teacher["choose"] = teacher_choose_section(self.teacher["choose"], self.name,
                                                            self.eval.get("split", "eval"))
        self.teacher["seeds"] = teacher_seeds_of(self.teacher, self.name)

    def to_dict(self) -> dict:
        return asdict(self)


def load_experiment(name_or_path: str) -> dict:
    """The experiment's sections (ExperimentConfig, `base:` inheritance as every YAML has), as a mapping."""
    p = Path(name_or_path)
    if not p.is_file():
        p = configs_dir() / "experiments" / f"{name_or_path}.yaml"
    if not p.is_file():
        raise DrivekitError(f"no experiment {name_or_path!r} (looked for {p})")
    return build(ExperimentConfig, load_yaml_with_base(p), str(p)).to_dict()


def _scaled(n, scale: float) -> int:
    return max(1, int(math.ceil(n * scale))) if n else 0


class StudyResumeError(DrivekitError):
    """OUT holds a teacher, distillation data or a trained agent that another experiment made: a resumed study
    reuses only what this one would make (a changed section would otherwise be silently ignored)."""

    exit_code = 2


def _refuse_stale(what: Path, saved: dict, wanted: dict) -> None:
    diff = differing_keys(saved, wanted)
    if diff:
        raise StudyResumeError(f"{what} was made by another experiment than this one (differs in {', '.join(diff)}); "
                               f"remove it or choose another --out")


@dataclass
class StudyResult:
    out: str
    teacher: str
    datasets: dict
    runs: dict
    results_md: str
    results_json: str
    preview: str | None
    seconds: float
    rows: list = field(default_factory=list)
    study: dict = field(default_factory=dict)  # summary.json / results.md / ds.png with intervals
    reused: list = field(default_factory=list)  # what a rerun into the same folder found done and kept


def study_teacher_config(exp: dict) -> TeacherTrainConfig:
    """The teacher recipe a study trains: configs/teacher/default.yaml, the experiment's BEV layout, then every key
    of its `teacher:` section (any TeacherTrainConfig field; an unknown key is refused). A section without
    `dagger_rounds` trains no DAgger round (BC only)."""
    section = {"dagger_rounds": 0, **{k: v for k, v in exp["teacher"].items() if k not in ("choose", "seeds")}}
    base = TeacherTrainConfig.from_yaml().to_dict()
    d = merge(base, {"bev_layout": exp.get("bev_layout", base["bev_layout"]), **section})
    return TeacherTrainConfig.from_dict(d, f"experiment {exp.get('name', '?')!r}, teacher section")


def teacher_seeds_of(teacher: dict, name: str) -> int:
    """The experiment's `teacher.seeds`, checked: how many teachers the study trains (the recipe's seed plus 0 to
    N - 1), the one whose chosen round drives best on the choice split being every row's teacher. More than one
    needs teacher.choose (a seed is chosen by driving, never on the split the study reports on)."""
    v = teacher.get("seeds", 1)
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ConfigError(f"experiment {name!r}: teacher.seeds must be an integer >= 1 (got {v!r})")
    if v > 1 and not teacher.get("choose"):
        raise ConfigError(f"experiment {name!r}: teacher.seeds: {v} needs teacher.choose (the teacher is chosen "
                          "among the seeds by driving on the choice split)")
    return v


def teacher_dirs(out: Path, seeds: int) -> list[Path]:
    """Each teacher's run folder: seed 0 in OUT/teacher (so a study run again with more seeds keeps it), seed k in
    OUT/teacher-seedk."""
    return [out / f"teacher{seed_suffix(k)}" for k in range(seeds)]


def distill_schema(exp: dict) -> FrameSchemaConfig:
    d = exp["distill_data"]
    cams = d.get("cameras") or {}
    cameras = tuple(replace(c, width=cams.get("width", c.width), height=cams.get("height", c.height))
                    for c in default_cameras())
    return FrameSchemaConfig(cameras=cameras, lidar_max_points=int(d.get("lidar_max_points", 8192)), taps=ALL_TAPS,
                             bev_layout=exp.get("bev_layout", "roach15"))


NOISE_KEYS = ("noise_std", "noise_episode_fraction", "noise_correlation_s")


def distill_noise(d: dict) -> dict:
    """The distillation collection's action noise (CollectConfig's fields; none by default): the teacher + rule
    drive, the noise perturbs what is applied, the labels stay the teacher's, so the students see recoveries."""
    try:
        noise = {k: float(d.get(k) or 0.0) for k in NOISE_KEYS}
    except (TypeError, ValueError):
        raise ConfigError(f"distill_data: {', '.join(NOISE_KEYS)} must be numbers, got "
                          f"{ {k: d[k] for k in NOISE_KEYS if k in d} }") from None
    if noise["noise_std"] < 0 or noise["noise_correlation_s"] < 0 or not 0.0 <= noise["noise_episode_fraction"] <= 1.0:
        raise ConfigError(f"distill_data: noise_std and noise_correlation_s must be >= 0 and noise_episode_fraction "
                          f"in [0, 1], got {noise}")
    return noise


def recorded_noise(collector: dict) -> dict:
    """The noise a dataset's manifest says it was collected with (older manifests: no correlation key = 0)."""
    return {k: float(collector.get(k) or 0.0) for k in NOISE_KEYS}


def run_study(experiment: str | dict, out, *, scale: float = 1.0, workers: int | None = None, progress: bool = True,
              log=print, results_dir=None) -> StudyResult:
    """Every stage of the study into OUT, each resumed or reused where OUT already holds it (see the module doc)."""
    clocks: list[StageClock] = []
    try:
        return _run_study(experiment, out, scale=scale, workers=workers, progress=progress, log=log,
                          results_dir=results_dir, clocks=clocks)
    finally:
        # a run that fails or is refused stops its stage clock too: in a process that goes on (a notebook, a
        # test) the clock would otherwise keep adding the stage it was in to OUT/stages.json
        for clock in clocks:
            clock.stop()


def _run_study(experiment, out, *, scale, workers, progress, log, results_dir, clocks: list) -> StudyResult:
    t_start = time.perf_counter()
    exp = load_experiment(experiment) if isinstance(experiment, str) else experiment
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    # the scale an earlier run into OUT made its teacher at (experiment.json is rewritten once the teacher is
    # known to be this experiment's)
    first_scale = json.loads((out / "experiment.json").read_text()).get("scale", scale) \
        if (out / "experiment.json").is_file() else scale
    workers = int(workers or exp.get("workers", 1))
    bench = exp["benchmark"]
    if exp["train"].get("choose_seed"):  # `--seeds` sets train.seeds after the experiment was loaded
        choose_seed_section(exp["train"]["choose_seed"], exp["name"], exp["eval"].get("split", "eval"),
                            seeds=int(exp["train"].get("seeds", 1)))
    # seconds per stage, summed over every run into OUT, killed ones included (a stage skipped on resume adds ~0)
    clock = StageClock(out / "stages.json")
    clocks.append(clock)
    clock.stage("teacher")

    # 1-2. teacher(s): expert data, BC, DAgger rounds; teacher.seeds > 1: one teacher per seed -----------------
    tcfg = study_teacher_config(exp)
    n_teachers = int(exp["teacher"].get("seeds", 1))
    tdirs = teacher_dirs(out, n_teachers)
    tcfgs = [replace(tcfg, seed=tcfg.seed + k) for k in range(n_teachers)]
    reused = []
    for tdir, c in zip(tdirs, tcfgs):
        if (tdir / "teacher.pt").exists():
            if not (tdir / "config.yaml").is_file():
                raise StudyResumeError(f"{tdir} holds no config.yaml, so which recipe made it is unknown; "
                                       "remove it or choose another --out")
            saved = TeacherTrainConfig.from_yaml(tdir / "config.yaml").to_dict()
            _refuse_stale(tdir, {**saved, "scale": first_scale}, {**c.to_dict(), "scale": scale})
            reused.append(f"teacher {tdir / 'teacher.pt'}")
    (out / "experiment.json").write_text(json.dumps({**exp, "scale": scale}, indent=2))
    for tdir, c in zip(tdirs, tcfgs):
        if not (tdir / "teacher.pt").exists():
            log(f"[1/5] teacher{f' (seed {c.seed})' if n_teachers > 1 else ''}: expert data, behaviour cloning and "
                f"{c.dagger_rounds} DAgger round(s)")
            # epochs: round 0 from scratch; each DAgger round warm-starts for dagger_epochs (the teacher recipe)
            run_dagger(tdir, c, rounds=c.dagger_rounds, episodes_per_round=_scaled(c.dagger_episodes, scale),
                       expert_episodes=_scaled(c.expert_episodes, scale), epochs=None,
                       benchmark=bench, workers=workers, eval_episodes=None, progress=progress, log=log)
    teacher_dir = tdirs[0]
    teacher = teacher_dir / "teacher.pt"
    log(f"teacher: {', '.join(str(d / 'teacher.pt') for d in tdirs)}")
    # the rounds' own collect and train seconds are a floor for the stage (an OUT made before the clock ticked
    # while it ran holds only its last run's time)
    clock.at_least("teacher", sum(_rounds_seconds(d / "rounds.json") for d in tdirs))

    # 2b. the teacher's DAgger round (and seed) chosen by driving on another split (teacher.choose) --------------
    tchoose = exp["teacher"].get("choose")
    chosen_round = None
    if tchoose:
        clock.stage("teacher_choose")
        n = _scaled(tchoose["episodes"], scale)
        by_seed = []
        for tdir, c in zip(tdirs, tcfgs):
            log(f"[1/5] choosing the teacher's round{f' (seed {c.seed})' if n_teachers > 1 else ''}: "
                f"{len(teacher_rounds(tdir))} rounds, each driven alone on {n} {bench}/{tchoose['split']} episodes")
            ch = choose_teacher_round(tdir, benchmark=bench, split=tchoose["split"], episodes=n,
                                      max_steps=exp["eval"].get("max_steps"), use_rule=False, workers=workers,
                                      progress=progress)
            best = next(r for r in ch["rounds"] if r["round"] == ch["chosen"]["round"])
            by_seed.append((ch, best["driving_score"]))
        # the best chosen round over the seeds; a tie goes to the lower seed
        k = max(range(n_teachers), key=lambda i: (by_seed[i][1]["mean"], -i))
        c = by_seed[k][0]
        teacher_dir = tdirs[k]
        chosen_round = {"episodes": n, "split": tchoose["split"], "round": c["chosen"]["round"],
                        "rounds": {str(r["round"]): r["driving_score"] for r in c["rounds"]}}
        if n_teachers > 1:
            chosen_round.update(seed=tcfgs[k].seed, folder=teacher_dir.name,
                                seeds={str(cf.seed): {"round": ch["chosen"]["round"], "driving_score": ds}
                                       for cf, (ch, ds) in zip(tcfgs, by_seed)})
        teacher = teacher_dir / "chosen.pt"
        log(f"teacher: round {chosen_round['round']}{f' of seed {tcfgs[k].seed}' if n_teachers > 1 else ''} "
            f"({teacher})")
    clock.stage("distill_data")

    # 3. distillation data: teacher + rule drive, sensors and taps logged ----------------------------------------
    d = exp["distill_data"]
    datasets = {}
    zarr_root = out / "data" / "distill-zarr"
    pairs = load_benchmark(bench).split("train")
    plans = plan_episodes(pairs, _scaled(d["episodes"], scale), prefix="distill-")

    sha = checkpoint_sha256(teacher)
    cfg = CollectConfig(store_every=int(d.get("store_every", 5)), max_steps=d.get("max_steps"), schema=distill_schema(exp),
                        **distill_noise(d))
    if DatasetLocation(zarr_root).exists("dataset.json") and _complete(zarr_root, len(plans)):
        made = open_dataset(zarr_root).manifest
        _refuse_stale(zarr_root, {"teacher_sha256": made.teacher_sha256, **recorded_noise(made.collector)},
                      {"teacher_sha256": sha, **distill_noise(d)})
        reused.append(f"distillation data {zarr_root}")
    else:
        log(f"[2/5] distillation data: {len(plans)} episodes, teacher + rule, into {zarr_root}")
        collect(zarr_root, plans, cfg, functools.partial(TeacherPolicy, str(teacher)), workers=workers, resume=True,
                progress=progress, manifest_extra={"teacher_sha256": sha, "teacher": {"path": str(teacher), "sha256": sha},
                                                   "sim": {"benchmark": bench, "split": "train"},
                                                   "collector": {"policy": "teacher"}})
    datasets["zarr"] = str(zarr_root)
    if "mcap" in d.get("formats", []):
        mcap_root = out / "data" / "distill-mcap"
        if (mcap_root / "dataset.json").exists():
            reused.append(f"MCAP copy {mcap_root}")
        else:
            log(f"      lossless copy as MCAP: {mcap_root}")
            convert_dataset(zarr_root, mcap_root, to="mcap")
        datasets["mcap"] = str(mcap_root)
    clock.stage("train")

    # 4. agents ------------------------------------------------------------------------------------------------
    tr = exp["train"]
    seeds = range(int(tr.get("seeds", 1)))
    # {row: [run folder of each training seed]}: seed 0 in runs/NAME, seed k in runs/NAME-seedk
    runs = {name: [str(out / "runs" / f"{name}{seed_suffix(s)}") for s in seeds] for name in exp["agents"]}
    # with train.shared_student, that agent's run is trained first and every recipe that trains its student by
    # the segmentation loss alone starts from its student, frozen (shared_students); the others wait for it
    student_from = {s: shared_students(exp, out, s) for s in seeds}
    sharing = student_from[0]
    # the agents that need no other's run first, then those sharing its student
    for phase in ([n for n in exp["agents"] if n not in sharing], [n for n in exp["agents"] if n in sharing]):
        todo = []
        for name in phase:
            for s in seeds:
                if _trained(Path(runs[name][s]), name, tr, agent_steps(exp, name, scale), sha, zarr_root,
                            student_from[s].get(name), seed=s):
                    reused.append(f"trained agent {runs[name][s]}")
                else:
                    todo.append((name, s))
        jobs = [dict(name=name, zarr_root=str(zarr_root), teacher=str(teacher), run_dir=runs[name][s], tr=tr,
                     steps=agent_steps(exp, name, scale), progress=progress, student_from=student_from[s].get(name),
                     seed=s)
                for name, s in todo]
        parallel = max(1, min(int(tr.get("parallel", 1)), len(jobs)))
        for name, s in todo:
            log(f"[3/5] training {name} ({exp['agents'].index(name) + 1}/{len(exp['agents'])}"
                + (f", seed {s}" if len(seeds) > 1 else "") + f") -> {runs[name][s]}"
                + (f", {parallel} at a time" if parallel > 1 else "")
                + (f", its student {Path(student_from[s][name]).name}'s, frozen" if name in sharing else ""))
        _train_agents(jobs, parallel, log, t_start)

    ev = exp["eval"]
    choose, pick = tr.get("choose"), tr.get("choose_seed")
    n_choose = _scaled(choose["episodes"], scale) if choose else 0
    chosen: dict = {}

    def choose_checkpoints(run_dirs) -> None:
        """train.choose: each run's checkpoint chosen by driving on another split (those not chosen yet)."""
        for run in run_dirs:
            if Path(run).name in chosen:
                continue
            log(f"[4/5] choosing {Path(run).name}'s checkpoint: {len(kept_checkpoints(run))} kept, each driven on "
                f"{n_choose} {bench}/{choose['split']} episodes")
            c = choose_checkpoint(run, benchmark=bench, split=choose["split"], episodes=n_choose,
                                  max_steps=ev.get("max_steps"), use_rule=False, workers=workers, progress=progress)
            chosen[Path(run).name] = c["chosen"]["step"]  # by run: NAME for seed 0, NAME-seedk
            log(f"      chose step {chosen[Path(run).name]} of {Path(run).name}")

    def weights(run) -> Path:  # what a run drives: its chosen checkpoint with train.choose, else its own
        return Path(run) / "chosen.pt" if choose else Path(run)

    # {row: [(training seed, run folder)]}: the runs each row drives in the closed loop
    evaluated = {name: list(enumerate(runs[name])) for name in exp["agents"]}

    # 4a. train.choose_seed: each row's trainings drive on another split, only the best is evaluated -------------
    picked: dict = {}
    n_pick = _scaled(pick["episodes"], scale) if pick else 0
    if pick:
        if choose:
            clock.stage("choose")
            choose_checkpoints([r for name in exp["agents"] for r in runs[name]])
        clock.stage("choose_training")
        for name in exp["agents"]:
            log(f"[4/5] choosing {row_name(name)}'s training: {len(runs[name])} seeds, each driven on {n_pick} "
                f"{bench}/{pick['split']} episodes")
            c = choose_training(out / "choice" / name, {k: weights(r) for k, r in enumerate(runs[name])},
                                benchmark=bench, split=pick["split"], episodes=n_pick, max_steps=ev.get("max_steps"),
                                use_rule=False, workers=workers, progress=progress)
            k = c["chosen"]["seed"]
            picked[name] = {"seed": k, "driving_score": {str(r["seed"]): r["driving_score"] for r in c["seeds"]}}
            evaluated[name] = [(k, runs[name][k])]
            log(f"      chose seed {k} ({Path(runs[name][k]).name})")

    # 4b. student DAgger: the listed agents drive, the teacher labels, each is trained again (with
    # train.choose_seed: from the chosen training only) -----------------------------------------------------------
    if exp.get("student_dagger"):
        clock.stage("student_dagger")
        made = _student_dagger_stage(exp, out, runs, zarr_root, teacher, sha, student_from,
                                     {name: [k for k, _ in evaluated[name]] for name in exp["agents"]}, scale=scale,
                                     workers=workers, progress=progress, log=log, reused=reused, t_start=t_start)
        runs.update({row: [r for _, r in v] for row, v in made.items()})
        evaluated.update(made)

    # 4c. each evaluated run's checkpoint chosen by driving on another split (train.choose) ----------------------
    if choose:
        clock.stage("choose")
        choose_checkpoints([r for v in evaluated.values() for _, r in v])
    clock.stage("eval")

    # 5. closed loop -------------------------------------------------------------------------------------------
    eval_dir = out / "eval"
    results = []
    n_eval = _scaled(ev["episodes"], scale)

    specs = []
    # (row, [(training seed, agent spec) of each run it drives: one for a reference row, one per training seed for
    # a student, or the chosen one with train.choose_seed], rule); seed k's run drives into eval/ROW (k = 0) or
    # eval/ROW-seedk
    for ref in ev.get("reference_agents", []):
        if ref == "expert":
            specs.append(("expert", [(0, "expert")], True))
        elif ref == "teacher":
            specs.append(("teacher", [(0, f"teacher:{teacher}")], False))
        elif ref == "teacher+rule":
            specs.append(("teacher+rule", [(0, f"teacher:{teacher}")], True))
    agent_rule = bool(ev.get("agent_rule", False))
    # with train.choose a row drives its chosen checkpoint, else the run's own (best.pt, else last.pt)
    drives = {name: [(k, f"distill:{weights(run)}") for k, run in row_runs] for name, row_runs in evaluated.items()}
    specs += [(name, drives[name], agent_rule) for name in runs]
    # agents also evaluated with the rule on top (row NAME+rule), e.g. DriveAdapter + rule as in the paper's Table 1
    specs += [(f"{name}+rule", drives[name], True) for name in ev.get("agents_with_rule", []) if name in runs]

    for row, agent_specs, rule in specs:
        for s, spec in agent_specs:
            folder = eval_dir / f"{row}{seed_suffix(s)}"
            done = reusable_eval(folder, n_eval, spec)
            if done is not None:  # a resumed study keeps the rows it already evaluated
                results.append(done)
                reused.append(f"closed-loop results {folder}")
                continue
            name = row_name(row) + (f" (seed {s})" if len(agent_specs) > 1 or s else "")
            log(f"[4/5] closed loop: {name} ({'with' if rule else 'without'} rule), {n_eval} episodes")
            factory, _ = agent_factory(spec)
            r = evaluate_policy(factory, bench, ev.get("split", "eval"), use_rule=rule, workers=workers,
                                episodes=n_eval, max_steps=ev.get("max_steps"), out_dir=folder, progress=progress,
                                agent_name=name, videos=int(ev.get("videos", 0)) if row in exp["agents"] and (s, spec) == agent_specs[0] else 0)
            results.append(r)
    clock.stop()
    stages = clock.stages
    md = markdown_table(results, title_col="method")
    header = (f"# {exp['name']}: closed loop on `{bench}`/{ev.get('split', 'eval')} (held-out seeds), "
              f"{n_eval} episodes per row, scale {scale}"
              + (f", at most {ev['max_steps']} steps each (still driving at the cap: a timeout, not a success)"
                 if ev.get("max_steps") else "") + "\n\n")
    (out / "results.md").write_text(header + md)
    (out / "results.json").write_text(json.dumps([r.to_dict() for r in results], indent=2))

    # figures with intervals: summary.json, results.md, ds.png (results_dir: also a copy to commit) ---------------

    rows = [(row, row_name(row), rule, [load_episode_scores(eval_dir / f"{row}{seed_suffix(s)}")
                                        for s, _ in agent_specs])
            for row, agent_specs, rule in specs]
    meta = {"experiment": exp["name"], "benchmark": bench, "split": ev.get("split", "eval"), "scale": scale,
            "git_sha": _git_sha(), "machine": _machine(), "wall_time_s": round(sum(stages.values()), 1),
            "stage_seconds": {k: round(v, 1) for k, v in stages.items()},
            "episodes_per_agent": n_eval, "max_steps": ev.get("max_steps"), "bev_layout": exp.get("bev_layout", "roach15"),
            "train": {"max_steps": _scaled(tr["max_steps"], scale), "batch_size": tr.get("batch_size"),
                      "seeds": len(seeds),
                      "shared_student": ({"agent": tr["shared_student"]["agent"],
                                          "max_steps": agent_steps(exp, tr["shared_student"]["agent"], scale),
                                          "sharing": sorted(sharing)} if tr.get("shared_student") else None),
                      "choose": ({**choose, "episodes": n_choose, "chosen_step": chosen}
                                 if choose else None),
                      "choose_seed": ({**pick, "episodes": n_pick, "chosen": picked} if pick else None),
                      "ema_decay": float((tr.get("optim") or {}).get("ema_decay") or 0.0) or None},
            "teacher_choose": chosen_round,
            "student_dagger_config": ({**exp["student_dagger"], "episodes": _scaled(exp["student_dagger"]["episodes"], scale)}
                               if exp.get("student_dagger") else None),
            "note": exp.get("note", "")}
    summary = build_summary(rows, meta, pairs=ev.get("pairs") or ())
    study_files = write_results(summary, out / "study", rows)
    if results_dir is not None:
        write_results(summary, results_dir, rows)

    # pictures ---------------------------------------------------------------------------------------------------
    preview = None
    pv = exp.get("preview")
    if pv:

        log("[5/5] preview video of an expert episode")
        preview = str(out / "preview.mp4")
        preview_episode(pv["scenario"], int(pv["seed"]), preview, max_steps=pv.get("max_steps"),
                        every=int(pv.get("every", 1)))

    ds = open_dataset(zarr_root)
    save_png(render_frame_grid(ds.read_frame(min(5, len(ds) - 1)), ds.schema), out / "frame.png")
    runs_by_name = {Path(r).name: r for row_runs in runs.values() for r in row_runs}  # NAME, NAME-seedk
    return StudyResult(str(out), str(teacher), datasets, runs_by_name, str(out / "results.md"), str(out / "results.json"),
                       preview, time.perf_counter() - t_start, [r.to_dict() for r in results], study=study_files,
                       reused=reused)


def reusable_eval(folder: Path, episodes: int, spec: str) -> EvalResult | None:
    """The closed-loop result in `folder` when a resumed study may keep it: all `episodes` driven, by the weights
    agent `spec` holds now (a folder that records none, written before evaluations recorded them, is trusted).
    None: drive it (again): a run trained anew since, or a chosen checkpoint that changed, is never reported with
    the episodes of the weights it replaced."""
    done = Path(folder) / "summary.json"
    if not done.is_file():
        return None
    d = json.loads(done.read_text())
    if d["summary"].get("episodes") != episodes:
        return None
    if d.get("agent_sha256") and d["agent_sha256"] != agent_spec_sha256(spec):
        return None
    vids = sorted((Path(folder) / "videos").glob("*.mp4"))
    return EvalResult(d["agent"], d["benchmark"], d["split"], d["use_rule"], d["summary"], d["per_family"],
                      failures=d.get("failures", []), videos=[{"path": str(v)} for v in vids],
                      agent_sha256=d.get("agent_sha256"))


def _train_agents(jobs: list[dict], parallel: int, log, t_start: float) -> None:
    """Run `_train_agent` for every job, `parallel` at a time (one process per agent: a fresh torch each)."""
    parallel = max(1, min(parallel, len(jobs)))
    if parallel == 1:
        for job in jobs:
            _train_agent(**job)
        return
    import multiprocessing as mp  # deferred: only a study that trains agents side by side needs a pool
    from concurrent.futures import ProcessPoolExecutor, as_completed

    with ProcessPoolExecutor(parallel, mp_context=mp.get_context("spawn"), initializer=exit_with_parent,
                             initargs=(os.getpid(),)) as pool:
        futures = {pool.submit(_train_agent, **{**job, "progress": False}): job["run_dir"] for job in jobs}
        for n_done, f in enumerate(as_completed(futures), 1):
            f.result()
            log(f"      trained {Path(futures[f]).name} ({n_done}/{len(jobs)}, {time.perf_counter() - t_start:.0f} s "
                "into this run)")


def agent_steps(exp: dict, name: str, scale: float) -> int:
    """Training steps of agent `name`'s run: train.max_steps, or train.shared_student.max_steps for the agent whose
    student the others share."""
    ss = exp["train"].get("shared_student") or {}
    return _scaled(ss["max_steps"] if ss.get("agent") == name else exp["train"]["max_steps"], scale)


def shared_students(exp: dict, out: Path, seed: int = 0) -> dict:
    """{agent: run folder whose student it starts from, frozen}: with train.shared_student, every other agent whose
    study recipe predicts the BEV and trains its student by the segmentation loss alone (student_gradient: seg),
    so the student it would train is trained the same way, once, in the shared agent's (longer) run of the same
    training seed."""
    ss = exp["train"].get("shared_student")
    if not ss:
        return {}
    out_runs = {}
    for name in exp["agents"]:
        if name == ss["agent"]:
            continue
        cfg = study_agent_config(name, exp["train"], 1)
        if cfg.target == "bev" and cfg.seg_loss and cfg.student_gradient == "seg" and not cfg.freeze_student:
            out_runs[name] = str(out / "runs" / f"{ss['agent']}{seed_suffix(seed)}")
    return out_runs


def _trained(run_dir: Path, name: str, tr: dict, steps: int, sha: str, data: Path,
             student_from: str | None = None, seed: int = 0) -> bool:
    """Whether run_dir holds a finished run of agent `name`'s study recipe on this teacher and on every episode of
    `data` (refused, exit 2, when another experiment made it)."""
    if not ((run_dir / "last.pt").exists() and (run_dir / "done").exists()):
        return False
    ckpt = load_checkpoint(run_dir / "last.pt")
    # read through the recipe, so a field added since the run was made counts at its default
    _refuse_stale(run_dir, {**DistillConfig.from_dict(ckpt["config"]).to_dict(), "teacher_sha256": ckpt["teacher_sha256"]},
                  {**study_agent_config(name, tr, steps, student_from, seed).to_dict(), "teacher_sha256": sha})
    if student_from is not None and ckpt.get("student_init", {}).get("sha256") != agent_sha256(student_from):
        raise StudyResumeError(f"{run_dir} started from another student than {student_from} holds now; remove it "
                               "or choose another --out")
    if tr.get("choose") and not kept_checkpoints(run_dir):
        raise StudyResumeError(f"{run_dir} was trained without kept checkpoints, which train.choose drives; remove "
                               "it or choose another --out")
    seen = set(ckpt["dataset"]["train_episodes"]) | set(ckpt["dataset"]["val_episodes"])
    held = set(open_dataset(data).episodes["episode_id"].to_pylist())
    if seen != held:
        raise StudyResumeError(f"{run_dir} was made by another experiment than this one (trained on {len(seen)} "
                               f"episodes, {data} holds {len(held)}); remove it or choose another --out")
    return True


def _student_dagger_stage(exp: dict, out: Path, runs: dict, zarr_root: Path, teacher: Path, sha: str,
                          student_from: dict, row_seeds: dict, *, scale: float, workers: int, progress: bool, log,
                          reused: list, t_start: float) -> dict:
    """Rounds of DAgger for trained students (distill/student_dagger.py). Round k of agent NAME: the run of round
    k - 1 (round 0: the agent itself) drives `episodes` train-split episodes (the teacher + rule on `teacher_prob`
    of the steps), the teacher labels them, and they join a copy of round k - 1's dataset
    (OUT/data/sdagger-NAME-rK-zarr, round 0: the distillation data); NAME's study recipe is then trained from
    scratch on that copy into OUT/runs/NAME+sdaggerK, a results row of its own; with a shared student
    (`student_from`: {seed: shared_students}) a round's run starts from it, as its agent's did. With several
    training seeds each seed of `row_seeds[NAME]` (every seed, or the one train.choose_seed chose) has rounds of its
    own (data sdagger-NAME-seedS-rK-zarr, run NAME+sdaggerK-seedS). Returns {row: [(seed, run folder)]}."""
    sd, tr, bench = exp["student_dagger"], exp["train"], exp["benchmark"]
    episodes = _scaled(sd["episodes"], scale)
    n_base = open_dataset(zarr_root).episodes.num_rows

    def where(name: str, k: int, seed: int) -> tuple[Path, Path]:
        return (out / "data" / f"sdagger-{name}{seed_suffix(seed)}-r{k}-zarr",
                out / "runs" / f"{name}+sdagger{k}{seed_suffix(seed)}")

    def record(k: int) -> dict:  # what made round k's run, kept beside it
        return {"round": k, "episodes": episodes, "teacher_prob": sd["teacher_prob"]}

    # before any work: refuse the rounds' data and runs that another experiment made
    for name, seed in ((n, s) for n in sd["agents"] for s in row_seeds[n]):
        rounds = [where(name, k, seed) for k in range(1, sd["rounds"] + 1)]
        students = {agent_sha256(p) for p in [Path(runs[name][seed])] + [r for _, r in rounds]
                    if (p / "done").exists()}
        for k, (data, run_dir) in enumerate(rounds, 1):
            for r in student_dagger_runs(data) if DatasetLocation(data).exists("dataset.json") else []:
                why = (f"driven by a student of sha256 {r['student'][:12]}, not this experiment's"
                       if r["student"] not in students else f"teacher_prob {r['teacher_prob']}, not {sd['teacher_prob']}"
                       if r["teacher_prob"] != sd["teacher_prob"] else None)
                if why:
                    raise StudyResumeError(f"{data} was made by another experiment than this one ({why}); remove it "
                                           "or choose another --out")
            made_by = run_dir / "student_dagger.json"
            if made_by.is_file() or run_dir.exists():
                _refuse_stale(run_dir, json.loads(made_by.read_text()) if made_by.is_file() else {}, record(k))

    made: dict = {}
    for name, seed in ((n, s) for n in sd["agents"] for s in row_seeds[n]):
        student, data_prev = Path(runs[name][seed]), Path(zarr_root)
        for k in range(1, sd["rounds"] + 1):
            data, run_dir = where(name, k, seed)
            if DatasetLocation(data).exists("dataset.json") and _complete(data, n_base + k * episodes):
                reused.append(f"student-DAgger data {data}")
            else:
                if not data.exists():  # a copy of the round before, renamed into place once whole
                    tmp = data.with_name(data.name + ".copying")
                    shutil.rmtree(tmp, ignore_errors=True)
                    shutil.copytree(data_prev, tmp)
                    os.replace(tmp, data)
                log(f"[3/5] student DAgger round {k} of {name}: {episodes} episodes driven by {student.name} "
                    f"(teacher + rule on {sd['teacher_prob']:.0%} of steps) into {data}")
                s = collect_student_dagger(data, student, teacher, episodes=episodes, teacher_prob=sd["teacher_prob"],
                                           benchmark=bench, workers=workers, prefix=f"sdagger{k}-", progress=progress)
                log(f"      {s.done} episode(s) added in {s.seconds:.0f} s; outcomes {s.outcomes}")
            steps = agent_steps(exp, name, scale)
            if _trained(run_dir, name, tr, steps, sha, data, student_from[seed].get(name), seed=seed):
                reused.append(f"trained agent {run_dir}")
            else:
                log(f"[3/5] training {name} on the distillation data + {k} student-DAgger round(s) -> {run_dir}")
                run_dir.mkdir(parents=True, exist_ok=True)
                (run_dir / "student_dagger.json").write_text(json.dumps(record(k)) + "\n")
                _train_agents([dict(name=name, zarr_root=str(data), teacher=str(teacher), run_dir=str(run_dir), tr=tr,
                                    steps=steps, progress=progress, student_from=student_from[seed].get(name),
                                    seed=seed)],
                              1, log, t_start)
            made.setdefault(f"{name}+sdagger{k}", []).append((seed, str(run_dir)))
            student, data_prev = run_dir, data
    return made


STUDY_RECIPE_SECTIONS = ("student", "adapter", "loss", "sampler", "optim")  # train.<section> overrides the recipe's


def study_agent_config(name: str, tr: dict, steps: int, student_from: str | None = None,
                       seed: int = 0) -> DistillConfig:
    """An agent's recipe (configs/distill/NAME.yaml) with the experiment's `train.student`, `train.adapter`,
    `train.loss`, `train.sampler`, `train.optim` and `train.batch_size` merged in field by field, then
    `train.recipe` (any recipe fields, for every agent), then `train.per_agent.NAME` (for this agent only) and built like any recipe (an
    unknown key or a mistyped value is refused). The cosine spans the run's own `steps`: the recipe's 60 epochs
    would leave the lr at its peak throughout. student_from: a run whose trained student this one starts from,
    frozen (`student_checkpoint`, `freeze_student`). seed: the training seed (train.seeds), added to the recipe's
    own seed (its initial weights and batch order; the train/val split of episodes stays the same)."""
    recipe = DistillConfig.from_yaml(configs_dir() / "distill" / f"{name}.yaml").to_dict()
    over = {k: tr[k] for k in STUDY_RECIPE_SECTIONS + ("batch_size",) if tr.get(k)}
    over = merge(over, tr.get("recipe") or {})
    over = merge(over, (tr.get("per_agent") or {}).get(name) or {})
    over["optim"] = {"schedule_steps": steps, **over.get("optim", {})}
    if student_from is not None:
        over.update(student_checkpoint=str(student_from), freeze_student=True)
    if seed:
        over["seed"] = int(over.get("seed", recipe.get("seed", 0))) + seed
    cfg = DistillConfig.from_dict(merge(recipe, over), f"experiment train section, agent {name}")
    cfg.validate()
    return cfg


def _train_agent(name: str, zarr_root: str, teacher: str, run_dir: str, tr: dict, steps: int,
                 progress: bool, student_from: str | None = None, seed: int = 0) -> str:
    """Train one study agent (study_agent_config) for `steps`; writes `done` beside the checkpoints when finished."""
    cfg_a = study_agent_config(name, tr, steps, student_from, seed)
    choose = tr.get("choose")
    train(cfg_a, zarr_root, teacher, run_dir, max_steps=steps,
          batch_size=cfg_a.batch_size, resume=True, progress=progress,
          workers=int(tr.get("loader_workers", 1)), threads=tr.get("threads"), device=tr.get("device", "cpu"),
          keep_every=keep_every(steps, choose["checkpoints"]) if choose else None)
    (Path(run_dir) / "done").write_text("trained\n")
    return run_dir


class StageClock:
    """Seconds per study stage in `path` (OUT/stages.json), summed over every run into OUT: a daemon thread adds
    the running stage's time every `every_s` seconds, so a killed run loses at most that much of it."""

    def __init__(self, path: Path, every_s: float = 15.0):
        self.path = Path(path)
        self.stages: dict = json.loads(self.path.read_text()) if self.path.is_file() else {}
        self.current: str | None = None
        self.t = time.perf_counter()
        self._lock = threading.Lock()
        self._stopped = threading.Event()
        self._every = every_s
        self._thread = threading.Thread(target=self._run, name="study-stage-clock", daemon=True)
        self._thread.start()

    def _tick(self) -> None:  # under the lock
        now = time.perf_counter()
        if self.current is not None:
            self.stages[self.current] = self.stages.get(self.current, 0.0) + now - self.t
        self.t = now
        atomic_write_bytes(self.path, json.dumps(self.stages, indent=2).encode())

    def _run(self) -> None:
        while not self._stopped.wait(self._every):
            with self._lock:
                self._tick()

    def stage(self, name: str | None) -> None:
        """End the running stage and start `name` (None: none)."""
        with self._lock:
            self._tick()
            self.current = name

    def at_least(self, name: str, seconds: float) -> None:
        with self._lock:
            self._tick()
            self.stages[name] = max(self.stages.get(name, 0.0), float(seconds))
            atomic_write_bytes(self.path, json.dumps(self.stages, indent=2).encode())

    def stop(self) -> None:
        self.stage(None)
        self._stopped.set()
        self._thread.join(timeout=5.0)


def _rounds_seconds(rounds_json: Path) -> float:
    """The collect and train seconds of every teacher round in rounds.json (0 when there is none)."""
    try:
        rounds = json.loads(rounds_json.read_text())
        return float(sum(r.get("collect_seconds", 0.0) + r.get("train_seconds", 0.0) for r in rounds))
    except (OSError, ValueError, TypeError, AttributeError):
        return 0.0


def _git_sha() -> str | None:
    import subprocess

    try:
        r = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True,
                           text=True, timeout=10)
        sha = r.stdout.strip()
        if r.returncode != 0 or not sha:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=Path(__file__).resolve().parent, capture_output=True, text=True, timeout=10)
        return sha + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def _machine() -> dict:
    import os
    import platform

    import psutil

    return {"cpus": os.cpu_count(), "memory_gib": round(psutil.virtual_memory().total / 2 ** 30, 1),
            "processor": platform.processor() or platform.machine(), "python": platform.python_version()}


def _complete(root: Path, n: int) -> bool:
    try:
        return open_dataset(root).episodes.num_rows >= n
    except DrivekitError:
        return False
