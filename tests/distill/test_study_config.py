"""The study's teacher section: any teacher recipe field, on top of configs/teacher/default.yaml."""
import pytest

from distill.pipeline import load_experiment, study_teacher_config
from distill.teacher.config import TeacherTrainConfig
from schemas.config_loader import ConfigError


def test_teacher_section_overrides_the_recipe_field_by_field():
    exp = load_experiment("study")
    recipe = TeacherTrainConfig.from_yaml()
    cfg = study_teacher_config(exp)
    assert cfg.bev_layout == exp["bev_layout"] != recipe.bev_layout
    for key, value in exp["teacher"].items():
        assert getattr(cfg, key) == value, key
    # what the section leaves out stays the recipe's
    assert (cfg.loss, cfg.target_concentration, cfg.optim) == (recipe.loss, recipe.target_concentration, recipe.optim)
    tweaked = study_teacher_config({**exp, "teacher": {**exp["teacher"], "expert_prob": 0.3, "optim": {"lr": 5e-4}}})
    assert tweaked.expert_prob == 0.3 != recipe.expert_prob
    assert tweaked.optim.lr == 5e-4 and tweaked.optim.weight_decay == recipe.optim.weight_decay


def test_a_section_without_dagger_rounds_trains_bc_only():
    cfg = study_teacher_config({"name": "x", "teacher": {"expert_episodes": 3}})
    assert cfg.dagger_rounds == 0 and cfg.expert_episodes == 3


@pytest.mark.parametrize("section, needle", [({"expert_episodes": 3, "dagger_round": 2}, "dagger_round"),
                                             ({"expert_episodes": "many"}, "expert_episodes"),
                                             ({"expert_prob": 1.5}, "expert_prob")])
def test_a_bad_teacher_section_is_refused_with_the_key(section, needle):
    with pytest.raises(ConfigError, match=needle):
        study_teacher_config({"name": "x", "teacher": section})
