"""The study's stage clock: seconds per stage survive a killed run (the summary's wall time sums every run)."""
import json
import os
import signal
import subprocess
import sys
import time

from distill.pipeline import StageClock, _rounds_seconds

from helpers import ROOT

CHILD = """
import sys, time
from pathlib import Path
from distill.pipeline import StageClock
c = StageClock(Path(sys.argv[1]), every_s=0.1)
c.stage("teacher")
print("started", flush=True)
time.sleep(60)
"""


def test_a_killed_run_keeps_the_time_its_stage_ran_and_the_next_run_adds_to_it(tmp_path):
    path = tmp_path / "stages.json"
    p = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], cwd=ROOT, stdout=subprocess.PIPE, text=True,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        assert p.stdout.readline().strip() == "started"
        time.sleep(1.5)
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=30)
    killed = json.loads(path.read_text())["teacher"]
    assert 1.0 <= killed <= 3.0, killed  # ticks every 0.1 s: at most that much is lost
    c = StageClock(path, every_s=60)
    c.stage("teacher")
    time.sleep(0.3)
    c.stage("eval")
    time.sleep(0.2)
    c.stop()
    s = json.loads(path.read_text())
    assert s == c.stages and set(s) == {"teacher", "eval"}
    assert killed + 0.3 <= s["teacher"] < killed + 1.0 and 0.2 <= s["eval"] < 1.0


def test_the_teacher_rounds_own_seconds_are_a_floor_for_its_stage(tmp_path):
    rounds = tmp_path / "rounds.json"
    rounds.write_text(json.dumps([{"collect_seconds": 10.0, "train_seconds": 100.0},
                                  {"collect_seconds": 5.5, "train_seconds": 50.0}]))
    assert _rounds_seconds(rounds) == 165.5 and _rounds_seconds(tmp_path / "none.json") == 0.0
    c = StageClock(tmp_path / "stages.json", every_s=60)
    c.at_least("teacher", _rounds_seconds(rounds))
    c.at_least("teacher", 1.0)  # a floor, never lowers it
    c.stop()
    assert json.loads((tmp_path / "stages.json").read_text()) == {"teacher": 165.5}


def test_a_resumed_study_keeps_an_evaluation_only_of_the_weights_its_run_holds_now(tiny_run, collection, tmp_path):
    # a real tiny trained agent drives one real episode; its folder records the weights it drove with
    import shutil

    from distill.agents import agent_factory, agent_spec_sha256
    from distill.checkpoint import agent_sha256
    from distill.evaluate import evaluate_policy
    from distill.pipeline import reusable_eval

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    spec, folder = f"distill:{run}", tmp_path / "eval" / "driveadapter"
    factory, _ = agent_factory(spec)
    r = evaluate_policy(factory, "smoke", "eval", use_rule=False, episodes=1, max_steps=6, out_dir=folder,
                        progress=False, agent_name="DriveAdapter")
    assert r.agent_sha256 == agent_sha256(run) == agent_spec_sha256(spec)
    assert json.loads((folder / "summary.json").read_text())["agent_sha256"] == r.agent_sha256
    kept = reusable_eval(folder, 1, spec)
    assert kept is not None and kept.summary == r.summary and kept.agent_sha256 == r.agent_sha256
    assert reusable_eval(folder, 2, spec) is None  # another episode count: driven again
    # the run trained anew (other weights in best.pt): its old episodes are not reported for it
    ckpt = next(p for p in ("best.pt", "last.pt") if (run / p).exists())
    data = bytearray((run / ckpt).read_bytes())
    (run / ckpt).write_bytes(bytes(data) + b"\0")  # other bytes, other sha256
    assert agent_spec_sha256(spec) != r.agent_sha256 and reusable_eval(folder, 1, spec) is None
    # a folder written before evaluations recorded their weights is trusted as it always was
    d = json.loads((folder / "summary.json").read_text())
    d.pop("agent_sha256")
    (folder / "summary.json").write_text(json.dumps(d))
    assert reusable_eval(folder, 1, spec) is not None
    assert agent_spec_sha256("expert") is None and agent_spec_sha256(f"teacher:{collection.teacher}")
