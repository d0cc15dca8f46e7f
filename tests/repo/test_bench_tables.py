"""The storage and collector benchmarks run end to end at toy size (`--quick`), and scripts/bench_tables.py
renders their real --json output into a README between the markers, goals judged from the figures.

The collector's smoke run is marked slow (two collections with worker processes); the storage one runs by
default, since the README's storage table comes from it."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from helpers import ROOT

sys.path.insert(0, str(ROOT / "scripts"))

import bench_tables  # noqa: E402
from schemas import FrameSchema  # noqa: E402


def _run(args, tmp_path, timeout=1200):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg"}
    r = subprocess.run([sys.executable, *args], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, (r.stdout[-3000:], r.stderr[-3000:])
    assert "Traceback" not in r.stderr
    return r.stdout


@pytest.fixture(scope="module")
def storage_json(tmp_path_factory):
    d = tmp_path_factory.mktemp("bench-storage")
    out = _run([str(ROOT / "bench" / "storage.py"), "--quick", "--scale", "2,4", "--json", str(d / "s.json")], d)
    return json.loads((d / "s.json").read_text()), out


def test_storage_quick_prints_every_row_beside_its_baseline(storage_json):
    res, out = storage_json
    for head in ("1. bytes per frame", "2a. random reads", "2b. random reads", "2c. decode floor", "2d. recipe reads",
                 "3. writer throughput", "4. scale"):
        assert head in out, head
    assert out.count("decode floor: 2 cores only decoding") == 2  # beside the hot and the cold read rows
    for cache in ("hot", "cold"):
        rates = res["reads"][cache]
        assert set(rates) == {"uniform", "uniform_batched", "uniform_loader", "uniform1", "chunk", "chunk1", "chunk16",
                              "folder", "naive"}
        assert all(v > 0 for v in rates.values())
    assert res["floor_ms"]["total"] == pytest.approx(res["floor_ms"]["inner"] + res["floor_ms"]["jpeg"])
    assert res["floor_ms"]["total"] > 0 and res["floor_ms"]["read_batch_one"] > 0
    assert 0 < res["recipe"]["fields"] < len(FrameSchema().names) and res["recipe"]["history"] > 0
    assert [r["shards"] for r in res["scale"]] == [2, 4]


def test_bench_tables_renders_the_figures_between_the_markers(storage_json, tmp_path):
    res, _ = storage_json
    (tmp_path / "s.json").write_text(json.dumps(res))
    readme = tmp_path / "README.md"
    readme.write_text("intro\n<!-- storage-table:start -->\nold figures\n<!-- storage-table:end -->\nafter\n"
                      "<!-- collect-table:start -->\nkept\n<!-- collect-table:end -->\n")
    assert bench_tables.main(["--storage", str(tmp_path / "s.json"), "--readme", str(readme)]) == 0
    text = readme.read_text()
    assert "old figures" not in text and text.startswith("intro\n") and "after\n" in text and "\nkept\n" in text
    table = text.split("<!-- storage-table:start -->")[1].split("<!-- storage-table:end -->")[0]
    u = res["reads"]["hot"]["uniform"] / res["reads"]["hot"]["folder"]
    assert f"| {u:.1f}x;" in table and bench_tables.shown_command(res["command"]) in table
    assert str(tmp_path.parent) not in table  # no path of the machine that measured it
    assert ("**not met**" in table) == any(
        v < g for v, g in ((u, 3), (res["reads"]["hot"]["chunk"] / res["reads"]["hot"]["folder"], 5),
                           (res["reads"]["cold"]["uniform"] / res["reads"]["cold"]["folder"], 3),
                           (res["reads"]["cold"]["chunk"] / res["reads"]["cold"]["folder"], 5),
                           (res["reads"]["hot"]["uniform"] / res["reads"]["hot"]["naive"], 20),
                           (res["reads"]["cold"]["uniform"] / res["reads"]["cold"]["naive"], 20),
                           *((res["reads"][c][k] / res["reads"][c][b], g) for k in ("uniform_batched", "uniform_loader")
                             for c in ("hot", "cold") for b, g in (("folder", 3), ("naive", 20))),
                           (res["writer_fps"]["DatasetWriter zarr v2"] / 20, 3),
                           *((res["bytes_per_frame"][g]["folder"] / res["bytes_per_frame"][g]["zarr"], x)
                             for g, x in (("bev.masks", 200), ("teacher features", 2), ("total (all files)", 10)))))
    assert "| 4 |" in table  # the scale rows


def test_bench_tables_refuses_a_readme_without_markers_and_a_foreign_json(storage_json, tmp_path):
    res, _ = storage_json
    (tmp_path / "s.json").write_text(json.dumps(res))
    (tmp_path / "README.md").write_text("no markers here\n")
    with pytest.raises(SystemExit, match="storage-table:start"):
        bench_tables.main(["--storage", str(tmp_path / "s.json"), "--readme", str(tmp_path / "README.md")])
    assert (tmp_path / "README.md").read_text() == "no markers here\n"
    (tmp_path / "x.json").write_text(json.dumps({"something": "else"}))
    assert bench_tables.main(["--storage", str(tmp_path / "x.json"), "--no-readme"]) == 2


def test_the_real_readme_holds_each_marker_pair_once():
    text = (ROOT / "README.md").read_text()
    for start, end in bench_tables.MARKERS.values():
        assert text.count(start) == 1 and text.count(end) == 1 and text.index(start) < text.index(end)


@pytest.mark.slow  # a minute or more: two collections, each with worker processes (run with -m slow)
def test_collect_quick_prints_the_distillation_row_beside_the_experts(tmp_path):
    out = _run([str(ROOT / "bench" / "collect.py"), "--quick", "--skip", "memory", "--json", str(tmp_path / "c.json")],
               tmp_path)
    res = json.loads((tmp_path / "c.json").read_text())
    assert "expert, no taps: logging overhead" in out
    assert "distillation: teacher, every tap, all sensors (the expert drives): 2 workers" in out
    for kind in ("expert", "distill", "distill-short"):
        o, s = res[kind]["overhead"], res[kind]["scaling"]
        assert o["null_s"] > 0 and o["writer_s"] > 0 and s["one_worker_thread_s"] > 0 and s["two_workers_s"] > 0
    assert res["distill"]["overhead"]["null_s"] > res["expert"]["overhead"]["null_s"]  # the teacher's forward costs
    table = bench_tables.collect_table(res)
    assert table.count("| distillation: teacher, every tap, all sensors (full-length episodes") == 4
    assert table.count("| distillation, the random teacher driving") == 4


def test_the_rendered_command_shows_output_paths_by_file_name():
    cmd = "python bench/storage.py --episodes 4 --json /tmp/x/run1/storage.json --scale 10"
    assert bench_tables.shown_command(cmd) == "python bench/storage.py --episodes 4 --json storage.json --scale 10"
    assert bench_tables.shown_command("python bench/collect.py") == "python bench/collect.py"
