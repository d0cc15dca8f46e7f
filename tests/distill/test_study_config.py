"""The study's teacher section: any teacher recipe field, on top of configs/teacher/default.yaml."""
import pytest
from pathlib import Path

from distill.pipeline import load_experiment, study_teacher_config
from distill.teacher.config import TeacherTrainConfig
from schemas.config_loader import ConfigError
from helpers import ROOT


def test_teacher_section_overrides_the_recipe_field_by_field():
    exp = load_experiment("study")
    recipe = TeacherTrainConfig.from_yaml()
    cfg = study_teacher_config(exp)
    assert cfg.bev_layout == exp["bev_layout"] != recipe.bev_layout
    assert exp["teacher"]["choose"] == {"episodes": 9, "split": "val"}  # the study's, not the recipe's
    assert exp["teacher"]["seeds"] == 1  # the study's too: how many teachers it trains
    for key, value in exp["teacher"].items():
        if key not in ("choose", "seeds"):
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


def test_train_section_merges_into_every_agents_recipe_field_by_field():
    from distill.config import DistillConfig
    from distill.pipeline import study_agent_config

    exp = load_experiment("study")
    tr = exp["train"]
    for name in exp["agents"]:
        recipe = DistillConfig.from_yaml(name)
        cfg = study_agent_config(name, tr, steps=tr["max_steps"])
        assert cfg.optim.schedule_steps == tr["max_steps"] and cfg.optim.lr == tr["optim"]["lr"]
        assert cfg.optim.weight_decay == recipe.optim.weight_decay
        for section in ("student", "adapter", "loss"):
            for key, value in tr[section].items():
                got = getattr(getattr(cfg, section), key)
                assert got == (tuple(value) if isinstance(value, list) else value), (name, section, key)
        # what the section leaves alone is the recipe's: the agent's own switches survive the merge
        assert (cfg.target, cfg.adapters, cfg.mask, cfg.feature_alignment, cfg.loss.tap_weights) == \
            (recipe.target, recipe.adapters, recipe.mask, recipe.feature_alignment, recipe.loss.tap_weights)
        assert cfg.student.camera_lift == recipe.student.camera_lift


def test_a_bad_train_section_is_refused_with_the_key():
    from distill.pipeline import study_agent_config

    with pytest.raises(ConfigError, match="bev_res"):
        study_agent_config("driveadapter", {"student": {"bev_res": 0.8}}, steps=10)
    with pytest.raises(ConfigError, match="raw_proj_dim"):
        study_agent_config("driveadapter", {"adapter": {"raw_proj_dim": "wide"}}, steps=10)


def test_train_recipe_reaches_every_agent_and_per_agent_only_its_own():
    from distill.pipeline import study_agent_config

    tr = {"max_steps": 5, "recipe": {"student_gradient": "seg"},
          "per_agent": {"bc_student": {"student_gradient": "all", "loss": {"action_weight": 3.0}}}}
    assert study_agent_config("driveadapter", tr, 5).student_gradient == "seg"
    assert study_agent_config("wo_mask", tr, 5).loss.action_weight == 2.0
    bc = study_agent_config("bc_student", tr, 5)
    assert bc.student_gradient == "all" and bc.loss.action_weight == 3.0
    # without its per-agent line the BC student (it predicts actions, not a BEV) is refused, naming the field
    with pytest.raises(ConfigError, match="student_gradient"):
        study_agent_config("bc_student", {**tr, "per_agent": {}}, 5)


def test_per_agent_must_name_agents_of_the_experiment():
    exp = load_experiment("tiny")
    from distill.pipeline import ExperimentConfig
    from schemas.config_loader import build

    with pytest.raises(ConfigError, match="per_agent names nobody"):
        build(ExperimentConfig, {**exp, "train": {**exp["train"], "per_agent": {"nobody": {}}}}, "x")


@pytest.mark.parametrize("section, needle", [({"agents": ["nobody"]}, "nobody is not one"),
                                             ({"agents": []}, "must name agents"),
                                             ({"agents": ["driveadapter"], "round": 2}, "unknown key.*round"),
                                             ({"agents": ["driveadapter"], "rounds": 0}, "rounds >= 1"),
                                             ({"agents": ["driveadapter"], "teacher_prob": 1.5}, "teacher_prob"),
                                             ({"agents": ["driveadapter"], "episodes": "many"}, "student_dagger")])
