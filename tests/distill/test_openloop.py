"""Open-loop evaluation of real distillation runs on the small real collection (highway-env, random teacher,
safety rule, teacher taps in Zarr): metrics recomputed by hand, trained vs freshly initialised, the CLI."""
import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from datatools.read import DriveDataset
from datatools.store import open_dataset
from distill.checkpoint import load_checkpoint, model_from_checkpoint, save_checkpoint
from distill.inputs import TrainCollate, input_fields, model_inputs
from schemas.actions import beta_mode
from distill.model import build_distill_model
from distill.openloop import GROUPS, OpenLoopError, evaluate_open_loop
from distill.teacher.featurize import featurize
from distill.train import train, trained_taps
from schemas.errors import TeacherMismatchError

from helpers.training import random_teacher, tiny_config

FAST = dict(workers=0, threads=1, progress=False)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def runs(collection, tmp_path_factory):
    """A DriveAdapter run trained 12 steps with a validation episode held out, and the same checkpoint with
    the weights the run started from (step 0)."""
    base = tmp_path_factory.mktemp("openloop")
    s = train(tiny_config(epochs=20), collection.root, collection.teacher, base / "run", max_steps=12,
              val_fraction=0.4, **FAST)
    assert s.val_episodes and s.train_episodes
    ckpt = load_checkpoint(base / "run" / "last.pt")
    trained = model_from_checkpoint(ckpt)
    torch.manual_seed(trained.config.seed)  # what train() builds before its first step
    fresh = build_distill_model(trained.config, trained.teacher, trained.student.schema)
    save_checkpoint(base / "init.pt", {**{k: v for k, v in ckpt.items() if k not in ("format", "version", "path")},
                                       "model": fresh.state_dict(), "step": 0})
    return base, s


def finite_nonneg(x):
    return x is not None and np.isfinite(x) and x >= 0


def test_metrics_are_finite_and_cover_every_predicted_tap_and_the_validation_frames(runs, collection):
    base, s = runs
    res = evaluate_open_loop(base / "run", collection.root, progress=False)
    model = model_from_checkpoint(load_checkpoint(base / "run"))
    assert res.episode_source == "val" and res.episodes == s.val_episodes
    assert res.taps == trained_taps(model) and len(res.taps) == 8 and not res.taps_not_stored
    for g in GROUPS:
        m = res.groups[g]
        if not m["frames"]:
            continue
        assert set(m["align"]) == set(res.taps)
        assert all(finite_nonneg(v["mse"]) and finite_nonneg(v["rel"]) for v in m["align"].values())
        assert all(finite_nonneg(m[k][d]) for k in ("action_vs_teacher", "action_vs_final") for d in ("accel", "steer"))
        assert set(m["bev"]["iou"]) == set(res.bev_classes)
        assert 0 <= m["bev"]["miou"] <= 1
        assert all(v is None or 0 <= v <= 1 for v in m["bev"]["iou"].values())

    # the frame counts: the index's rule_override column over the evaluated (outcome-trimmed) rows
    ds = open_dataset(collection.root)
    ids = np.asarray(ds.index["episode_id"].to_pylist(), dtype=object)
    rows = ds.trimmed_rows()
    rows = rows[np.isin(ids[rows], res.episodes)]
    override = ds.index["rule_override"].to_numpy(zero_copy_only=False)[rows]
    g = res.groups
    assert g["all"]["frames"] == len(rows) > 0
    assert (g["override"]["frames"], g["no_override"]["frames"]) == (int(override.sum()), int((~override).sum()))

    # every episode, untrimmed: the whole index
    every = evaluate_open_loop(base / "run", collection.root, episodes=ids.tolist(), trimmed=False,
                               batch_size=7, progress=False)
    col = ds.index["rule_override"].to_numpy(zero_copy_only=False)
    assert every.episode_source == "given" and every.frames == collection.frames == len(col)
    assert every.groups["override"]["frames"] == int(col.sum()) > 0
    assert every.groups["no_override"]["frames"] == int((~col).sum()) > 0


