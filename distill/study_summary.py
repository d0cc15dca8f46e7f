"""The study's figures with their uncertainty: per-agent means with 95% bootstrap intervals over episodes, and
paired deltas of DriveAdapter against every other student row (every agent drives the same seeds, so the
difference is taken per episode before resampling).

    summary = build_summary(rows, meta)         rows: [(row name, display name, use_rule, scores)]
    write_results(summary, out_dir)             summary.json, results.md, ds.png

scores: one run's [EpisodeScore], or a list of them, one per training seed of the row (`train.seeds`), every run
driving the same episodes. Intervals are percentile bootstraps (numpy, seeded): 10,000 resamples of the episodes
with replacement; for a row of several runs each resample also draws the runs with replacement (two levels), so
the spread between trainings counts as well as the spread between episodes. A paired delta whose interval
contains 0 is inside the noise; the text generated from it says so.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from .metrics import EpisodeScore

BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0
MAIN_ROW = "driveadapter"
# student rows the paper puts below DriveAdapter (Tables 1, 4, 5)
STUDENT_ROWS = ("bc_student", "student_frozen_teacher", "wo_feature_alignment", "wo_mask", "wo_action_loss",
                "adapters_early", "adapters_late", "wo_raw_bev_feature", "unfrozen_teacher")
# rows compared with DriveAdapter that are not the paper's: the same recipe trained another way (a "holds"
# verdict there reads "DriveAdapter's way is better"; inside noise reads "no difference found")
OTHER_ROWS = ("driveadapter_uniform", "driveadapter_teacher_target", "driveadapter_no_prev_action",
              "adapters_late_identity")
# NAME+sdaggerK: agent NAME trained again after K rounds of student DAgger (distill/pipeline.py)
SDAGGER_ROW = re.compile(r"^(?P<base>[a-z0-9_]+)\+sdagger(?P<round>[0-9]+)$")
METRICS = (("driving_score", "DS"), ("route_completion", "RC"), ("infraction_score", "IS"))


def bootstrap_ci(values, *, resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED,
                 level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of `values` (one value per episode): `bootstrap_ci_runs` of one
    run."""
    return bootstrap_ci_runs(np.asarray(values, dtype=np.float64)[None, :], resamples=resamples, seed=seed,
                             level=level)


def bootstrap_ci_runs(mat, *, resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED,
                      level: float = 0.95) -> tuple[float, float]:
    """Two-level percentile bootstrap interval of the mean of `mat` (runs x episodes, every run on the same
    episodes): each resample draws the episodes with replacement (one draw for every run) and the runs with
    replacement."""
    x = np.asarray(mat, dtype=np.float64)
    if x.size == 0:
        return (float("nan"), float("nan"))
    k, n = x.shape
    rng = np.random.default_rng(seed)
    ep = rng.integers(0, n, size=(resamples, n))
    rr = rng.integers(0, k, size=(resamples, k))
    means = x[rr[:, :, None], ep[:, None, :]].mean(axis=(1, 2))
    a = (1.0 - level) / 2.0
    return (float(np.quantile(means, a)), float(np.quantile(means, 1.0 - a)))


def _value(score: EpisodeScore, metric: str) -> float:
    return float(getattr(score, metric))


def runs_of(scores) -> list[list[EpisodeScore]]:
    """A row's scores as runs: a list of per-run lists as it is, one run's list as a list of one."""
    return [list(r) for r in scores] if scores and isinstance(scores[0], (list, tuple)) else [list(scores)]


def _common_matrix(runs: list[list[EpisodeScore]], metric: str) -> np.ndarray:
    """runs x episodes of `metric` over the episodes every run drove, in the first run's order."""
    common = set.intersection(*[{s.episode_id for s in r} for r in runs])
    ids = [s.episode_id for s in runs[0] if s.episode_id in common]
    by_id = [{s.episode_id: s for s in r} for r in runs]
    return np.array([[_value(b[i], metric) for i in ids] for b in by_id]).reshape(len(runs), len(ids))


