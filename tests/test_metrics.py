import pytest

from distill.metrics import EpisodeScore, infraction_score, infractions_of, summarize


def test_collision_halfway_gives_rc_half_is_060():
    s = EpisodeScore("e", "intersection-left", 1, "collision", 0.5, infractions_of("collision"))
    assert s.route_completion == 0.5
    assert s.infraction_score == pytest.approx(0.60)
    assert s.driving_score == pytest.approx(0.30)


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
