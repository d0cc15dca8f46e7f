"""The highway-env simulation layer: scenarios, routes, ISO frame, outcomes, determinism, benchmarks."""
import hashlib
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from datatools.sim.benchmarks import BenchmarkError, load_benchmark, parse_benchmark
from datatools.sim.env import SimError
from datatools.sim.roadmap import CMD_LEFT, CMD_RIGHT, CMD_STRAIGHT, to_iso
from datatools.sim.scenarios import FAMILIES, ScenarioConfig, ScenarioError, load_scenario, make_scenario
from datatools.sim.vehicles import HighwayIDMVehicle
from schemas import OUTCOMES

FAMILY_SCENARIO = {f: f for f in FAMILIES}


def state_digest(scene) -> str:
    h = hashlib.sha256()
    e = scene.ego
    h.update(np.array([e.x, e.y, e.yaw, e.speed, scene.route_progress_m, scene.command]).tobytes())
    a = scene.actors_world
    for arr in (a.ids, a.x, a.y, a.yaw, a.vx, a.vy):
        h.update(np.asarray(arr).tobytes())
    return h.hexdigest()


DIGEST_SCRIPT = textwrap.dedent("""
    import hashlib, sys
    import numpy as np
    sys.path.insert(0, {tests!r})
    from test_sim import state_digest
    from datatools.sim.scenarios import make_scenario
    sim = make_scenario("intersection-left", seed=int(sys.argv[1]))
    s = sim.reset()
    out = [state_digest(s)]
    for k in range(40):
        s = sim.step([0.4 * np.sin(k / 5.0), 0.2 * np.cos(k / 7.0)])
        out.append(state_digest(s))
        if s.done:
            break
    print(hashlib.sha256("".join(out).encode()).hexdigest())
""")


def test_same_seed_same_states_in_two_processes():
    script = DIGEST_SCRIPT.format(tests=os.path.dirname(__file__))
    procs = []
    for seed, hashseed in ((7, "1"), (7, "2"), (8, "1")):
        env = dict(os.environ, PYTHONHASHSEED=hashseed)
        procs.append(subprocess.Popen([sys.executable, "-c", script, str(seed)], stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True, env=env))
    outs = []
    for p in procs:
        out, err = p.communicate(timeout=120)
        assert p.returncode == 0, err[-2000:]
        outs.append(out.strip())
    assert outs[0] == outs[1]  # same seed, different processes and hash seeds
    assert outs[0] != outs[2]  # another seed gives another episode


@pytest.mark.parametrize("family", FAMILIES)
def test_route_reaches_destination(family):
    cfg = load_scenario(FAMILY_SCENARIO[family])
    if family != "highway":
        cfg = cfg.with_(route_length_m=None)  # the whole planned route, up to the destination's end
    sim = make_scenario(cfg, seed=3)
    s = sim.reset()
    route = sim.route
    # starts at the ego, continuous, as long as the state says
    assert np.hypot(*(s.route_world[0] - [s.ego.x, s.ego.y])) < 1.0
    seg = np.linalg.norm(np.diff(s.route_world, axis=0), axis=1)
    assert seg.max() < 1.05 and abs(seg.sum() - sim.route_length_m) < 1e-6
    assert s.route_progress_m == 0.0 and s.route_completion == 0.0
    last = route.lane_ids[-1]
    if cfg.route_destination is not None:
        assert last[1] == cfg.route_destination
        lane = sim.env.road.network.get_lane(last)
        end = to_iso(lane.position(lane.length, 0.0))
        assert np.hypot(*(s.route_world[-1] - end)) < 0.5
    else:
        assert abs(sim.route_length_m - cfg.route_length_m) < 1.0
    # every lane follows the previous one on the lane graph
    for a, b in zip(route.lane_ids[:-1], route.lane_ids[1:]):
        assert a[1] == b[0] and b[1] in sim.env.road.network.graph[b[0]]
    commands = {c for _, _, c in route.maneuvers}
    expected = {"intersection-left": {CMD_LEFT}, "intersection-right": {CMD_RIGHT},
                "intersection-straight": {CMD_STRAIGHT}, "roundabout": {CMD_STRAIGHT}}.get(family, set())
    assert commands == expected
    for (j0, j1), (_, _, cmd) in zip(s.route_junctions, route.maneuvers):
        # the command is given before the junction, held through it, and dropped after it
        assert route.command_at(j0 - 5.0) == route.command_at(j1 - 1.0) == cmd
        assert route.command_at(j1 + 5.0) == 0
    # the turn goes the way the command says, in the ISO frame (left = counter-clockwise)
    h = np.unwrap(np.arctan2(*np.diff(s.route_world, axis=0)[:, ::-1].T))
    turn = np.degrees(h[-1] - h[0])
    if family == "intersection-left":
        assert 80 < turn < 100
    elif family == "intersection-right":
        assert -100 < turn < -80
    else:
        assert abs(turn) < 15


