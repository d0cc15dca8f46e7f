import pytest

from distill.metrics import EpisodeScore, infraction_score, infractions_of, summarize


def test_collision_halfway_gives_rc_half_is_060():
    """RC from a real highway-env scene's route (progress over planned length), IS from the outcome."""
    from dataclasses import replace

    from datatools.sim.scenarios import make_scenario

    scene = make_scenario("intersection-left", 1).reset()
    assert scene.route_length_m > 10 and scene.route_completion < 0.05  # the episode starts at the route's start
    halfway = replace(scene, route_progress_m=0.5 * scene.route_length_m)
    assert halfway.route_completion == pytest.approx(0.5)
    assert replace(scene, route_progress_m=2 * scene.route_length_m).route_completion == 1.0  # capped
    assert replace(scene, route_length_m=0.0).route_completion == 0.0  # no route: nothing completed
    s = EpisodeScore("e", "intersection-left", 1, "collision", halfway.route_completion, infractions_of("collision"))
    assert s.infractions == ["collision_vehicle"]
    assert s.infraction_score == pytest.approx(0.60)
    assert s.driving_score == pytest.approx(0.30)
    static = EpisodeScore("e", "intersection-left", 1, "collision", halfway.route_completion,
                          infractions_of("collision", "static"))
    assert static.infractions == ["collision_static"] and static.driving_score == pytest.approx(0.5 * 0.65)
    assert EpisodeScore("e", "x", 1, "timeout", 0.5, infractions_of("timeout")).driving_score == pytest.approx(0.5)


def test_penalties_multiply_and_unknown_is_refused():
    assert infraction_score(["collision_vehicle", "off_road"]) == pytest.approx(0.60 * 0.65)
    assert infraction_score([]) == 1.0
    with pytest.raises(ValueError):
        infraction_score(["red_light"])


def test_summary_means():
    a = EpisodeScore("a", "highway", 1, "success", 1.0)
    b = EpisodeScore("b", "highway", 2, "off_road", 0.4, infractions_of("off_road"))
    c = EpisodeScore("c", "merge", 3, "timeout", 0.8)
    m = summarize([a, b, c])
    assert m["episodes"] == 3
    assert m["driving_score"] == pytest.approx((1.0 + 0.4 * 0.65 + 0.8) / 3)
    assert m["success_rate"] == pytest.approx(1 / 3)
    assert m["collision_rate"] == 0.0
    assert summarize([])["episodes"] == 0
