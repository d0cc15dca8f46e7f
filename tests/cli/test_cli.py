"""The CLI for scripts: every reporting command's --json parses, episodes --format csv, nothing is cut off in a
pipe at 60 columns, --version, exit codes (ours distinct from click's usage error 2), -v shows the library's log."""
from __future__ import annotations

import csv
import io
import json
import os
import re
import shlex
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from cli.main import app
from schemas.errors import EXIT_CODES, DatasetNotFoundError, NotFoundError

from helpers import ROOT

runner = CliRunner()


def run(*args, code=0) -> str:
    res = runner.invoke(app, [str(a) for a in args])
    assert "Traceback" not in res.output, res.output
    assert res.exit_code == code, (args, res.exit_code, res.output)
    return res.stdout


def run_json(*args, code=0):
    return json.loads(run(*args, "--json", code=code))


def shell(cmd: str, columns: int = 60) -> subprocess.CompletedProcess:
    env = {**os.environ, "COLUMNS": str(columns), "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg"}
    return subprocess.run(["bash", "-o", "pipefail", "-c", cmd], capture_output=True, text=True, cwd=ROOT, env=env,
                          timeout=300)


DRIVEKIT = f"{shlex.quote(sys.executable)} -m cli.main"


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    """A real (tiny) collected dataset: episode ids as long as real ones (smoke-train-highway-s0)."""
    root = tmp_path_factory.mktemp("cli") / "expert"
    summary = run_json("collect", "--out", root, "--benchmark", "smoke", "--episodes", 2, "--max-steps", 6,
                       "--no-sensors", "--store-every", 2, "--quiet")
    assert summary["done"] == 2 and summary["failed"] == 0 and summary["frames"] > 0
    assert len(summary["episodes"]) == 2 and summary["episodes"][0]["episode_id"].startswith("smoke-train-")
    return root


def test_info_episodes_json_and_csv(ds):
    info = run_json("info", ds)
    assert info["episodes"] == 2 and info["format"] == "zarr" and info["frames"] > 0
    eps = run_json("episodes", ds)
    ids = [e["episode_id"] for e in eps["episodes"]]
    assert eps["count"] == 2 and len(ids) == 2 and all(i.startswith("smoke-train-") for i in ids)
    assert sum(e["num_frames"] for e in eps["episodes"]) == info["frames"]
    rows = list(csv.DictReader(io.StringIO(run("episodes", ds, "--format", "csv"))))
    assert [r["episode_id"] for r in rows] == ids and {"outcome", "shard", "num_frames"} <= set(rows[0])
    where = run_json("episodes", ds, "--where", f"episode_id == '{ids[0]}'")
    assert [e["episode_id"] for e in where["episodes"]] == ids[:1]
    run("episodes", ds, "--format", "xml", code=2)


def test_validate_index_repair_convert_json(ds, tmp_path):
    v = run_json("validate", ds)
    assert v["ok"] is True and v["problems"] == [] and v["episodes"] == 2
    idx = run_json("index", ds)
    assert idx["rebuilt"] is False and idx["episodes"] == 2 and idx["frames"] == v["frames"]
    assert run_json("index", ds, "--rebuild")["frames"] == v["frames"]
    rep = run_json("repair", ds)
    assert rep["salvaged"] == [] and rep["quarantined"] == [] and rep["salvaged_episodes"] == 0
    conv = run_json("convert", ds, tmp_path / "m", "--to", "mcap", "--check")
    assert conv["episodes"] == 2 and conv["frames"] == v["frames"] and conv["checked"] is True


def test_validate_json_lists_each_problem_and_repair_json_what_it_did(tmp_path):
    root = tmp_path / "ds"
    run("synth", root, "-n", 2, "-f", 3, "--cameras", 0, "--lidar-points", 8)
    shard = next((root / "shards").iterdir())
    (shard / "zarr.json").write_text("{broken")
    v = run_json("validate", root, code=1)
    assert v["ok"] is False and v["problems"], v
    first = v["problems"][0]
    assert set(first) == {"code", "file", "message"}
    assert first["code"] == "shard_unreadable" and first["file"] == f"shards/{shard.name}"
    assert any(p["code"] == "counts_mismatch" and p["file"] == "dataset.json" for p in v["problems"])
    rep = run_json("repair", root)
    assert rep["quarantined"] == [shard.name] and shard.name in rep["quarantine_reasons"]
    assert run_json("validate", root)["warnings"][0]["code"] == "quarantined"