def test_steer_left_is_left_in_iso_frame():
    sim = make_scenario("highway", seed=1)
    s0 = sim.reset()
    ego = sim.env.vehicle
    assert s0.ego.y == pytest.approx(-ego.position[1]) and s0.ego.yaw == pytest.approx(-ego.heading)
    s = s0
    for _ in range(5):
        s = sim.step([0.0, 0.3])
    local = s0.world_to_ego(np.array([s.ego.x, s.ego.y]))
    assert s.ego.yaw > s0.ego.yaw + 0.05 and local[1] > 0.3 and local[0] > 10  # forward and to the left
    assert s.ego.yaw_rate > 0 and s.ego.vy > 0  # slip to the left in a left turn
    # the route ahead (straight lane) now lies to the right of the ego
    assert s.route[min(20, len(s.route) - 1), 1] < 0
    assert s.target_point[0] > 0


def test_map_geometry_is_cached_and_borders_sit_left_and_right():
    a, b = make_scenario("roundabout", 0), make_scenario("roundabout-left", 5)
    sa, sb = a.reset(), b.reset()
    assert sa.map is sb.map  # one map object per road network
    # the map holds every lane of the live highway-env network, once, and the bounds hold every border point
    net_ids = {(f, t, int(i)) for f, t, i in a._env.road.network.lanes_dict()}
    assert len(sa.map.lanes) == len(net_ids) > 4 and {ln.lane_id for ln in sa.map.lanes} == net_ids
    x0, y0, x1, y1 = sa.map.bounds
    assert x1 > x0 and y1 > y0
    pts = np.concatenate([np.concatenate([ln.left, ln.right]) for ln in sa.map.lanes])
    assert pts[:, 0].min() == x0 and pts[:, 0].max() == x1 and pts[:, 1].min() == y0 and pts[:, 1].max() == y1
    other = make_scenario("highway", 0).reset().map  # another road network: another map
    assert other is not sa.map and {ln.lane_id for ln in other.lanes} != net_ids
    for lane in sa.map.lanes:
        c, left, right = lane.centerline, lane.left, lane.right
        d = c[min(1, len(c) - 1)] - c[0]
        for side, sign in ((left, 1), (right, -1)):
            v = side[0] - c[0]
            assert sign * (d[0] * v[1] - d[1] * v[0]) > 0
            assert abs(np.hypot(*v) - lane.width / 2) < 1e-6


def test_actors_and_paths_in_both_frames():
    sim = make_scenario("intersection-straight", seed=2)
    s = sim.reset()
    for _ in range(5):
        s = sim.step([0.0, 0.0])
    aw, ae = s.actors_world, s.actors
    assert len(aw) == len(ae) == len(s.actor_paths) > 0 and aw.frame == "world" and ae.frame == "ego"
    pts = s.world_to_ego(np.stack([aw.x, aw.y], -1))
    assert np.allclose(pts[:, 0], ae.x) and np.allclose(pts[:, 1], ae.y)
    assert len(set(aw.ids.tolist())) == len(aw)
    for k in range(len(aw)):
        assert np.hypot(*(s.actor_paths[k][0] - [aw.x[k], aw.y[k]])) < 1e-9  # a path starts at its actor
    ids_before = dict(zip(aw.ids.tolist(), zip(aw.x, aw.y)))
    s2 = sim.step([0.0, 0.0])
    for i, x, y in zip(s2.actors_world.ids.tolist(), s2.actors_world.x, s2.actors_world.y):
        if i in ids_before:  # the same vehicle keeps its id and moves little in 0.1 s
            assert np.hypot(x - ids_before[i][0], y - ids_before[i][1]) < 2.5