def row_summary(scores) -> dict:
    """agent_summary of one run; for several runs (training seeds) the means over runs and the episodes every run
    drove, two-level intervals, each run's means (`per_run`), and outcome counts over every run's episodes."""
    runs = runs_of(scores)
    if len(runs) == 1:
        return {**agent_summary(runs[0]), "runs": 1}
    out: dict = {}
    for metric, _ in METRICS:
        mat = _common_matrix(runs, metric)
        lo, hi = bootstrap_ci_runs(mat)
        out[metric] = {"mean": float(mat.mean()) if mat.size else float("nan"), "ci95": [lo, hi]}
        out["episodes"] = int(mat.shape[1])  # the episodes every run drove: the same for every metric
    out["runs"] = len(runs)
    every = [s for r in runs for s in r]
    counted = agent_summary(every)
    for key in ("successes", "collisions", "off_road", "timeouts", "stuck", "rule_share", "mean_steps"):
        out[key] = counted[key]
    out["per_run"] = [{m: float(np.mean([_value(s, m) for s in r])) if r else float("nan") for m, _ in METRICS}
                      for r in runs]
    return out


def row_delta(a, b, metric: str = "driving_score") -> dict:
    """A minus B paired per episode: `paired_delta` for one run each, `paired_delta_runs` when a row has several."""
    ra, rb = runs_of(a), runs_of(b)
    if len(ra) == 1 and len(rb) == 1:
        return paired_delta(ra[0], rb[0], metric)
    return paired_delta_runs(ra, rb, metric)


def agent_summary(scores: list[EpisodeScore]) -> dict:
    n = len(scores)
    out: dict = {"episodes": n}
    for metric, _ in METRICS:
        vals = [_value(s, metric) for s in scores]
        lo, hi = bootstrap_ci(vals)
        out[metric] = {"mean": float(np.mean(vals)) if n else float("nan"), "ci95": [lo, hi]}
    outcomes = [s.outcome for s in scores]
    for outcome, key in (("success", "successes"), ("collision", "collisions"), ("off_road", "off_road"),
                         ("timeout", "timeouts"), ("stuck", "stuck")):
        out[key] = int(sum(o == outcome for o in outcomes))
    out["rule_share"] = float(np.mean([s.rule_fired_frac for s in scores])) if n else 0.0
    out["mean_steps"] = float(np.mean([s.steps for s in scores])) if n else 0.0
    return out


def paired_delta(a: list[EpisodeScore], b: list[EpisodeScore], metric: str = "driving_score") -> dict:
    """mean(a - b) over the episodes both drove (matched by episode id), with its bootstrap interval."""
    bb = {s.episode_id: s for s in b}
    common = [s for s in a if s.episode_id in bb]
    d = [_value(s, metric) - _value(bb[s.episode_id], metric) for s in common]
    lo, hi = bootstrap_ci(d)
    mean = float(np.mean(d)) if d else float("nan")
    return {"episodes": len(d), "mean": mean, "ci95": [lo, hi], "verdict": _verdict(lo, hi)}


# the tables print scores in per cent to one decimal: a whole interval within half of that (0.05 points) of zero is
# a difference no table can show (two policies driving the same episodes a millimetre apart), not a finding
MIN_EFFECT = 0.0005


def _verdict(lo: float, hi: float) -> str:
    """A delta's verdict from its 95% interval: above 0 holds, below 0 reversed, else inside the noise. An interval
    that does not reach MIN_EFFECT away from zero is inside the noise whatever its sign."""
    return "holds" if lo > MIN_EFFECT else ("reversed" if hi < -MIN_EFFECT else "inside noise")


