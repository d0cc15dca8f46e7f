"""The README's "Using it" and "For scripts" commands run verbatim, in their order.

The cheap ones run here as written (bash, from a fresh folder). The expensive ones (collecting 40 episodes,
training, DAgger, evaluation) are listed in EXPENSIVE by their first words and skipped; every command of those
blocks must be one or the other, so a new README command cannot go untested unnoticed. The dataset the cheap
commands read (`data/distill`) is made first by a small real collection with the same benchmark, so episode
ids such as `default-train-highway-s0` are the ones the README's 40-episode collection writes.

`source .venv/bin/activate` is run as written: the test's folder holds a `.venv/bin/activate` that puts a
`drivekit` running this checkout (and `python`) on PATH, as scripts/setup.sh's venv does for an installed one."""
from __future__ import annotations

import os
import re
import subprocess
import sys

from helpers import ROOT

BLOCKS = ("## Using it", "## For scripts")
CHEAP = ("source .venv/bin/activate", "drivekit info", "drivekit validate", "drivekit convert", "drivekit show",
         "drivekit video", "drivekit episodes", "drivekit --version")
EXPENSIVE = ("drivekit sim preview", "drivekit collect", "drivekit teacher train", "drivekit teacher dagger", "drivekit teacher choose",
             "drivekit featurize", "drivekit distill train", "drivekit distill eval-open", "drivekit distill eval-bev",
             "drivekit distill dagger", "drivekit distill choose",
             "drivekit eval")


def readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    cmds = []
    for heading in BLOCKS:
        section = text.split(heading, 1)[1].split("\n## ", 1)[0]
        for block in re.findall(r"```bash\n(.*?)```", section, flags=re.S):
            lines = block.strip().splitlines()
            i = 0
            while i < len(lines):  # join continued lines
                line = lines[i]
                while line.endswith("\\"):
                    i += 1
                    line = line[:-1] + lines[i]
                cmds.append(line.strip())
                i += 1
    return cmds


def test_every_readme_command_is_classified():
    cmds = readme_commands()
    assert "source .venv/bin/activate" in cmds and any(c.startswith("drivekit distill train driveadapter ")
                                                       for c in cmds)
    for c in cmds:
        assert c.startswith(CHEAP) or c.startswith(EXPENSIVE), f"README command neither cheap nor expensive: {c}"


def test_the_cheap_readme_commands_run_verbatim_in_order(tmp_path):
    bin_dir = tmp_path / ".venv" / "bin"
    bin_dir.mkdir(parents=True)
    (bin_dir / "drivekit").write_text(f'#!/bin/sh\nPYTHONPATH="{ROOT}" exec "{sys.executable}" -m cli.main "$@"\n')
    (bin_dir / "drivekit").chmod(0o755)
    (bin_dir / "python").symlink_to(sys.executable)
    (bin_dir / "activate").write_text(f'PATH="{bin_dir}:$PATH"\nexport PATH\n')
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "DRIVEKIT_CONFIGS")}
    env.update(MPLBACKEND="Agg", PATH="/usr/bin:/bin")  # no drivekit on PATH until the README activates it

    # the dataset the README's `collect --out data/distill ... --episodes 40` writes, at 2 short episodes
    prep = subprocess.run([sys.executable, "-m", "cli.main", "collect", "--out", str(tmp_path / "data" / "distill"),
                           "--benchmark", "default", "--split", "train", "--episodes", "2", "--max-steps", "12",
                           "--store-every", "1", "--no-sensors", "--quiet"], cwd=ROOT, capture_output=True,
                          text=True, timeout=900,
                          env={**env, "PYTHONPATH": str(ROOT)})
    assert prep.returncode == 0, prep.stderr[-2000:]

    assert subprocess.run(["bash", "-c", "command -v drivekit"], cwd=tmp_path, env=env).returncode != 0
    cheap = [c for c in readme_commands() if c.startswith(CHEAP)]
    assert len(cheap) >= 8, cheap
    script = "set -euo pipefail\n" + "\n".join(cheap) + "\n"
    r = subprocess.run(["bash", "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-3000:])
    assert "Traceback" not in r.stderr
    # what the commands wrote is real
    assert (tmp_path / "frame.png").stat().st_size > 10_000 and (tmp_path / "episode.mp4").stat().st_size > 1000
    assert (tmp_path / "data" / "distill-mcap" / "dataset.json").exists()
    assert (tmp_path / "episodes.csv").read_text().startswith("episode_index,episode_id,")  # format v2: the integer index first
    assert "True" in r.stdout.split()  # validate --json piped into python
