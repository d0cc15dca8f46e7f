"""A recipe's student started from another run's trained student, and frozen (`student_checkpoint`,
`freeze_student`): what a study's shared student stage (`train.shared_student`) trains every BEV row with."""
import pytest
import torch

from distill.checkpoint import agent_sha256, load_checkpoint
from distill.config import ConfigError, DistillConfig
from distill.train import TrainError, train

from helpers.training import tiny_config

FAST = dict(workers=0, threads=1, progress=False, val_fraction=0.0)


def _part(state: dict, prefix: str) -> dict:
    return {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}


def test_a_frozen_student_is_the_checkpoints_to_the_last_bit_and_only_the_adapters_train(collection, tiny_run,
                                                                                           tmp_path):
    source = load_checkpoint(tiny_run)["model"]
    out = tmp_path / "frozen"
    train(tiny_config(epochs=2, student_checkpoint=str(tiny_run), freeze_student=True), collection.root,
          collection.teacher, out, max_steps=3, **FAST)
    ckpt = load_checkpoint(out / "last.pt")
    got = ckpt["model"]
    student, start = _part(got, "student."), _part(source, "student.")
    # weights and the BatchNorm running statistics: nothing of the student moved in three optimizer steps
    assert student.keys() == start.keys() and all(torch.equal(student[k], start[k]) for k in start)
    assert any("running_mean" in k for k in student)
    # ... while the adapters did (they start from this recipe's own initialisation, as in any run)
    adapters = [k for k in got if k.startswith("drive.") and ".teacher." not in k and got[k].is_floating_point()]
    fresh = _fresh_model_state()
    assert adapters and any(not torch.equal(got[k], fresh[k]) for k in adapters)
    assert ckpt["student_init"] == {"path": load_checkpoint(tiny_run)["path"], "sha256": agent_sha256(tiny_run),
                                    "step": 4}


def _fresh_model_state() -> dict:
    from distill.model import build_distill_model
    from distill.runs import seed_everything
    from distill.teacher import RoachNet
    from schemas import FrameSchema

    from helpers.training import SMALL

    schema = FrameSchema(SMALL)
    cfg = tiny_config(epochs=2)
    seed_everything(cfg.seed)
    return build_distill_model(cfg, RoachNet(schema.layout), schema).state_dict()


def test_a_student_checkpoint_without_freezing_starts_there_and_trains_on(collection, tiny_run, tmp_path):
    out = tmp_path / "warm"
    train(tiny_config(epochs=2, student_checkpoint=str(tiny_run)), collection.root, collection.teacher, out,
          max_steps=2, **FAST)
    start = _part(load_checkpoint(tiny_run)["model"], "student.")
    got = _part(load_checkpoint(out / "last.pt")["model"], "student.")
    moved = [k for k in start if start[k].is_floating_point() and not torch.equal(start[k], got[k])]
    assert moved  # it trained
    # and it started from the checkpoint, not from scratch: closer to it than a fresh student is
    fresh = _part(_fresh_model_state(), "student.")
    k = next(k for k in moved if k.endswith("weight") and start[k].ndim == 4)
    assert (got[k] - start[k]).abs().mean() < (fresh[k] - start[k]).abs().mean() / 5


def test_bad_student_sources_are_refused_with_one_line_before_any_run_is_written(collection, tiny_run, tmp_path):
    with pytest.raises(ConfigError, match="freeze_student.*student_checkpoint"):
        tiny_config(freeze_student=True)
    out = tmp_path / "bad"
    with pytest.raises(TrainError, match="student_checkpoint: no distillation checkpoint at"):
        train(tiny_config(student_checkpoint=str(tmp_path / "nowhere"), freeze_student=True), collection.root,
              collection.teacher, out, max_steps=1, **FAST)
    wider = tiny_config(student_checkpoint=str(tiny_run), freeze_student=True,
                        student={"lidar_channels": 16, "camera_channels": 8, "raw_channels": 8})
    with pytest.raises(TrainError, match="its student does not fit this recipe's") as e:
        train(wider, collection.root, collection.teacher, out, max_steps=1, **FAST)
    assert "\n" not in str(e.value)
    assert not (out / "last.pt").exists()


def test_a_run_resumes_only_from_the_student_it_started_from(collection, tiny_run, tmp_path):
    import shutil

    src = tmp_path / "source"
    shutil.copytree(tiny_run, src)
    cfg = tiny_config(epochs=3, student_checkpoint=str(src), freeze_student=True)
    out = tmp_path / "run"
    train(cfg, collection.root, collection.teacher, out, max_steps=1, **FAST)
    # from the same student it resumes (and records the same source)
    assert train(cfg, collection.root, collection.teacher, out, max_steps=2, resume=True, **FAST).step == 2
    assert load_checkpoint(out / "last.pt")["student_init"]["sha256"] == agent_sha256(src)
    ckpt = load_checkpoint(src / "last.pt")
    ckpt["model"] = {k: (v + 1 if k.startswith("student.") and v.is_floating_point() else v)
                     for k, v in ckpt["model"].items()}
    torch.save({k: v for k, v in ckpt.items() if k != "path"}, src / "last.pt")  # another student there now
    with pytest.raises(TrainError, match="started its student from another checkpoint"):
        train(cfg, collection.root, collection.teacher, out, max_steps=3, resume=True, **FAST)


def test_a_run_made_before_a_recipe_field_existed_is_still_the_same_recipe():
    cfg = tiny_config()
    stored = cfg.to_dict()
    for k in ("student_checkpoint", "freeze_student"):  # what an older drivekit's checkpoint lacks
        stored.pop(k)
    assert cfg.same_recipe(stored)
    assert not tiny_config(seed=1).same_recipe(stored)
    assert not cfg.same_recipe({**stored, "student_gradient": "seg"})
    assert not cfg.same_recipe({**stored, "no_such_field": 1})  # unreadable: not this recipe
    assert DistillConfig.from_dict(stored).freeze_student is False
