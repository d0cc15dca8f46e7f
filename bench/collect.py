"""Collector benchmark: logging overhead, worker scaling, memory over run length. Ratios from one run.

    python bench/collect.py [--episodes 6] [--steps 200] [--json results.json]
    python bench/collect.py --quick          (toy sizes: a smoke run)

Collections, each measured against its own baseline in the same run:
  expert   the rule-based expert, no feature taps (what `drivekit collect --policy expert` stores)
  distill  the distillation collection, as a trained teacher gives it: every frame carries a teacher policy's
           forward (RoachNet, random weights: the cost does not depend on them) with every feature tap, all
           sensors (4 cameras, LiDAR), what `drivekit collect --policy teacher.pt --features` stores; the expert
           drives (the stored action and labels stay the teacher's, as in a DAgger round), so episodes run
           their full length as a trained teacher's do
  distill-short  the same frames with the random teacher driving: it leaves the road within 2 s (4-17 stored
           frames an episode), so per-episode and per-run fixed costs weigh far more than in any real collection
1. Logging overhead: the same episodes through EpisodeRunner into a DatasetWriter vs a NullSink, in this
   process; the writer encodes in a child process (what `collect` uses), and for comparison on a thread.
   Goal: at most 10% slower.
2. Scaling: the same plan with 2 workers vs 1 worker encoding on a thread (one core each), goal >= 1.7x; and
   vs 1 worker whose writer runs in a child process (the default with a core to spare, so it uses the
   second core already and the ratio is smaller).
3. Memory (expert): peak RSS of a 50-episode run vs a 10-episode run (each in a fresh process). Goal: within 10%.
--json writes every figure; scripts/bench_tables.py renders them into README.md between markers.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchutil import parse_args_with_quick  # noqa: E402
from datatools.collect import CollectConfig, EpisodeRunner, NullSink, collect, plan_episodes  # noqa: E402
from datatools.collect.run import start_worker_context  # noqa: E402
from datatools.sim.expert import RuleBasedExpert  # noqa: E402
from datatools.store.writer import DatasetWriter  # noqa: E402
from schemas import ALL_TAPS, FrameSchema, FrameSchemaConfig  # noqa: E402


def _cfg(steps: int, taps=()):
    return CollectConfig(max_steps=steps, schema=FrameSchemaConfig(taps=tuple(taps)))  # the expert has no taps


class Collection:
    """What is collected: the policy factory and the config (taps) of one row of the table."""

    def __init__(self, kind: str, work: Path):
        self.kind = kind
        if kind == "expert":
            self.factory, self.taps = functools.partial(RuleBasedExpert), ()
            return
        # deferred: only the distillation rows load torch and the teacher; the expert rows run without them
        from distill.teacher.checkpoint import save_teacher
        from distill.teacher.model import RoachNet
        from distill.teacher.policy import TeacherPolicy
        import torch
        layout = FrameSchema(FrameSchemaConfig()).layout
        torch.manual_seed(0)
        ckpt = work / "teacher.pt"
        save_teacher(ckpt, RoachNet(layout), layout, {"data": "random init (bench/collect.py)"})
        teacher = functools.partial(TeacherPolicy, str(ckpt), num_threads=1)
        self.factory = teacher if kind == "distill-short" else functools.partial(ExpertDriven, teacher)
        self.taps = ALL_TAPS

    def cfg(self, steps: int):
        return _cfg(steps, self.taps)


class ExpertDriven:
    """A teacher whose every output (action, Beta, taps) is computed and stored while the rule-based expert
    drives: the simulator applies the expert's action (PolicyOutput.applied_native, the student-DAgger path)."""

    privileged = True

    def __init__(self, teacher_factory):
        self.teacher, self.expert = teacher_factory(), RuleBasedExpert()
        self.name = self.teacher.name

    def reset(self, seed: int) -> None:
        self.teacher.reset(seed)
        self.expert.reset(seed)

    def act(self, obs):
        out = self.teacher.act(obs)
        return dataclasses.replace(out, applied_native=np.asarray(self.expert.act(obs).native, np.float32))


def _plans(n: int, families=("highway", "merge")):
    pairs = [(families[i % len(families)], 100 + i) for i in range(n)]
    return plan_episodes(pairs)


def logging_overhead(col: Collection, episodes: int, steps: int) -> dict:

    cfg = col.cfg(steps)
    plans = [p for p in _plans(episodes, ("highway",))]
    runner = EpisodeRunner(cfg, col.factory())
    runner.run(plans[0], NullSink())  # warm caches (maps, imports)
    times = {}
    for mode in ("null", "process", "thread") * 2:  # interleaved to spread machine noise
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            if mode == "null":
                sink = NullSink()
                for p in plans:
                    runner.run(p, sink)
            else:
                with DatasetWriter(d, runner.schema, encoder=mode, finalize_on_close=True) as w:
                    for p in plans:
                        runner.run(p, w)
            times.setdefault(mode, []).append(time.perf_counter() - t0)
    null, proc, thread = min(times["null"]), min(times["process"]), min(times["thread"])
    return {"null_s": null, "writer_s": proc, "overhead": proc / null - 1, "thread_s": thread,
            "thread_overhead": thread / null - 1}


