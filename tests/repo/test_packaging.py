"""drivekit works where pip puts it: build the sdist and the wheel (`python -m build`), install the wheel into a
fresh virtual environment, and from a folder outside the checkout run a tiny collect, info, validate, teacher
train, teacher collect and a 2-step `distill train driveadapter` with the installed `drivekit`.

The fresh environment gets drivekit from the wheel alone; its third-party packages (torch, zarr, ...) come from
the environment running this test through one .pth line, so the test does not download torch again. The test
checks that every drivekit package, the configs included, is imported from the fresh environment."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import time
from pathlib import Path

import pytest

from helpers import ROOT

pytestmark = pytest.mark.slow


def _env() -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "DRIVEKIT_CONFIGS", "VIRTUAL_ENV")}
    env["MPLBACKEND"] = "Agg"
    return env


def sh(args, cwd, env=None, timeout=1800) -> subprocess.CompletedProcess:
    r = subprocess.run([str(a) for a in args], cwd=cwd, env=env or _env(), capture_output=True, text=True,
                       timeout=timeout)
    assert r.returncode == 0, (args, r.stdout[-2000:], r.stderr[-3000:])
    return r


def test_wheel_installs_and_runs_outside_the_checkout(tmp_path):
    pytest.importorskip("build")
    t0 = time.perf_counter()
    dist = tmp_path / "dist"
    # sdist first, then the wheel built from the unpacked sdist (so the sdist is checked too)
    sh([sys.executable, "-m", "build", "--no-isolation", "--outdir", dist, ROOT], cwd=tmp_path)
    wheels, sdists = sorted(dist.glob("drivekit-*.whl")), sorted(dist.glob("drivekit-*.tar.gz"))
    assert len(wheels) == 1 and len(sdists) == 1, list(dist.iterdir())
    import zipfile

    names = zipfile.ZipFile(wheels[0]).namelist()
    for cfg in ("configs/benchmarks/default.yaml", "configs/scenarios/highway.yaml",
                "configs/distill/driveadapter.yaml", "configs/teacher/default.yaml", "configs/experiments/demo.yaml",
                "schemas/proto/tensor.proto"):
        assert cfg in names, cfg
    t_build = time.perf_counter() - t0

    venv = tmp_path / "venv"
    sh([sys.executable, "-m", "venv", "--without-pip", venv], cwd=tmp_path)
    py = venv / "bin" / "python"
    site = Path(sh([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], cwd=tmp_path).stdout.strip())
    (site / "pinned-stack.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    sh([sys.executable, "-m", "pip", "--python", py, "install", "-q", "--no-deps", "--no-index", wheels[0]],
       cwd=tmp_path)
    work = tmp_path / "work"
    work.mkdir()
    where = json.loads(sh([py, "-c", "import json, cli, configs, schemas, datatools, distill; "
                                     "from schemas.paths import configs_dir; "
                                     "print(json.dumps([m.__file__ for m in (cli, configs, schemas, datatools, distill)]"
                                     " + [str(configs_dir())]))"], cwd=work).stdout)
    assert all(Path(p).resolve().is_relative_to(site.resolve()) for p in where), where
    t_install = time.perf_counter() - t0 - t_build

    dk = venv / "bin" / "drivekit"
    assert sh([dk, "--version"], cwd=work).stdout.startswith("drivekit 0.1.0")
    assert "intersection-left" in sh([dk, "sim", "scenarios"], cwd=work).stdout.split()
    sh([dk, "collect", "--out", "expert", "--benchmark", "smoke", "--episodes", 1, "--max-steps", 20,
        "--no-sensors", "--quiet"], cwd=work)
    info = json.loads(sh([dk, "info", "expert", "--json"], cwd=work).stdout)
    assert info["episodes"] == 1 and info["frames"] > 0
    assert json.loads(sh([dk, "validate", "expert", "--json"], cwd=work).stdout)["ok"]
    sh([dk, "teacher", "train", "--data", "expert", "--out", "teacher", "--max-steps", 2, "--quiet"], cwd=work)
    sh([dk, "collect", "--out", "distill", "--benchmark", "smoke", "--policy", "teacher", "--episodes", 1,
        "--max-steps", 10, "--lidar-points", 256, "--quiet"], cwd=work)
    # a recipe by its bare name, found in the installed package's configs
    sh([dk, "distill", "train", "driveadapter", "--data", "distill", "--teacher", "teacher", "--out", "run",
        "--max-steps", 2, "--workers", 0, "--batch-size", 2, "--val-fraction", 0, "--quiet"], cwd=work)
    assert (work / "run" / "last.pt").stat().st_size > 1_000_000

    # DRIVEKIT_CONFIGS still replaces the shipped configs, and an explicit YAML path still works
    mine = tmp_path / "my-configs"
    shutil.copytree(site / "configs", mine)
    (mine / "scenarios" / "highway.yaml").rename(mine / "scenarios" / "my-highway.yaml")
    env = {**_env(), "DRIVEKIT_CONFIGS": str(mine)}
    listed = sh([dk, "sim", "scenarios"], cwd=work, env=env).stdout.split()
    assert "my-highway" in listed and "highway" not in listed
    recipe = tmp_path / "my-recipe.yaml"
    text = (site / "configs" / "distill" / "driveadapter.yaml").read_text()
    assert "name: driveadapter\n" in text
    recipe.write_text(text.replace("name: driveadapter\n", "name: my-recipe\n"))
    loaded = sh([py, "-c", "import sys; from distill.config import DistillConfig; "
                           "print(DistillConfig.from_yaml(sys.argv[1]).name)", recipe], cwd=work).stdout
    assert loaded.strip() == "my-recipe"
    r = subprocess.run([dk, "distill", "train", "no-such-recipe", "--data", "distill", "--teacher", "teacher.pt",
                        "--out", "run2"], cwd=work, env=_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 7 and "no distill config 'no-such-recipe'" in r.stderr and "driveadapter" in r.stderr, r.stderr
    print(f"\npackaging smoke: build {t_build:.0f} s, venv + install {t_install:.0f} s, "
          f"commands {time.perf_counter() - t0 - t_build - t_install:.0f} s")
