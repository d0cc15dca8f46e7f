"""Teacher BC + DAgger on real, small highway-env collections (BEV-only frames, the rule on)."""
import json
from dataclasses import replace

import yaml

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from cli.main import app
from datatools.collect import EpisodeRunner, plan_episodes
from datatools.read import DriveDataset
from datatools.sim.expert import RuleBasedExpert
from datatools.store import DatasetWriter, open_dataset
from distill.teacher import load_teacher
from distill.teacher.config import TeacherTrainConfig
from distill.teacher.dagger import run_dagger, spread_pairs, teacher_data_config, warm_start_config
from distill.runs import RunFolder
from distill.teacher.train import FIELDS, TrainStateError, bc_loss, expert_labels, shuffle_previous_action, train_teacher
from schemas.actions import triple_to_native

TINY = TeacherTrainConfig(batch_size=16, epochs=2, val_fraction=0.0, log_every=1, checkpoint_every=2,
                          store_every=2, max_episode_steps=36, optim=replace(TeacherTrainConfig().optim, lr=1e-3))


@pytest.fixture(scope="module")
def expert_root(tmp_path_factory):
    """Three short expert episodes (18 frames each), collected in this process by the real writer."""
    root = tmp_path_factory.mktemp("bc") / "expert"
    runner = EpisodeRunner(teacher_data_config(TINY, label_with_expert=False), RuleBasedExpert())
    with DatasetWriter(root, runner.schema) as w:
        for plan in plan_episodes([("highway", 1), ("merge", 2), ("roundabout", 3)]):
            runner.run(plan, w)
    return root


def _dataset_loss(model, root, cfg) -> float:
    ds = DriveDataset(root, fields=FIELDS)
    b = ds.read_batch(np.arange(len(ds)))
    with torch.no_grad():
        out = model(b["bev.masks"], b["measurements"])
        return float(bc_loss(out["alpha"], out["beta"], expert_labels(b), cfg)["main"])


def test_bc_run_lowers_the_loss_and_writes_checkpoint_metrics_and_curves(tmp_path, expert_root):
    cfg = replace(TINY, epochs=4)
    init = tmp_path / "init.pt"
    train_teacher([expert_root], init, cfg, max_steps=0, progress=False)  # the seeded initial weights
    r = train_teacher([expert_root], tmp_path / "t", cfg, progress=False)
    assert r.finished and r.steps == 4 * 4  # 54 frames in batches of 16: 4 steps per epoch
    before = _dataset_loss(load_teacher(init).model, expert_root, cfg)
    after = _dataset_loss(load_teacher(r.checkpoint).model, expert_root, cfg)
    assert after < before - 0.1, (before, after)
    ck = load_teacher(r.checkpoint)
    assert ck.sha256 == r.sha256 and ck.provenance["epochs"] == 4 and ck.provenance["loss"] == "kl"
    assert ck.provenance["data_roots"] == [str(expert_root.resolve())] and ck.provenance["train_frames"] == 54
    assert r.checkpoint == str(tmp_path / "t" / "teacher.pt")  # the run folder layout of distill/runs.py
    recs = [json.loads(x) for x in open(r.metrics)]
    assert [x["step"] for x in recs if x["split"] == "train"] == list(range(1, 17))
    assert sum(x["split"] == "val" for x in recs) == 4
    for name in ("total", "main", "entropy"):
        assert (tmp_path / "t" / "curves" / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    saved = yaml.safe_load((tmp_path / "t" / "config.yaml").read_text())
    assert saved["epochs"] == 4 and saved["run"]["data"] == [str(expert_root.resolve())]
    assert TeacherTrainConfig.from_yaml(tmp_path / "t" / "config.yaml").epochs == 4  # a run's config is a recipe


def test_labels_are_the_expert_where_it_labelled_else_the_drivers_own(expert_root):
    ds = DriveDataset(expert_root, fields=FIELDS)
    b = ds.read_batch(np.arange(4))
    np.testing.assert_allclose(expert_labels(b), b["action.teacher_native"])  # expert-driven: has_expert False
    b["action.has_expert"] = torch.tensor([True, False, True, False])
    b["action.expert"] = torch.tensor([[0.3, -0.2, 0.0], [0, 0, 0], [0.0, 0.5, 0.7], [0, 0, 0]])
    lab = expert_labels(b)
    np.testing.assert_allclose(lab[0], triple_to_native([0.3, -0.2, 0.0]))
    np.testing.assert_allclose(lab[2], [-0.7, 0.5])
    np.testing.assert_allclose(lab[1], b["action.teacher_native"][1])


def test_previous_action_shuffle_moves_only_the_previous_action_between_samples(expert_root):
    ds = DriveDataset(expert_root, fields=["measurements"])
    meas = ds.read_batch(np.arange(len(ds)))["measurements"]
    out = shuffle_previous_action(meas, 1.0, seed=5)
    torch.testing.assert_close(out[:, 3:], meas[:, 3:])  # gear and velocity untouched
    assert not torch.equal(out[:, :3], meas[:, :3])
    # every row's previous action is some sample's previous action (the marginal is kept)
    assert all((meas[:, :3] == row).all(1).any() for row in out[:, :3])
    torch.testing.assert_close(shuffle_previous_action(meas, 1.0, seed=5), out)  # seeded
    assert torch.equal(shuffle_previous_action(meas, 0.0, seed=5), meas)


def test_resume_continues_at_the_same_step_and_ends_where_an_unbroken_run_does(tmp_path, expert_root):
    out = tmp_path / "r"
    first = train_teacher([expert_root], out, TINY, max_steps=3, progress=False)
    assert not first.finished and first.steps == 3 and RunFolder(out).last.exists()
    second = train_teacher([expert_root], out, TINY, progress=False)
    assert second.resumed_from == 3 and second.steps == 8 and second.finished
    steps = [json.loads(x)["step"] for x in open(second.metrics) if '"train"' in x]
    assert steps == list(range(1, 9))  # no step lost or repeated across the break
    unbroken = train_teacher([expert_root], tmp_path / "u", TINY, progress=False)
    a, b = load_teacher(out).model.state_dict(), load_teacher(unbroken.checkpoint).model.state_dict()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5, msg=k)
    with pytest.raises(TrainStateError, match="other epochs"):
        train_teacher([expert_root], out, TINY, epochs=3, progress=False)


