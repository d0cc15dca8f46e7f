"""Compare two closed-loop evaluations of agents that drove the same episodes, paired per episode.

    python scripts/compare_eval.py A_DIR B_DIR --names "A name" "B name" --out results/NAME
    python scripts/compare_eval.py A_DIR B_DIR --a-runs A2_DIR A3_DIR --b-runs B2_DIR --out results/NAME

A_DIR / B_DIR: folders holding the episodes/*.json of one agent (a study's `eval/<row>`, or the
`<agent>-rule|norule` folder `drivekit eval --out` writes). Both agents are summarised over the episodes both
drove (matched by episode id; the others are left out and counted). Writes compare.json (both agents' means with
95% bootstrap intervals, and the paired delta A - B) and compare.md, with the same bootstrap as the study
(distill/study_summary.py).

A_DIR / B_DIR may also be `RESULTS::ROW`: row ROW of a study's results folder (the episodes.jsonl that
`drivekit study` writes beside summary.json), every training run of the row at once, e.g.
`results/study::driveadapter`; so studies of other sessions pair per episode without their evaluation folders.

`--a-runs` / `--b-runs`: more training runs of the same recipe (other seeds), evaluated on the same episodes. Then
the comparison also gives each run's mean and the delta of the arms' means over all their runs, with a two-level
bootstrap that resamples the runs as well as the episodes (`paired_delta_runs`), over the episodes every run
drove: the spread between trainings counts, which one run per arm cannot show. `--paired-runs`: A's k-th run and
B's k-th run are one training each way (the same weights averaged or not, the same run with and without the
rule): each resample draws the same runs for both arms, so the interval keeps the pairing (narrower where the
runs differ a lot and their pairs move together).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from distill.study_summary import (EPISODES_FILE, METRICS, _pct, agent_summary, load_episode_scores,  # noqa: E402
                                   load_row_runs, paired_delta, paired_delta_runs, row_names, seed_suffix)


def delta_table(deltas: dict, names: list[str]) -> list[str]:
    """One markdown row per metric: the delta A - B, its interval, and which arm it favours."""
    lines = ["| metric | episodes | delta [95% CI] | verdict |", "|---|---|---|---|"]
    for m, short in METRICS:
        d = deltas[m]
        verdict = {"holds": f"{names[0]} higher", "reversed": f"{names[1]} higher"}.get(d["verdict"], "inside noise")
        lines.append(f"| {short} | {d['episodes']} | {_pct(d['mean'])} [{_pct(d['ci95'][0])}, {_pct(d['ci95'][1])}] "
                     f"| {verdict} |")
    return lines


def load_arm(refs: list[str]) -> tuple[list[list], list[str]]:
    """Each reference's runs (an evaluation folder: one; `RESULTS::ROW`: every run of the row) and their labels."""
    runs, labels = [], []
    for ref in refs:
        if "::" in ref:
            folder, row = ref.rsplit("::", 1)
            try:
                found = load_row_runs(folder, row)
            except FileNotFoundError:
                sys.exit(f"{folder}: no {EPISODES_FILE} (not a study's results folder, or one written before it "
                         "kept per-episode scores)")
            if not found:
                sys.exit(f"{folder}: no row {row!r} in {EPISODES_FILE} (it holds {', '.join(row_names(folder))})")
            runs += found
            labels += [row + seed_suffix(k) for k in range(len(found))]
        else:
            scores = load_episode_scores(ref)
            if not scores:
                sys.exit(f"{ref}: no episodes/*.json (not an evaluation folder)")
            runs.append(scores)
            labels.append(Path(ref).name)
    return runs, labels


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--names", nargs=2, default=None)
    ap.add_argument("--out", required=True)
    ap.add_argument("--command", default="", help="how the two evaluations were made (recorded)")
    ap.add_argument("--a-runs", nargs="+", default=[], help="more runs (seeds) of A's recipe, same episodes")
    ap.add_argument("--b-runs", nargs="+", default=[], help="more runs (seeds) of B's recipe, same episodes")
    ap.add_argument("--paired-runs", action="store_true",
                    help="A's k-th run and B's k-th run are one training each way: resample them together")
    args = ap.parse_args()
    (a_runs, a_labels), (b_runs, b_labels) = load_arm([args.a, *args.a_runs]), load_arm([args.b, *args.b_runs])
    runs, labels = [a_runs, b_runs], [a_labels, b_labels]
    if args.paired_runs and len(a_runs) != len(b_runs):
        sys.exit(f"--paired-runs needs as many runs in each arm (A {len(a_runs)}, B {len(b_runs)})")
    names = args.names or [a_labels[0], b_labels[0]]
    rows = [runs[0][0], runs[1][0]]
    # both agents are summarised over the episodes both drove, so their means are comparable
    common = {s.episode_id for s in rows[0]} & {s.episode_id for s in rows[1]}
    if not common:
        sys.exit(f"{args.a} and {args.b} share no episode id: they did not drive the same episodes")
    dropped = [len(r) - len(common) for r in rows]
    rows = [[s for s in r if s.episode_id in common] for r in rows]
    out = {"a": {"name": names[0], "dir": a_labels[0], **agent_summary(rows[0])},
           "b": {"name": names[1], "dir": b_labels[0], **agent_summary(rows[1])},
           "paired_delta_a_minus_b": {m: paired_delta(rows[0], rows[1], m) for m, _ in METRICS},
           "episodes_only_in_a_or_b_left_out": dropped, "command": args.command}
    several = len(a_runs) > 1 or len(b_runs) > 1
    if several:
        out["runs"] = {"a": a_labels, "b": b_labels}
        out["paired_delta_runs_a_minus_b"] = {m: paired_delta_runs(runs[0], runs[1], m, paired_runs=args.paired_runs)
                                              for m, _ in METRICS}
    dst = Path(args.out)
    dst.mkdir(parents=True, exist_ok=True)
    (dst / "compare.json").write_text(json.dumps(out, indent=2) + "\n")
    lines = ["| agent | episodes | DS [95% CI] | RC [95% CI] | IS [95% CI] | collisions | off-road | stuck |",
             "|---|---|---|---|---|---|---|---|"]
    for k in ("a", "b"):
        s = out[k]
        cells = [f"{_pct(s[m]['mean'])} [{_pct(s[m]['ci95'][0])}, {_pct(s[m]['ci95'][1])}]" for m, _ in METRICS]
        lines.append(f"| {s['name']} | {s['episodes']} | " + " | ".join(cells)
                     + f" | {s['collisions']} | {s['off_road']} | {s['stuck']} |")
    lines += ["", f"Paired over the episodes both drove, {names[0]} minus {names[1]}:", ""]
    lines += delta_table(out["paired_delta_a_minus_b"], names)
    if several:
        multi = out["paired_delta_runs_a_minus_b"]
        ds = multi["driving_score"]
        lines += ["", f"Every training run, DS over the {ds['episodes']} episodes all of them drove:", "",
                  "| arm | run | DS |", "|---|---|---|"]
        for k, arm in enumerate(("a", "b")):
            lines += [f"| {names[k]} | {run} | {_pct(v)} |" for run, v in zip(out["runs"][arm], ds["per_run_means"][k])]
        lines += ["", f"Mean over runs and episodes, {names[0]} minus {names[1]} ({ds['runs'][0]} against "
                  f"{ds['runs'][1]} runs; the interval resamples runs and episodes"
                  + (", each run of A with its pair in B" if args.paired_runs else "") + "):", ""]
        lines += delta_table(multi, names)
    (dst / "compare.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
