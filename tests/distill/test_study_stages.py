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