def test_metrics_equal_a_recomputation_by_hand(runs, collection):
    base, s = runs
    res = evaluate_open_loop(base / "run" / "last.pt", collection.root, batch_size=64, progress=False)
    model = model_from_checkpoint(load_checkpoint(base / "run" / "last.pt"))
    schema = open_dataset(collection.root).schema
    fields = input_fields(model.student.fields) + [f"teacher.{t}" for t in res.taps] + [
        "teacher.alpha", "teacher.beta", "action.final_native", "rule_override", "bev.masks"]
    ds = DriveDataset(collection.root, fields=fields, history=model.student.history_request(), trimmed=True,
                      episodes=s.val_episodes)
    batch = TrainCollate(schema.layout, fields)(ds.__getitems__(list(range(len(ds)))))  # one batch: every frame
    with torch.no_grad():
        out = model(model_inputs(batch, model.student.fields))
    o = batch["rule_override"]
    assert len(o) == res.frames
    for tap in res.taps:
        a, t = out["taps"][tap].double(), batch[f"teacher.{tap}"].double()
        assert res.groups["all"]["align"][tap]["mse"] == pytest.approx(torch.mean((a - t) ** 2).item(), rel=1e-6)
        assert res.groups["all"]["align"][tap]["rel"] == pytest.approx(
            (torch.sum((a - t) ** 2) / torch.sum(t ** 2)).item(), rel=1e-6)
        if o.any():
            assert res.groups["override"]["align"][tap]["mse"] == pytest.approx(
                torch.mean((a[o] - t[o]) ** 2).item(), rel=1e-6)
    native = beta_mode(out["alpha"], out["beta"]).double() * 2 - 1
    teacher = beta_mode(batch["teacher.alpha"], batch["teacher.beta"]).double() * 2 - 1
    final = batch["action.final_native"].double()
    for i, d in enumerate(("accel", "steer")):
        assert res.groups["all"]["action_vs_teacher"][d] == pytest.approx(
            (native[:, i] - teacher[:, i]).abs().mean().item(), rel=1e-5, abs=1e-7)
        assert res.groups["all"]["action_vs_final"][d] == pytest.approx(
            (native[:, i] - final[:, i]).abs().mean().item(), rel=1e-5, abs=1e-7)
        if (~o).any():
            assert res.groups["no_override"]["action_vs_final"][d] == pytest.approx(
                (native[~o, i] - final[~o, i]).abs().mean().item(), rel=1e-5, abs=1e-7)
    pred = out["seg_logits"] > 0  # sigmoid > 0.5
    tgt = batch["seg_target"].bool()
    inter, union, gt = (pred & tgt).sum((0, 2, 3)), (pred | tgt).sum((0, 2, 3)), tgt.sum((0, 2, 3))
    # the mean over the classes present in the ground truth; the others are n/a
    ious = [(i / u).item() for i, u, g in zip(inter, union, gt) if g > 0]
    assert res.groups["all"]["bev"]["miou"] == pytest.approx(float(np.mean(ious)), rel=1e-6)
    assert sum(v is None for v in res.groups["all"]["bev"]["iou"].values()) == int((gt == 0).sum())
    assert len(res.groups["all"]["bev"]["absent"]) == int((gt == 0).sum())


def test_training_lowers_the_alignment_error_of_the_trained_taps(runs, collection):
    base, _ = runs
    trained = evaluate_open_loop(base / "run" / "last.pt", collection.root, progress=False)
    init = evaluate_open_loop(base / "init.pt", collection.root, progress=False)
    assert init.step == 0 and trained.step == 12 and init.episodes == trained.episodes
    weights = tiny_config().loss.tap_weights
    weighted = [t for t in trained.taps if weights.get(t)]
    assert len(weighted) >= 7  # cnn0..cnn5 and latent
    a, b = trained.groups["all"]["align"], init.groups["all"]["align"]
    for t in weighted:
        assert a[t]["mse"] < b[t]["mse"], t
    loss_like = lambda m: sum(weights[t] * m[t]["mse"] for t in weighted)  # noqa: E731
    assert loss_like(a) < 0.8 * loss_like(b)


def test_a_recipe_without_seg_loss_reports_no_miou(collection, tmp_path):
    train(tiny_config("target_cnn4", epochs=1), collection.root, collection.teacher, tmp_path / "run",
          max_steps=1, val_fraction=0.0, **FAST)
    res = evaluate_open_loop(tmp_path / "run", collection.root, progress=False, out=tmp_path / "ol")
    model = model_from_checkpoint(load_checkpoint(tmp_path / "run"))
    assert res.episode_source == "all" and res.frames == collection.frames  # no validation episodes: all of them
    assert res.taps == trained_taps(model) and model.config.target_tap in res.taps and "cnn0" not in res.taps
    assert res.bev_note and all(res.groups[g]["bev"] is None for g in GROUPS)
    assert "BEV mIoU: none" in (tmp_path / "ol" / "openloop.md").read_text()
    assert json.loads((tmp_path / "ol" / "openloop.json").read_text())["groups"]["all"]["bev"] is None


