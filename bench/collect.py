"""Collector benchmark: logging overhead, worker scaling, memory over run length. Ratios from one run.

    python bench/collect.py [--episodes 6] [--steps 200]

1. Logging overhead: the same episodes through EpisodeRunner into a DatasetWriter vs a NullSink, in this
   process; the writer encodes in a child process (what `collect` uses), and for comparison on a thread.
   Goal: at most 10% slower.
2. Scaling: the same plan with 2 workers vs 1 worker encoding on a thread (one core each), goal >= 1.7x; and
   vs 1 worker whose writer runs in a child process (the default with a core to spare, so it uses the
   second core already and the ratio is smaller).
3. Memory: peak RSS of a 50-episode run vs a 10-episode run (each in a fresh process). Goal: within 10%.
"""
from __future__ import annotations

import argparse
import functools
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _cfg(steps: int):
    from datatools.collect import CollectConfig
    from schemas import FrameSchemaConfig
    return CollectConfig(max_steps=steps, schema=FrameSchemaConfig(taps=()))  # the expert has no taps


def _plans(n: int, families=("highway", "merge")):
    from datatools.collect import plan_episodes
    pairs = [(families[i % len(families)], 100 + i) for i in range(n)]
    return plan_episodes(pairs)


def logging_overhead(episodes: int, steps: int) -> dict:
    from datatools.collect import EpisodeRunner, NullSink
    from datatools.sim.expert import RuleBasedExpert
    from datatools.store.writer import DatasetWriter

    cfg = _cfg(steps)
    plans = [p for p in _plans(episodes, ("highway",))]
    runner = EpisodeRunner(cfg, RuleBasedExpert())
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


def scaling(episodes: int, steps: int) -> dict:
    from datatools.collect import collect
    from datatools.sim.expert import RuleBasedExpert

    out = {}
    for key, workers, encoder in (("one_thread", 1, "thread"), ("one", 1, None), ("two", 2, None)):
        with tempfile.TemporaryDirectory() as d:
            s = collect(d, _plans(episodes), _cfg(steps), functools.partial(RuleBasedExpert), workers=workers,
                        progress=False, encoder=encoder)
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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--memory-steps", type=int, default=20)
    ap.add_argument("--skip", nargs="*", default=[])
    a = ap.parse_args()
    rows = []
    if "overhead" not in a.skip:
        o = logging_overhead(a.episodes, a.steps)
        rows.append(("logging overhead (writer process vs null sink)",
                     f"{o['writer_s']:.2f} s vs {o['null_s']:.2f} s", f"{100 * o['overhead']:+.1f}%", "<= +10%"))
        rows.append(("  the same, writer thread (GIL shared)", f"{o['thread_s']:.2f} s vs {o['null_s']:.2f} s",
                     f"{100 * o['thread_overhead']:+.1f}%", ""))
    if "scaling" not in a.skip:
        s = scaling(a.episodes * 2, a.steps)
        rows.append(("2 workers vs 1 worker (one core each)",
                     f"{s['two_workers_s']:.2f} s vs {s['one_worker_thread_s']:.2f} s", f"{s['speedup']:.2f}x",
                     ">= 1.7x"))
        rows.append(("  vs 1 worker + writer process (2nd core)",
                     f"{s['two_workers_s']:.2f} s vs {s['one_worker_s']:.2f} s", f"{s['speedup_vs_process']:.2f}x",
                     ""))
    if "memory" not in a.skip:
        m = memory(a.memory_steps)
        rows.append(("peak RSS 50 vs 10 episodes", f"{m['rss_50_mib']:.0f} MiB vs {m['rss_10_mib']:.0f} MiB",
                     f"{100 * m['growth']:+.1f}%", "within 10%"))
        rows.append(("  its writer process, 50 vs 10 episodes",
                     f"{m['writer_50_mib']:.0f} MiB vs {m['writer_10_mib']:.0f} MiB",
                     f"{100 * m['writer_growth']:+.1f}%", "within 10%"))
    w = max(len(r[0]) for r in rows)
    print(f"{'measure':<{w}}  {'figures':<28}  {'ratio':>8}  goal")
    for r in rows:
        print(f"{r[0]:<{w}}  {r[1]:<28}  {r[2]:>8}  {r[3]}")


if __name__ == "__main__":
    main()
