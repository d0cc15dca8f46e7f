"""distill.choose: every kept checkpoint of a real tiny run drives real highway-env episodes; the best is copied."""
import json

import pytest
from typer.testing import CliRunner

from distill.choose import ChooseError, choose_checkpoint, choose_training, kept_checkpoints
from distill.teacher.checkpoint import checkpoint_sha256
from distill.train import train

from helpers.training import tiny_config

CHOICE = dict(benchmark="smoke", split="val", episodes=1, max_steps=6, progress=False)


@pytest.fixture(scope="module")
def kept_run(collection, tmp_path_factory):
    out = tmp_path_factory.mktemp("choose") / "run"
    train(tiny_config(epochs=4, batch_size=2), collection.root, collection.teacher, out, max_steps=2, keep_every=1,
          val_fraction=0.0, workers=0, threads=1, progress=False)
    return out


def test_every_kept_checkpoint_drives_and_the_best_is_copied(kept_run):
    assert [s for s, _ in kept_checkpoints(kept_run)] == [1, 2]
    res = choose_checkpoint(kept_run, **CHOICE)
    rec = json.loads((kept_run / "choice.json").read_text())
    assert rec == json.loads(json.dumps(res))
    assert [r["step"] for r in rec["steps"]] == [1, 2] and all(r["episodes"] == 1 for r in rec["steps"])
    for r in rec["steps"]:
        lo, hi = r["driving_score"]["ci95"]
        assert lo <= r["driving_score"]["mean"] <= hi
        assert len(list((kept_run / "choice" / f"step-{r['step']:06d}" / "episodes").glob("*.json"))) == 1
    best = max(rec["steps"], key=lambda r: (r["driving_score"]["mean"], r["step"]))
    assert rec["chosen"]["step"] == best["step"]
    kept = kept_run / "steps" / f"step-{best['step']:06d}.pt"
    assert checkpoint_sha256(kept_run / "chosen.pt") == checkpoint_sha256(kept)
    assert (kept_run / "choice.png").stat().st_size > 0

    # again with the same settings: nothing is driven again, the same choice comes back
    episodes = sorted((kept_run / "choice").rglob("episodes/*.json"))
    stamps = [p.stat().st_mtime_ns for p in episodes]
    assert choose_checkpoint(kept_run, **CHOICE)["chosen"] == rec["chosen"]
    assert [p.stat().st_mtime_ns for p in episodes] == stamps

    # other settings are refused, not mixed in
    with pytest.raises(ChooseError, match="differs in episodes"):
        choose_checkpoint(kept_run, **{**CHOICE, "episodes": 2})


def test_the_reported_split_and_a_run_without_kept_checkpoints_are_refused(kept_run, tiny_run, tmp_path):
    from cli.main import app

    with pytest.raises(ChooseError, match="refusing to choose on the 'eval' split"):
        choose_checkpoint(kept_run, **{**CHOICE, "split": "eval"})
    r = CliRunner().invoke(app, ["distill", "choose", str(tiny_run), "--benchmark", "smoke", "--split", "train"])
    assert r.exit_code == 1 and "has no kept checkpoints" in r.output and "--keep-every" in r.output
    r = CliRunner().invoke(app, ["distill", "choose", str(tmp_path / "none")])
    assert r.exit_code == 7 and "not found" in r.output


def test_trainings_are_chosen_among_by_seed_the_lower_seed_on_a_tie(kept_run, tmp_path):
    import shutil

    from cli.main import app

    # four "trainings": the run's two kept checkpoints, and a copy of each as seeds 2 and 3 (the same weights drive
    # the same episodes the same way, so each copy ties with its original and the lower seed must win)
    steps = [kept_run / "steps" / f"step-{k:06d}.pt" for k in (1, 2)]
    runs = {0: steps[0], 1: steps[1]}
    for seed, src in ((2, steps[0]), (3, steps[1])):
        runs[seed] = tmp_path / f"seed{seed}.pt"
        shutil.copy(src, runs[seed])
    out = tmp_path / "choice"
    res = choose_training(out, runs, **CHOICE)
    rec = json.loads((out / "choice.json").read_text())
    assert rec == json.loads(json.dumps(res))
    ds = {r["seed"]: r["driving_score"]["mean"] for r in rec["seeds"]}
    assert sorted(ds) == [0, 1, 2, 3] and ds[0] == ds[2] and ds[1] == ds[3]
    assert [r["sha256"] for r in rec["seeds"]] == [checkpoint_sha256(runs[k]) for k in range(4)]
    best = max(ds.values())
    assert rec["chosen"] == {"seed": min(k for k, v in ds.items() if v == best), "run": str(runs[rec["chosen"]["seed"]])}
    assert rec["chosen"]["seed"] in (0, 1)
    assert all(len(list((out / f"seed-{k}" / "episodes").glob("*.json"))) == 1 for k in range(4))
    assert (out / "choice.png").stat().st_size > 0

    # by hand, with SEED=RUN: every seed is there, nothing is driven again, the same seed is named
    episodes = sorted(out.rglob("episodes/*.json"))
    stamps = [p.stat().st_mtime_ns for p in episodes]
    r = CliRunner().invoke(app, ["distill", "choose-training", *[f"{k}={runs[k]}" for k in range(4)], "--out", str(out),
                                 "--benchmark", "smoke", "--episodes", "1", "--max-steps", "6", "--quiet"])
    assert r.exit_code == 0, r.output
    assert f"chose seed {rec['chosen']['seed']} on smoke/val" in r.output
    assert [p.stat().st_mtime_ns for p in episodes] == stamps

    # a seed whose weights changed since it drove is refused, not reused; so is the reported split
    shutil.copy(steps[1], runs[2])
    with pytest.raises(ChooseError, match="seed 2 was driven with other weights"):
        choose_training(out, runs, **CHOICE)
    with pytest.raises(ChooseError, match="a training chosen on the episodes a figure is reported on"):
        choose_training(tmp_path / "other", runs, **{**CHOICE, "split": "eval"})
    r = CliRunner().invoke(app, ["distill", "choose-training", str(runs[0]), f"0={runs[1]}", "--out", str(out)])
    assert r.exit_code == 2 and "seed 0 is given twice" in r.output


