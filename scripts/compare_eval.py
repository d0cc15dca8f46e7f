"""Compare two closed-loop evaluations of agents that drove the same episodes, paired per episode.

    python scripts/compare_eval.py A_DIR B_DIR --names "A name" "B name" --out results/NAME
    python scripts/compare_eval.py A_DIR B_DIR --a-runs A2_DIR A3_DIR --b-runs B2_DIR --out results/NAME

A_DIR / B_DIR: folders holding the episodes/*.json of one agent (a study's `eval/<row>`, or the
`<agent>-rule|norule` folder `drivekit eval --out` writes). Both agents are summarised over the episodes both
drove (matched by episode id; the others are left out and counted). Writes compare.json (both agents' means with
95% bootstrap intervals, and the paired delta A - B) and compare.md, with the same bootstrap as the study
(distill/study_summary.py).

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

from distill.study_summary import (METRICS, _pct, agent_summary, load_episode_scores, paired_delta,  # noqa: E402
                                   paired_delta_runs)


def delta_table(deltas: dict, names: list[str]) -> list[str]:
    """One markdown row per metric: the delta A - B, its interval, and which arm it favours."""
    lines = ["| metric | episodes | delta [95% CI] | verdict |", "|---|---|---|---|"]
    for m, short in METRICS:
        d = deltas[m]
        verdict = {"holds": f"{names[0]} higher", "reversed": f"{names[1]} higher"}.get(d["verdict"], "inside noise")
        lines.append(f"| {short} | {d['episodes']} | {_pct(d['mean'])} [{_pct(d['ci95'][0])}, {_pct(d['ci95'][1])}] "
                     f"| {verdict} |")
    return lines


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
    if args.paired_runs and len(args.a_runs) != len(args.b_runs):
        sys.exit(f"--paired-runs needs as many runs in each arm (A {1 + len(args.a_runs)}, B {1 + len(args.b_runs)})")
    names = args.names or [Path(args.a).name, Path(args.b).name]
    dirs = [[args.a, *args.a_runs], [args.b, *args.b_runs]]
    runs = [[load_episode_scores(d) for d in arm] for arm in dirs]
    for d, r in zip(dirs[0] + dirs[1], runs[0] + runs[1]):
        if not r:
            sys.exit(f"{d}: no episodes/*.json (not an evaluation folder)")
    rows = [runs[0][0], runs[1][0]]
    # both agents are summarised over the episodes both drove, so their means are comparable
    common = {s.episode_id for s in rows[0]} & {s.episode_id for s in rows[1]}
    if not common:
        sys.exit(f"{args.a} and {args.b} share no episode id: they did not drive the same episodes")
    dropped = [len(r) - len(common) for r in rows]
    rows = [[s for s in r if s.episode_id in common] for r in rows]
    out = {"a": {"name": names[0], "dir": Path(args.a).name, **agent_summary(rows[0])},
           "b": {"name": names[1], "dir": Path(args.b).name, **agent_summary(rows[1])},
           "paired_delta_a_minus_b": {m: paired_delta(rows[0], rows[1], m) for m, _ in METRICS},
           "episodes_only_in_a_or_b_left_out": dropped, "command": args.command}
    several = bool(args.a_runs or args.b_runs)
    if several:
        out["runs"] = {"a": [Path(d).name for d in dirs[0]], "b": [Path(d).name for d in dirs[1]]}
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
