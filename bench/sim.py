"""Cost per step of the simulation layer, and how well the rule-based expert drives, per family.

    python bench/sim.py cost [--steps 150] [--families highway intersection-left ...]
    python bench/sim.py drive [--benchmark default] [--split eval] [--per-scenario 20] [--rule]

cost: one episode per family driven by the expert; each step times the bare highway-env step (the
baseline, 1.00x), building the SceneState, the expert, the safety rule, and the BEV rasteriser and the
sensor suite when datatools.bev / datatools.sensors are installed. Medians over steps.

drive: the benchmark split's episodes driven by the expert and, on the same seeds in the same run, by the
baseline: the same controller without predictive yielding (pure pursuit + IDM behind the leader on the
route only, which is what highway-env's own IDM ego does). Collision rate, route completion, success.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from datatools.sim.benchmarks import load_benchmark  # noqa: E402
from datatools.sim.expert import ExpertParams, RuleBasedExpert  # noqa: E402
from datatools.sim.safety_rule import SafetyRule  # noqa: E402
from datatools.sim.scenarios import FAMILIES, make_scenario  # noqa: E402
from datatools.bev import BevHistory, BevRasterizer  # noqa: E402
from datatools.sensors import SensorSuite  # noqa: E402


def optional_components():
    """BEV rasteriser and sensor suite: name -> fn(scene, prev_triple)."""
    out = {}
    raster, history = BevRasterizer(), BevHistory()
    out["bev"] = lambda scene, prev: raster.rasterize(scene, history)
    suite = SensorSuite(seed=0)
    out["sensors"] = lambda scene, prev: suite.read(scene, prev)
    return out


def cost(args) -> None:
    extra = optional_components()
    cols = ["sim step", "SceneState", "expert", "rule"] + list(extra)
    print(f"ms per policy step (median over up to {args.steps} steps; ratio to the bare highway-env step)")
    print(f"{'family':22s}" + "".join(f"{c:>18s}" for c in cols))
    for family in args.families:
        sim = make_scenario(family, seed=args.seed)
        env_step = sim.env.step
        t_env: list[float] = []

        def timed_step(action, _f=env_step):
            t0 = time.perf_counter()
            r = _f(action)
            t_env.append(time.perf_counter() - t0)
            return r

        sim.env.step = timed_step  # the bare environment step, timed inside DrivingSim.step
        ex, rule = RuleBasedExpert(), SafetyRule()
        times = defaultdict(list)
        s = sim.reset()
        ex.reset(args.seed)
        prev = np.zeros(3, np.float32)
        for _ in range(args.steps):
            if s.done:
                break
            t0 = time.perf_counter()
            a = ex.drive(s)
            t1 = time.perf_counter()
            final, _, _ = rule.apply(s, a)
            t2 = time.perf_counter()
            times["expert"].append(t1 - t0)
            times["rule"].append(t2 - t1)
            for name, fn in extra.items():
                t3 = time.perf_counter()
                fn(s, prev)
                times[name].append(time.perf_counter() - t3)
            t4 = time.perf_counter()
            s = sim.step(final)
            times["step"].append(time.perf_counter() - t4)
        base = statistics.median(t_env)
        scene = statistics.median(np.array(times["step"]) - np.array(t_env))
        row = {"sim step": base, "SceneState": scene, **{k: statistics.median(times[k]) for k in ["expert", "rule", *extra]}}
        print(f"{family:22s}" + "".join(f"{row[c] * 1e3:9.2f} ({row[c] / base:4.2f}x)" for c in cols))
        sim.close()


def run_episode(sim, policy, seed: int, rule: SafetyRule | None):
    s = sim.reset(seed)
    policy.reset(seed)
    fired = 0
    while not s.done:
        a = policy.drive(s)
        if rule is not None:
            a, f, _ = rule.apply(s, a)
            fired += f
        s = sim.step(a)
    return s.outcome, s.route_completion, s.step, fired


def drive(args) -> None:
    bench = load_benchmark(args.benchmark)
    pairs = bench.split(args.split)
    by_scenario = defaultdict(list)
    for scen, seed in pairs:
        if len(by_scenario[scen]) < args.per_scenario:
            by_scenario[scen].append(seed)
    policies = {"expert": lambda: RuleBasedExpert()}
    if not args.no_baseline:
        policies["no-yield baseline"] = lambda: RuleBasedExpert(ExpertParams(yielding=False))
    rule = SafetyRule() if args.rule else None
    results = defaultdict(lambda: defaultdict(list))  # policy -> family -> [(outcome, rc, steps, fired)]
    t0 = time.perf_counter()
    steps = 0
    for scen, seeds in sorted(by_scenario.items()):
        sim = make_scenario(scen, seed=seeds[0])
        fam = bench.families.get(scen, scen)
        for name, make in policies.items():
            pol = make()
            for seed in seeds:
                r = run_episode(sim, pol, seed, rule)
                results[name][fam].append(r)
                steps += r[2]
        sim.close()
        print(f"  {scen}: {len(seeds)} seeds done ({time.perf_counter() - t0:.0f} s)", flush=True)
    wall = time.perf_counter() - t0
    print(f"\n{args.benchmark}/{args.split}, {'with' if args.rule else 'without'} the safety rule; "
          f"{steps} steps in {wall:.0f} s ({steps / wall:.0f} steps/s)")
    names = list(policies)
    head = f"{'family':22s}{'episodes':>9s}" + "".join(
        f"{n[:18] + ' coll%':>24s}{'RC':>7s}{'succ%':>7s}" for n in names)
    if args.rule:
        head += f"{'rule fires%':>12s}"
    print(head)
    fams = [f for f in FAMILIES if f in results["expert"]]
    for fam in fams + ["all"]:
        line = ""
        for n in names:
            rs = [r for f in (fams if fam == "all" else [fam]) for r in results[n][f]]
            coll = 100 * np.mean([o == "collision" for o, *_ in rs])
            rc = np.mean([r[1] for r in rs])
            succ = 100 * np.mean([o == "success" for o, *_ in rs])
            line += f"{coll:24.1f}{rc:7.3f}{succ:7.1f}"
        rs = [r for f in (fams if fam == "all" else [fam]) for r in results["expert"][f]]
        out = f"{fam:22s}{len(rs):9d}" + line
        if args.rule:
            out += f"{100 * sum(r[3] for r in rs) / max(1, sum(r[2] for r in rs)):12.1f}"
        print(out)
    other = defaultdict(int)
    for f in fams:
        for o, *_ in results["expert"][f]:
            other[o] += 1
    print("expert outcomes: " + ", ".join(f"{k} {v}" for k, v in sorted(other.items())))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="what", required=True)
    c = sub.add_parser("cost")
    c.add_argument("--steps", type=int, default=150)
    c.add_argument("--seed", type=int, default=1000)
    c.add_argument("--families", nargs="+", default=list(FAMILIES))
    d = sub.add_parser("drive")
    d.add_argument("--benchmark", default="default")
    d.add_argument("--split", default="eval")
    d.add_argument("--per-scenario", type=int, default=20)
    d.add_argument("--rule", action="store_true", help="apply the safety rule to the actions (as the collector does)")
    d.add_argument("--no-baseline", action="store_true")
    args = ap.parse_args()
    cost(args) if args.what == "cost" else drive(args)


if __name__ == "__main__":
    main()
