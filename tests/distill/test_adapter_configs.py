from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from datatools.bev.segmentation import to_segmentation
from distill.config import ConfigError, DistillConfig
from distill.losses import distill_loss
from distill.model import build_distill_model
from distill.student.model import collate_windows
from distill.teacher import RoachNet
from schemas import FrameSchema, FrameSchemaConfig, configs_dir, default_cameras
from schemas.synthetic import synthetic_frame
from schemas.taps import ALL_TAPS

YAMLS = sorted((configs_dir() / "distill").glob("*.yaml"))
PAPER_ROWS = {"driveadapter", "wo_feature_alignment", "wo_mask", "wo_action_loss", "adapters_early", "adapters_late",
              "wo_raw_bev_feature", "unfrozen_teacher", "target_bev", "target_cnn2", "target_cnn4", "target_cnn6",
              "target_latent", "target_action", "bc_student", "student_frozen_teacher"}
OTHER_RECIPES = {"driveadapter_uniform", "driveadapter_teacher_target", "driveadapter_no_prev_action",  # the full
                 # recipe trained another way (the study-levers experiment: sampler, override target, previous
                 # action input), and a Table 5 placement with identity-initialised adapters
                 "adapters_late_identity"}


@pytest.fixture(scope="module")
def schema():
    # small cameras and LiDAR budget keep 16 training steps fast; every shape still follows the schema
    cams = tuple(replace(c, width=64, height=32) for c in default_cameras())
    return FrameSchema(FrameSchemaConfig(cameras=cams, lidar_max_points=1024))


@pytest.fixture(scope="module")
def batch(schema):
    """Two windows [-1, 0] of schema-valid frames + the stored targets, collated as a reader would."""
    windows = [[synthetic_frame(schema, f"ep{b}", s) for s in (4, 5)] for b in range(2)]
    for w in windows:
        for i, f in enumerate(w):
            f["t_ns"] = np.int64(i * 500_000_000)
    names = [n for n in schema.names if n not in ("episode_id",)]
    data = collate_windows(windows, names)
    current = {k: v[:, -1] for k, v in data.items()}
    current["route_mask"] = current["bev.masks"][:, schema.layout.route_channel]
    current["seg_target"] = to_segmentation(current["bev.masks"], schema.layout)
    current["rule_override"] = torch.tensor([True, False])
    return data, current


def teacher_size(teacher) -> int:
    return sum(p.numel() for p in teacher.parameters())


def test_every_paper_row_has_a_yaml():
    assert {p.stem for p in YAMLS} == PAPER_ROWS | OTHER_RECIPES


