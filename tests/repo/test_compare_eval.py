"""scripts/compare_eval.py: two evaluations paired per episode, and several training runs per arm."""
import json
import subprocess
import sys

from distill.metrics import EpisodeScore
from distill.study_summary import load_row_runs, write_episodes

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


def test_paired_runs_keep_each_training_with_its_pair(tmp_path):
    # two trainings that differ a lot (0.9 and 0.1), each lifted by exactly 0.05 in arm A: resampled apart the
    # runs' spread swamps the lift; resampled as pairs the lift is all there is
    a, a2 = _write(tmp_path / "a", [0.95] * 20), _write(tmp_path / "a2", [0.15] * 20)
    b, b2 = _write(tmp_path / "b", [0.9] * 20), _write(tmp_path / "b2", [0.1] * 20)
    apart = _run(a, b, "--a-runs", a2, "--b-runs", b2, "--out", tmp_path / "apart")
    paired = _run(a, b, "--a-runs", a2, "--b-runs", b2, "--paired-runs", "--out", tmp_path / "paired")
    assert apart.returncode == 0 and paired.returncode == 0, (apart.stderr, paired.stderr)
    da = json.loads((tmp_path / "apart" / "compare.json").read_text())["paired_delta_runs_a_minus_b"]["driving_score"]
    dp = json.loads((tmp_path / "paired" / "compare.json").read_text())["paired_delta_runs_a_minus_b"]["driving_score"]
    assert abs(da["mean"] - 0.05) < 1e-9 and abs(dp["mean"] - 0.05) < 1e-9
    assert da["verdict"] == "inside noise" and not da["paired_runs"]
    assert dp["verdict"] == "holds" and dp["paired_runs"] and abs(dp["ci95"][0] - 0.05) < 1e-9
    assert "each run of A with its pair in B" in (tmp_path / "paired" / "compare.md").read_text()
    # pairs need as many runs on each side: one line, non-zero exit
    r = _run(a, b, "--a-runs", a2, "--paired-runs", "--out", tmp_path / "bad")
    assert r.returncode != 0 and "as many runs" in r.stderr and "Traceback" not in r.stderr


def _scores(rcs, outcome="timeout"):
    return [EpisodeScore(f"ep{i:02d}", "highway", i, outcome, rc, [], 0.0, 100) for i, rc in enumerate(rcs)]


def test_rows_of_a_study_results_folder_pair_with_an_evaluation_folder(tmp_path):
    # a results folder as `drivekit study --results` writes it: row "student" of two runs, row "teacher" of one
    results = tmp_path / "results"
    results.mkdir()
    student = [_scores([0.9] * 20), _scores([0.1] * 20)]
    write_episodes([("teacher", "Teacher", False, [_scores([0.5] * 20, "collision")]),
                    ("student", "Student", False, student)], results)
    back = load_row_runs(results, "student")
    assert [[e.to_dict() for e in run] for run in back] == [[e.to_dict() for e in run] for run in student]
    assert load_row_runs(results, "teacher")[0][0].infractions == [] and load_row_runs(results, "nobody") == []
    b = _write(tmp_path / "b", [0.5] * 20)
    r = _run(f"{results}::student", b, "--out", tmp_path / "rows")
    assert r.returncode == 0, r.stderr
    got = json.loads((tmp_path / "rows" / "compare.json").read_text())
    assert got["runs"] == {"a": ["student", "student-seed1"], "b": ["b"]}  # every run of the row, at once
    d = got["paired_delta_runs_a_minus_b"]["driving_score"]
    assert d["runs"] == [2, 1] and abs(d["mean"]) < 1e-9
    # the same two runs given as evaluation folders give the same comparison
    r = _run(_write(tmp_path / "s0", [0.9] * 20), b, "--a-runs", _write(tmp_path / "s1", [0.1] * 20),
             "--out", tmp_path / "dirs")
    dirs = json.loads((tmp_path / "dirs" / "compare.json").read_text())["paired_delta_runs_a_minus_b"]
    assert dirs == got["paired_delta_runs_a_minus_b"]
    # a row it does not hold, or a folder without episodes.jsonl: one line naming what is there, non-zero exit
    r = _run(f"{results}::nobody", b, "--out", tmp_path / "bad")
    assert r.returncode != 0 and "no row 'nobody'" in r.stderr and "teacher, student" in r.stderr
    assert "Traceback" not in r.stderr
    r = _run(f"{tmp_path / 'b'}::student", b, "--out", tmp_path / "bad")
    assert r.returncode != 0 and "no episodes.jsonl" in r.stderr and "Traceback" not in r.stderr