def test_dagger_round_labels_the_teachers_states_with_the_expert(tmp_path):
    cfg = replace(TINY, max_episode_steps=24, expert_prob=0.5)
    res = run_dagger(tmp_path / "run", cfg, rounds=1, episodes_per_round=1, expert_episodes=2, epochs=1,
                     benchmark="default", eval_episodes=None, workers=1, progress=False, log=lambda s: None)
    assert [r.round for r in res] == [0, 1] and res[1].expert_prob == 0.5
    r0 = open_dataset(res[0].data_root)
    r1 = open_dataset(res[1].data_root)
    assert not r0.read_field("action.has_expert", np.arange(len(r0))).any()
    f = r1.read_fields(["action.has_expert", "action.expert", "action.teacher_native"], np.arange(len(r1)))
    assert len(r1) == 12 and f["action.has_expert"].all()
    assert np.abs(f["action.expert"]).sum() > 0  # real labels, not the zero placeholder
    assert r1.manifest.collector["policy"] == "dagger"
    ck = load_teacher(tmp_path / "run" / "teacher.pt")
    assert ck.sha256 == res[1].sha256 and len(ck.provenance["data_roots"]) == 2
    assert ck.provenance["init_from"] == res[0].checkpoint
    # no two rounds drive the same (scenario, seed)
    ids0 = {e.split("-", 1)[1] for e in r0.episodes["episode_id"].to_pylist()}
    ids1 = {e.split("-", 1)[1] for e in r1.episodes["episode_id"].to_pylist()}
    assert not ids0 & ids1


def test_spread_pairs_and_the_warm_start_recipe():
    pairs = [("a", 0), ("a", 1), ("b", 0), ("b", 1), ("c", 0)]
    assert spread_pairs(pairs, 4) == [("a", 0), ("b", 0), ("c", 0), ("a", 1)]
    assert spread_pairs(pairs, 3, start=1) == [("a", 1), ("b", 1), ("c", 0)]
    cfg = TeacherTrainConfig.from_yaml()  # the committed recipe
    warm = warm_start_config(cfg)
    assert warm.optim.lr == cfg.dagger_lr < cfg.optim.lr and warm.optim.warmup_steps == 0
    assert warm_start_config(replace(cfg, dagger_lr=None)) == replace(cfg, dagger_lr=None)


def test_cli_train_and_its_one_line_errors(tmp_path, expert_root):
    r = CliRunner().invoke(app, ["teacher", "train", "--data", str(expert_root), "--out", str(tmp_path / "c"),
                                 "--epochs", "1", "--quiet"])
    assert r.exit_code == 0, r.output
    assert str(tmp_path / "c" / "teacher.pt") in r.output.replace("\n", "")
    assert (tmp_path / "c" / "curves" / "total.png").exists()
    bad = CliRunner().invoke(app, ["teacher", "train", "--data", str(tmp_path / "nothing"), "--out",
                                   str(tmp_path / "d.pt"), "--quiet"])
    from schemas.errors import DatasetNotFoundError

    assert bad.exit_code == DatasetNotFoundError.exit_code == 7 and "Traceback" not in bad.output  # 7: not found
    assert len(bad.output.strip().splitlines()) == 1 and f"no dataset at {tmp_path / 'nothing'}" in bad.output
    assert not (tmp_path / "d.pt").exists()
