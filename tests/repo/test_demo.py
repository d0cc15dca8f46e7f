"""End to end: the whole pipeline at its smallest size, through the CLI like the README's first command."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from typer.testing import CliRunner

from cli.main import app
from datatools.store import open_dataset, validate_dataset
from distill.study_summary import readme_section, seed_suffix

from helpers import ROOT


ROWS = ["Teacher + Rule", "Student + frozen teacher", "DriveAdapter", "DriveAdapter + student DAgger (1 round)",
        "DriveAdapter + student DAgger (2 rounds)", "DriveAdapter + student DAgger (2 rounds) + Rule"]


def test_tiny_study_end_to_end(tmp_path):
    out = tmp_path / "tiny"
    r = subprocess.run([sys.executable, "-m", "cli.main", "study", "--experiment", "tiny", "--out", str(out), "--quiet"],
                       capture_output=True, text=True, timeout=900,
                       cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    # every artefact the demo promises exists and is real
    # teacher.seeds: 2, two teachers (seeds 0 and 1 of the recipe), each its own training
    teachers = [out / "teacher" / "teacher.pt", out / "teacher-seed1" / "teacher.pt"]
    assert all(t.stat().st_size > 1_000_000 for t in teachers)  # 1.46 M float32 parameters
    import torch
    import yaml
    from distill.teacher.checkpoint import load_teacher

    assert [yaml.safe_load((t.parent / "config.yaml").read_text())["seed"] for t in teachers] == [0, 1]
    weights = [load_teacher(t).model.state_dict() for t in teachers]
    assert not all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])
    summary = json.loads((out / "study" / "summary.json").read_text())
    chosen_teacher = out / summary["teacher_choose"]["folder"] / "chosen.pt"
    zarr_root, mcap_root = out / "data" / "distill-zarr", out / "data" / "distill-mcap"
    assert validate_dataset(zarr_root).ok and validate_dataset(mcap_root).ok
    z, m = open_dataset(zarr_root), open_dataset(mcap_root)
    assert z.manifest.teacher_sha256 and z.manifest.teacher_sha256 == m.manifest.teacher_sha256
    assert len(z) == len(m) > 0 and "teacher.cnn5" in z.schema
    # the run's checkpoint: a loadable model, trained on this teacher's features, its steps all logged
    from distill.checkpoint import load_checkpoint, model_from_checkpoint
    from distill.runs import read_metrics
    from distill.teacher import checkpoint_sha256

    run = out / "runs" / "driveadapter"
    ckpt = load_checkpoint(run / "last.pt")
    assert ckpt["step"] > 0 and ckpt["teacher_sha256"] == z.manifest.teacher_sha256
    assert ckpt["teacher_sha256"] == checkpoint_sha256(chosen_teacher)
    assert model_from_checkpoint(ckpt).student is not None
    saved = yaml.safe_load((run / "config.yaml").read_text())  # the experiment's train.loss override was applied
    assert saved["loss"]["seg_dice_classes"] == "present" and saved["loss"]["seg_weight"] == 1.0
    steps = [rec["step"] for rec in read_metrics(run / "metrics.jsonl") if rec["split"] == "train"]
    assert steps == list(range(1, ckpt["step"] + 1))
    # the shared student: the student + frozen teacher's run trained first, for its own 4 steps; DriveAdapter's
    # 3 steps started from its student (best.pt) and left it as it was
    shared = out / "runs" / "student_frozen_teacher"
    assert load_checkpoint(shared / "last.pt")["step"] == 4 and ckpt["step"] == 3
    assert ckpt["config"]["freeze_student"] and ckpt["config"]["student_checkpoint"] == str(shared)
    src = load_checkpoint(shared)
    assert ckpt["student_init"] == {"path": src["path"], "sha256": checkpoint_sha256(src["path"]), "step": src["step"]}
    student = {k: v for k, v in src["model"].items() if k.startswith("student.")}
    assert student and all(np.array_equal(ckpt["model"][k].numpy(), v.numpy()) for k, v in student.items())
    # the pictures are pictures: a video of several distinct frames, a frame grid that is not blank
    import imageio.v2 as imageio

    preview = imageio.get_reader(str(out / "preview.mp4"))
    first, last = preview.get_data(0), preview.get_data(preview.count_frames() - 1)
    assert preview.count_frames() > 1 and first.ndim == 3 and first.shape[2] == 3 and first.std() > 0
    assert not np.array_equal(first, last)  # the episode moves
    grid = imageio.imread(out / "frame.png")
    assert grid.ndim == 3 and grid.shape[0] > 50 and grid.shape[1] > 50 and grid.std() > 0
    rows = json.loads((out / "results.json").read_text())
    assert [row["agent"] for row in rows] == ROWS
    assert all(row["summary"]["episodes"] == 2 for row in rows)
    # the trained agent's first eval episode as a video, driven again the same way as in the evaluation
    assert rows[0]["videos"] == [] and len(rows[1]["videos"]) == len(rows[2]["videos"]) == 1
    video = Path(rows[2]["videos"][0])
    assert video.parent == out / "eval" / "driveadapter" / "videos" and str(video) in r.stdout
    meta = json.loads((video.parent / "videos.json").read_text())[0]
    assert meta["same_as_eval"], meta
    assert imageio.get_reader(str(video)).count_frames() == meta["frames"] > 1
    md = (out / "results.md").read_text()
    assert "| DriveAdapter |" in md and str(out / "results.md") in r.stdout

    # the figures with intervals: every field, intervals around their means, the ratio to teacher + rule
    s = json.loads((out / "study" / "summary.json").read_text())
    for key in ("git_sha", "wall_time_s", "machine", "stage_seconds", "episodes_per_agent", "agents",
                "paired_deltas_vs_driveadapter", "bootstrap"):
        assert key in s, key
    assert set(s["stage_seconds"]) == {"teacher", "teacher_choose", "distill_data", "train", "student_dagger",
                                       "choose", "eval"}
    # teacher.choose: the one round (BC, no DAgger round here) drove 1 val episode and is the study's teacher
    assert {k: s["teacher_choose"][k] for k in ("episodes", "split", "round")} == {"episodes": 1, "split": "val",
                                                                                   "round": 0}
    assert list(s["teacher_choose"]["rounds"]) == ["0"]
    # ... of the seed whose chosen round drove best on val (a tie: the lower seed)
    seeds = s["teacher_choose"]["seeds"]
    assert sorted(seeds) == ["0", "1"] and all(v["round"] == 0 for v in seeds.values())
    best = max(seeds, key=lambda k: (seeds[k]["driving_score"]["mean"], -int(k)))
    assert s["teacher_choose"]["seed"] == int(best)
    assert s["teacher_choose"]["folder"] == ("teacher" if best == "0" else "teacher-seed1")
    for k, folder in (("0", "teacher"), ("1", "teacher-seed1")):
        choice = json.loads((out / folder / "choice.json").read_text())
        assert choice["rounds"][0]["driving_score"] == seeds[k]["driving_score"]
    assert open_dataset(out / "data" / "distill-zarr").manifest.teacher_sha256 == checkpoint_sha256(chosen_teacher)
    assert "of the 2 teachers trained (one per seed)" in readme_section(s, "drivekit study")
    assert s["train"]["shared_student"] == {"agent": "student_frozen_teacher", "max_steps": 4,
                                            "sharing": ["driveadapter"]}
    # train.choose: every run kept 2 checkpoints (its last among them), each drove 1 val episode, and the row
    # drove the better one (chosen.pt, a copy of it) on eval
    chosen = s["train"]["choose"].pop("chosen_step")
    assert s["train"]["choose"] == {"checkpoints": 2, "episodes": 1, "split": "val"}
    assert sorted(chosen) == ["driveadapter", "driveadapter+sdagger1", "driveadapter+sdagger2", "student_frozen_teacher"]
    for name, step in chosen.items():
        run_dir = out / "runs" / name
        kept = sorted(p.name for p in (run_dir / "steps").iterdir())
        assert kept == (["step-000002.pt", "step-000004.pt"] if name == "student_frozen_teacher"
                        else ["step-000002.pt", "step-000003.pt"]), (name, kept)
        choice = json.loads((run_dir / "choice.json").read_text())
        assert choice["settings"]["split"] == "val" and [r["episodes"] for r in choice["steps"]] == [1, 1]
        assert choice["chosen"]["step"] == step
        assert checkpoint_sha256(run_dir / "chosen.pt") == checkpoint_sha256(run_dir / "steps" / f"step-{step:06d}.pt")
    assert list(s["agents"]) == ["teacher+rule", "student_frozen_teacher", "driveadapter", "driveadapter+sdagger1", "driveadapter+sdagger2",
                                 "driveadapter+sdagger2+rule"]
    # eval.pairs: A minus B over the episodes both drove
    assert [(d["a"], d["b"], d["driving_score"]["episodes"]) for d in s["paired_deltas"]] == \
        [("driveadapter+sdagger2+rule", "teacher+rule", 2)]
    for a in s["agents"].values():
        assert a["episodes"] == 2
        for m in ("driving_score", "route_completion", "infraction_score"):
            lo, hi = a[m]["ci95"]
            assert lo <= a[m]["mean"] <= hi, (m, a[m])
        assert a["successes"] + a["collisions"] + a["off_road"] + a["timeouts"] + a["stuck"] == a["episodes"]
    ds = {k: a["driving_score"]["mean"] for k, a in s["agents"].items()}
    assert abs(s["driveadapter_vs_teacher_rule_ds"] - ds["driveadapter"] / ds["teacher+rule"]) < 1e-9
    assert (out / "study" / "ds.png").stat().st_size > 0 and "[" in (out / "study" / "results.md").read_text()
    # every row's per-episode scores beside the summary (episodes.jsonl), as its evaluation folder holds them
    from distill.study_summary import load_episode_scores, load_row_runs

    for row in s["agents"]:
        assert [[e.to_dict() for e in run] for run in load_row_runs(out / "study", row)] == \
            [[e.to_dict() for e in load_episode_scores(out / "eval" / row)]], row

    # student DAgger, two rounds: each round's student drove one episode into a copy of the round before's data,
    # the teacher labelled it, and the recipe was trained again on all of it; each round is compared with the last
    n = len(z.episodes)
    students = [checkpoint_sha256(load_checkpoint(out / "runs" / r / "best.pt")["path"])
                for r in ("driveadapter", "driveadapter+sdagger1")]
    for k in (1, 2):
        data = out / "data" / f"sdagger-driveadapter-r{k}-zarr"
        d = open_dataset(data)
        ids = d.episodes["episode_id"].to_pylist()
        assert validate_dataset(data).ok and len(ids) == n + k, ids
        assert sum(i.startswith(f"sdagger{k}-") for i in ids) == 1
        assert d.manifest.teacher_sha256 == z.manifest.teacher_sha256
        drove = [r["collector"]["student"]["sha256"] for r in d.manifest.collector["runs"]
                 if r["collector"].get("policy") == "student-dagger"]
        assert drove == students[:k]  # round 2 was driven by round 1's student, on top of round 1's episodes
        c = load_checkpoint(out / "runs" / f"driveadapter+sdagger{k}" / "last.pt")
        assert sorted(c["dataset"]["train_episodes"] + c["dataset"]["val_episodes"]) == sorted(ids)
        assert c["config"] == ckpt["config"]  # the same recipe, from scratch (on the same shared student)
        assert c["student_init"] == ckpt["student_init"]
        sd = s["student_dagger"][f"driveadapter+sdagger{k}"]
        assert sd["before"] == ("driveadapter" if k == 1 else "driveadapter+sdagger1")
        delta = sd["paired_delta"]["driving_score"]
        assert delta["episodes"] == 2 and delta["ci95"][0] <= delta["mean"] <= delta["ci95"][1]
        assert abs(delta["mean"] - (ds[f"driveadapter+sdagger{k}"] - ds[sd["before"]])) < 1e-9
    assert "Student DAgger (not in the paper)" in (out / "study" / "results.md").read_text()

    before = (out / "runs" / "driveadapter" / "last.pt").stat().st_mtime_ns
    assert "capped at 30 policy steps" in r.stdout and "at most 30 steps each" in md
    # a rerun into the same folder says what it reuses; --json gives the summary alone on stdout
    again = subprocess.run([sys.executable, "-m", "cli.main", "study", "--experiment", "tiny", "--out", str(out),
                            "--quiet", "--json"], capture_output=True, text=True, timeout=900,
                           cwd=ROOT)
    assert again.returncode == 0, again.stderr[-3000:]
    summary = json.loads(again.stdout)
    assert summary["out"] == str(out) and [row["agent"] for row in summary["rows"]] == ROWS
    kinds = [x.split(" ")[0] for x in summary["reused"]]
    assert kinds == ["teacher", "teacher", "distillation", "MCAP", "trained", "trained", "student-DAgger", "trained",
                     "student-DAgger", "trained"] + ["closed-loop"] * 6, summary["reused"]
    assert (out / "runs" / "driveadapter" / "last.pt").stat().st_mtime_ns == before  # nothing trained again
    assert json.loads((out / "study" / "summary.json").read_text())["agents"] == s["agents"]

    # a rerun of another experiment into the same folder reuses nothing it would not make: one line, exit 2,
    # naming the artefact and what differs, before any work
    def variant(name: str, text: str) -> str:
        p = tmp_path / f"{name}.yaml"
        p.write_text(f"base: {ROOT / 'configs' / 'experiments' / 'tiny.yaml'}\n{text}")
        return str(p)

    teacher_mtime = (out / "teacher" / "teacher.pt").stat().st_mtime_ns
    for args, where, key in [
            (["--experiment", variant("epochs", "teacher: {epochs: 2}")], "teacher", "epochs"),
            (["--experiment", "tiny", "--scale", "2"], "teacher", "scale"),
            (["--experiment", variant("loss", "train: {loss: {seg_dice_classes: all}}")], "runs/student_frozen_teacher",
             "loss"),
            (["--experiment", variant("prob", "student_dagger: {agents: [driveadapter], episodes: 1, rounds: 2, "
                                              "teacher_prob: 0.5}")], "data/sdagger-driveadapter-r1-zarr", "teacher_prob"),
            (["--experiment", variant("more", "student_dagger: {agents: [driveadapter], episodes: 2, rounds: 2}")],
             "runs/driveadapter+sdagger1", "episodes")]:
        # in this process: the refusal comes before any work, so nothing is spawned for it to run in
        r = CliRunner().invoke(app, ["study", *args, "--out", str(out), "--quiet"])
        assert r.exit_code == 2, (args, r.stdout[-2000:], r.stderr[-2000:])
        lines = [x for x in r.stderr.splitlines() if x.strip()]
        assert len(lines) == 1 and f"{out / where} was made by another experiment" in lines[0] and key in lines[0], \
            (args, r.stderr)
    # a refused run stops its stage clock: nothing goes on adding to OUT/stages.json in this process
    import threading

    assert not [t for t in threading.enumerate() if t.name == "study-stage-clock"]
    assert (out / "teacher" / "teacher.pt").stat().st_mtime_ns == teacher_mtime
    assert (out / "runs" / "driveadapter" / "last.pt").stat().st_mtime_ns == before
    assert json.loads((out / "experiment.json").read_text())["scale"] == 1.0


    # train.seeds: a second training of every student row, into the same folder. Seed 0's runs and rows are reused
    # as they are; seed 1 trains, chooses and drives the same episodes; each row pools its two runs
    # (`--seeds 2` is train.seeds: 2; one student-DAgger round and DriveAdapter + rule keep the test short)
    seeds = variant("seeds", "student_dagger: {agents: [driveadapter], episodes: 1, rounds: 1}\n"
                             "eval: {agents_with_rule: [driveadapter], pairs: [[driveadapter+rule, teacher+rule]]}")
    r = subprocess.run([sys.executable, "-m", "cli.main", "study", "--experiment", seeds, "--seeds", "2", "--out",
                        str(out), "--quiet", "--json"], capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout)
    assert f"trained agent {out / 'runs' / 'driveadapter'}" in got["reused"]
    assert f"closed-loop results {out / 'eval' / 'driveadapter'}" in got["reused"]
    assert (out / "runs" / "driveadapter" / "last.pt").stat().st_mtime_ns == before
    assert sorted(got["runs"]) == ["driveadapter", "driveadapter+sdagger1", "driveadapter+sdagger1-seed1",
                                   "driveadapter-seed1", "student_frozen_teacher", "student_frozen_teacher-seed1"]
    c1 = load_checkpoint(out / "runs" / "driveadapter-seed1" / "last.pt")
    assert c1["config"]["seed"] == ckpt["config"]["seed"] + 1
    assert c1["config"]["student_checkpoint"] == str(out / "runs" / "student_frozen_teacher-seed1")
    assert {k: v for k, v in c1["config"].items() if k not in ("seed", "student_checkpoint")} == \
        {k: v for k, v in ckpt["config"].items() if k not in ("seed", "student_checkpoint")}
    assert not all(np.array_equal(c1["model"][k].numpy(), v.numpy()) for k, v in ckpt["model"].items())
    s2 = json.loads((out / "study" / "summary.json").read_text())
    assert s2["train"]["seeds"] == 2 and s2["agents"]["teacher+rule"]["runs"] == 1
    assert s2["agents"]["teacher+rule"]["driving_score"] == s["agents"]["teacher+rule"]["driving_score"]
    for row in ("student_frozen_teacher", "driveadapter", "driveadapter+sdagger1", "driveadapter+rule"):
        a = s2["agents"][row]
        assert a["runs"] == 2 and a["episodes"] == 2, (row, a)
        per_run = [x["driving_score"] for x in a["per_run"]]
        assert abs(a["driving_score"]["mean"] - np.mean(per_run)) < 1e-9
        assert a["driving_score"]["ci95"][0] <= a["driving_score"]["mean"] <= a["driving_score"]["ci95"][1]
        assert a["successes"] + a["collisions"] + a["off_road"] + a["timeouts"] + a["stuck"] == 4
        seed1 = json.loads((out / "eval" / f"{row}-seed1" / "summary.json").read_text())
        assert seed1["summary"]["episodes"] == 2 and abs(seed1["summary"]["driving_score"] - per_run[1]) < 1e-9
        if row in s["agents"]:  # seed 0's row, driven before, is the first run's
            assert abs(per_run[0] - s["agents"][row]["driving_score"]["mean"]) < 1e-9
    assert s2["paired_deltas_vs_driveadapter"]["student_frozen_teacher"]["driving_score"]["runs"] == [2, 2]
    pair = s2["paired_deltas"][0]["driving_score"]  # a row of two trainings against the one teacher + rule
    assert (s2["paired_deltas"][0]["a"], pair["runs"]) == ("driveadapter+rule", [2, 1])
    assert s2["student_dagger"]["driveadapter+sdagger1"]["paired_delta"]["driving_score"]["runs"] == [2, 2]
    assert set(s2["train"]["choose"]["chosen_step"]) == set(got["runs"])
    assert "| DriveAdapter | no | 2 x 2 |" in (out / "study" / "results.md").read_text()
    assert [[e.to_dict() for e in run] for run in load_row_runs(out / "study", "driveadapter")] == \
        [[e.to_dict() for e in load_episode_scores(out / "eval" / d)] for d in ("driveadapter", "driveadapter-seed1")]

    # train.choose_seed: the same two trainings of every student row, each driven on 1 val episode (its chosen
    # checkpoint, as train.choose makes it), and only the better one is evaluated; its student-DAgger round is
    # the chosen training's. Everything was trained and evaluated above, so nothing is trained or driven on eval
    pick = variant("pick", "student_dagger: {agents: [driveadapter], episodes: 1, rounds: 1}\n"
                           "eval: {agents_with_rule: [driveadapter], pairs: [[driveadapter+rule, teacher+rule]]}\n"
                           "train: {choose_seed: {episodes: 1}}")
    r = subprocess.run([sys.executable, "-m", "cli.main", "study", "--experiment", pick, "--seeds", "2", "--out",
                        str(out), "--quiet", "--json"], capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout)
    # the four trainings, the chosen one's student-DAgger round and all five rows' evaluations are the ones above
    assert sum(x.startswith("trained agent") for x in got["reused"]) == 5, got["reused"]
    assert sum(x.startswith("closed-loop") for x in got["reused"]) == 5, got["reused"]
    assert (out / "runs" / "driveadapter" / "last.pt").stat().st_mtime_ns == before
    s3 = json.loads((out / "study" / "summary.json").read_text())
    assert "choose_training" in s3["stage_seconds"]
    picked = s3["train"]["choose_seed"]
    assert {k: picked[k] for k in ("episodes", "split")} == {"episodes": 1, "split": "val"}
    assert sorted(picked["chosen"]) == ["driveadapter", "student_frozen_teacher"]
    for name, c in picked["chosen"].items():
        choice = json.loads((out / "choice" / name / "choice.json").read_text())
        assert [x["seed"] for x in choice["seeds"]] == [0, 1] and [x["episodes"] for x in choice["seeds"]] == [1, 1]
        assert [x["run"] for x in choice["seeds"]] == [str(out / "runs" / f"{name}{sfx}" / "chosen.pt")
                                                       for sfx in ("", "-seed1")]
        best = max(choice["seeds"], key=lambda x: (x["driving_score"]["mean"], -x["seed"]))
        assert c["seed"] == choice["chosen"]["seed"] == best["seed"]
        assert c["driving_score"] == {str(x["seed"]): x["driving_score"] for x in choice["seeds"]}
        assert (out / "choice" / name / "choice.png").stat().st_size > 0
        sfx = seed_suffix(c["seed"])
        # one run per row: the chosen training's evaluation, the one of the pooled study above
        rows_of = {"student_frozen_teacher": [name], "driveadapter": [name, f"{name}+rule", f"{name}+sdagger1"]}[name]
        for row in rows_of:
            a = s3["agents"][row]
            assert a["runs"] == 1, (row, a)
            e = json.loads((out / "eval" / f"{row}{sfx}" / "summary.json").read_text())
            assert abs(a["driving_score"]["mean"] - e["summary"]["driving_score"]) < 1e-9, row
    assert sorted(got["runs"]) == sorted(["driveadapter", "driveadapter-seed1", "student_frozen_teacher",
                                          "student_frozen_teacher-seed1",
                                          f"driveadapter+sdagger1{seed_suffix(picked['chosen']['driveadapter']['seed'])}"])
    text = readme_section(s3, "drivekit study")
    assert "is the best of its 2 trainings" in text and "student-DAgger rounds start from the chosen" in text
    md = (out / "study" / "results.md").read_text()
    assert "Each student row is one training: of its 2 (seeds 0-1)" in md
    assert f"DriveAdapter {picked['chosen']['driveadapter']['seed']}" in md.split("seeds chosen:")[1]
    # the same choice by hand: `drivekit distill choose-training` finds every seed driven and names the same seed;
    # other settings are refused in one line
    choice_dir = out / "choice" / "driveadapter"
    def choose_by_hand(episodes: int):
        return CliRunner().invoke(app, ["distill", "choose-training",
                                        *[str(out / "runs" / f"driveadapter{sfx}" / "chosen.pt") for sfx in ("", "-seed1")],
                                        "--out", str(choice_dir), "--episodes", str(episodes), "--max-steps", "30",
                                        "--benchmark", "smoke", "--quiet"])

    r = choose_by_hand(1)
    assert r.exit_code == 0, r.stdout[-2000:]
    assert f"chose seed {picked['chosen']['driveadapter']['seed']} on smoke/val" in r.stdout
    r = choose_by_hand(2)
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert r.exit_code == 1 and len(lines) == 1 and "other settings (differs in episodes)" in lines[0], r.stderr
