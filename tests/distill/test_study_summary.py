"""The study's statistics: bootstrap intervals of the mean and paired per-episode deltas (distill/study_summary.py)."""
import numpy as np

from distill.metrics import EpisodeScore
from distill.study_summary import bootstrap_ci, build_summary, paired_delta, paired_delta_runs, results_markdown


def _ep(i, rc, outcome="timeout", scenario="highway"):
    return EpisodeScore(f"ep{i}", scenario, i, outcome, rc, ["collision_vehicle"] if outcome == "collision" else [])


def test_bootstrap_interval_contains_the_mean_narrows_with_more_episodes_and_is_seeded():
    rng = np.random.default_rng(1)
    small, big = rng.uniform(0, 1, 10), rng.uniform(0, 1, 400)
    lo_s, hi_s = bootstrap_ci(small)
    lo_b, hi_b = bootstrap_ci(big)
    assert lo_s < small.mean() < hi_s and lo_b < big.mean() < hi_b
    assert (hi_b - lo_b) < (hi_s - lo_s) / 3  # width ~ 1/sqrt(n): 40x the episodes, about 6x narrower
    assert bootstrap_ci(small) == (lo_s, hi_s)  # seeded
    assert bootstrap_ci(small, seed=7) != (lo_s, hi_s)
    assert bootstrap_ci([0.4] * 8) == (0.4, 0.4)
    # about 95% coverage of a known mean (uniform(0, 1): 0.5) over repeated samples of 30
    hits = sum(lo <= 0.5 <= hi for lo, hi in (bootstrap_ci(rng.uniform(0, 1, 30), resamples=2000)
                                             for _ in range(200)))
    assert 170 <= hits <= 200


def test_paired_delta_matches_episodes_by_id_and_says_which_way():
    a = [_ep(i, 0.8 + 0.01 * i) for i in range(20)]
    b = [_ep(i, 0.5 + 0.01 * i) for i in reversed(range(20))]  # order must not matter
    d = paired_delta(a, b)
    assert d["episodes"] == 20 and abs(d["mean"] - 0.3) < 1e-9 and d["verdict"] == "holds"
    assert d["ci95"][0] <= 0.3 <= d["ci95"][1]
    assert paired_delta(b, a)["verdict"] == "reversed"
    noisy = [_ep(i, 0.5 + (0.3 if i % 2 else -0.3)) for i in range(20)]
    flat = [_ep(i, 0.5) for i in range(20)]
    assert paired_delta(noisy, flat)["verdict"] == "inside noise"
    # unpaired episodes are left out, not matched by position
    assert paired_delta(a, b[:5])["episodes"] == 5


def test_a_difference_below_the_tables_precision_is_no_finding():
    # two policies that drive the same episodes a few millimetres apart: every per-episode difference has the same
    # sign, so the bootstrap interval excludes zero, yet no table (one decimal of a per cent) can show it
    a = [_ep(i, 0.4 + 0.01 * i) for i in range(10)]
    b = [_ep(i, 0.4 + 0.01 * i + 2.5e-6) for i in range(10)]
    d = paired_delta(a, b)
    assert d["ci95"][1] < 0 and d["verdict"] == "inside noise"
    assert paired_delta_runs([a], [b])["verdict"] == "inside noise"
    # a tenth of a point is shown, and called
    c = [_ep(i, 0.4 + 0.01 * i + 0.001) for i in range(10)]
    assert paired_delta(c, a)["verdict"] == "holds" and paired_delta(a, c)["verdict"] == "reversed"


