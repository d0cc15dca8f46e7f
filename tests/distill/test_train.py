"""distill.train on a small real collection (highway-env, random teacher, safety rule, teacher taps in Zarr)."""
import json

import yaml

import imageio.v3 as iio
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from distill.checkpoint import load_checkpoint, model_from_checkpoint
from distill.config import DistillConfig
from distill.runs import read_metrics, torch_threads
from distill.teacher import load_teacher
from distill.train import TrainError, cosine_lr_factor, split_episodes, train, weights_sha256
from schemas.errors import TeacherMismatchError

from helpers.training import random_teacher, tiny_config, write_tiny_yaml
from helpers.loader_recording import recording_loader

FAST = dict(workers=1, threads=1, progress=False)


@pytest.fixture(scope="module")
def trained(collection, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "run"
    summary = train(tiny_config(epochs=20), collection.root, collection.teacher, out, max_steps=12,
                    val_fraction=0.0, **FAST)
    return out, summary


def test_a_short_real_run_lowers_the_loss_and_writes_its_records(trained, collection):
    out, s = trained
    assert s.step == 12 and s.train_samples == collection.frames  # episodes ended off the road: nothing trimmed
    train_recs = [r for r in read_metrics(out / "metrics.jsonl") if r["split"] == "train"]
    assert [r["step"] for r in train_recs] == list(range(1, 13))
    total = np.array([r["loss/total"] for r in train_recs])
    assert total[-4:].mean() < 0.8 * total[:4].mean(), total
    # every term of the recipe is logged, and they add up to the total
    for r in train_recs:
        assert r["loss/align"] + r["loss/action"] + r["loss/seg"] == pytest.approx(r["loss/total"], rel=1e-5)
    # cosine decay from the configured lr over epochs * steps_per_epoch, gradient norms recorded
    lrs = np.array([r["lr"] for r in train_recs])
    assert lrs[0] == pytest.approx(1e-3) and (np.diff(lrs) < 0).all()
    assert lrs[-1] == pytest.approx(1e-3 * cosine_lr_factor(11, 20 * s.steps_per_epoch))
    assert all(np.isfinite(r["grad_norm"]) and r["grad_norm"] > 0 for r in train_recs)
    for term in ("total", "align", "action", "seg"):
        png = iio.imread(out / "curves" / f"{term}.png")
        assert png.ndim == 3 and png.shape[0] > 100
    assert 0.0 <= s.data_wait_share < 1.0 and s.samples_per_s > 0
    # the run's config: the recipe, loadable as one, and the command's knobs that change the run
    saved = yaml.safe_load((out / "config.yaml").read_text())
    assert saved["run"]["val_fraction"] == 0.0 and saved["run"]["workers"] == 1 and saved["run"]["trimmed"] is True
    assert DistillConfig.from_yaml(out / "config.yaml").to_dict() == tiny_config(epochs=20).to_dict()
    # the same scalars in TensorBoard's event files
    tb = _tensorboard_scalars(out / "tensorboard", "train/loss/total")
    assert [e.step for e in tb] == list(range(1, 13))
    assert [e.value for e in tb] == pytest.approx(list(total), rel=1e-6)


def test_schedule_steps_sets_the_run_length_and_the_cosine_reaches_zero_at_its_end(collection, tmp_path):
    # the study's short runs: a recipe of 60 epochs, a 6-step schedule with 2 warmup steps
    cfg = tiny_config(epochs=60, optim={"lr": 1e-3, "warmup_steps": 2, "schedule_steps": 6})
    s = train(cfg, collection.root, collection.teacher, tmp_path / "run", val_fraction=0.0, **FAST)
    lrs = [r["lr"] for r in read_metrics(tmp_path / "run" / "metrics.jsonl") if r["split"] == "train"]
    assert s.step == 6 and len(lrs) == 6
    assert lrs == pytest.approx([1e-3 * cosine_lr_factor(i, 6, 2) for i in range(6)])
    assert lrs[0] == pytest.approx(5e-4) and lrs[1] == pytest.approx(1e-3) and lrs[-1] < 0.2 * lrs[1]
    assert cosine_lr_factor(6, 6, 2) == pytest.approx(0.0)  # the step after the last one would have lr 0
    # the teacher's recipe ends its cosine at a tenth of the peak (optim.final_lr_fraction), with the same function
    assert cosine_lr_factor(6, 6, 2, final=0.1) == pytest.approx(0.1)
    assert cosine_lr_factor(4, 6, 2, final=0.1) == pytest.approx(0.1 + 0.9 * cosine_lr_factor(4, 6, 2))


def _tensorboard_scalars(logdir, tag):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    ea = EventAccumulator(str(logdir))
    ea.Reload()
    return ea.Scalars(tag)


def test_the_checkpoint_holds_the_run_and_the_untouched_teacher(trained, collection):
    out, s = trained
    ckpt = load_checkpoint(out / "last.pt")
    assert ckpt["step"] == 12 and ckpt["teacher_sha256"] == load_teacher(collection.teacher).sha256
    assert {"optimizer", "scheduler", "rng", "config", "frame_schema"} <= set(ckpt)
    model = model_from_checkpoint(ckpt)
    assert weights_sha256(model) == s.rank_weight_sha256[0]
    frozen = load_teacher(collection.teacher).model.state_dict()
    for k, v in model.teacher.state_dict().items():
        torch.testing.assert_close(v, frozen[k], rtol=0, atol=0)  # frozen: the action loss only flowed through it
    assert ckpt["model"]["student.fuse.0.0.weight"].shape[0] == 8  # the tiny recipe was trained, not a default
    from datatools.store import open_dataset
    stored = open_dataset(collection.root)
    # the agent spaces its history frames by the dataset's rate; the episodes are the split the run trained on
    assert ckpt["dataset"]["fps"] == float(stored.manifest.fps) > 0
    assert sorted(ckpt["dataset"]["train_episodes"]) == sorted(stored.episodes["episode_id"].to_pylist())


def test_an_existing_run_is_not_overwritten_and_resume_checks_the_config(trained, collection):
    out, _ = trained
    before = (out / "last.pt").read_bytes()
    with pytest.raises(TrainError, match="--resume"):
        train(tiny_config(epochs=20), collection.root, collection.teacher, out, max_steps=1, **FAST)
    with pytest.raises(TrainError, match="another config.*epochs"):
        train(tiny_config(epochs=3), collection.root, collection.teacher, out, resume=True, **FAST)
    assert (out / "last.pt").read_bytes() == before


def test_resume_takes_the_same_next_step_as_an_uninterrupted_run(collection, tmp_path):
    cfg = tiny_config(epochs=4, batch_size=2)
    kw = dict(val_fraction=0.4, **FAST)
    full = train(cfg, collection.root, collection.teacher, tmp_path / "full", max_steps=4, **kw)
    assert full.val_episodes and 3 % full.steps_per_epoch != 0  # the resumed step starts mid-epoch
    train(cfg, collection.root, collection.teacher, tmp_path / "cut", max_steps=3, **kw)
    resumed = train(cfg, collection.root, collection.teacher, tmp_path / "cut", max_steps=4, resume=True, **kw)
    a = [r for r in read_metrics(tmp_path / "full" / "metrics.jsonl") if r["split"] == "train"]
    b = [r for r in read_metrics(tmp_path / "cut" / "metrics.jsonl") if r["split"] == "train"]
    assert [r["step"] for r in b] == [1, 2, 3, 4]
    for key in ("loss/total", "loss/align", "loss/action", "loss/seg", "lr", "grad_norm"):
        assert a[3][key] == b[3][key], key  # bit-identical step 4
    assert resumed.rank_weight_sha256 == full.rank_weight_sha256
    best, last = tmp_path / "cut" / "best.pt", tmp_path / "cut" / "last.pt"
    # the optimizer state (Adam: two moments per weight) lives in last.pt only
    best_ckpt = load_checkpoint(best)
    assert "optimizer" not in best_ckpt and "scheduler" not in best_ckpt and "model" in best_ckpt
    assert "optimizer" in load_checkpoint(last)
    assert best.stat().st_size < last.stat().st_size
    model_from_checkpoint(best_ckpt)  # best.pt alone still builds the agent
    val = [r for r in read_metrics(tmp_path / "cut" / "metrics.jsonl") if r["split"] == "val"]
    assert val and all(np.isfinite(r["loss/total"]) for r in val)
    assert [e.step for e in _tensorboard_scalars(tmp_path / "cut" / "tensorboard", "train/loss/total")] == [1, 2, 3, 4]


def test_a_resumed_run_keeps_the_best_validation_loss_it_had(collection, tmp_path):
    """best.pt after a resume is replaced only by a validation loss below the best before the stop: the best
    loss travels in last.pt (here set below anything reachable, so no later step may take best.pt)."""
    from distill.checkpoint import save_checkpoint

    cfg = tiny_config(epochs=4, batch_size=2)
    kw = dict(val_fraction=0.4, eval_every=1, **FAST)
    out = tmp_path / "run"
    train(cfg, collection.root, collection.teacher, out, max_steps=2, **kw)
    state = load_checkpoint(out / "last.pt")
    best_step = load_checkpoint(out / "best.pt")["step"]
    save_checkpoint(out / "last.pt", {**state, "best_val": -1.0})
    train(cfg, collection.root, collection.teacher, out, max_steps=4, resume=True, **kw)
    assert load_checkpoint(out / "best.pt")["step"] == best_step <= 2
    assert load_checkpoint(out / "last.pt")["best_val"] == -1.0
    val = [r for r in read_metrics(out / "metrics.jsonl") if r["split"] == "val"]
    assert [r["step"] for r in val] == [1, 2, 3, 4]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["last_val"] == {k.split("/", 1)[1]: v for k, v in val[-1].items() if k.startswith("loss/")}
    # a run of another process count is refused by name, not resumed
    save_checkpoint(out / "last.pt", {**load_checkpoint(out / "last.pt"), "world_size": 2})
    with pytest.raises(TrainError, match="was trained with 2 process"):
        train(cfg, collection.root, collection.teacher, out, max_steps=5, resume=True, **kw)


def test_keep_every_keeps_each_kth_steps_weights_and_an_agent_drives_them(collection, tmp_path):
    from distill.agent import DistillAgent

    out = tmp_path / "run"
    train(tiny_config(epochs=4, batch_size=2), collection.root, collection.teacher, out, max_steps=5,
          keep_every=2, val_fraction=0.0, **FAST)
    kept = sorted(p.name for p in (out / "steps").iterdir())
    assert kept == ["step-000002.pt", "step-000004.pt", "step-000005.pt"]  # every 2nd, and the last
    ckpts = {n: load_checkpoint(out / "steps" / n) for n in kept}
    assert [c["step"] for c in ckpts.values()] == [2, 4, 5]
    assert all("optimizer" not in c and "rng" not in c for c in ckpts.values())  # weights only
    last = load_checkpoint(out / "last.pt")
    assert all(torch.equal(v, ckpts["step-000005.pt"]["model"][k]) for k, v in last["model"].items())
    changed = [k for k, v in last["model"].items() if not torch.equal(v, ckpts["step-000004.pt"]["model"][k])]
    assert changed  # step 5 trained on after the kept step 4
    assert any(not torch.equal(v, ckpts["step-000004.pt"]["model"][k])
               for k, v in ckpts["step-000002.pt"]["model"].items())
    DistillAgent(str(out / "steps" / "step-000002.pt"))  # drivable as distill:PATH
    with pytest.raises(TrainError, match="keep_every"):
        train(tiny_config(), collection.root, collection.teacher, tmp_path / "bad", max_steps=1, keep_every=0, **FAST)


def test_the_weight_average_follows_the_trained_steps_drives_and_resumes_without_changing_training(
        collection, tmp_path):
    """optim.ema_decay: the average of the trained weights by its formula (from a plain run's every step), the
    trained weights themselves untouched by it, the average in best.pt, the kept steps and last.pt's `model`, and
    a resumed run ending on the uninterrupted one's average."""
    kw = dict(val_fraction=0.4, **FAST)
    plain = tmp_path / "plain"
    train(tiny_config(epochs=4, batch_size=2), collection.root, collection.teacher, plain, max_steps=4, keep_every=1,
          **kw)
    steps = [load_checkpoint(plain / "steps" / f"step-{k:06d}.pt")["model"] for k in (1, 2, 3, 4)]
    cfg = tiny_config(epochs=4, batch_size=2, optim={"lr": 1e-3, "ema_decay": 0.5})
    avg = tmp_path / "avg"
    train(cfg, collection.root, collection.teacher, avg, max_steps=4, keep_every=2, **kw)
    last = load_checkpoint(avg / "last.pt")
    for k, v in steps[-1].items():
        assert torch.equal(last["trained_model"][k], v), k  # the average does not feed back into training
    expect = {k: v.clone() for k, v in steps[0].items()}  # the first update copies, each later one moves by 0.5
    for w in steps[1:]:
        expect = {k: (e + (w[k] - e) * 0.5) if e.is_floating_point() else w[k] for k, e in expect.items()}
    moved = [k for k in expect if not torch.equal(steps[-1][k], expect[k])]
    assert moved  # the average differs from the last step's weights
    for k, e in expect.items():
        torch.testing.assert_close(last["model"][k], e, rtol=1e-5, atol=1e-6, msg=k)
    kept = load_checkpoint(avg / "steps" / "step-000004.pt")
    assert "trained_model" not in kept and "weight_average" not in kept
    assert all(torch.equal(kept["model"][k], v) for k, v in last["model"].items())
    assert "trained_model" not in load_checkpoint(avg / "best.pt")
    val = [r for r in read_metrics(avg / "metrics.jsonl") if r["split"] == "val"]
    plain_val = [r for r in read_metrics(plain / "metrics.jsonl") if r["split"] == "val"]
    assert val[-1]["loss/total"] != plain_val[-1]["loss/total"]  # validation scores the average
    cut = tmp_path / "cut"
    train(cfg, collection.root, collection.teacher, cut, max_steps=3, **kw)
    train(cfg, collection.root, collection.teacher, cut, max_steps=4, resume=True, **kw)
    resumed = load_checkpoint(cut / "last.pt")
    assert all(torch.equal(resumed["model"][k], v) for k, v in last["model"].items())
    with pytest.raises(Exception, match="ema_decay"):
        tiny_config(optim={"ema_decay": 1.0})


def test_a_teacher_other_than_the_datasets_is_refused_with_the_featurize_command(collection, tmp_path):
    other = tmp_path / "other.pt"
    random_teacher(other, seed=1)
    with pytest.raises(TeacherMismatchError) as e:
        train(tiny_config(), collection.root, other, tmp_path / "run", max_steps=1, **FAST)
    msg = str(e.value)
    assert "\n" not in msg and f"drivekit featurize {collection.root} --teacher {other}" in msg
    assert not (tmp_path / "run").exists()

    from cli.main import app

    cfg = write_tiny_yaml(tmp_path / "tiny.yaml")
    r = CliRunner().invoke(app, ["distill", "train", str(cfg), "--data", str(collection.root), "--teacher",
                                 str(other), "--out", str(tmp_path / "run"), "--max-steps", "1"])
    assert r.exit_code == 5 and "drivekit featurize" in r.output and "Traceback" not in r.output


def test_validation_split_is_by_episode_deterministic_and_stable():
    ids = [f"ep-{i:03d}" for i in range(200)]
    tr, va = split_episodes(ids, 0.1)
    assert (tr, va) == split_episodes(list(reversed(ids)), 0.1)
    assert not set(tr) & set(va) and set(tr) | set(va) == set(ids)
    assert 5 <= len(va) <= 40
    _, va_more = split_episodes(ids + [f"new-{i}" for i in range(50)], 0.1)
    assert set(va) <= set(va_more)  # growing a dataset never moves a validation episode into training
    assert [len(x) for x in split_episodes(["a", "b"], 0.1)] == [1, 1]
    assert split_episodes(["a", "b"], 0.0) == (["a", "b"], [])


def test_cli_trains_and_prints_a_summary(collection, tmp_path):
    from cli.main import app

    cfg = write_tiny_yaml(tmp_path / "tiny.yaml", name="tiny_cli")
    r = CliRunner().invoke(app, ["distill", "train", str(cfg), "--data", str(collection.root), "--teacher",
                                 str(collection.teacher), "--out", str(tmp_path / "run"), "--max-steps", "2",
                                 "--workers", "0", "--threads", "1", "--quiet", "--keep-every", "1"])
    assert r.exit_code == 0, r.output
    assert "trained 2 steps" in r.output
    assert sorted(p.name for p in (tmp_path / "run" / "steps").iterdir()) == ["step-000001.pt", "step-000002.pt"]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["step"] == 2 and load_checkpoint(tmp_path / "run")["config"]["name"] == "tiny_cli"
    base = ["distill", "train", str(cfg), "--data", str(collection.root), "--teacher", str(collection.teacher),
            "--max-steps", "1", "--workers", "0", "--threads", "1", "--quiet"]
    r = CliRunner().invoke(app, [*base, "--out", str(tmp_path / "avg"), "--ema-decay", "0.9"])
    assert r.exit_code == 0, r.output
    last = load_checkpoint(tmp_path / "avg" / "last.pt")
    assert last["config"]["optim"]["ema_decay"] == 0.9 and "trained_model" in last
    r = CliRunner().invoke(app, [*base, "--out", str(tmp_path / "bad"), "--ema-decay", "1.5"])
    assert r.exit_code == 2 and "ema_decay must lie in [0, 1)" in r.output and "Traceback" not in r.output
    assert len(r.output.strip().splitlines()) == 1 and not (tmp_path / "bad").exists()


def test_training_never_reads_a_validation_episode_and_the_split_covers_every_episode(collection, tmp_path,
                                                                                    monkeypatch):
    """Record the episode of every frame each loader of train() reads (through the loaders' own batch samplers)."""
    import distill.train as train_mod

    batches = {"train": [], "val": []}
    monkeypatch.setattr(train_mod, "DataLoader", recording_loader(train_mod, batches))
    cfg = tiny_config(epochs=2, batch_size=8)
    out = tmp_path / "run"
    s = train(cfg, collection.root, collection.teacher, out, val_fraction=0.4, eval_every=1, workers=0, threads=1,
              progress=False)
    read = {k: [pair for b in v for pair in b] for k, v in batches.items()}
    all_eps = sorted(set(open_dataset_episode_ids(collection.root)))
    assert (s.train_episodes, s.val_episodes) == split_episodes(all_eps, 0.4)
    assert s.val_episodes and s.train_episodes
    assert not set(s.train_episodes) & set(s.val_episodes)
    assert sorted(s.train_episodes + s.val_episodes) == all_eps
    # two whole epochs: the training loader read every training frame once per epoch, only training episodes'
    assert s.step == 2 * s.steps_per_epoch
    assert len(read["train"]) == 2 * s.train_samples and len(set(read["train"])) == s.train_samples
    assert sorted(read["train"][:s.train_samples]) == sorted(read["train"][s.train_samples:])
    assert {e for e, _ in read["train"]} == set(s.train_episodes)
    # validation read its episodes, and none of training's: no frame read by both
    assert read["val"] and {e for e, _ in read["val"]} == set(s.val_episodes)
    assert not {r for _, r in read["train"]} & {r for _, r in read["val"]}
    ckpt = load_checkpoint(out / "last.pt")
    assert ckpt["dataset"]["train_episodes"] == s.train_episodes and ckpt["dataset"]["val_episodes"] == s.val_episodes

    # best.pt is the step of the lowest validation loss in metrics.jsonl (validated after every step)
    val = [r for r in read_metrics(out / "metrics.jsonl") if r["split"] == "val"]
    assert [r["step"] for r in val] == list(range(1, s.step + 1))
    losses = [r["loss/total"] for r in val]
    lowest = val[int(np.argmin(losses))]
    assert int(np.argmin(losses)) != int(np.argmax(losses))  # the run tells lowest from highest apart
    best = load_checkpoint(out / "best.pt")
    assert best["step"] == lowest["step"] and best["best_val"] == pytest.approx(lowest["loss/total"], rel=1e-6)
    assert s.best_val == pytest.approx(min(losses), rel=1e-6) and ckpt["step"] == s.step
    assert load_checkpoint(out)["step"] == lowest["step"]  # a run folder resolves to best.pt
    if lowest["step"] != s.step:  # best.pt kept that step's weights, not the last ones
        assert weights_sha256(model_from_checkpoint(best)) != s.rank_weight_sha256[0]


def open_dataset_episode_ids(root) -> list[str]:
    from datatools.store import open_dataset

    return open_dataset(root).episodes["episode_id"].to_pylist()


def test_torch_threads_sets_the_count_inside_and_gives_the_callers_back_after_an_error():
    before = torch.get_num_threads()
    other = 1 if before != 1 else 2
    with pytest.raises(RuntimeError):
        with torch_threads(other):
            assert torch.get_num_threads() == other
            raise RuntimeError("a failing step")
    assert torch.get_num_threads() == before
    with torch_threads(None):
        torch.set_num_threads(other)  # what TeacherPolicy(num_threads=) does inside such a block
    assert torch.get_num_threads() == before


def test_epoch_batches_take_the_first_batches_skip_the_trained_ones_and_say_how_many_are_left():
    # a resumed run starts mid-epoch: the DataLoader's length (what the loop and DDP count on) is what is left
    from distill.train import EpochBatches

    class Batches:
        def __init__(self):
            self.epoch = None

        def set_epoch(self, epoch):
            self.epoch = epoch

        def __iter__(self):
            return iter([[self.epoch, i] for i in range(7)])

    eb = EpochBatches(Batches(), take=5)
    eb.set_epoch(3)
    assert list(eb) == [[3, i] for i in range(5)] and len(eb) == 5
    eb.set_epoch(4, skip=2)
    assert list(eb) == [[4, 2], [4, 3], [4, 4]] and len(eb) == len(list(eb)) == 3
    # a fresh one, before any set_epoch, skips nothing
    assert list(EpochBatches(Batches(), take=4)) == [[None, i] for i in range(4)] and len(EpochBatches(Batches(), 4)) == 4


def test_the_nan_policy_stops_naming_the_checkpoint_kept_or_counts_the_batches_it_leaves_out(tmp_path):
    from distill.train import _NonFinite
    from schemas.errors import NonFiniteValueError

    stop = _NonFinite("stop", tmp_path / "last.pt", saved_step=40)
    assert stop.check(None, "training", 41) is None  # a clean batch trains
    with pytest.raises(NonFiniteValueError) as e:
        stop.check("NaN in lidar.points of episode ep-3", "training", 41)
    assert str(e.value) == (f"NaN in lidar.points of episode ep-3; training stopped in the training batch after "
                            f"step 41 ({tmp_path / 'last.pt'} holds step 40); pass --nan skip to leave such "
                            "batches out")
    with pytest.raises(NonFiniteValueError, match=r"validation batch after step 0 \(no checkpoint was written\)"):
        _NonFinite("stop", tmp_path / "last.pt", saved_step=None).check("inf in imu", "validation", 0)

    skip = _NonFinite("skip", tmp_path / "last.pt", saved_step=None)
    assert skip.skips == {"training": 0, "validation": 0} and skip.first is None
    assert skip.check("first bad", "training", 1) == "first bad"
    assert skip.check("second bad", "training", 2) == "second bad"
    skip.check("third bad", "validation", 2)
    assert skip.skips == {"training": 2, "validation": 1} and skip.first == "first bad"


def test_the_alignment_targets_are_the_adapted_taps_and_a_target_recipes_own_tap(collection):
    from distill.model import build_distill_model
    from distill.train import trained_taps

    teacher = load_teacher(collection.teacher).model
    da = build_distill_model(tiny_config("driveadapter"), teacher, collection.schema)
    assert trained_taps(da) == list(da.drive.adapted) and "cnn5" in trained_taps(da)
    cnn4 = build_distill_model(tiny_config("target_cnn4"), teacher, collection.schema)
    tap = cnn4.config.target_tap  # the paper's "CNN 4" is the tap cnn3 (cnn0 is the first)
    assert tap == "cnn3" and tap not in cnn4.drive.adapted and trained_taps(cnn4)[0] == tap
    assert trained_taps(cnn4) == [tap, *cnn4.drive.adapted]
    frozen = build_distill_model(tiny_config("student_frozen_teacher"), teacher, collection.schema)
    assert frozen.config.target_tap is None and trained_taps(frozen) == list(frozen.drive.adapted)


def test_a_resume_with_nothing_to_resume_says_so_and_a_new_run_says_nothing(collection, tmp_path, capsys):
    from distill.runs import RunFolder
    from distill.train import resumable_checkpoint

    cfg = tiny_config()
    for resume, main, said in ((True, True, True), (False, True, False), (True, False, False)):
        assert resumable_checkpoint(RunFolder(tmp_path / "run"), cfg, "ab" * 32, collection.teacher, 1, resume,
                                    main) is None
        got = capsys.readouterr()
        assert (f"nothing to resume in {tmp_path / 'run'}: starting a new run" in got.err) is said, (resume, main, got)
        assert got.out == ""  # stdout may be a command's --json answer


def test_the_schedule_at_its_edges_warmup_end_constant_and_past_the_last_step():
    from distill.runs import cosine_lr_factor

    assert [cosine_lr_factor(s, 10, 4) for s in range(4)] == pytest.approx([0.25, 0.5, 0.75, 1.0])
    assert cosine_lr_factor(4, 10, 4) == pytest.approx(1.0)  # the first step after warmup is the cosine's peak
    assert cosine_lr_factor(7, 10, 4) == pytest.approx(0.5)  # half way through the 6 cosine steps
    assert cosine_lr_factor(25, 10, 4) == pytest.approx(0.0)  # past the end it stays at the floor
    assert cosine_lr_factor(25, 10, 4, final=0.1) == pytest.approx(0.1)
    assert cosine_lr_factor(1, 2, 0) == pytest.approx(0.5) and cosine_lr_factor(0, 1, 0) == pytest.approx(1.0)
    assert cosine_lr_factor(1, 1, 0) == pytest.approx(0.0)  # a one-step cosine is over after its step
    assert [cosine_lr_factor(s, 10, 0, schedule="constant") for s in (0, 5, 50)] == [1.0, 1.0, 1.0]
    assert cosine_lr_factor(1, 10, 4, schedule="constant") == pytest.approx(0.5)  # warmup holds for constant too


def test_a_recipes_optim_section_reaches_the_schedule():
    from distill.config import OptimConfig
    from distill.runs import lr_factor

    assert lr_factor(9, 10, OptimConfig(schedule="constant")) == 1.0
    assert lr_factor(10, 10, OptimConfig(final_lr_fraction=0.1)) == pytest.approx(0.1)  # the teacher's floor
    assert lr_factor(0, 10, OptimConfig(warmup_steps=4, final_lr_fraction=0.1)) == pytest.approx(0.25)
    assert lr_factor(5, 10, OptimConfig()) == pytest.approx(0.5)


def test_metrics_after_a_damaged_line_are_still_read(tmp_path):
    p = tmp_path / "metrics.jsonl"
    p.write_text('{"step": 1}\n{"step": 2, "loss\n{"step": 3}\n')  # a line cut by a kill, then a resumed run's
    assert [m["step"] for m in read_metrics(p)] == [1, 3]


def test_seeding_fixes_every_generator_training_draws_from():
    import random

    from distill.runs import seed_everything

    draws = []
    for _ in range(2):
        seed_everything(5)
        draws.append((torch.rand(1).item(), float(np.random.rand()), random.random()))
    assert draws[0] == draws[1]
    seed_everything(6)
    assert (torch.rand(1).item(), float(np.random.rand()), random.random()) != draws[0]


def test_a_run_folder_is_made_with_its_parents_and_keeps_the_recipes_key_order(tmp_path):
    from distill.runs import RunFolder

    run = RunFolder(tmp_path / "study" / "runs" / "da")
    run.write_config({"name": "da", "batch_size": 8, "adapter": {"z": 1, "a": 2}})
    text = run.config.read_text()
    assert yaml.safe_load(text) == {"name": "da", "batch_size": 8, "adapter": {"z": 1, "a": 2}}
    assert text.index("name:") < text.index("batch_size:") < text.index("adapter:") and text.index("z:") < text.index("a:")


def test_the_training_collate_keeps_the_workers_shared_memory_in_use(collection):
    # TrainCollate builds a dict of its own from the collated batch and passes the batch's lease on
    # (datatools/read/arenas.py): over many batches two workers write into at most their kept arenas, and every
    # batch equals the same rows collated in this process
    import os

    from torch.utils.data import DataLoader

    from datatools.read import DriveDataset
    from datatools.read.arenas import SLOTS
    from distill.inputs import TrainCollate

    fields = ["lidar.points", "measurements", "route.waypoints", "bev.masks", "teacher.alpha"]
    ds = DriveDataset(collection.root, fields=fields)
    collate = TrainCollate(collection.schema.layout, fields)
    loader = DataLoader(ds, batch_size=2, shuffle=False, num_workers=2, persistent_workers=True, collate_fn=collate)
    segments, batches = set(), 0
    for _ in range(-(-8 * SLOTS // len(loader))):
        for k, batch in enumerate(loader):
            want = collate(ds.__getitems__(list(range(2 * k, min(2 * k + 2, len(ds))))))
            assert set(batch) == set(want)
            for name, v in want.items():
                assert torch.equal(batch[name], v), name
            fd, _ = batch["lidar.points"].untyped_storage()._share_fd_cpu_()
            segments.add(os.fstat(fd).st_ino)
            batches += 1
    assert batches >= 8 * SLOTS and len(segments) <= 2 * SLOTS