@pytest.mark.parametrize("path", YAMLS, ids=lambda p: p.stem)
def test_yaml_builds_a_model_that_trains_one_step(path: Path, schema, batch):
    cfg = DistillConfig.from_yaml(path)
    assert cfg.name == path.stem and cfg.description
    torch.manual_seed(0)
    teacher = RoachNet(schema.layout)
    assert sum(p.numel() for p in build_distill_model(cfg, teacher, schema).parameters()) > teacher_size(teacher)
    # the recipe's switches at a tiny width: the switches are under test here, not the sizes
    cfg = replace(cfg, student=replace(cfg.student, lidar_channels=4, camera_channels=4, raw_channels=4),
                  adapter=replace(cfg.adapter, raw_stack_channels=(4, 4, 4, 4, 8, 8), raw_proj_dim=32, head_hidden=32))
    model = build_distill_model(cfg, teacher, schema).train()
    data, current = batch
    inputs = {k: data[k] for k in model.student.fields}
    inputs.update(measurements=current["measurements"], route_mask=current["route_mask"])
    out = model(inputs)
    assert out["alpha"].shape == (2, 2) and (out["beta"] > 0).all()
    for tap, x in out["taps"].items():
        assert tuple(x.shape[1:]) == schema[f"teacher.{tap}"].shape and tap in ALL_TAPS
    terms = distill_loss(out, current, cfg)
    assert torch.isfinite(terms["total"]) and terms["total"] > 0
    assert ("align" in terms) == (cfg.feature_alignment and bool(out["taps"]))
    assert ("action" in terms) == cfg.action_loss and ("seg" in terms) == cfg.seg_loss
    terms["total"].backward()
    teacher_grads = [p.grad for p in teacher.parameters()]
    if cfg.freeze_teacher:
        assert all(g is None for g in teacher_grads)
    else:
        assert any(g is not None and g.abs().sum() > 0 for g in teacher_grads)
    trained = [p for p in model.parameters() if p.requires_grad and p.grad is not None and p.grad.abs().sum() > 0]
    assert trained
    if cfg.target == "bev" and cfg.adapters == "none" and not cfg.action_loss:
        # the student alone learns: from the segmentation loss
        assert all(any(p is q for q in model.student.parameters()) for p in trained)

    # the adapter switches build what they name
    conv = set(ALL_TAPS[:6])
    adapted = set(model.drive.adapted)
    if cfg.adapters == "none":
        assert not adapted
    elif cfg.adapters == "early":
        assert adapted <= conv
    elif cfg.adapters == "late":
        assert not adapted & conv
    assert model.drive.use_raw_in_adapters == (cfg.raw_bev_feature and bool(adapted))
    if cfg.target == "bev":  # the teacher runs whole: every tap the switch names gets an adapter
        from distill.adapter.model import ADAPTED_TAPS

        assert adapted == set(ADAPTED_TAPS[cfg.adapters])
        assert (model.drive.raw_pyramid is not None) == model.drive.use_raw_in_adapters
    # the mask switch: on an all-override batch the alignment vanishes exactly when the recipe masks
    if "align" in terms:
        all_override = dict(current, rule_override=torch.ones(2, dtype=torch.bool))
        align = distill_loss(out, all_override, cfg)["align"].item()
        assert (align == 0.0) == cfg.mask, align

    # one optimizer step: the loss on the batch goes down, the teacher moves exactly when it is not frozen
    names = {id(p): n for n, p in model.named_parameters()}
    teacher_ids = {id(p) for p in teacher.parameters()}
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    optimizer.step()
    moved = {id(p) for n, p in model.named_parameters() if not torch.equal(p.detach(), before[n])}
    assert bool(moved & teacher_ids) == (not cfg.freeze_teacher)
    assert {id(p) for p in trained} <= moved, sorted(names[i] for i in {id(p) for p in trained} - moved)
    after = distill_loss(model(inputs), current, cfg)["total"].item()
    assert after < terms["total"].item(), (after, terms["total"].item())


def test_table_switches_are_what_the_paper_ablates():
    load = lambda name: DistillConfig.from_yaml(configs_dir() / "distill" / f"{name}.yaml")
    base = load("driveadapter")
    assert (base.target, base.adapters, base.raw_bev_feature, base.freeze_teacher, base.feature_alignment, base.mask,
            base.action_loss) == ("bev", "all", True, True, True, True, True)
    assert (base.optim.lr, base.optim.weight_decay, base.optim.grad_clip, base.optim.schedule, base.epochs) == \
        (1e-4, 1e-7, 35.0, "cosine", 60)
    assert base.loss.tap_weights["cnn0"] == 50.0 and base.loss.tap_weights["latent"] == 2.5
    assert tuple(base.loss.override_accel_beta) == (0.8, 5.5) and base.loss.action_weight == 2.0
    # each ablation differs from the full recipe in exactly the switch it names
    b = base.to_dict()
    b_loss = b["loss"]
    changed = {"wo_feature_alignment": {"feature_alignment": False}, "wo_mask": {"mask": False},
               "wo_action_loss": {"action_loss": False}, "adapters_early": {"adapters": "early"},
               "adapters_late": {"adapters": "late"}, "wo_raw_bev_feature": {"raw_bev_feature": False},
               "unfrozen_teacher": {"freeze_teacher": False}, "driveadapter_uniform": {"sampler": "uniform"},
               "driveadapter_teacher_target": {"loss": {**b_loss, "override_accel_beta": None}},
               "driveadapter_no_prev_action": {"previous_action_input": False},
               "adapters_late_identity": {"adapters": "late", "adapter": {**b["adapter"], "init": "identity"}}}
    for name, diff in changed.items():
        d = load(name).to_dict()
        assert {k: v for k, v in d.items() if b[k] != v and k not in ("name", "description")} == diff, name
    assert load("target_cnn6").target_tap == "cnn5" and load("target_cnn2").target_tap == "cnn1"
    assert load("student_frozen_teacher").to_dict() | {"name": 0, "description": 0} == \
        load("target_bev").to_dict() | {"name": 0, "description": 0}


