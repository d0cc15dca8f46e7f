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
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import yaml

from schemas import FrameSchemaConfig, CameraConfig, ALL_TAPS, default_cameras
from schemas.errors import DrivekitError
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
    "wo_raw_bev_feature": "w/o raw BEV feature",
    "unfrozen_teacher": "unfrozen teacher",
}


def load_experiment(name_or_path: str) -> dict:
    p = Path(name_or_path)
    if not p.is_file():
        p = configs_dir() / "experiments" / f"{name_or_path}.yaml"
    if not p.is_file():
        raise DrivekitError(f"no experiment {name_or_path!r} (looked for {p})")
    return yaml.safe_load(p.read_text())


def _scaled(n, scale: float) -> int:
    return max(1, int(math.ceil(n * scale))) if n else 0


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
    reused: list = field(default_factory=list)  # what a rerun into the same folder found done and kept


def distill_schema(exp: dict) -> FrameSchemaConfig:
    d = exp["distill_data"]
    cams = d.get("cameras") or {}
    cameras = tuple(replace(c, width=cams.get("width", c.width), height=cams.get("height", c.height))
                    for c in default_cameras())
    return FrameSchemaConfig(cameras=cameras, lidar_max_points=int(d.get("lidar_max_points", 8192)), taps=ALL_TAPS)


