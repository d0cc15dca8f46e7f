"""The rule-based expert: predictive yielding on a hand-built crossing, short real routes of every family."""
import numpy as np
import pytest

from datatools.sim.policy import Observation, Policy
from datatools.sim.expert import ExpertInputError, RuleBasedExpert
from datatools.sim.scenarios import FAMILIES, load_scenario, make_scenario
from datatools.sim.state import Actors, EgoState, MapGeometry, SceneState, actors_to_ego

SHORT_ROUTE_M = {"highway": 150.0, "merge": 300.0, "roundabout": 60.0}  # intersections: 60 m, through the junction


def crossing_scene(other_x: float, other_speed: float, ego_speed: float = 8.0) -> SceneState:
    """Ego at the origin heading +x on a straight 100 m route; another car on a path crossing it at x=25,
    coming from the right (y < 0) and driving +y."""
    ego = EgoState(x=0.0, y=0.0, yaw=0.0, speed=ego_speed, vx=ego_speed, vy=0.0, ax=0.0, ay=0.0, yaw_rate=0.0)
    world = Actors(np.array([7]), np.array([0], np.int8), np.array([25.0]), np.array([-other_x]),
                   np.array([np.pi / 2]), np.array([5.0]), np.array([2.0]), np.array([1.5]), np.array([0.0]),
                   np.array([other_speed]), "world")
    path = np.stack([np.full(61, 25.0), np.linspace(-other_x, -other_x + 60.0, 61)], -1)
    route = np.stack([np.arange(0.0, 101.0), np.zeros(101)], -1)
    return SceneState(step=0, t_ns=0, ego=ego, actors=actors_to_ego(world, 0, 0, 0), actors_world=world,
                      map=MapGeometry([]), route_world=route, route=route, route_length_m=100.0,
                      route_progress_m=0.0, command=0, target_point=np.array([10.0, 0.0]), speed_limit=10.0,
                      actor_paths=[path])


def test_expert_is_a_privileged_policy():
    ex = RuleBasedExpert()
    assert isinstance(ex, Policy) and ex.name == "expert" and ex.privileged
    with pytest.raises(ExpertInputError, match="needs obs.scene"):
        ex.act(Observation(measurements=np.zeros(6), command=0, target_point=np.zeros(2)))


def test_predictive_yielding_on_a_crossing():
    ex = RuleBasedExpert()
    # the other car reaches the crossing (25 m ahead) in about 2.5 s, as we would: yield
    a_conflict = ex.drive(crossing_scene(other_x=20.0, other_speed=8.0))
    assert a_conflict[0] < -0.1 and [c.kind for c in ex.constraints] == ["yield"]
    assert ex.constraints[0].actor_id == 7 and 0 < ex.constraints[0].gap_m < 25
    # far away (beyond the horizon): nothing to yield to, drive on
    a_free = ex.drive(crossing_scene(other_x=80.0, other_speed=8.0))
    assert a_free[0] > 0 and ex.constraints == []
    # it has already crossed (its path no longer meets our route): drive on
    a_gone = ex.drive(crossing_scene(other_x=-10.0, other_speed=8.0))
    assert a_gone[0] > 0 and ex.constraints == []
    # standing still well before the crossing: not in our way
    assert ex.drive(crossing_scene(other_x=20.0, other_speed=0.0))[0] > 0
    # standing in the crossing: an obstacle, stop before it
    assert ex.drive(crossing_scene(other_x=0.0, other_speed=0.0))[0] < -0.1
    # straight route, no lateral error: no steering
    assert abs(a_free[1]) < 1e-6


@pytest.mark.parametrize("family", FAMILIES)
def test_expert_completes_a_short_route(family):
    cfg = load_scenario(family)
    cfg = cfg.with_(route_length_m=SHORT_ROUTE_M.get(family, 60.0), duration_s=40.0)
    sim = make_scenario(cfg, seed=1)
    ex = RuleBasedExpert()
    s = sim.reset()
    ex.reset(1)
    junctions = s.route_junctions
    if family.startswith(("intersection", "roundabout")):
        assert len(junctions) and junctions[0][0] < sim.route_length_m  # the short route enters the junction
    min_gap = np.inf
    while not s.done:
        a = ex.act(Observation(measurements=np.zeros(6), command=s.command, target_point=s.target_point, scene=s))
        assert a.native.shape == (2,) and np.all(np.abs(a.native) <= 1.0)
        s = sim.step(a.native)
        if len(s.actors):
            min_gap = min(min_gap, float(np.min(np.hypot(s.actors.x, s.actors.y))))
    assert s.outcome == "success", (s.outcome, s.route_completion)
    assert not s.collision and s.route_completion == 1.0 and min_gap > 2.0


@pytest.mark.slow
@pytest.mark.parametrize("family", FAMILIES)
def test_expert_full_routes(family):
    """Full default routes on held-out seeds: no collision, route completed in most episodes."""
    outcomes = []
    for seed in range(1000, 1010):
        sim = make_scenario(family, seed)
        ex = RuleBasedExpert()
        s = sim.reset()
        ex.reset(seed)
        while not s.done:
            s = sim.step(ex.drive(s))
        outcomes.append((s.outcome, s.route_completion))
    assert sum(o == "collision" for o, _ in outcomes) <= 1, outcomes
    assert np.mean([rc for _, rc in outcomes]) >= 0.9, outcomes
