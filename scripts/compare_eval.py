"""Compare two closed-loop evaluations of agents that drove the same episodes, paired per episode.

    python scripts/compare_eval.py A_DIR B_DIR --names "A name" "B name" --out results/NAME

A_DIR / B_DIR: folders holding the episodes/*.json of one agent (a study's `eval/<row>`, or the
`<agent>-rule|norule` folder `drivekit eval --out` writes). Both agents are summarised over the episodes both
drove (matched by episode id; the others are left out and counted). Writes compare.json (both agents' means with
95% bootstrap intervals, and the paired delta A - B) and compare.md, with the same bootstrap as the study
(distill/study_summary.py).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from distill.study_summary import METRICS, _pct, agent_summary, load_episode_scores, paired_delta  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--names", nargs=2, default=None)
    ap.add_argument("--out", required=True)
    ap.add_argument("--command", default="", help="how the two evaluations were made (recorded)")
    args = ap.parse_args()
    names = args.names or [Path(args.a).name, Path(args.b).name]
    rows = [load_episode_scores(args.a), load_episode_scores(args.b)]
    for d, r in zip((args.a, args.b), rows):
        if not r:
            sys.exit(f"{d}: no episodes/*.json (not an evaluation folder)")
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
    lines += ["", f"Paired over the episodes both drove, {names[0]} minus {names[1]}:", "",
              "| metric | episodes | delta [95% CI] | verdict |", "|---|---|---|---|"]
    for m, short in METRICS:
        d = out["paired_delta_a_minus_b"][m]
        verdict = {"holds": f"{names[0]} higher", "reversed": f"{names[1]} higher"}.get(d["verdict"], "inside noise")
        lines.append(f"| {short} | {d['episodes']} | {_pct(d['mean'])} [{_pct(d['ci95'][0])}, {_pct(d['ci95'][1])}] "
                     f"| {verdict} |")
    (dst / "compare.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