def test_summary_rows_counts_and_table():
    da = [_ep(i, 0.9) for i in range(6)]
    bc = [_ep(i, 0.3, "collision" if i < 2 else "off_road") for i in range(6)]
    tr = [_ep(i, 1.0, "success") for i in range(6)]
    s = build_summary([("teacher+rule", "Teacher + Rule", True, tr), ("driveadapter", "DriveAdapter", False, da),
                       ("bc_student", "BC student", False, bc)], {"experiment": "t"})
    assert s["agents"]["bc_student"]["collisions"] == 2 and s["agents"]["bc_student"]["off_road"] == 4
    assert s["agents"]["teacher+rule"]["successes"] == 6
    assert abs(s["driveadapter_vs_teacher_rule_ds"] - 0.9) < 1e-9
    assert set(s["paired_deltas_vs_driveadapter"]) == {"bc_student"}
    md = results_markdown(s)
    assert "| BC student | no | 6 |" in md and "holds" in md and "90%" in md
    # the sampler comparison: the same recipe on uniform batches is paired with DriveAdapter too, no teacher row
    uni = [_ep(i, 0.9 if i % 2 else 0.85) for i in range(6)]
    s2 = build_summary([("driveadapter", "DriveAdapter", False, da),
                        ("driveadapter_uniform", "DriveAdapter, uniform batches", False, uni)], {"experiment": "s"})
    assert set(s2["paired_deltas_vs_driveadapter"]) == {"driveadapter_uniform"}
    assert s2["driveadapter_vs_teacher_rule_ds"] is None and "uniform batches" in results_markdown(s2)
    # a variant of the recipe is not one the paper ranks: its verdict says which way it drives
    worse = [_ep(i, 0.8) for i in range(6)]
    s3 = build_summary([("driveadapter", "DriveAdapter", False, da),
                        ("driveadapter_no_prev_action", "DriveAdapter, no previous-action input", False, worse)], {})
    assert s3["paired_deltas_vs_driveadapter"]["driveadapter_no_prev_action"]["driving_score"]["verdict"] == "holds"
    assert "| holds: the variant drives worse |" in results_markdown(s3)


def test_readme_section_states_goals_from_the_numbers():
    from distill.study_summary import readme_section

    t = [_ep(i, 0.5) for i in range(6)]
    tr = [_ep(i, 0.95, "success") for i in range(6)]
    da = [_ep(i, 0.9) for i in range(6)]
    s = build_summary([("teacher", "Teacher", False, t), ("teacher+rule", "Teacher + Rule", True, tr),
                       ("driveadapter", "DriveAdapter", False, da)],
                      {"git_sha": "abc", "wall_time_s": 600, "stage_seconds": {"train": 600}, "machine": {"cpus": 2}})
    text = readme_section(s, "drivekit study")
    assert "Teacher: DS 50.0" in text and "goal >= 80.0: not met." in text
    assert "Teacher + Rule: DS 95.0" in text and "goal >= 90.0: met." in text
    assert "reaches 95% of teacher + rule" in text and "(goal >= 90%): met." in text
    assert "`abc`" in text and "10 minutes" in text
    assert "![driving score per agent](results/study/ds.png)" in text
    assert "(results/study-levers/ds.png)" in readme_section(s, "drivekit study", "results/study-levers")
    assert "first, and its student" not in text  # no shared student: nothing said about one
    assert s["episodes_per_scenario"] == {"highway": 6} and "(6 seeds of each of the 1 scenario)" in text
    s["train"] = {"max_steps": 240, "batch_size": 8,
                  "shared_student": {"agent": "teacher", "max_steps": 1000, "sharing": ["driveadapter"]}}
    text = readme_section(s, "drivekit study")
    assert ("Each student trained 240 steps of batch 8; Teacher trained 1000 steps first, and its student, frozen, is "
            "the student of DriveAdapter (only their adapters and heads trained)") in text
    assert "moving average" not in text and "checkpoints with the highest" not in text
    s["train"] = {"max_steps": 240, "batch_size": 8, "ema_decay": 0.98,
                  "choose": {"checkpoints": 3, "episodes": 18, "split": "val",
                             "chosen_step": {"driveadapter": 160, "bc_student": 240, "wo_mask": 160}}}
    text = readme_section(s, "drivekit study")
    assert ("Each student trained 240 steps of batch 8; every checkpoint holds a moving average of the weights "
            "(decay 0.98); each row drives the one of its 3 evenly spaced checkpoints with the highest mean DS over "
            "18 episodes of the val split (steps chosen: 160, 240).") in text
    assert "DAgger round" not in text
    s["teacher_choose"] = {"episodes": 18, "split": "val", "round": 4,
                           "rounds": {str(r): {"mean": m} for r, m in enumerate((0.3, 0.5, 0.6, 0.7, 0.8, 0.75))}}
    assert ("The teacher of every row is its DAgger round 4, the best of its rounds driving alone over 18 episodes of "
            "the val split (DS by round: 0: 30.0, 1: 50.0, 2: 60.0, 3: 70.0, 4: 80.0, 5: 75.0).") in readme_section(
                s, "drivekit study")