def paired_delta_runs(runs_a: list[list[EpisodeScore]], runs_b: list[list[EpisodeScore]],
                      metric: str = "driving_score", *, resamples: int = BOOTSTRAP_RESAMPLES,
                      seed: int = BOOTSTRAP_SEED, paired_runs: bool = False) -> dict:
    """A minus B where each arm is several training runs of one recipe (seeds), each evaluated on the same episodes.

    The estimate is the mean over A's runs and the episodes minus the same for B. Its interval comes from a
    two-level percentile bootstrap: each resample draws the episodes with replacement (the same draw for both
    arms, so the difference stays paired per episode) and, independently per arm, the runs with replacement, so
    the spread between trainings counts as well as the spread between episodes. With one run per arm it is
    `paired_delta` (the same episode draws, nothing to draw among runs). Episodes: those every run drove.
    paired_runs: run i of A and run i of B are one training each way (the same weights averaged or not, say), so
    each resample draws the run indices once, for both arms; the arms must have as many runs."""
    if paired_runs and len(runs_a) != len(runs_b):
        raise ValueError(f"paired runs need as many runs in each arm (got {len(runs_a)} and {len(runs_b)})")
    # the episodes every run of both arms drove, in A's first run's order (as paired_delta)
    both = _common_matrix(runs_a + runs_b, metric)
    a, b = both[:len(runs_a)], both[len(runs_a):]
    n = both.shape[1]
    if n == 0:
        return {"episodes": 0, "runs": [len(runs_a), len(runs_b)], "mean": float("nan"),
                "ci95": [float("nan"), float("nan")], "verdict": "inside noise", "per_run_means": [[], []]}
    rng = np.random.default_rng(seed)
    ep = rng.integers(0, n, size=(resamples, n))
    ra = rng.integers(0, len(a), size=(resamples, len(a)))
    rb = ra if paired_runs else rng.integers(0, len(b), size=(resamples, len(b)))
    deltas = np.empty(resamples)
    for k in range(resamples):
        deltas[k] = a[ra[k]][:, ep[k]].mean() - b[rb[k]][:, ep[k]].mean()
    lo, hi = (float(np.quantile(deltas, 0.025)), float(np.quantile(deltas, 0.975)))
    return {"episodes": n, "runs": [len(a), len(b)], "mean": float(a.mean() - b.mean()), "ci95": [lo, hi],
            "verdict": _verdict(lo, hi), "per_run_means": [a.mean(1).tolist(), b.mean(1).tolist()],
            "paired_runs": bool(paired_runs)}


def build_summary(rows: list[tuple[str, str, bool, list]], meta: dict, pairs=()) -> dict:
    """The study's summary: every row's figures, DriveAdapter minus each student row, each student-DAgger round
    minus the row it was trained from, and A minus B for each [A, B] of `pairs` (eval.pairs) whose rows both ran."""
    agents = {}
    for key, display, rule, scores in rows:
        agents[key] = {"name": display, "rule": bool(rule), **row_summary(scores)}
    by_key = {key: scores for key, _, _, scores in rows}
    deltas = {}
    if MAIN_ROW in by_key:
        for other in STUDENT_ROWS + OTHER_ROWS:
            if other in by_key:
                deltas[other] = {m: row_delta(by_key[MAIN_ROW], by_key[other], m) for m, _ in METRICS}
    ref = agents.get("teacher+rule", {}).get("driving_score", {}).get("mean")
    main = agents.get(MAIN_ROW, {}).get("driving_score", {}).get("mean")
    ratio = (main / ref) if (ref and main is not None) else None
    # each student-DAgger round against the row it was trained from (round 1: the agent itself)
    sdagger = {}
    for key in by_key:
        m = SDAGGER_ROW.match(key)
        if not m:
            continue
        k = int(m["round"])
        before = m["base"] if k == 1 else f"{m['base']}+sdagger{k - 1}"
        if before in by_key:
            ds = agents[key]["driving_score"]["mean"]
            sdagger[key] = {"before": before, "round": k,
                            "paired_delta": {mt: row_delta(by_key[key], by_key[before], mt) for mt, _ in METRICS},
                            "share_of_teacher_rule_ds": (ds / ref) if ref else None}
    pair_deltas = [{"a": a, "b": b, **{mt: row_delta(by_key[a], by_key[b], mt) for mt, _ in METRICS}}
                   for a, b in pairs if a in by_key and b in by_key]
    # the episodes per scenario the first row drove (every row drives the same ones)
    scenarios: dict = {}
    for s in (runs_of(rows[0][3])[0] if rows else []):
        scenarios[s.scenario] = scenarios.get(s.scenario, 0) + 1
    return {**meta, "bootstrap": {"resamples": BOOTSTRAP_RESAMPLES, "seed": BOOTSTRAP_SEED, "level": 0.95},
            "episodes_per_scenario": dict(sorted(scenarios.items())),
            "agents": agents, "paired_deltas_vs_driveadapter": deltas,
            "driveadapter_vs_teacher_rule_ds": ratio, "student_dagger": sdagger, "paired_deltas": pair_deltas}


