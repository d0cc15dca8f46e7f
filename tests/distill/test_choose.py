"""distill.choose: every kept checkpoint of a real tiny run drives real highway-env episodes; the best is copied."""
import json

import pytest
from typer.testing import CliRunner

from distill.choose import ChooseError, choose_checkpoint, kept_checkpoints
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
