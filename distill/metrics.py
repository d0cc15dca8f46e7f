"""Closed-loop driving metrics: the CARLA leaderboard definitions adapted to highway-env.

- Route completion RC: share of the planned route length driven (projected progress), in [0, 1].
- Infraction score IS: product of the penalty factors of every infraction in the episode:
    collision with a vehicle          0.60
    collision with a static object    0.65
    off-road (leaving the drivable area; CARLA's "outside route lanes" ends the route here) 0.65
  highway-env ends an episode at the first collision or when the ego leaves the road, so an episode has at most
  one such infraction.
- Driving score DS = RC x IS per episode; benchmark figures are means over episodes.
- Stuck (no progress for the scenario's stuck window) and timeout end the route with no penalty factor, as
  CARLA's "agent blocked" and "route timeout": they cost through RC only.
"""
from __future__ import annotations

from dataclasses import dataclass, asdict, field

PENALTIES = {"collision_vehicle": 0.60, "collision_static": 0.65, "off_road": 0.65}


def infraction_score(infractions: list[str]) -> float:
    s = 1.0
    for inf in infractions:
        if inf not in PENALTIES:
            raise ValueError(f"unknown infraction {inf!r}; known: {', '.join(PENALTIES)}")
        s *= PENALTIES[inf]
    return s


def infractions_of(outcome: str, collided_with: str = "vehicle") -> list[str]:
    if outcome == "collision":
        return ["collision_static" if collided_with == "static" else "collision_vehicle"]
    if outcome == "off_road":
        return ["off_road"]
    return []


@dataclass
class EpisodeScore:
    episode_id: str
    scenario: str
    seed: int
    outcome: str
    route_completion: float
    infractions: list[str] = field(default_factory=list)
    rule_fired_frac: float = 0.0
    steps: int = 0

    @property
    def infraction_score(self) -> float:
        return infraction_score(self.infractions)

    @property
    def driving_score(self) -> float:
        return self.route_completion * self.infraction_score

    def to_dict(self) -> dict:
        d = asdict(self)
        d["infraction_score"] = self.infraction_score
        d["driving_score"] = self.driving_score
        return d


def summarize(scores: list[EpisodeScore]) -> dict:
    n = len(scores)
    if n == 0:
        return {"episodes": 0, "driving_score": 0.0, "route_completion": 0.0, "infraction_score": 0.0,
                "collision_rate": 0.0, "success_rate": 0.0, "rule_fired_frac": 0.0}
    mean = lambda xs: float(sum(xs) / n)  # noqa: E731
    return {
        "episodes": n,
        "driving_score": mean([s.driving_score for s in scores]),
        "route_completion": mean([s.route_completion for s in scores]),
        "infraction_score": mean([s.infraction_score for s in scores]),
        "collision_rate": mean([1.0 if s.outcome == "collision" else 0.0 for s in scores]),
        "success_rate": mean([1.0 if s.outcome == "success" else 0.0 for s in scores]),
        "rule_fired_frac": mean([s.rule_fired_frac for s in scores]),
    }