def _scenario_text(summary: dict) -> str:
    per = summary.get("episodes_per_scenario") or {}
    if not per:
        return ""
    counts = set(per.values())
    if len(counts) == 1:
        k = counts.pop()
        return f" ({k} seed{'s' if k > 1 else ''} of each of the {len(per)} scenario{'s' if len(per) > 1 else ''})"
    return f" (over {len(per)} scenarios, {min(counts)}-{max(counts)} seeds each)"


def _shared_student_text(summary: dict) -> str:
    ss = (summary.get("train") or {}).get("shared_student")
    if not ss:
        return ""

    def name(key: str) -> str:
        return summary.get("agents", {}).get(key, {}).get("name", key)

    rounds = ", as in their student-DAgger rounds" if summary.get("student_dagger_config") else ""
    return (f"; {name(ss['agent'])} trained {ss['max_steps']} steps first, and its student, frozen, is the student "
            f"of {', '.join(name(n) for n in ss.get('sharing', [])) or 'no other row'} (only their adapters and "
            f"heads trained{rounds})")


def _train_extras_text(summary: dict) -> str:
    """How the rows' weights were kept and chosen (train.optim.ema_decay, train.choose), for the README's line."""
    tr = summary.get("train") or {}
    out = ""
    pick = tr.get("choose_seed")
    if pick:
        names = summary.get("agents", {})
        each = ", ".join(f"{names.get(row, {}).get('name', row)} {c['seed']}"
                         for row, c in (pick.get("chosen") or {}).items())
        out += (f"; every student row is the best of its {tr['seeds']} trainings (seeds 0-{tr['seeds'] - 1}) by mean "
                f"DS driving alone over {pick['episodes']} episodes of the {pick['split']} split, and only that "
                f"training is evaluated" + (f" (seed chosen: {each})" if each else "")
                + ("; student-DAgger rounds start from the chosen training" if summary.get("student_dagger_config")
                   else ""))
    elif (tr.get("seeds") or 1) > 1:
        out += (f"; every student row is {tr['seeds']} trainings (seeds 0-{tr['seeds'] - 1}), each evaluated on the "
                "same episodes")
    if tr.get("ema_decay"):
        out += f"; every checkpoint holds a moving average of the weights (decay {tr['ema_decay']:g})"
    ch = tr.get("choose")
    if ch:
        steps = sorted(set((ch.get("chosen_step") or {}).values()))
        out += (f"; each row drives the one of its {ch['checkpoints']} evenly spaced checkpoints with the highest mean "
                f"DS over {ch['episodes']} episodes of the {ch['split']} split"
                + (f" (steps chosen: {', '.join(str(x) for x in steps)})" if steps else ""))
    return out


def _teacher_choose_text(summary: dict) -> str:
    """Which DAgger round is the study's teacher (teacher.choose), for the README's line."""
    tc = summary.get("teacher_choose")
    if not tc:
        return ""
    by_round = ", ".join(f"{r}: {_pct(ds['mean'])}" for r, ds in sorted(tc["rounds"].items(), key=lambda x: int(x[0])))
    text = (f" The teacher of every row is its DAgger round {tc['round']}, the best of its rounds driving alone over "
            f"{tc['episodes']} episodes of the {tc['split']} split (DS by round: {by_round}).")
    seeds = tc.get("seeds") or {}
    if len(seeds) > 1:
        each = ", ".join(f"seed {sd}: round {v['round']}, {_pct(v['driving_score']['mean'])}"
                         for sd, v in sorted(seeds.items(), key=lambda x: int(x[0])))
        text = (text[:-1] + f"; of the {len(seeds)} teachers trained (one per seed), seed {tc['seed']}'s chosen "
                f"round drove best there ({each}).")
    return text