def test_eval_json_is_the_summary(tmp_path):
    out = run_json("eval", "--agent", "expert", "--benchmark", "smoke", "--episodes", 1, "--max-steps", 5,
                   "--out", tmp_path, "--quiet")
    (agent,) = out["agents"]
    assert agent["agent"] == "expert" and agent["summary"]["episodes"] == 1
    written = json.loads((tmp_path / "expert" / "summary.json").read_text())
    assert agent["summary"] == written["summary"]  # the same summary dict the eval writes


def test_pipes_never_truncate(ds):
    ids = [e["episode_id"] for e in run_json("episodes", ds)["episodes"]]
    shards = {e["shard"] for e in run_json("episodes", ds)["episodes"]}
    r = shell(f"{DRIVEKIT} episodes {shlex.quote(str(ds))} | cat")
    assert r.returncode == 0, r.stderr
    assert "…" not in r.stdout
    for i in ids + sorted(shards):
        assert i in r.stdout, (i, r.stdout)
    r = shell(f"{DRIVEKIT} info {shlex.quote(str(ds))} | cat")
    assert r.returncode == 0, r.stderr
    names = [f["name"] for f in run_json("info", ds)["fields"]]
    assert "…" not in r.stdout and all(re.search(rf"\b{re.escape(n)}\b", r.stdout) for n in names), r.stdout
    assert str(ds) in r.stdout
    # a root longer than the tables are wide is printed whole, on one line (a table title would wrap it)
    deep = ds.parent / ("a-folder-with-a-long-name-" * 4) / "expert"
    deep.parent.mkdir(exist_ok=True)
    if not deep.exists():
        deep.symlink_to(ds, target_is_directory=True)
    r = shell(f"{DRIVEKIT} info {shlex.quote(str(deep))} | cat")
    assert r.returncode == 0 and len(str(deep)) > 100 and str(deep) in r.stdout, r.stdout


def test_version_and_exit_codes(tmp_path):
    from importlib.metadata import version

    r = shell(f"{DRIVEKIT} --version")
    assert r.returncode == 0 and r.stdout.startswith(f"drivekit {version('drivekit')} (frame schema v")
    # click's usage error keeps 2; ours have their own numbers
    assert shell(f"{DRIVEKIT} info --no-such-option x").returncode == 2
    assert shell(f"{DRIVEKIT} no-such-command").returncode == 2
    missing = shell(f"{DRIVEKIT} info {shlex.quote(str(tmp_path / 'nope'))}")
    assert missing.returncode == NotFoundError.exit_code == DatasetNotFoundError.exit_code == 7
    assert missing.stderr.strip().startswith("error: no dataset at") and "Traceback" not in missing.stderr
    codes = [c for c in EXIT_CODES]
    assert len(set(codes)) == len(codes) and 2 in codes and 7 in codes
    help_text = run("--help")
    for code in EXIT_CODES:
        assert re.search(rf"\b{code} ", help_text), (code, help_text)


def test_exit_code_table_in_readme_matches():
    readme = (ROOT / "README.md").read_text()
    table = readme.split("| code | meaning |", 1)[1].split("\n\n", 1)[0]  # the exit-code table only
    rows = dict(re.findall(r"^\| `?(\d+)`? \| (.+?) \|$", table, flags=re.M))
    assert {int(k) for k in rows} == set(EXIT_CODES), rows
    for code, what in EXIT_CODES.items():
        assert rows[str(code)] == what


def test_verbose_shows_the_librarys_log_quiet_hides_it(ds):
    r = shell(f"{DRIVEKIT} -v validate {shlex.quote(str(ds))}")
    assert r.returncode == 0 and "validating shards/" in r.stderr, r.stderr
    r = shell(f"{DRIVEKIT} validate {shlex.quote(str(ds))}")
    assert r.returncode == 0 and "validating shards/" not in r.stderr
    r = shell(f"{DRIVEKIT} -q validate {shlex.quote(str(ds))}")
    assert r.returncode == 0 and r.stderr == ""


def test_shell_completion_is_on():
    assert "--install-completion" in run("--help")
    # typer finds the user's shell among the process's ancestors (shellingham); under a detached runner there may
    # be none, so the shell is named, through typer's own switch for that
    r = shell(f"_TYPER_COMPLETE_TEST_DISABLE_SHELL_DETECTION=1 {DRIVEKIT} --show-completion bash", columns=200)
    # typer names the completion after the program; here it is `python -m cli.main`
    assert r.returncode == 0 and "complete" in r.stdout, r.stdout + r.stderr