def test_a_teacher_run_is_chosen_among_by_dagger_round(tmp_path):
    """`drivekit teacher choose`: every DAgger round's teacher of a teacher run drives real episodes, the best
    round's teacher becomes RUN/chosen.pt, RUN/teacher.pt stays the last round's. The run folder is the layout
    `teacher dagger` writes (rounds.json, round<r>/teacher.pt), its rounds two differently initialised teachers:
    the choice does not depend on how they were trained."""
    import shutil

    from cli.main import app
    from distill.choose import choose_teacher_round, teacher_rounds
    from distill.teacher.dagger import RoundResult, _write_rounds

    from helpers.training import random_teacher

    run = tmp_path / "teacher"
    rounds = []
    for r in (0, 1):
        (run / f"round{r}").mkdir(parents=True)
        random_teacher(run / f"round{r}" / "teacher.pt", seed=r)
        rounds.append(RoundResult(r, str(run / "data" / f"round{r}"), str(run / f"round{r}" / "teacher.pt"),
                                  checkpoint_sha256(run / f"round{r}" / "teacher.pt"), 1.0 if r == 0 else 0.5,
                                  2, 40, 1.0, 1.0))
    _write_rounds(run, rounds)
    shutil.copyfile(run / "round1" / "teacher.pt", run / "teacher.pt")
    last = checkpoint_sha256(run / "teacher.pt")
    assert [r for r, _ in teacher_rounds(run)] == [0, 1]
    r = CliRunner().invoke(app, ["teacher", "choose", str(run), "--benchmark", "smoke", "--episodes", "1",
                                 "--max-steps", "6", "--quiet"])
    assert r.exit_code == 0, r.output
    rec = json.loads((run / "choice.json").read_text())
    assert [x["round"] for x in rec["rounds"]] == [0, 1] and rec["settings"]["use_rule"] is False
    best = max(rec["rounds"], key=lambda x: (x["driving_score"]["mean"], x["round"]))
    assert rec["chosen"]["round"] == best["round"] and f"chose round {best['round']}" in r.output
    assert checkpoint_sha256(run / "chosen.pt") == checkpoint_sha256(run / f"round{best['round']}" / "teacher.pt")
    assert checkpoint_sha256(run / "teacher.pt") == last
    assert len(list((run / "choice" / "round-0" / "episodes").glob("*.json"))) == 1
    assert "teacher:" in r.output and (run / "choice.png").stat().st_size > 0
    # resumed: nothing driven again; other settings and the reported split refused
    stamps = [p.stat().st_mtime_ns for p in sorted((run / "choice").rglob("episodes/*.json"))]
    assert choose_teacher_round(run, **CHOICE)["chosen"] == rec["chosen"]
    assert [p.stat().st_mtime_ns for p in sorted((run / "choice").rglob("episodes/*.json"))] == stamps
    with pytest.raises(ChooseError, match="differs in use_rule"):
        choose_teacher_round(run, **CHOICE, use_rule=True)
    with pytest.raises(ChooseError, match="'eval' split"):
        choose_teacher_round(run, **{**CHOICE, "split": "eval"})
    (tmp_path / "empty").mkdir()
    r = CliRunner().invoke(app, ["teacher", "choose", str(tmp_path / "empty")])
    assert r.exit_code == 1 and "no finished DAgger round" in r.output