def run_study(experiment: str | dict, out, *, scale: float = 1.0, workers: int | None = None, progress: bool = True,
              log=print) -> StudyResult:
    from datatools.collect import CollectConfig, collect, plan_episodes
    from datatools.sim.benchmarks import load_benchmark
    from datatools.store.convert import convert_dataset
    from datatools.store.location import DatasetLocation
    from distill.config import DistillConfig
    from distill.evaluate import evaluate_policy, markdown_table
    from distill.teacher.config import TeacherTrainConfig
    from distill.teacher.dagger import run_dagger
    from distill.teacher.policy import TeacherPolicy
    from distill.train import train

    t_start = time.perf_counter()
    exp = load_experiment(experiment) if isinstance(experiment, str) else experiment
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "experiment.json").write_text(json.dumps({**exp, "scale": scale}, indent=2))
    workers = int(workers or exp.get("workers", 1))
    bench = exp["benchmark"]

    # 1-2. teacher: expert data, BC, DAgger rounds --------------------------------------------------------------
    tcfg_d = exp["teacher"]
    teacher_dir = out / "teacher"
    teacher = teacher_dir / "teacher.pt"
    reused = []
    if teacher.exists():
        reused.append(f"teacher {teacher}")
    if not teacher.exists():
        tcfg = TeacherTrainConfig.from_yaml()
        tcfg = replace(tcfg, max_episode_steps=tcfg_d.get("max_episode_steps"),
                       store_every=int(tcfg_d.get("store_every", tcfg.store_every)), epochs=int(tcfg_d["epochs"]),
                       dagger_epochs=tcfg_d.get("dagger_epochs", tcfg.dagger_epochs))
        log(f"[1/5] teacher: expert data, behaviour cloning and {tcfg_d.get('dagger_rounds', 0)} DAgger round(s)")
        # epochs: round 0 from scratch; each DAgger round warm-starts for dagger_epochs (the teacher recipe)
        run_dagger(teacher_dir, tcfg, rounds=int(tcfg_d.get("dagger_rounds", 0)),
                   episodes_per_round=_scaled(tcfg_d.get("dagger_episodes", 0), scale),
                   expert_episodes=_scaled(tcfg_d["expert_episodes"], scale), epochs=None,
                   benchmark=bench, workers=workers, eval_episodes=None, progress=progress, log=log)
    log(f"teacher: {teacher}")

    # 3. distillation data: teacher + rule drive, sensors and taps logged ----------------------------------------
    d = exp["distill_data"]
    datasets = {}
    zarr_root = out / "data" / "distill-zarr"
    pairs = load_benchmark(bench).split("train")
    plans = plan_episodes(pairs, _scaled(d["episodes"], scale), prefix="distill-")
    from distill.teacher.checkpoint import checkpoint_sha256

    sha = checkpoint_sha256(teacher)
    cfg = CollectConfig(store_every=int(d.get("store_every", 5)), max_steps=d.get("max_steps"), schema=distill_schema(exp))
    if DatasetLocation(zarr_root).exists("dataset.json") and _complete(zarr_root, len(plans)):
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

    # 4. agents ------------------------------------------------------------------------------------------------
    tr = exp["train"]
    runs = {}
    for i, name in enumerate(exp["agents"]):
        run_dir = out / "runs" / name
        runs[name] = str(run_dir)
        if (run_dir / "last.pt").exists() and (run_dir / "done").exists():
            reused.append(f"trained agent {run_dir}")
            continue
        cfg_a = DistillConfig.from_yaml(configs_dir() / "distill" / f"{name}.yaml")
        if tr.get("student"):
            cfg_a = replace(cfg_a, student=replace(cfg_a.student, **tr["student"]))
        log(f"[3/5] training {name} ({i + 1}/{len(exp['agents'])}) -> {run_dir}")
        train(cfg_a, zarr_root, teacher, run_dir, max_steps=_scaled(tr["max_steps"], scale),
              batch_size=int(tr.get("batch_size", cfg_a.batch_size)), resume=True, progress=progress,
              workers=int(tr.get("loader_workers", 1)), threads=tr.get("threads"))
        (run_dir / "done").write_text("trained\n")

    # 5. closed loop -------------------------------------------------------------------------------------------
    ev = exp["eval"]
    eval_dir = out / "eval"
    results = []
    n_eval = _scaled(ev["episodes"], scale)
    from cli.agents import agent_factory  # the same agent specs as `drivekit eval`

    specs = []
    for ref in ev.get("reference_agents", []):
        if ref == "expert":
            specs.append(("expert", "expert", True))
        elif ref == "teacher":
            specs.append(("teacher", f"teacher:{teacher}", False))
        elif ref == "teacher+rule":
            specs.append(("teacher+rule", f"teacher:{teacher}", True))
    agent_rule = bool(ev.get("agent_rule", False))
    specs += [(name, f"distill:{runs[name]}", agent_rule) for name in exp["agents"]]
    from distill.evaluate import EvalResult

    for row, spec, rule in specs:
        done = eval_dir / row / "summary.json"
        if done.exists():  # a resumed study keeps the rows it already evaluated
            d = json.loads(done.read_text())
            if d["summary"].get("episodes") == n_eval:
                vids = sorted((eval_dir / row / "videos").glob("*.mp4"))
                results.append(EvalResult(d["agent"], d["benchmark"], d["split"], d["use_rule"], d["summary"],
                                          d["per_family"], failures=d.get("failures", []),
                                          videos=[{"path": str(v)} for v in vids]))
                reused.append(f"closed-loop results {eval_dir / row}")
                continue
        log(f"[4/5] closed loop: {ROW_NAMES.get(row, row)} ({'with' if rule else 'without'} rule), {n_eval} episodes")
        factory, _ = agent_factory(spec)
        r = evaluate_policy(factory, bench, ev.get("split", "eval"), use_rule=rule, workers=workers, episodes=n_eval,
                            max_steps=ev.get("max_steps"), out_dir=eval_dir / row, progress=progress,
                            agent_name=ROW_NAMES.get(row, row),
                            videos=int(ev.get("videos", 0)) if row in exp["agents"] else 0)
        results.append(r)
    md = markdown_table(results, title_col="method")
    header = (f"# {exp['name']}: closed loop on `{bench}`/{ev.get('split', 'eval')} (held-out seeds), "
              f"{n_eval} episodes per row, scale {scale}"
              + (f", at most {ev['max_steps']} steps each (still driving at the cap: a timeout, not a success)"
                 if ev.get("max_steps") else "") + "\n\n")
    (out / "results.md").write_text(header + md)
    (out / "results.json").write_text(json.dumps([r.to_dict() for r in results], indent=2))

    # pictures ---------------------------------------------------------------------------------------------------
    preview = None
    pv = exp.get("preview")
    if pv:
        from datatools.inspect.preview import preview_episode

        log("[5/5] preview video of an expert episode")
        preview = str(out / "preview.mp4")
        preview_episode(pv["scenario"], int(pv["seed"]), preview, max_steps=pv.get("max_steps"),
                        every=int(pv.get("every", 1)))
    from datatools.inspect.render import render_frame_grid, save_png
    from datatools.store import open_dataset

    ds = open_dataset(zarr_root)
    save_png(render_frame_grid(ds.read_frame(min(5, len(ds) - 1)), ds.schema), out / "frame.png")
    return StudyResult(str(out), str(teacher), datasets, runs, str(out / "results.md"), str(out / "results.json"),
                       preview, time.perf_counter() - t_start, [r.to_dict() for r in results], reused)


def _complete(root: Path, n: int) -> bool:
    from datatools.store import open_dataset

    try:
        return open_dataset(root).episodes.num_rows >= n
    except DrivekitError:
        return False
