"""write_synthetic_dataset: a dataset of schemas.synthetic frames, with plausible episode outcomes.

Outcomes cycle success / collision / timeout / stuck so trimming and --where have something to act on:
a collision episode collides on its last frame, a stuck or timed-out one stands still for its last third.
"""
from __future__ import annotations

import numpy as np

from schemas import FrameSchema, FrameSchemaConfig
from schemas.synthetic import synthetic_episode

from .base import EpisodeMeta, EpisodeOutcome
from .writer import DatasetWriter

OUTCOME_CYCLE = ("success", "collision", "timeout", "stuck")


def synthetic_outcome(frames: list[dict], outcome: str) -> EpisodeOutcome:
    """Edit an episode's frames so its events and speeds fit `outcome`; returns the matching outcome."""
    n = len(frames)
    still_from = n - n // 3 if outcome in ("timeout", "stuck") else n
    for i, f in enumerate(frames):
        if "speed" in f:
            f["speed"] = np.float32(0.0 if i >= still_from else 5.0 + abs(float(f["speed"])))
        if "event.collision" in f:
            f["event.collision"] = np.bool_(outcome == "collision" and i == n - 1)
        if "route.completion" in f:
            f["route.completion"] = np.float32((i + 1) / n if outcome == "success" else 0.8 * (i + 1) / n)
    steps = [int(f["step"]) for f in frames] if frames and "step" in frames[0] else list(range(n))
    return EpisodeOutcome(
        outcome=outcome, route_completion=1.0 if outcome == "success" else 0.8 * (n > 0), num_steps=n,
        collision_step=steps[-1] if outcome == "collision" and n else -1,
        last_moving_step=steps[still_from - 1] if still_from > 0 and n else -1)


def write_synthetic_dataset(root, episodes: int, frames: int, format: str = "zarr", seed: int = 0,
                            config: FrameSchemaConfig | None = None, max_shard_frames: int = 2048,
                            worker: int = 0) -> FrameSchema:
    schema = FrameSchema(config)
    with DatasetWriter(root, schema, format=format, worker=worker, max_shard_frames=max_shard_frames,
                       collector={"policy": "synthetic"}, sim={"scenario": "synthetic"}) as w:
        for i in range(episodes):
            ep_seed = seed * 100_003 + i
            ep_id = f"synth-s{seed}-{i:05d}"
            ep = synthetic_episode(schema, ep_id, frames, seed=ep_seed)
            outcome = synthetic_outcome(ep, OUTCOME_CYCLE[i % len(OUTCOME_CYCLE)])
            w.begin_episode(EpisodeMeta(ep_id, "synthetic", ep_seed, policy="synthetic"))
            for f in ep:
                w.write_frame(f)
            w.end_episode(outcome)
    return schema