def test_student_dagger_rounds_are_paired_with_the_round_before_and_shared_of_teacher_rule():
    from distill.study_summary import findings, readme_section

    tr = [_ep(i, 1.0, "success") for i in range(8)]
    da = [_ep(i, 0.5) for i in range(8)]
    r1 = [_ep(i, 0.7) for i in range(8)]  # better than DriveAdapter in every episode
    r2 = [_ep(i, 0.7 + (0.2 if i % 2 else -0.2)) for i in range(8)]  # level with round 1 on average
    s = build_summary([("teacher+rule", "Teacher + Rule", True, tr), ("driveadapter", "DriveAdapter", False, da),
                       ("driveadapter+sdagger1", "DA + sd1", False, r1), ("driveadapter+sdagger2", "DA + sd2", False, r2),
                       ("driveadapter+sdagger2+rule", "DA + sd2 + Rule", True, r2)],
                      {"student_dagger_config": {"agents": ["driveadapter"], "rounds": 2, "episodes": 36,
                                                 "teacher_prob": 0.3}})
    sd = s["student_dagger"]
    assert set(sd) == {"driveadapter+sdagger1", "driveadapter+sdagger2"}  # the +rule row is not a round
    assert sd["driveadapter+sdagger1"]["before"] == "driveadapter"
    assert sd["driveadapter+sdagger2"]["before"] == "driveadapter+sdagger1"
    d1, d2 = (sd[k]["paired_delta"]["driving_score"] for k in ("driveadapter+sdagger1", "driveadapter+sdagger2"))
    assert abs(d1["mean"] - 0.2) < 1e-9 and d1["verdict"] == "holds" and d2["verdict"] == "inside noise"
    assert abs(sd["driveadapter+sdagger1"]["share_of_teacher_rule_ds"] - 0.7) < 1e-9
    # the rounds stay out of the paper's orderings
    assert not set(s["paired_deltas_vs_driveadapter"]) & set(sd)
    md = results_markdown(s)
    assert "| DA + sd1 | DriveAdapter | 8 | 20.0 [20.0, 20.0] | better | 70% |" in md
    assert "| DA + sd2 | DA + sd1 | 8 |" in md and "inside noise: no difference found" in md
    f = findings(s)
    assert any(x.startswith("DA + sd1 against DriveAdapter: delta DS 20.0") and "(goal >= 90%: not met)" in x
               for x in f)
    assert "student DAgger for driveadapter: 2 round(s) of 36 train episodes each" in readme_section(s, "x")


def test_several_training_runs_per_arm_count_the_spread_between_runs():
    rng = np.random.default_rng(3)
    a = [_ep(i, float(x)) for i, x in enumerate(rng.uniform(0.4, 1.0, 30))]
    b = [_ep(i, float(x)) for i, x in enumerate(rng.uniform(0.2, 0.8, 30))]
    # one run per arm: exactly the per-episode paired bootstrap
    one, plain = paired_delta_runs([a], [b]), paired_delta(a, b)
    assert one["episodes"] == plain["episodes"] == 30 and one["runs"] == [1, 1]
    np.testing.assert_allclose([one["mean"], *one["ci95"]], [plain["mean"], *plain["ci95"]], atol=1e-12)
    # two trainings of A that disagree (every episode 0.9, every episode 0.1) against two that agree (0.5):
    # pooled per episode the difference is 0 with no spread; across runs it may be -0.4 ... +0.4
    hi, lo, mid = ([_ep(i, v) for i in range(30)] for v in (0.9, 0.1, 0.5))
    d = paired_delta_runs([hi, lo], [mid, mid])
    assert abs(d["mean"]) < 1e-12 and d["verdict"] == "inside noise"
    assert d["ci95"][0] <= -0.39 and d["ci95"][1] >= 0.39, d["ci95"]
    np.testing.assert_allclose(d["per_run_means"], [[0.9, 0.1], [0.5, 0.5]])
    # runs that agree and differ from B: the verdict holds; episodes are those every run drove
    d = paired_delta_runs([hi, hi[:20]], [mid, mid])
    assert d["episodes"] == 20 and d["verdict"] == "holds" and abs(d["mean"] - 0.4) < 1e-12


