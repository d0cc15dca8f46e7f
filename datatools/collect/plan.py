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


TASKS_PER_WORKER = 2  # with several workers: tasks a worker takes in turn, so that a long family evens out


def split_by_family(plans: list[EpisodePlan], workers: int) -> list[list[EpisodePlan]]:
    """Tasks of one env family each (highway-env's IntersectionEnv changes IDM constants process-wide, so a
    process never mixes families), balanced over `workers` by splitting big families into chunks.

    Each task is a process of its own and writes shards of its own. With one worker, one task per family. With
    several, chunks of at most total / (workers x TASKS_PER_WORKER) episodes: the pool hands the next chunk to
    whichever worker is free, so a family whose episodes run twice as long (highway against merge) no longer
    holds one worker while the other waits. A task starts in about 0.5 s (datatools.collect.run.worker_context)."""
    by_family: dict[str, list[EpisodePlan]] = {}
    for p in plans:
        by_family.setdefault(p.family, []).append(p)
    total = len(plans)
    workers = max(1, workers)
    target = total if workers == 1 else max(1, -(-total // (workers * TASKS_PER_WORKER)))
    tasks: list[list[EpisodePlan]] = []
    for fam_plans in by_family.values():
        for i in range(0, len(fam_plans), target):
            tasks.append(fam_plans[i:i + target])
    tasks.sort(key=len, reverse=True)
    return tasks