def scaling(col: Collection, episodes: int, steps: int) -> dict:

    start_worker_context()  # the pools' fork server, started once per process: no timed run pays for it
    out = {}
    for key, workers, encoder in (("one_thread", 1, "thread"), ("one", 1, None), ("two", 2, None)):
        with tempfile.TemporaryDirectory() as d:
            s = collect(d, _plans(episodes), col.cfg(steps), col.factory, workers=workers,
                        progress=False, encoder=encoder)
            if s.failed:
                raise RuntimeError(f"{col.kind} collection failed: {s.failures[:1]}")
            out[key] = s.seconds
    return {"one_worker_thread_s": out["one_thread"], "one_worker_s": out["one"], "two_workers_s": out["two"],
            "speedup": out["one_thread"] / out["two"], "speedup_vs_process": out["one"] / out["two"]}


MEMORY_CHILD = r"""
import functools, json, resource, sys, tempfile
sys.path.insert(0, sys.argv[3])
from datatools.collect import EpisodeRunner, CollectConfig, plan_episodes
from datatools.sim.expert import RuleBasedExpert
from datatools.store.writer import DatasetWriter
n, steps = int(sys.argv[1]), int(sys.argv[2])
from schemas import FrameSchemaConfig
runner = EpisodeRunner(CollectConfig(max_steps=steps, schema=FrameSchemaConfig(taps=())), RuleBasedExpert())
plans = plan_episodes([("highway", 200 + i) for i in range(n)])
with tempfile.TemporaryDirectory() as d:
    with DatasetWriter(d, runner.schema, encoder="process", max_shard_frames=64) as w:
        for p in plans:
            runner.run(p, w)
print(json.dumps({"peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "writer_peak_rss_mib": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024}))
"""


def memory(steps: int) -> dict:
    root = str(Path(__file__).resolve().parents[1])
    res = {}
    for n in (10, 50):
        r = subprocess.run([sys.executable, "-c", MEMORY_CHILD, str(n), str(steps), root], capture_output=True,
                           text=True, check=True)
        res[n] = json.loads(r.stdout.strip().splitlines()[-1])
    return {"rss_10_mib": res[10]["peak_rss_mib"], "rss_50_mib": res[50]["peak_rss_mib"],
            "growth": res[50]["peak_rss_mib"] / res[10]["peak_rss_mib"] - 1,
            "writer_10_mib": res[10]["writer_peak_rss_mib"], "writer_50_mib": res[50]["writer_peak_rss_mib"],
            "writer_growth": res[50]["writer_peak_rss_mib"] / res[10]["writer_peak_rss_mib"] - 1}


KINDS = {"expert": "expert, no taps",
         "distill": "distillation: teacher, every tap, all sensors (the expert drives)",
         "distill-short": "the same, the random teacher driving (4-17 frames an episode)"}
QUICK = dict(episodes=1, steps=20, memory_steps=5)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--memory-steps", type=int, default=20)
    ap.add_argument("--skip", nargs="*", default=[],
                    help="any of: overhead scaling memory expert distill distill-short")
    ap.add_argument("--json", default=None, help="write every figure to this JSON file (for scripts/bench_tables.py)")
    a = parse_args_with_quick(ap, QUICK, argv)
    t_start = time.perf_counter()
    res: dict = {"command": " ".join(["python bench/collect.py"] + list(sys.argv[1:] if argv is None else argv)),
                 "load_before": os.getloadavg()[0], "episodes": a.episodes, "steps": a.steps}
    rows = []
    with tempfile.TemporaryDirectory() as work:
        for kind in KINDS:
            if kind in a.skip:
                continue
            col = Collection(kind, Path(work))
            what = KINDS[kind]
            r = res[kind] = {}
            if "overhead" not in a.skip:
                o = r["overhead"] = logging_overhead(col, a.episodes, a.steps)
                rows.append((f"{what}: logging overhead (writer process vs null sink)",
                             f"{o['writer_s']:.2f} s vs {o['null_s']:.2f} s", f"{100 * o['overhead']:+.1f}%", "<= +10%"))
                rows.append(("  the same, writer thread (GIL shared)", f"{o['thread_s']:.2f} s vs {o['null_s']:.2f} s",
                             f"{100 * o['thread_overhead']:+.1f}%", ""))
            if "scaling" not in a.skip:
                sc = r["scaling"] = scaling(col, a.episodes * 2, a.steps)
                rows.append((f"{what}: 2 workers vs 1 worker (one core each)",
                             f"{sc['two_workers_s']:.2f} s vs {sc['one_worker_thread_s']:.2f} s", f"{sc['speedup']:.2f}x",
                             ">= 1.7x"))
                rows.append(("  vs 1 worker + writer process (2nd core)",
                             f"{sc['two_workers_s']:.2f} s vs {sc['one_worker_s']:.2f} s",
                             f"{sc['speedup_vs_process']:.2f}x", ""))
    if "memory" not in a.skip:
        m = res["memory"] = memory(a.memory_steps)
        rows.append(("peak RSS 50 vs 10 episodes (expert)", f"{m['rss_50_mib']:.0f} MiB vs {m['rss_10_mib']:.0f} MiB",
                     f"{100 * m['growth']:+.1f}%", "within 10%"))
        rows.append(("  its writer process, 50 vs 10 episodes",
                     f"{m['writer_50_mib']:.0f} MiB vs {m['writer_10_mib']:.0f} MiB",
                     f"{100 * m['writer_growth']:+.1f}%", "within 10%"))
    w = max(len(r[0]) for r in rows)
    print(f"{'measure':<{w}}  {'figures':<28}  {'ratio':>8}  goal")
    for r in rows:
        print(f"{r[0]:<{w}}  {r[1]:<28}  {r[2]:>8}  {r[3]}")
    res["wall_s"] = time.perf_counter() - t_start
    res["load_after"] = os.getloadavg()[0]
    print(f"\n{res['wall_s']:.0f} s; load average {res['load_before']:.1f} before, {res['load_after']:.1f} after")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