def test_a_row_of_several_trainings_pools_them_and_its_interval_counts_their_spread():
    from distill.study_summary import findings, readme_section, row_summary

    rng = np.random.default_rng(5)
    noise = rng.uniform(-0.05, 0.05, 30)
    good, bad = ([_ep(i, float(v + x), "success" if v > 0.5 else "timeout") for i, x in enumerate(noise)]
                 for v in (0.85, 0.25))
    mid = [_ep(i, 0.5 + float(x)) for i, x in enumerate(noise)]
    tr = [_ep(i, 1.0, "success") for i in range(30)]
    # one run: the plain summary, with its run count
    one = row_summary(good)
    assert one["runs"] == 1 and one["driving_score"] == row_summary([good])["driving_score"]
    # two trainings that disagree: the mean pools both, the interval spans the runs' spread, the counts cover both
    two = row_summary([good, bad])
    ds = two["driving_score"]
    assert two["runs"] == 2 and two["episodes"] == 30 and abs(ds["mean"] - (0.55 + noise.mean())) < 1e-9
    assert ds["ci95"][0] < 0.35 and ds["ci95"][1] > 0.75, ds  # one run's own interval is about +-0.02
    assert two["successes"] == 30 and two["timeouts"] == 30
    np.testing.assert_allclose([r["driving_score"] for r in two["per_run"]], [0.85 + noise.mean(), 0.25 + noise.mean()])
    # the summary: rows of runs, deltas over runs against DriveAdapter, the table and the findings say so
    s = build_summary([("teacher+rule", "Teacher + Rule", True, tr), ("driveadapter", "DriveAdapter", False, [good, bad]),
                       ("bc_student", "BC student", False, [mid, mid])],
                      {"experiment": "t", "train": {"seeds": 2, "max_steps": 3, "batch_size": 4}})
    assert s["agents"]["teacher+rule"]["runs"] == 1 and s["agents"]["driveadapter"]["runs"] == 2
    d = s["paired_deltas_vs_driveadapter"]["bc_student"]["driving_score"]
    assert d["runs"] == [2, 2] and abs(d["mean"] - 0.05) < 1e-9 and d["verdict"] == "inside noise"
    assert abs(s["driveadapter_vs_teacher_rule_ds"] - (0.55 + noise.mean())) < 1e-9
    md = results_markdown(s)
    assert "| DriveAdapter | no | 2 x 30 |" in md and "| Teacher + Rule | yes | 30 |" in md
    assert "30 (2 vs 2 runs)" in md and "R trainings (seeds)" in md
    assert any("30 paired episodes and 2 vs 2 trainings" in f for f in findings(s))
    assert "every student row is 2 trainings (seeds 0-1)" in readme_section(s, "drivekit study")


def test_named_pairs_are_a_minus_b_per_episode_in_the_table_and_findings():
    from distill.study_summary import findings

    sft = [_ep(i, 0.5) for i in range(8)]
    late = [_ep(i, 0.8) for i in range(8)]  # above the student + frozen teacher in every episode
    level = [_ep(i, 0.5 + (0.2 if i % 2 else -0.2)) for i in range(8)]  # level with it on average
    s = build_summary([("student_frozen_teacher", "SFT", False, sft), ("adapters_late_identity", "late id", False, late),
                       ("adapters_late", "late", False, level)],
                      {}, pairs=[["adapters_late_identity", "student_frozen_teacher"], ["adapters_late", "student_frozen_teacher"],
                                 ["student_frozen_teacher", "adapters_late_identity"], ["adapters_late", "not_run"]])
    pd = s["paired_deltas"]
    assert [(d["a"], d["b"]) for d in pd] == [("adapters_late_identity", "student_frozen_teacher"),
                                             ("adapters_late", "student_frozen_teacher"),
                                             ("student_frozen_teacher", "adapters_late_identity")]  # not_run left out
    assert abs(pd[0]["driving_score"]["mean"] - 0.3) < 1e-9 and pd[0]["driving_score"]["verdict"] == "holds"
    assert pd[1]["driving_score"]["verdict"] == "inside noise" and pd[2]["driving_score"]["verdict"] == "reversed"
    md = results_markdown(s)
    assert "| late id | SFT | 8 | 30.0 [30.0, 30.0] |" in md and "| late id higher |" in md
    assert "| SFT | late id | 8 | -30.0 [-30.0, -30.0] |" in md
    assert any(x.startswith("late against SFT: delta DS 0.0") and x.endswith("inside noise: no difference found.")
               for x in findings(s))
    # no pairs asked: no table
    assert "Other paired comparisons" not in results_markdown(build_summary([("adapters_late", "late", False, level)], {}))
