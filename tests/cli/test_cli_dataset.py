"""The dataset commands end to end: synth, info, episodes, validate, repair, convert, index, show, video;
every failure is one line and a non-zero exit, never a traceback."""
from __future__ import annotations

import json
import subprocess
import sys

import cv2
import pytest
from typer.testing import CliRunner

from cli.main import app
from helpers import ROOT
from helpers.store import MCAP_AVAILABLE

runner = CliRunner()


def run(*args, code=0):
    res = runner.invoke(app, [str(a) for a in args])
    assert "Traceback" not in res.output, res.output
    assert res.exit_code == code, (args, res.exit_code, res.output)
    return res.output


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli") / "ds"
    run("synth", root, "--episodes", 4, "--frames", 12, "--cameras", 1, "--lidar-points", 64)
    return root


def test_synth_info_episodes_index(synth_root):
    out = run("info", synth_root, "--json")
    info = json.loads(out)
    assert info["episodes"] == 4 and info["frames"] == 48 and info["format"] == "zarr"
    bev = next(f for f in info["fields"] if f["name"] == "bev.masks")
    assert bev["codec"] == "mask" and 0 < bev["bytes_per_frame"] < 15 * 192 * 192 / 100
    assert "bev.masks" in run("info", synth_root)
    out = run("episodes", synth_root, "--where", "outcome == 'collision'")
    assert "1 episode(s)" in out and "collision" in out
    assert "4 episode(s)" in run("episodes", synth_root)
    assert "48 frames" in run("index", synth_root) and "trimmed: 37 frames" in run("index", synth_root)
    assert "rebuilt" in run("index", synth_root, "--rebuild")


def test_validate_repair_show_video(synth_root, tmp_path):
    assert ": ok" in run("validate", synth_root)
    assert "nothing to repair" in run("repair", synth_root)
    png = tmp_path / "f.png"
    run("show", synth_root, "--frame", 13, "-o", png)
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 192 * 2 + 144 and img.shape[1] >= 192 * 8 and img.std() > 5
    mp4 = tmp_path / "e.mp4"
    assert "12 frames" in run("video", synth_root, "--episode", "synth-s0-00001", "-o", mp4)
    assert mp4.stat().st_size > 1000


@pytest.mark.skipif(not MCAP_AVAILABLE, reason="no MCAP module yet")
def test_convert_to_mcap_and_back(synth_root, tmp_path):
    assert "compared equal" in run("convert", synth_root, tmp_path / "m", "--to", "mcap", "--check")
    assert ": ok" in run("validate", tmp_path / "m")
    run("convert", tmp_path / "m", tmp_path / "z", "--to", "zarr", "--check")
    assert json.loads(run("info", tmp_path / "z", "--json"))["frames"] == 48


def one_line_error(out: str) -> str:
    lines = [ln for ln in out.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), out
    return lines[0]


def test_errors_are_one_line(synth_root, tmp_path):
    assert "does not exist" in one_line_error(run("info", tmp_path / "nope", code=7))
    assert "dataset.json not found" in one_line_error(run("validate", tmp_path, code=7))
    assert "out of range" in one_line_error(run("show", synth_root, "--frame", 999, code=2))
    assert "unknown column" in one_line_error(run("episodes", synth_root, "--where", "nope == 1", code=1))
    assert "not a comparison" in one_line_error(run("episodes", synth_root, "--where", "open('x')", code=1))
    assert "already holds a dataset" in one_line_error(run("convert", synth_root, synth_root, "--to", "zarr", code=1))
    bad = tmp_path / "bad"
    run("synth", bad, "-n", 1, "-f", 2, "--cameras", 0, "--lidar-points", 8)
    m = json.loads((bad / "dataset.json").read_text())
    m["version"] = 99
    (bad / "dataset.json").write_text(json.dumps(m))
    assert "manifest version 99" in one_line_error(run("info", bad, code=3))
    (bad / "dataset.json").write_text("{not json")
    assert "not valid JSON" in one_line_error(run("validate", bad, code=1))


def test_corrupt_shard_in_cli(tmp_path):
    root = tmp_path / "ds"
    run("synth", root, "-n", 2, "-f", 3, "--cameras", 0, "--lidar-points", 8)
    shard = next((root / "shards").iterdir())
    (shard / "zarr.json").write_text("{broken")
    out = run("validate", root, code=1)
    assert "problem:" in out and shard.name in out and out.strip().splitlines()[-1].endswith("frames)")
    err = one_line_error(run("show", root, "--frame", 0, code=4))
    assert shard.name in err and "cannot open zarr group" in err
    assert "salvaged 0" in run("repair", root) and (root / "shards" / ".quarantine" / shard.name).exists()


def test_console_script_prints_no_traceback(tmp_path):
    res = subprocess.run([sys.executable, "-m", "cli.main", "validate", str(tmp_path / "missing")],
                         capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert res.returncode == 7 and "Traceback" not in res.stderr
    assert res.stderr.strip().startswith("error: no dataset at")
