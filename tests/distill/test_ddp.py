"""`torchrun --nproc-per-node 2` DDP training on CPU (gloo): both ranks end with the same weights, each trained on
its own share of the epoch."""
import json
import os
import subprocess
import sys

from pathlib import Path

import pytest
import torch

from distill.checkpoint import load_checkpoint, model_from_checkpoint
from distill.runs import read_metrics
from distill.model import build_distill_model
from distill.teacher import load_teacher
from distill.train import weights_sha256

from helpers import SCRIPTS
from helpers.training import tiny_config, write_tiny_yaml


def test_two_process_ddp_ends_with_identical_weights_on_both_ranks(collection, tmp_path):
    c = collection
    cfg = write_tiny_yaml(tmp_path / "tiny.yaml", epochs=2)
    out = tmp_path / "run"
    record = tmp_path / "record"
    record.mkdir()
    # the real CLI, with each rank's loaders recording the rows they read (tests/scripts/ddp_recording_cli.py)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           str(SCRIPTS / "ddp_recording_cli.py"), "distill", "train", str(cfg), "--data", str(c.root),
           "--teacher", str(c.teacher),
           "--out", str(out), "--max-steps", "3", "--workers", "0", "--threads", "1", "--quiet",
           "--val-fraction", "0.4"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env={**os.environ, "OMP_NUM_THREADS": "1",
                                                                               "DDP_RECORD_DIR": str(record)})
    assert r.returncode == 0, r.stderr[-3000:]
    assert "trained 3 steps" in r.stdout and r.stdout.count("trained") == 1  # rank 0 alone reports

    summary = json.loads((out / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["step"] == 3
    hashes = summary["rank_weight_sha256"]
    assert len(hashes) == 2 and hashes[0] == hashes[1]
    trained = model_from_checkpoint(load_checkpoint(out / "last.pt"))
    assert weights_sha256(trained) == hashes[0]  # what rank 0 saved is what both ranks hold

    # the run moved the weights away from the seeded initialisation every rank started from
    torch.manual_seed(0)
    initial = build_distill_model(tiny_config(epochs=2), load_teacher(c.teacher).model, trained.student.schema)
    assert weights_sha256(initial) != hashes[0]
    recs = [x for x in read_metrics(out / "metrics.jsonl") if x["split"] == "train"]
    assert [x["batch"] for x in recs] == [4, 4, 4]  # the global batch: 2 samples on each rank
    assert summary["steps_per_epoch"] == summary["train_samples"] // 4

    # the ranks' batches inside train(): 2 samples a step on each rank, disjoint, together the whole epoch
    ranks = [json.loads((record / f"rank{r}.json").read_text()) for r in range(2)]
    steps = summary["step"]
    assert summary["steps_per_epoch"] == steps and summary["train_samples"] == 4 * steps  # one epoch, no remainder
    for rec in ranks:
        assert [len(b) for b in rec["train"]] == [2] * steps
    rows = [{r for b in rec["train"] for _, r in b} for rec in ranks]
    assert len(rows[0]) == len(rows[1]) == 2 * steps and not rows[0] & rows[1]
    assert {e for rec in ranks for b in rec["train"] for e, _ in b} == set(summary["train_episodes"])
    assert len(rows[0] | rows[1]) == summary["train_samples"]  # every training frame, once
    # validation: each rank its own share, none of training's frames, together every validation frame
    val = [{r for b in rec["val"] for _, r in b} for rec in ranks]
    assert val[0] and val[1] and not val[0] & val[1] and not (val[0] | val[1]) & (rows[0] | rows[1])
    assert {e for rec in ranks for b in rec["val"] for e, _ in b} == set(summary["val_episodes"])


# 35 s of three torchrun launches: under `-m slow`, to keep the default suite inside its 15 minutes (the two-process
# run above still checks DDP's weights and data split by default; a single process's resume is in test_train.py)
@pytest.mark.slow
def test_a_ddp_run_stopped_and_resumed_ends_bit_identical_to_an_uninterrupted_one(collection, tmp_path):
    """2 ranks (gloo, CPU): 4 steps straight, against 2 steps then --resume to 4 (the cut falls mid-epoch: 3 steps
    an epoch). The weights of both ranks, every step's losses and the learning rate agree bit for bit."""
    c = collection
    cfg = write_tiny_yaml(tmp_path / "tiny.yaml", epochs=2)

    def run(out: Path, steps: int, *extra: str) -> dict:
        record = tmp_path / f"record-{out.name}-{steps}"
        record.mkdir()
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
               str(SCRIPTS / "ddp_recording_cli.py"), "distill", "train", str(cfg), "--data",
               str(c.root), "--teacher", str(c.teacher), "--out", str(out), "--max-steps", str(steps),
               "--workers", "0", "--threads", "1", "--quiet", "--val-fraction", "0.4", *extra]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=900,
                           env={**os.environ, "OMP_NUM_THREADS": "1", "DDP_RECORD_DIR": str(record)})
        assert r.returncode == 0, r.stderr[-3000:]
        return json.loads((out / "summary.json").read_text())

    full = run(tmp_path / "full", 4)
    assert full["steps_per_epoch"] == 3 and full["world_size"] == 2
    cut = run(tmp_path / "cut", 2)
    assert cut["step"] == 2 and cut["rank_weight_sha256"] != full["rank_weight_sha256"]
    resumed = run(tmp_path / "cut", 4, "--resume")
    assert resumed["step"] == 4
    assert resumed["rank_weight_sha256"] == full["rank_weight_sha256"]
    assert len(set(resumed["rank_weight_sha256"])) == 1
    a = [r for r in read_metrics(tmp_path / "full" / "metrics.jsonl") if r["split"] == "train"]
    b = [r for r in read_metrics(tmp_path / "cut" / "metrics.jsonl") if r["split"] == "train"]
    assert [r["step"] for r in b] == [1, 2, 3, 4]
    for x, y in zip(a, b):
        for key in ("loss/total", "lr", "grad_norm"):
            assert x[key] == y[key], (x["step"], key, x[key], y[key])
    va = [r["loss/total"] for r in read_metrics(tmp_path / "full" / "metrics.jsonl") if r["split"] == "val"]
    vb = [r["loss/total"] for r in read_metrics(tmp_path / "cut" / "metrics.jsonl") if r["split"] == "val"]
    assert va[-1] == vb[-1]
