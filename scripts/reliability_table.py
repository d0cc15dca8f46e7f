"""The README's Reliability table, counted from tests/repo/test_faults.py's own measurements.

    python scripts/reliability_table.py            # run the fault module, print the table, update README.md
    python scripts/reliability_table.py --from F   # count an earlier run's results file instead

Each case of the module records what it saw (exit code, traceback or not, one error line or not, frames of
whole episodes lost, values made up); this script only counts those records.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
START, END = "<!-- reliability-table:start -->", "<!-- reliability-table:end -->"


def run_module(out: Path) -> int:
    env = {**os.environ, "DRIVEKIT_FAULTS_REPORT": str(out), "MPLBACKEND": "Agg",
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
    return subprocess.call([sys.executable, "-m", "pytest", str(ROOT / "tests" / "repo" / "test_faults.py"), "-q",
                            "-p", "no:cacheprovider"], env=env, cwd=ROOT)


def table(results: list[dict]) -> str:
    by = defaultdict(list)
    for r in results:
        by[r["class"]].append(r)
    rows = ["| class | cases | refused in one line or handled | tracebacks seen | frames lost (whole) | values made up |",
            "| --- | ---: | ---: | ---: | ---: | ---: |"]
    tot = [0, 0, 0, 0, 0]
    for cls in sorted(by):
        rs = by[cls]
        vals = [len(rs), sum(bool(r["one_line"]) and not r["traceback"] for r in rs),
                sum(bool(r["traceback"]) for r in rs), sum(int(r["frames_lost"]) for r in rs),
                sum(int(r["made_up"]) for r in rs)]
        tot = [a + b for a, b in zip(tot, vals)]
        rows.append(f"| {cls} | " + " | ".join(map(str, vals)) + " |")
    rows.append("| **all** | " + " | ".join(f"**{v}**" for v in tot) + " |")
    return "\n".join(rows)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--from", dest="src", help="results JSON of an earlier run")
    ap.add_argument("--no-readme", action="store_true", help="print only")
    a = ap.parse_args()
    rc = 0
    if a.src:
        path = Path(a.src)
    else:
        path = Path(tempfile.mkdtemp()) / "faults.json"
        rc = run_module(path)
    if not path.is_file():
        print(f"no results at {path} (the module did not run to its end)", file=sys.stderr)
        return 1
    text = table(json.loads(path.read_text()))
    print(text)
    if not a.no_readme:
        readme = ROOT / "README.md"
        s = readme.read_text()
        if START in s and END in s:
            head, rest = s.split(START, 1)
            readme.write_text(head + START + "\n" + text + "\n" + END + rest.split(END, 1)[1])
    return rc


if __name__ == "__main__":
    sys.exit(main())
