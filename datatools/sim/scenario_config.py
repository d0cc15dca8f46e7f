"""The scenario recipe as a typed value: which highway-env family, how much traffic, where the ego goes, for how long.

Its own module so that the simulator (datatools/sim/env.py) and the recipe loader (datatools/sim/scenarios.py,
which builds simulators) both import it downward; neither has to import the other back.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace

from schemas.errors import DrivekitError

FAMILIES = ("highway", "merge", "intersection-left", "intersection-right", "intersection-straight", "roundabout")

# the destination node of each family's route on its lane graph (None: keep the lane for route_length_m)
DEFAULT_DESTINATIONS = {
    "highway": None,
    "merge": "d",
    "intersection-left": "o1",
    "intersection-right": "o3",
    "intersection-straight": "o2",
    "roundabout": "nxr",
}


class ScenarioError(DrivekitError):
    """A scenario name or recipe is unknown or invalid."""


@dataclass(frozen=True)
class ScenarioConfig:
    name: str
    family: str
    variant: str = ""
    vehicles_count: int | None = None  # highway: other vehicles; intersection: initial vehicles
    density: float = 1.0  # highway vehicles_density (spacing divisor)
    # intersection: chance per second of a new vehicle (highway-env's per-step chance at its native 1 Hz
    # policy; converted to a per-step chance so traffic does not grow with policy_hz)
    spawn_probability: float | None = None
    lanes_count: int = 3  # highway
    road_length_m: float = 1500.0  # highway
    ego_speed: float | None = None  # initial ego speed, m/s (None: the family's own)
    target_speed: float = 10.0  # cruise speed on the route, m/s (the expert's speed limit)
    destination: str | None = "default"  # lane-graph node; "default": the family's
    route_length_m: float | None = None  # cap on the route length
    duration_s: float = 30.0
    policy_hz: int = 10
    sim_hz: int = 10
    stuck_s: float = 20.0  # no route progress for this long ends the episode as "stuck"
    offroad_margin_m: float = 1.0  # beyond a lane's border by this much counts as off road
    target_ahead_m: float = 10.0  # the target point lies this far ahead on the route
    # other vehicles that crashed among themselves are taken off the road after this long (None: never),
    # since highway-env leaves them standing in the junction for the rest of the episode
    clear_crashed_s: float | None = 3.0
    # likewise other vehicles standing still inside a junction this long (IDM gridlock: two cars each
    # taking the other for its leader) are taken off the road (None: never)
    clear_stalled_s: float | None = 10.0
    env: dict = field(default_factory=dict)  # extra highway-env config entries

    def __post_init__(self):
        if self.family not in FAMILIES:
            raise ScenarioError(f"scenario {self.name!r}: unknown family {self.family!r} "
                                f"(known: {', '.join(FAMILIES)})")
        if self.policy_hz <= 0 or self.sim_hz <= 0 or self.sim_hz % self.policy_hz:
            raise ScenarioError(f"scenario {self.name!r}: sim_hz ({self.sim_hz}) must be a positive multiple "
                                f"of policy_hz ({self.policy_hz})")
        for key in ("duration_s", "target_speed", "stuck_s", "target_ahead_m"):
            if not getattr(self, key) > 0:
                raise ScenarioError(f"scenario {self.name!r}: {key} must be > 0, got {getattr(self, key)}")
        if self.spawn_probability is not None and not 0.0 <= self.spawn_probability <= 1.0:
            raise ScenarioError(f"scenario {self.name!r}: spawn_probability must be in [0, 1]")
        if self.route_length_m is not None and self.route_length_m <= 0:
            raise ScenarioError(f"scenario {self.name!r}: route_length_m must be > 0")
        if self.family == "highway" and self.route_length_m is None:
            raise ScenarioError(f"scenario {self.name!r}: a highway route needs route_length_m")
        if self.vehicles_count is not None and self.family in ("merge", "roundabout"):
            raise ScenarioError(f"scenario {self.name!r}: family {self.family} has fixed traffic; "
                                "remove vehicles_count")

    @property
    def route_destination(self) -> str | None:
        return DEFAULT_DESTINATIONS[self.family] if self.destination == "default" else self.destination

    @property
    def max_steps(self) -> int:
        return int(round(self.duration_s * self.policy_hz))

    def to_dict(self) -> dict:
        return asdict(self)

    def with_(self, **changes) -> "ScenarioConfig":
        return replace(self, **changes)

    @classmethod
    def from_dict(cls, d: dict, name: str | None = None) -> "ScenarioConfig":
        if not isinstance(d, dict):
            raise ScenarioError(f"scenario {name!r}: expected a mapping of fields, got {type(d).__name__}")
        d = dict(d)
        if name is not None:
            d.setdefault("name", name)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ScenarioError(f"scenario {d.get('name', name)!r}: unknown field(s) {', '.join(unknown)} "
                                f"(known: {', '.join(sorted(known))})")
        for req in ("name", "family"):
            if req not in d:
                raise ScenarioError(f"scenario {name!r}: missing field {req!r}")
        try:
            return cls(**d)
        except TypeError as e:
            raise ScenarioError(f"scenario {d['name']!r}: {e}") from None