def test_unknown_episodes_are_refused(runs, collection):
    base, _ = runs
    with pytest.raises(OpenLoopError, match="not in the dataset"):
        evaluate_open_loop(base / "run", collection.root, episodes=["no-such-episode"], progress=False)


def test_cli_writes_the_report_and_refuses_bad_paths_and_another_teacher(runs, collection, tmp_path):
    from cli.main import app

    base, _ = runs
    cli = CliRunner()
    r = cli.invoke(app, ["distill", "eval-open", str(base / "run"), "--data", str(collection.root), "--out",
                         str(tmp_path / "ol"), "--batch-size", "4", "--quiet"])
    assert r.exit_code == 0, r.output
    assert "align MSE cnn0" in r.output and "BEV mIoU" in r.output
    rep = json.loads((tmp_path / "ol" / "openloop.json").read_text())
    assert rep["step"] == 12 and rep["episode_source"] == "val" and rep["groups"]["all"]["frames"] > 0
    assert "| action MAE vs final, accel |" in (tmp_path / "ol" / "openloop.md").read_text()

    r = cli.invoke(app, ["distill", "eval-open", str(base / "run"), "--data", str(tmp_path / "missing"), "--quiet"])
    assert r.exit_code != 0 and "Traceback" not in r.output
    assert len(r.output.strip().splitlines()) == 1 and "no dataset" in r.output

    r = cli.invoke(app, ["distill", "eval-open", str(tmp_path / "no-run"), "--data", str(collection.root)])
    assert r.exit_code != 0 and len(r.output.strip().splitlines()) == 1 and "no distillation checkpoint" in r.output

    random_teacher(tmp_path / "other.pt", seed=1)
    featurize(collection.root, tmp_path / "other.pt", tmp_path / "other-ds", progress=False, num_threads=1)
    with pytest.raises(TeacherMismatchError):
        evaluate_open_loop(base / "run", tmp_path / "other-ds", progress=False)
    r = cli.invoke(app, ["distill", "eval-open", str(base / "run"), "--data", str(tmp_path / "other-ds"),
                         "--out", str(tmp_path / "ol-other")])
    assert r.exit_code == 5 and "Traceback" not in r.output
    assert len(r.output.strip().splitlines()) == 1 and "drivekit featurize" in r.output
    assert not (tmp_path / "ol-other").exists()


def test_bypass_adapters_writes_a_drivable_checkpoint_without_them(runs, collection, tmp_path):
    """`distill bypass-adapters RUN --adapters conv`: the new best.pt is the trained model with the conv adapters
    set to the identity and nothing else changed; open loop reads it; a tap the model has no adapter after is one
    line and exit 2, and nothing is written."""
    from cli.main import app

    base, _ = runs
    cli = CliRunner()
    r = cli.invoke(app, ["distill", "bypass-adapters", str(base / "run"), "--adapters", "conv",
                         "--out", str(tmp_path / "no-conv")])
    assert r.exit_code == 0, r.output
    ckpt, src = load_checkpoint(tmp_path / "no-conv"), load_checkpoint(base / "run")
    assert ckpt["bypassed_adapters"] == [f"cnn{i}" for i in range(6)] and ckpt["bypassed_from"] == src["path"]
    changed = {k for k in src["model"] if not torch.equal(src["model"][k], ckpt["model"][k])}
    assert changed and all(k.startswith("drive.adapters.cnn") for k in changed)
    expected = model_from_checkpoint(src)
    expected.drive.set_identity([f"cnn{i}" for i in range(6)])
    for k, v in expected.state_dict().items():
        assert torch.equal(v, ckpt["model"][k]), k
    res = evaluate_open_loop(tmp_path / "no-conv", collection.root, progress=False)
    assert res.groups["all"]["frames"] > 0

    for bad, what in (("cnn9", "cnn9"), ("value,1d", "value")):
        r = cli.invoke(app, ["distill", "bypass-adapters", str(base / "run"), "--adapters", bad,
                             "--out", str(tmp_path / "bad")])
        assert r.exit_code == 2 and "Traceback" not in r.output, r.output
        assert len(r.output.strip().splitlines()) == 1 and f"no adapter after {what}" in r.output
    assert not (tmp_path / "bad").exists()