def test_a_bad_student_dagger_section_is_refused_with_what_is_wrong(section, needle):
    from distill.pipeline import ExperimentConfig
    from schemas.config_loader import build

    exp = load_experiment("tiny")
    with pytest.raises(ConfigError, match=needle):
        build(ExperimentConfig, {**exp, "student_dagger": section}, "x")


def test_student_dagger_section_defaults_and_rows_are_named():
    from distill.pipeline import ExperimentConfig, row_name
    from schemas.config_loader import build

    exp = build(ExperimentConfig, {**load_experiment("tiny"), "student_dagger": {"agents": ["driveadapter"]}}, "x")
    assert exp.student_dagger == {"agents": ["driveadapter"], "episodes": 36, "teacher_prob": 0.3, "rounds": 1}
    assert row_name("driveadapter+sdagger1") == "DriveAdapter + student DAgger (1 round)"
    assert row_name("driveadapter+sdagger2+rule") == "DriveAdapter + student DAgger (2 rounds) + Rule"
    assert row_name("driveadapter+rule") == "DriveAdapter + Rule"


@pytest.mark.parametrize("noise, needle", [({"noise_std": -0.1}, "noise_std"),
                                           ({"noise_episode_fraction": 1.5}, "noise_episode_fraction"),
                                           ({"noise_correlation_s": "long"}, "must be numbers")])
def test_bad_distillation_noise_is_refused_at_load(noise, needle):
    from distill.pipeline import ExperimentConfig
    from schemas.config_loader import build

    exp = load_experiment("tiny")
    with pytest.raises(ConfigError, match=needle):
        build(ExperimentConfig, {**exp, "distill_data": {**exp["distill_data"], **noise}}, "x")


def test_a_resumed_study_refuses_distillation_data_of_other_noise(collection):
    from datatools.store import open_dataset
    from distill.pipeline import StudyResumeError, _refuse_stale, distill_noise, recorded_noise

    made = open_dataset(collection.root).manifest  # collected without noise, before the correlation option
    have = {"teacher_sha256": "x", **recorded_noise(made.collector)}
    _refuse_stale(collection.root, have, {"teacher_sha256": "x", **distill_noise({})})  # the same: reused
    with pytest.raises(StudyResumeError, match="noise_std"):
        _refuse_stale(collection.root, have, {"teacher_sha256": "x", **distill_noise({"noise_std": 0.05})})
    with pytest.raises(StudyResumeError, match="noise_correlation_s"):
        _refuse_stale(collection.root, {**have, "noise_std": 0.05},
                      {"teacher_sha256": "x", **distill_noise({"noise_std": 0.05, "noise_correlation_s": 0.5})})


def test_a_shared_student_goes_to_every_row_that_trains_its_student_by_segmentation_alone(tmp_path):
    from distill.pipeline import agent_steps, shared_students, study_agent_config

    exp = load_experiment("study")
    assert shared_students(exp, tmp_path) == {}  # the section is optional
    exp["train"]["shared_student"] = {"agent": "student_frozen_teacher", "max_steps": 1000}
    got = shared_students(exp, tmp_path)
    src = str(tmp_path / "runs" / "student_frozen_teacher")
    # the BC student predicts actions and trains its student by the action loss: it keeps its own
    assert set(got) == set(exp["agents"]) - {"student_frozen_teacher", "bc_student"}
    assert set(got.values()) == {src}
    assert agent_steps(exp, "student_frozen_teacher", 1.0) == 1000 and agent_steps(exp, "driveadapter", 1.0) == 240
    assert agent_steps(exp, "student_frozen_teacher", 0.5) == 500
    cfg = study_agent_config("driveadapter", exp["train"], 240, got["driveadapter"])
    assert cfg.student_checkpoint == src and cfg.freeze_student and cfg.optim.schedule_steps == 240
    # everything else of the recipe as without the section
    plain = study_agent_config("driveadapter", exp["train"], 240).to_dict()
    assert {k: v for k, v in cfg.to_dict().items() if plain[k] != v} == {"student_checkpoint": src,
                                                                        "freeze_student": True}