def test_outcomes_timeout_stuck_offroad_collision():
    s = None
    sim = make_scenario(load_scenario("merge").with_(duration_s=1.0), 0)
    s = sim.reset()
    while not s.done:
        s = sim.step([0.0, 0.0])
    assert s.outcome == "timeout" and s.step == 10
    with pytest.raises(SimError, match="episode is over"):
        sim.step([0.0, 0.0])

    sim = make_scenario(load_scenario("merge").with_(stuck_s=1.0), 0)
    s = sim.reset()
    while not s.done:
        s = sim.step([-1.0, 0.0])
    assert s.outcome == "stuck" and s.stuck and s.ego.speed == 0.0  # braking stops, it never reverses

    sim = make_scenario("highway", 0)
    s = sim.reset()
    while not s.done:
        s = sim.step([0.0, 1.0])
    assert s.outcome == "off_road" and s.off_road and s.step < 60

    sim = make_scenario("highway", 4)
    s = sim.reset()
    ego = sim.env.vehicle
    lane = ego.lane
    sim.env.road.vehicles.append(Vehicle(sim.env.road, lane.position(lane.local_coordinates(ego.position)[0] + 15, 0),
                                         lane.heading_at(0), 0.0))
    while not s.done:
        s = sim.step([1.0, 0.0])
    assert s.outcome == "collision" and s.collision and s.step < 20
    assert set(o for o in ("timeout", "stuck", "off_road", "collision")) <= set(OUTCOMES)


def test_every_scenario_file_loads():
    from datatools.sim.scenarios import list_scenarios
    names = list_scenarios()
    cfgs = [load_scenario(n) for n in names]
    assert {c.family for c in cfgs} == set(FAMILIES) and all(c.name == n for c, n in zip(cfgs, names))
    assert all(c.policy_hz == 10 and c.max_steps == round(c.duration_s * 10) for c in cfgs)


def test_bad_input_gives_clear_errors(tmp_path):
    with pytest.raises(ScenarioError, match="unknown scenario 'nope'"):
        make_scenario("nope")
    with pytest.raises(ScenarioError, match="unknown family"):
        ScenarioConfig(name="x", family="racetrack")
    with pytest.raises(ScenarioError, match="unknown field"):
        ScenarioConfig.from_dict({"name": "x", "family": "merge", "speed": 3})
    with pytest.raises(ScenarioError, match="multiple of policy_hz"):
        ScenarioConfig(name="x", family="merge", sim_hz=15, policy_hz=10)
    # a scenario may name a `base:` scenario and change a few fields (the loader every YAML shares)
    dense, plain = load_scenario("highway-dense"), load_scenario("highway")
    assert (dense.lanes_count, dense.vehicles_count, dense.name) == (4, 40, "highway-dense")
    assert (dense.family, dense.target_speed, dense.route_length_m) == (plain.family, plain.target_speed, 400.0)
    bad = tmp_path / "broken.yaml"
    bad.write_text("name: [unclosed\n")
    with pytest.raises(ScenarioError, match="not valid YAML"):
        load_scenario(bad)
    sim = make_scenario("merge", 0)
    with pytest.raises(SimError, match="reset"):
        sim.step([0.0, 0.0])
    sim.reset()
    with pytest.raises(SimError, match="finite"):
        sim.step([np.nan, 0.0])
    with pytest.raises(SimError, match="finite"):
        sim.step([0.1])


def test_idm_constants_do_not_leak_between_families():
    sim = make_scenario("intersection-right", 0)
    sim.reset()
    # IntersectionEnv writes its constants onto its own traffic class only
    assert IDMVehicle.DISTANCE_WANTED == 10.0 and IDMVehicle.COMFORT_ACC_MIN == -5.0
    assert HighwayIDMVehicle.DISTANCE_WANTED == 10.0 and HighwayIDMVehicle.COMFORT_ACC_MAX == 3.0
    types = {type(v).__name__ for v in sim.env.road.vehicles if v is not sim.env.vehicle}
    assert types == {"JunctionIDMVehicle"}


def test_benchmarks_load_and_reject_overlap():
    b = load_benchmark("default")
    train, ev, val = set(b.split("train")), set(b.split("eval")), set(b.split("val"))
    assert train and ev and not train & ev
    # the val split (choices made by driving) shares no episode with either, and covers every scenario
    assert val and not val & train and not val & ev and {s for s, _ in val} == {s for s, _ in ev}
    assert set(b.families.values()) == set(FAMILIES)
    smoke = load_benchmark("smoke")
    assert {load_scenario(s).family for s, _ in smoke.split("train")} == set(FAMILIES)
    with pytest.raises(BenchmarkError, match="no split 'test'"):
        b.split("test")
    with pytest.raises(BenchmarkError, match="both 'train' and 'eval'"):
        parse_benchmark({"splits": {"train": [{"scenario": "merge", "seeds": [1, 2]}],
                                    "eval": [{"scenario": "merge", "seeds": {"start": 2, "count": 3}}]}}, "x")
    with pytest.raises(BenchmarkError, match="unknown scenario"):
        parse_benchmark({"splits": {"train": [{"scenario": "mars", "seeds": [1]}]}}, "x")
    with pytest.raises(BenchmarkError, match="unknown benchmark"):
        load_benchmark("no-such-benchmark")