BAD_RECIPES = [
    ("adapters: middle\n", "adapters must be one of all, early, late, none"),
    ("optim: {lr: 1e-4, momentum: 0.9}\n", "unknown key\\(s\\) momentum for OptimConfig"),
    ("sampler: sequential\n", "sampler must be one of chunk, uniform"),
    ("optim: {schedule_steps: -1}\n", "optim.schedule_steps must be >= 0"),
    ("optim: {lr: 1e-4}\nbatch_size: many\n", "batch_size must be int"),
    ("base: bad.yaml\n", "loops back"),
    ("target: [bev\n", "not valid YAML"),
]


@pytest.mark.parametrize("text, message", BAD_RECIPES)
def test_bad_recipes_are_refused_with_one_line(tmp_path, text, message):
    (tmp_path / "bad.yaml").write_text(text)
    with pytest.raises(ConfigError, match=message):
        DistillConfig.from_yaml(tmp_path / "bad.yaml")


def test_a_recipe_on_a_base_overrides_only_what_it_names(tmp_path):
    # "1e-4" without a dot is a string to YAML 1.1; it still reads as a number
    (tmp_path / "f.yaml").write_text(f"base: {configs_dir() / 'distill' / 'driveadapter.yaml'}\noptim: {{lr: 3e-4}}\n")
    cfg = DistillConfig.from_yaml(tmp_path / "f.yaml")
    assert cfg.optim.lr == 3e-4 and cfg.optim.grad_clip == 35.0 and cfg.adapters == "all"
    assert DistillConfig.from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize("mode", ["all", "seg"])
def test_student_gradient_says_which_losses_train_the_student(mode, schema, batch):
    """student_gradient: seg -> the alignment and action losses train the adapters and never reach the student;
    all (the paper) -> they reach it, through its predicted BEV and its raw feature."""
    cfg = DistillConfig.from_yaml("driveadapter")
    cfg = replace(cfg, student_gradient=mode,
                  student=replace(cfg.student, lidar_channels=4, camera_channels=4, raw_channels=4),
                  adapter=replace(cfg.adapter, raw_stack_channels=(4, 4, 4, 4, 8, 8), raw_proj_dim=32, head_hidden=32))
    torch.manual_seed(0)
    model = build_distill_model(cfg, RoachNet(schema.layout), schema).train()
    data, current = batch
    inputs = {k: data[k] for k in model.student.fields}
    inputs.update(measurements=current["measurements"], route_mask=current["route_mask"])
    terms = distill_loss(model(inputs), current, cfg)
    (terms["align"] + terms["action"]).backward()  # every term but the segmentation loss
    student = [p.grad for p in model.student.parameters()]
    adapters = [p.grad for n, p in model.drive.named_parameters() if p.requires_grad]
    assert any(g is not None and g.abs().sum() > 0 for g in adapters)
    reached = any(g is not None and g.abs().sum() > 0 for g in student)
    assert reached == (mode == "all")
    model.zero_grad(set_to_none=True)
    distill_loss(model(inputs), current, cfg)["seg"].backward()  # the segmentation loss trains it either way
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.student.parameters())


def test_student_gradient_seg_needs_a_segmenting_student():
    with pytest.raises(ConfigError, match="student_gradient"):
        replace(DistillConfig.from_yaml("bc_student"), student_gradient="seg")
    with pytest.raises(ConfigError, match="student_gradient"):
        replace(DistillConfig.from_yaml("driveadapter"), student_gradient="sometimes")