def _pct(x: float) -> str:
    s = f"{100 * x:.1f}"
    return "0.0" if s == "-0.0" else s  # a delta that rounds to zero has no sign


def _ci(x: dict) -> str:
    """A mean with its 95% interval, in per cent: "65.2 [57.0, 73.8]"."""
    return f"{_pct(x['mean'])} [{_pct(x['ci95'][0])}, {_pct(x['ci95'][1])}]"


def results_markdown(summary: dict) -> str:
    lines = ["| method | rule | episodes | DS [95% CI] | RC [95% CI] | IS [95% CI] | success | collisions | "
             "off-road | timeouts | stuck | rule share |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for a in summary["agents"].values():
        cells = [_ci(a[m]) for m, _ in METRICS]
        lines.append(f"| {a['name']} | {'yes' if a['rule'] else 'no'} | {_episodes_cell(a)} | " + " | ".join(cells)
                     + f" | {a['successes']} | {a['collisions']} | {a['off_road']} | {a['timeouts']} | "
                     f"{a['stuck']} | {_pct(a['rule_share'])} |")
    lines += ["", "Figures in per cent, means over episodes with 95% bootstrap intervals; DS = RC x IS per episode; "
              "success / collisions / off-road / timeouts / stuck count episodes."
              + (" A row of R x N episodes is R trainings (seeds), each driving the same N episodes: its means are "
                 "over trainings and episodes, its intervals resample both, and its counts are over all R x N."
                 if any(a.get("runs", 1) > 1 for a in summary["agents"].values()) else "")
              + _chosen_training_text(summary), ""]
    deltas = summary.get("paired_deltas_vs_driveadapter") or {}
    if deltas:
        lines += ["Paired deltas, DriveAdapter minus each row, per episode (same seeds), DS:", "",
                  "| DriveAdapter vs | episodes | delta DS [95% CI] | "
                  + ("the paper's ordering" if set(deltas) & set(STUDENT_ROWS) else "verdict") + " |", "|---|---|---|---|"]
        for other, d in deltas.items():
            ds = d["driving_score"]
            lines.append(f"| {summary['agents'][other]['name']} | {_delta_episodes(ds)} | {_ci(ds)} | "
                         f"{_verdict_text(other, ds['verdict'])} |")
        lines.append("")
    r = summary.get("driveadapter_vs_teacher_rule_ds")
    if r is not None:
        lines.append(f"DriveAdapter (no rule) reaches {100 * r:.0f}% of teacher + rule's DS (goal >= 90%; "
                     "the paper: 71%).")
        lines.append("")
    sd = summary.get("student_dagger") or {}
    if sd:
        lines += ["Student DAgger (not in the paper): each round minus the row it was trained from, per episode, DS:", "",
                  "| row | minus | episodes | delta DS [95% CI] | verdict | share of teacher + rule's DS |",
                  "|---|---|---|---|---|---|"]
        for key, d in sd.items():
            ds, share = d["paired_delta"]["driving_score"], d["share_of_teacher_rule_ds"]
            lines.append(f"| {summary['agents'][key]['name']} | {summary['agents'][d['before']]['name']} | "
                         f"{_delta_episodes(ds)} | {_ci(ds)} | {SDAGGER_VERDICTS[ds['verdict']]} | {'' if share is None else f'{100 * share:.0f}%'} |")
        lines.append("")
    pd = summary.get("paired_deltas") or []
    if pd:
        lines += ["Other paired comparisons (eval.pairs), A minus B per episode:", "",
                  "| A | B | episodes | delta DS [95% CI] | delta RC | delta IS | verdict (DS) |",
                  "|---|---|---|---|---|---|---|"]
        for d in pd:
            a, b = (summary["agents"][k]["name"] for k in (d["a"], d["b"]))
            ds = d["driving_score"]
            lines.append(f"| {a} | {b} | {_delta_episodes(ds)} | " + " | ".join(_ci(d[m]) for m, _ in METRICS)
                         + f" | {_pair_verdict(ds['verdict'], a, b)} |")
        lines.append("")
    return "\n".join(lines)


def _chosen_training_text(summary: dict) -> str:
    """With train.choose_seed: that each student row is one training, chosen on another split, and which."""
    tr = summary.get("train") or {}
    pick = tr.get("choose_seed")
    if not pick or not pick.get("chosen"):
        return ""
    names = summary.get("agents", {})
    each = ", ".join(f"{names.get(row, {}).get('name', row)} {c['seed']}" for row, c in pick["chosen"].items())
    return (f" Each student row is one training: of its {tr.get('seeds')} (seeds 0-{(tr.get('seeds') or 1) - 1}), "
            f"the one with the highest mean DS driving alone over {pick['episodes']} episodes of the {pick['split']} "
            f"split (its +rule row drives it, its student-DAgger rows start from it); seeds chosen: {each}.")


def _pair_verdict(verdict: str, a: str, b: str) -> str:
    return {"holds": f"{a} higher", "reversed": f"{b} higher"}.get(verdict, "inside noise: no difference found")


def _episodes_cell(a: dict) -> str:
    return f"{a['runs']} x {a['episodes']}" if a.get("runs", 1) > 1 else str(a["episodes"])


def _delta_episodes(d: dict) -> str:
    """A delta's episodes, and its runs per arm where either arm has several."""
    runs = d.get("runs")
    return f"{d['episodes']} ({runs[0]} vs {runs[1]} runs)" if runs and max(runs) > 1 else str(d["episodes"])


# what a verdict says for a student-DAgger round against the row before it
SDAGGER_VERDICTS = {"holds": "better", "reversed": "worse", "inside noise": "inside noise: no difference found"}


# what a verdict says for a row that is the same recipe trained another way (not one the paper ranks)
OTHER_VERDICTS = {"holds": "holds: the variant drives worse", "reversed": "reversed: the variant drives better",
                  "inside noise": "inside noise: no difference found"}


def _verdict_text(row: str, verdict: str) -> str:
    return OTHER_VERDICTS.get(verdict, verdict) if row in OTHER_ROWS else verdict


def plot_ds(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    agents = list(summary["agents"].values())
    # a row driven with the rule says so once: a ROW+rule row's name already ends in "+ Rule" (row_name)
    names = [a["name"] + (" (rule)" if a["rule"] and not k.endswith("+rule") else "")
             for k, a in summary["agents"].items()]
    mean = np.array([100 * a["driving_score"]["mean"] for a in agents])
    lo = np.array([100 * a["driving_score"]["ci95"][0] for a in agents])
    hi = np.array([100 * a["driving_score"]["ci95"][1] for a in agents])
    fig, ax = plt.subplots(figsize=(max(9.0, 2.0 + 0.55 * len(agents)), 4.8), dpi=110)
    colours = ["#888888" if a["rule"] or k in ("expert", "teacher") else "#3b75af"
               for k, a in zip(summary["agents"], agents)]
    ax.bar(range(len(agents)), mean, yerr=[mean - lo, hi - mean], capsize=4, color=colours)
    ref = summary["agents"].get("teacher+rule")
    if ref:
        ax.axhline(100 * ref["driving_score"]["mean"], color="#c44e52", ls="--", lw=1.2, label="teacher + rule")
        ax.axhline(90 * ref["driving_score"]["mean"], color="#c44e52", ls=":", lw=1.0, label="90% of teacher + rule")
        ax.legend(loc="upper right", fontsize=8)
    ax.set_xticks(range(len(agents)), names, rotation=35, ha="right", fontsize=8)
    ax.set_ylabel("driving score (%)")
    ax.set_ylim(0, 105)
    n = max((a["episodes"] for a in agents), default=0)
    runs = max((a.get("runs", 1) for a in agents), default=1)
    ax.set_title(f"closed loop, {n} episodes per agent, 95% bootstrap intervals"
                 + (f"\n(student rows: {runs} trainings each, intervals over trainings and episodes)" if runs > 1 else ""),
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def seed_suffix(seed: int) -> str:
    """What a run folder, an eval folder and a row's run name add for training seed `seed` (seed 0: nothing, so a
    one-seed study's layout is what it always was)."""
    return f"-seed{seed}" if seed else ""


EPISODES_FILE = "episodes.jsonl"  # every row's per-episode scores, beside summary.json


def write_episodes(rows, out_dir: str | Path) -> str:
    """rows [(row, name, rule, [scores of each run])] -> out_dir/episodes.jsonl: one line per row, run and episode
    (the episode's EpisodeScore fields, its DS and IS, and the row, the run's index and whether the rule drove)."""
    path = Path(out_dir) / EPISODES_FILE
    with open(path, "w") as f:
        for row, _name, rule, runs in rows:
            for k, scores in enumerate(runs):
                for e in scores:
                    f.write(json.dumps({"row": row, "run": k, "rule": bool(rule), **e.to_dict()}) + "\n")
    return str(path)


def write_results(summary: dict, out_dir: str | Path, rows=None) -> dict:
    """summary.json, results.md and ds.png into out_dir; with `rows` (the summary's [(row, name, rule, [scores of
    each run])]) also episodes.jsonl, one line per row, run and episode, so that a later study can be paired with
    this one per episode (scripts/compare_eval.py `DIR::ROW`) without the evaluation folders."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {"episodes": write_episodes(rows, out)} if rows is not None else {}
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    (out / "results.md").write_text(f"# {summary.get('experiment', 'study')}: closed loop on "
                                    f"`{summary.get('benchmark', '?')}`/{summary.get('split', 'eval')}\n\n"
                                    + results_markdown(summary))
    plot_ds(summary, out / "ds.png")
    return {"summary": str(out / "summary.json"), "results": str(out / "results.md"), "plot": str(out / "ds.png"),
            **files}


def _score(d: dict) -> EpisodeScore:
    return EpisodeScore(d["episode_id"], d["scenario"], int(d["seed"]), d["outcome"], float(d["route_completion"]),
                        list(d.get("infractions", [])), float(d.get("rule_fired_frac", 0.0)), int(d.get("steps", 0)))


def load_episode_scores(eval_row_dir: str | Path) -> list[EpisodeScore]:
    """The per-episode JSON files `evaluate_policy` wrote for one agent."""
    return [_score(json.loads(p.read_text())) for p in sorted(Path(eval_row_dir, "episodes").glob("*.json"))]


def load_row_runs(results_dir: str | Path, row: str) -> list[list[EpisodeScore]]:
    """Row `row`'s per-episode scores of each training run, from a study's results folder (its episodes.jsonl);
    [] when the folder has no such row. Raises FileNotFoundError without episodes.jsonl."""
    runs: dict[int, list[EpisodeScore]] = {}
    with open(Path(results_dir) / EPISODES_FILE) as f:
        for line in f:
            d = json.loads(line)
            if d["row"] == row:
                runs.setdefault(int(d["run"]), []).append(_score(d))
    return [sorted(runs[k], key=lambda e: e.episode_id) for k in sorted(runs)]


def row_names(results_dir: str | Path) -> list[str]:
    """The rows episodes.jsonl holds, in the order the study wrote them."""
    seen: dict[str, None] = {}
    with open(Path(results_dir) / EPISODES_FILE) as f:
        for line in f:
            seen.setdefault(json.loads(line)["row"], None)
    return list(seen)


GOALS = {"teacher": 0.80, "teacher+rule": 0.90}  # the study's targets for the teacher rows (DS)
GOAL_RATIO = 0.90  # DriveAdapter without the rule, as a share of teacher + rule's DS


def findings(summary: dict) -> list[str]:
    """What does and does not reproduce, stated from the numbers (no hand-written claims)."""
    ag = summary["agents"]
    out = []
    for key, goal in GOALS.items():
        if key in ag:
            m, (lo, hi) = ag[key]["driving_score"]["mean"], ag[key]["driving_score"]["ci95"]
            out.append(f"{ag[key]['name']}: DS {_pct(m)} [{_pct(lo)}, {_pct(hi)}], goal >= {_pct(goal)}: "
                       + ("met." if m >= goal else "not met."))
    if "teacher" in ag and "teacher+rule" in ag:
        t, tr = ag["teacher"]["driving_score"]["mean"], ag["teacher+rule"]["driving_score"]["mean"]
        out.append(f"The rule on top of the teacher: DS {_pct(t)} -> {_pct(tr)} (the paper's Table 1 direction: "
                   + ("reproduces)." if tr > t else "does not reproduce)."))
    r = summary.get("driveadapter_vs_teacher_rule_ds")
    if r is not None:
        out.append(f"DriveAdapter without the rule reaches {100 * r:.0f}% of teacher + rule's DS (goal >= "
                   f"{100 * GOAL_RATIO:.0f}%): " + ("met." if r >= GOAL_RATIO else "not met."))
    for other, d in (summary.get("paired_deltas_vs_driveadapter") or {}).items():
        ds = d["driving_score"]
        out.append(f"DriveAdapter above {ag[other]['name']}: delta DS {_ci(ds)} over {_paired_text(ds)}: "
                   f"{_verdict_text(other, ds['verdict'])}.")
    for key, d in (summary.get("student_dagger") or {}).items():
        ds, share = d["paired_delta"]["driving_score"], d["share_of_teacher_rule_ds"]
        out.append(f"{ag[key]['name']} against {ag[d['before']]['name']}: delta DS {_ci(ds)} over {_paired_text(ds)}: "
                   f"{SDAGGER_VERDICTS[ds['verdict']]}"
                   + ("." if share is None else f"; {100 * share:.0f}% of teacher + rule's DS (goal >= "
                                                  f"{100 * GOAL_RATIO:.0f}%: {'met' if share >= GOAL_RATIO else 'not met'})."))
    for d in summary.get("paired_deltas") or []:
        a, b, ds = ag[d["a"]]["name"], ag[d["b"]]["name"], d["driving_score"]
        out.append(f"{a} against {b}: delta DS {_ci(ds)} over {_paired_text(ds)}: {_pair_verdict(ds['verdict'], a, b)}.")
    return out


def _paired_text(d: dict) -> str:
    runs = d.get("runs")
    if runs and max(runs) > 1:
        return f"{d['episodes']} paired episodes and {runs[0]} vs {runs[1]} trainings"
    return f"{d['episodes']} paired episodes"


def _student_dagger_text(sd: dict | None) -> str:
    if not sd:
        return ""
    return (f"; student DAgger for {', '.join(sd['agents'])}: {sd['rounds']} round(s) of {sd['episodes']} train "
            f"episodes each (the teacher + rule on {100 * sd['teacher_prob']:.0f}% of the steps), the recipe trained "
            "again from scratch after each")


def readme_section(summary: dict, command: str, results_dir: str = "results/study") -> str:
    """The README's study section, generated from summary.json (scripts/update_readme_study.py puts it in)."""
    m = summary.get("machine", {})
    st = summary.get("stage_seconds", {})
    lines = [f"Produced by `{command}` at commit `{summary.get('git_sha')}` in "
             f"{summary.get('wall_time_s', 0) / 60:.0f} minutes on {m.get('cpus')} CPUs "
             f"({m.get('processor')}, {m.get('memory_gib')} GiB): "
             + ", ".join(f"{k} {v / 60:.0f} min" for k, v in st.items()) + "."]
    if summary.get("note"):
        lines.append(summary["note"])
    lines += ["", f"Closed loop on `{summary.get('benchmark')}`/{summary.get('split')} (held-out seeds), "
              f"{summary.get('episodes_per_agent')} episodes per agent{_scenario_text(summary)}, at "
              f"most {summary.get('max_steps')} steps. Each student trained {summary.get('train', {}).get('max_steps')}"
              f" steps of batch {summary.get('train', {}).get('batch_size')}"
              + _shared_student_text(summary)
              + _train_extras_text(summary)
              + _student_dagger_text(summary.get("student_dagger_config"))
              + "." + _teacher_choose_text(summary) + f" `{results_dir}/` holds summary.json, results.md and ds.png.", "", f"![driving score per agent]({results_dir}/ds.png)", "",
              results_markdown(summary), "What does and does not reproduce (generated from summary.json):", ""]
    lines += [f"- {f}" for f in findings(summary)]
    return "\n".join(lines) + "\n"