@pytest.mark.parametrize("section,needle", [({"agent": "driveadapterx", "max_steps": 5}, "must name an agent"),
                                            ({"agent": "driveadapter", "max_steps": 0}, "max_steps must be"),
                                            ({"agent": "driveadapter", "max_steps": "long"}, "max_steps must be"),
                                            ({"agent": "driveadapter", "steps": 5}, "unknown key")])
def test_a_bad_shared_student_section_is_refused_at_load(tmp_path, section, needle):
    import yaml

    from distill.pipeline import load_experiment as load

    p = tmp_path / "x.yaml"
    p.write_text(yaml.safe_dump({"base": str(ROOT / "configs" / "experiments" / "tiny.yaml"),
                                 "train": {"shared_student": section}}))
    with pytest.raises(ConfigError, match=needle):
        load(str(p))


@pytest.mark.parametrize("section, needle", [({"checkpoints": 3, "episodes": 2, "every": 4}, "unknown key.*every"),
                                             ({"checkpoints": 0, "episodes": 2}, "checkpoints must be an integer"),
                                             ({"checkpoints": 3, "episodes": True}, "episodes must be an integer"),
                                             ({"checkpoints": 3}, "episodes must be an integer"),
                                             ({"checkpoints": 3, "episodes": 2, "split": "eval"},
                                              "the split the study reports on")])
def test_a_bad_choose_section_is_refused_in_one_line(section, needle):
    exp = load_experiment("tiny")
    from distill.pipeline import ExperimentConfig
    from schemas.config_loader import build

    with pytest.raises(ConfigError, match=needle):
        build(ExperimentConfig, {**exp, "train": {**exp["train"], "choose": section}}, "x")


@pytest.mark.parametrize("section, needle", [({"episodes": 2, "checkpoints": 3}, "unknown key.*checkpoints"),
                                             ({"episodes": 0}, "teacher.choose.episodes must be an integer"),
                                             ({"split": "val"}, "teacher.choose.episodes must be an integer"),
                                             ({"episodes": 2, "split": "eval"}, "the split the study reports on")])
def test_a_bad_teacher_choose_section_is_refused_in_one_line(section, needle):
    exp = load_experiment("tiny")
    from distill.pipeline import ExperimentConfig, study_teacher_config
    from schemas.config_loader import build

    with pytest.raises(ConfigError, match=needle):
        build(ExperimentConfig, {**exp, "teacher": {**exp["teacher"], "choose": section}}, "x")
    # a good one is the study's business, not the teacher recipe's
    assert exp["teacher"]["choose"] == {"episodes": 1, "split": "val"}
    assert "choose" not in study_teacher_config(exp).to_dict()


def test_choose_keeps_evenly_spaced_checkpoints_the_last_among_them():
    from distill.pipeline import keep_every

    assert load_experiment("tiny")["train"]["choose"] == {"checkpoints": 2, "episodes": 1, "split": "val"}
    for steps, n, kept in ((240, 6, [40, 80, 120, 160, 200, 240]), (1000, 6, [167, 334, 501, 668, 835, 1000]),
                           (3, 2, [2, 3]), (4, 2, [2, 4]), (2, 5, [1, 2])):
        k = keep_every(steps, n)
        assert sorted({s for s in range(1, steps + 1) if s % k == 0} | {steps}) == kept, (steps, n)


@pytest.mark.parametrize("seeds", [0, -1, True, "2", 1.5])
def test_bad_train_seeds_are_refused_in_one_line(seeds):
    from distill.pipeline import ExperimentConfig
    from schemas.config_loader import build

    exp = load_experiment("tiny")
    with pytest.raises(ConfigError, match="train.seeds must be an integer >= 1"):
        build(ExperimentConfig, {**exp, "train": {**exp["train"], "seeds": seeds}}, "x")
    assert exp["train"]["seeds"] == 1  # the default: one training per row


@pytest.mark.parametrize("teacher,needle", [({"seeds": 0}, "teacher.seeds must be an integer >= 1"),
                                            ({"seeds": "2"}, "teacher.seeds must be an integer >= 1"),
                                            ({"seeds": 2, "choose": None}, "teacher.seeds: 2 needs teacher.choose")])
