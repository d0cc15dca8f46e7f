"""End to end: the whole pipeline at its smallest size, through the CLI like the README's first command."""
import json
import subprocess
import sys
from pathlib import Path

from datatools.store import open_dataset, validate_dataset


def test_tiny_study_end_to_end(tmp_path):
    out = tmp_path / "tiny"
    r = subprocess.run([sys.executable, "-m", "cli.main", "study", "--experiment", "tiny", "--out", str(out), "--quiet"],
                       capture_output=True, text=True, timeout=900,
                       cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr[-3000:]
    # every artefact the demo promises exists and is real
    assert (out / "teacher" / "teacher.pt").stat().st_size > 1_000_000  # 1.46 M float32 parameters
    zarr_root, mcap_root = out / "data" / "distill-zarr", out / "data" / "distill-mcap"
    assert validate_dataset(zarr_root).ok and validate_dataset(mcap_root).ok
    z, m = open_dataset(zarr_root), open_dataset(mcap_root)
    assert z.manifest.teacher_sha256 and z.manifest.teacher_sha256 == m.manifest.teacher_sha256
    assert len(z) == len(m) > 0 and "teacher.cnn5" in z.schema
    assert (out / "runs" / "driveadapter" / "last.pt").exists()
    assert (out / "preview.mp4").stat().st_size > 0 and (out / "frame.png").stat().st_size > 0
    rows = json.loads((out / "results.json").read_text())
    assert [row["agent"] for row in rows] == ["Teacher + Rule", "DriveAdapter"]
    assert all(row["summary"]["episodes"] == 2 for row in rows)
    # the trained agent's first eval episode as a video, driven again the same way as in the evaluation
    assert rows[0]["videos"] == [] and len(rows[1]["videos"]) == 1
    import imageio.v2 as imageio
    video = Path(rows[1]["videos"][0])
    assert video.parent == out / "eval" / "driveadapter" / "videos" and str(video) in r.stdout
    meta = json.loads((video.parent / "videos.json").read_text())[0]
    assert meta["same_as_eval"], meta
    assert imageio.get_reader(str(video)).count_frames() == meta["frames"] > 1
    md = (out / "results.md").read_text()
    assert "| DriveAdapter |" in md and str(out / "results.md") in r.stdout
    assert "capped at 30 policy steps" in r.stdout and "at most 30 steps each" in md
    # a rerun into the same folder says what it reuses; --json gives the summary alone on stdout
    again = subprocess.run([sys.executable, "-m", "cli.main", "study", "--experiment", "tiny", "--out", str(out),
                            "--quiet", "--json"], capture_output=True, text=True, timeout=900,
                           cwd=Path(__file__).resolve().parents[1])
    assert again.returncode == 0, again.stderr[-3000:]
    summary = json.loads(again.stdout)
    assert summary["out"] == str(out) and [row["agent"] for row in summary["rows"]] == ["Teacher + Rule", "DriveAdapter"]
    kinds = [x.split(" ")[0] for x in summary["reused"]]
    assert kinds == ["teacher", "distillation", "MCAP", "trained", "closed-loop", "closed-loop"], summary["reused"]
