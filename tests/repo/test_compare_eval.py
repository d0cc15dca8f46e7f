"""scripts/compare_eval.py: two evaluations paired per episode, and several training runs per arm."""
import json
import subprocess
import sys

from distill.metrics import EpisodeScore

from helpers import ROOT


def _write(folder, rcs, outcome="timeout"):
    (folder / "episodes").mkdir(parents=True)
    for i, rc in enumerate(rcs):
        e = EpisodeScore(f"ep{i:02d}", "highway", i, outcome, rc, [], 0.0, 100)
        (folder / "episodes" / f"ep{i:02d}.json").write_text(json.dumps(e.to_dict()))
    return folder


def _run(*args):
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "compare_eval.py"), *map(str, args)],
                          capture_output=True, text=True, cwd=ROOT)


def test_one_run_per_arm_and_several(tmp_path):
    a = _write(tmp_path / "a", [0.9] * 20)
    a2 = _write(tmp_path / "a2", [0.1] * 20)
    b = _write(tmp_path / "b", [0.5] * 20)
    r = _run(a, b, "--names", "A", "B", "--out", tmp_path / "one")
    assert r.returncode == 0, r.stderr
    one = json.loads((tmp_path / "one" / "compare.json").read_text())
    assert one["paired_delta_a_minus_b"]["driving_score"]["verdict"] == "holds"
    assert "paired_delta_runs_a_minus_b" not in one
    # a second training of A that drives far worse: the arms' means level, and the runs' spread shows
    r = _run(a, b, "--a-runs", a2, "--names", "A", "B", "--out", tmp_path / "two")
    assert r.returncode == 0, r.stderr
    two = json.loads((tmp_path / "two" / "compare.json").read_text())
    d = two["paired_delta_runs_a_minus_b"]["driving_score"]
    assert d["runs"] == [2, 1] and abs(d["mean"]) < 1e-9 and d["verdict"] == "inside noise"
    assert d["ci95"][0] < -0.3 and d["ci95"][1] > 0.3
    md = (tmp_path / "two" / "compare.md").read_text()
    assert "| A | a2 | 10.0 |" in md and "| B | b | 50.0 |" in md
    # a run folder with no episodes: one line, non-zero exit
    (tmp_path / "empty").mkdir()
    r = _run(a, b, "--b-runs", tmp_path / "empty", "--out", tmp_path / "bad")
    assert r.returncode != 0 and "no episodes" in r.stderr and "Traceback" not in r.stderr