def test_bad_teacher_seeds_are_refused_in_one_line(teacher, needle):
    from distill.pipeline import ExperimentConfig, study_teacher_config, teacher_dirs
    from schemas.config_loader import build

    exp = load_experiment("tiny")
    with pytest.raises(ConfigError, match=needle):
        build(ExperimentConfig, {**exp, "teacher": {**exp["teacher"], **teacher}}, "x")
    one = build(ExperimentConfig, {**exp, "teacher": {**exp["teacher"], "seeds": 1}}, "x").to_dict()
    # seeds is the study's, not the recipe's: every teacher has the recipe of seed 0 but its seed
    assert study_teacher_config(one) == study_teacher_config(exp)
    assert [d.name for d in teacher_dirs(Path("OUT"), 3)] == ["teacher", "teacher-seed1", "teacher-seed2"]


def test_a_training_seed_offsets_the_recipes_seed_and_changes_nothing_else(tmp_path):
    from distill.pipeline import seed_suffix, shared_students, study_agent_config

    tr = load_experiment("tiny")["train"]
    base = study_agent_config("driveadapter", tr, 3).to_dict()
    for s in (1, 2):
        other = study_agent_config("driveadapter", tr, 3, seed=s).to_dict()
        assert other.pop("seed") == base["seed"] + s and other == {k: v for k, v in base.items() if k != "seed"}
    assert study_agent_config("driveadapter", tr, 3, seed=0).to_dict() == base
    assert [seed_suffix(s) for s in (0, 1, 2)] == ["", "-seed1", "-seed2"]
    # a shared student is the shared agent's run of the same seed
    exp = load_experiment("tiny")
    assert shared_students(exp, tmp_path) == {"driveadapter": str(tmp_path / "runs" / "student_frozen_teacher")}
    assert shared_students(exp, tmp_path, 2) == {"driveadapter": str(tmp_path / "runs" / "student_frozen_teacher-seed2")}


@pytest.mark.parametrize("pairs, needle", [([["driveadapter", "nobody"]], "names nobody, not a row"),
                                           ([["driveadapter"]], "not a pair"),
                                           ([["driveadapter", "driveadapter"]], "not a pair"),
                                           ("driveadapter", "must be a list")])
def test_a_bad_eval_pairs_entry_is_refused_with_what_is_wrong(pairs, needle):
    from distill.pipeline import ExperimentConfig
    from schemas.config_loader import build

    exp = load_experiment("tiny")
    with pytest.raises(ConfigError, match=needle):
        build(ExperimentConfig, {**exp, "eval": {**exp["eval"], "pairs": pairs}}, "x")


def test_the_study_compares_its_identity_late_adapters_with_their_starting_point():
    exp = load_experiment("study")
    pairs = exp["eval"]["pairs"]
    assert ["adapters_late_identity", "student_frozen_teacher"] in pairs


@pytest.mark.parametrize("section, needle", [
    ({"episodes": 0}, "train.choose_seed.episodes must be an integer"),
    ({"episodes": 3, "split": "eval"}, "the split the study reports on"),
    ({"episodes": 3, "checkpoints": 2}, "unknown key.*checkpoints")])
def test_a_bad_choose_seed_section_is_refused_in_one_line(section, needle):
    from distill.pipeline import ExperimentConfig
    from schemas.config_loader import build

    exp = load_experiment("tiny")
    with pytest.raises(ConfigError, match=needle):
        build(ExperimentConfig, {**exp, "train": {**exp["train"], "seeds": 2, "choose_seed": section}}, "x")
    good = build(ExperimentConfig, {**exp, "train": {**exp["train"], "seeds": 3, "choose_seed": {"episodes": 3}}}, "x")
    assert good.train["choose_seed"] == {"episodes": 3, "split": "val"}


def test_choose_seed_with_one_training_is_refused_before_any_work(tmp_path):
    # train.seeds may come from `drivekit study --seeds N` after loading, so the study checks it when it starts
    from distill.pipeline import run_study

    exp = load_experiment("tiny")
    exp["train"]["choose_seed"] = {"episodes": 1, "split": "val"}
    with pytest.raises(ConfigError, match="train.choose_seed needs train.seeds >= 2 \\(got 1\\)"):
        run_study(exp, tmp_path / "out", progress=False, log=lambda *a: None)
    assert not (tmp_path / "out" / "teacher").exists()
