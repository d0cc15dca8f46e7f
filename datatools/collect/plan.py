"""Episode plans: which (scenario, seed) pairs a collection run drives, with ids unique across workers."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class EpisodePlan:
    episode_id: str
    scenario: str
    seed: int
    repeat: int = 0  # > 0 when a (scenario, seed) pair is driven again (e.g. with other action noise)

    @property
    def family(self) -> str:
        return self.scenario.split("-")[0]


def plan_episodes(pairs: list[tuple[str, int]], num_episodes: int | None = None, prefix: str = "") -> list[EpisodePlan]:
    """Deterministic plan: the benchmark's pairs in order, cycled (with a repeat counter) up to num_episodes.

    The episode id is derived from the plan alone, so two workers, or a resumed run, agree on it without talking.
    """
    if not pairs:
        return []
    pairs = interleave_scenarios(pairs)
    n = len(pairs) if num_episodes is None else num_episodes
    out = []
    for i in range(n):
        scenario, seed = pairs[i % len(pairs)]
        rep = i // len(pairs)
        eid = f"{prefix}{scenario}-s{seed}" + (f"-r{rep}" if rep else "")
        out.append(EpisodePlan(eid, scenario, int(seed), rep))
    return out


def interleave_scenarios(pairs: list[tuple[str, int]]) -> list[tuple[str, int]]:
    """Round-robin over scenarios (each keeping its seed order), so the first N episodes of a plan cover every
    scenario instead of N seeds of the first one."""
    by_scenario: dict[str, list[tuple[str, int]]] = {}
    for sc, seed in pairs:
        by_scenario.setdefault(sc, []).append((sc, seed))
    queues = list(by_scenario.values())
    out = []
    for i in range(max(len(q) for q in queues)):
        out += [q[i] for q in queues if i < len(q)]
    return out


def split_by_family(plans: list[EpisodePlan], workers: int) -> list[list[EpisodePlan]]:
    """Tasks of one env family each (highway-env's IntersectionEnv changes IDM constants process-wide, so a
    process never mixes families), balanced over `workers` by splitting big families into chunks."""
    by_family: dict[str, list[EpisodePlan]] = {}
    for p in plans:
        by_family.setdefault(p.family, []).append(p)
    total = len(plans)
    # one task per worker where the families allow: every task is a fresh process (imports, map caches), so
    # fewer, longer tasks spend less time starting up
    target = max(1, -(-total // max(1, workers)))
    tasks: list[list[EpisodePlan]] = []
    for fam_plans in by_family.values():
        for i in range(0, len(fam_plans), target):
            tasks.append(fam_plans[i:i + target])
    tasks.sort(key=len, reverse=True)
    return tasks
