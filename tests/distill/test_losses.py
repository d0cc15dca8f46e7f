import math

import pytest
import torch
from torch.distributions import Beta, kl_divergence

from distill.losses import (DEFAULT_TAP_WEIGHTS, action_kl_loss, bev_seg_loss, masked_alignment_loss,
                            override_target_beta)


def test_default_tap_weights_are_the_facts():
    assert DEFAULT_TAP_WEIGHTS == {"cnn0": 50.0, "cnn1": 20.0, "cnn2": 10.0, "cnn3": 5.0, "cnn4": 2.0, "cnn5": 1.0,
                                   "latent": 2.5}


def test_alignment_smooth_l1_by_hand():
    # |d| < 1: 0.5 d^2; |d| >= 1: |d| - 0.5
    adapted = {"cnn5": torch.tensor([[[[0.5, 2.0]]]]), "latent": torch.tensor([[1.0, 1.0]])}
    target = {"cnn5": torch.zeros(1, 1, 1, 2), "latent": torch.tensor([[0.0, 4.0]])}
    loss = masked_alignment_loss(adapted, target, torch.tensor([False]))
    cnn5 = (0.5 * 0.25 + 1.5) / 2  # mean over the tap's elements
    latent = (0.5 + 2.5) / 2
    assert loss.item() == pytest.approx(1.0 * cnn5 + 2.5 * latent)
    # a tap with no weight (or no target) does not count
    assert masked_alignment_loss(adapted, target, torch.tensor([False]), {"cnn5": 1.0}).item() == pytest.approx(cnn5)
    assert masked_alignment_loss(adapted, {"cnn5": target["cnn5"]}, torch.tensor([False])).item() == pytest.approx(cnn5)


def test_alignment_normalised_by_unmasked_samples():
    torch.manual_seed(0)
    a = {"cnn3": torch.randn(4, 2, 3, 3), "latent": torch.randn(4, 5)}
    t = {"cnn3": torch.randn(4, 2, 3, 3), "latent": torch.randn(4, 5)}
    override = torch.tensor([False, True, False, True])
    keep = [0, 2]
    masked = masked_alignment_loss(a, t, override)
    only_kept = masked_alignment_loss({k: v[keep] for k, v in a.items()}, {k: v[keep] for k, v in t.items()},
                                      torch.zeros(2, dtype=torch.bool))
    assert masked.item() == pytest.approx(only_kept.item(), rel=1e-6)
    # mask off (the "w/o mask" ablation): every sample counts, i.e. the plain batch mean
    unmasked = masked_alignment_loss(a, t, override, mask=False)
    assert unmasked.item() == pytest.approx(masked_alignment_loss(a, t, torch.zeros(4, dtype=torch.bool)).item())
    assert unmasked.item() != pytest.approx(masked.item())


def test_all_override_batch_zero_alignment_nonzero_action():
    a = {"cnn0": torch.randn(3, 8, 4, 4, requires_grad=True), "latent": torch.randn(3, 256, requires_grad=True)}
    t = {"cnn0": torch.randn(3, 8, 4, 4), "latent": torch.randn(3, 256)}
    override = torch.ones(3, dtype=torch.bool)
    align = masked_alignment_loss(a, t, override)
    assert align.item() == 0.0 and torch.isfinite(align)
    align.backward()
    assert all(torch.isfinite(v.grad).all() and (v.grad == 0).all() for v in a.values())
    alpha_p = torch.full((3, 2), 2.0, requires_grad=True)
    beta_p = torch.full((3, 2), 2.0, requires_grad=True)
    act = action_kl_loss(alpha_p, beta_p, torch.full((3, 2), 2.0), torch.full((3, 2), 2.0), override)
    # the teacher's own Beta equals the prediction, but on override frames the target accel is the brake Beta
    assert act.item() > 0.1
    act.backward()
    assert alpha_p.grad[:, 0].abs().sum() > 0


def test_action_kl_by_hand():
    # KL(Beta(1,1) || Beta(2,1)) = integral of log(1 / 2x) over [0, 1] = 1 - ln 2
    one, two = torch.ones(1, 2), torch.tensor([[2.0, 2.0]])
    loss = action_kl_loss(two, one, one, one, torch.tensor([False]), steer=torch.tensor([0.0]))
    kl = 1 - math.log(2)
    assert loss.item() == pytest.approx(2.0 * 0.5 * (0.5 * kl + 0.5 * kl))  # weight 2, (1 + 0)^3 / 2, both dims
    # a steer of 1 weighs (1 + 1)^3 / 2 = 4 instead of 1/2
    loss_turn = action_kl_loss(two, one, one, one, torch.tensor([False]), steer=torch.tensor([1.0]))
    assert loss_turn.item() == pytest.approx(loss.item() * 8)
    # identical distributions: zero
    assert action_kl_loss(two, one, two, one, torch.tensor([False])).item() == pytest.approx(0.0, abs=1e-7)
    # without an explicit steer, the target's mode steer weighs the sample: Beta(1,1) has mean 0.5 -> steer 0
    assert action_kl_loss(two, one, one, one, torch.tensor([False])).item() == pytest.approx(loss.item())


def test_action_weight_is_per_sample_not_the_public_broadcast():
    alpha_p = torch.tensor([[2.0, 2.0], [2.0, 5.0]])
    beta_p = torch.tensor([[2.0, 2.0], [3.0, 1.5]])
    alpha_t = torch.tensor([[2.0, 3.0], [2.0, 2.0]])
    beta_t = torch.tensor([[2.0, 2.0], [3.0, 2.0]])
    steer = torch.tensor([0.0, 0.8])
    loss = action_kl_loss(alpha_p, beta_p, alpha_t, beta_t, torch.zeros(2, dtype=torch.bool), steer=steer)
    kl = kl_divergence(Beta(alpha_t, beta_t), Beta(alpha_p, beta_p))
    w = (1 + steer.abs()) ** 3 / 2
    per_sample = 2.0 * (w * (0.5 * kl[:, 0] + 0.5 * kl[:, 1])).mean()
    assert loss.item() == pytest.approx(per_sample.item(), rel=1e-6)
    # the public release: mean(kl_acc * w) * 0.5 + mean(kl_steer[:, None]... ) broadcasts to (B, B)
    buggy = 2.0 * (torch.mean(kl[..., 0] * w) * 0.5 + torch.mean(kl[..., 1] * w.unsqueeze(1)) * 0.5)
    assert abs(buggy.item() - loss.item()) > 1e-3


def test_override_replaces_the_accel_target_only():
    alpha_t = torch.tensor([[3.0, 2.0], [4.0, 6.0]])
    beta_t = torch.tensor([[2.0, 2.0], [1.5, 3.0]])
    override = torch.tensor([True, False])
    a, b = override_target_beta(alpha_t, beta_t, override)
    torch.testing.assert_close(a, torch.tensor([[0.8, 2.0], [4.0, 6.0]]))
    torch.testing.assert_close(b, torch.tensor([[5.5, 2.0], [1.5, 3.0]]))
    assert alpha_t[0, 0] == 3.0  # the caller's tensors are not modified
    alpha_p, beta_p = torch.full((2, 2), 1.5), torch.full((2, 2), 2.5)
    steer = torch.tensor([0.3, -0.2])
    with_override = action_kl_loss(alpha_p, beta_p, alpha_t, beta_t, override, steer)
    explicit = action_kl_loss(alpha_p, beta_p, a, b, torch.zeros(2, dtype=torch.bool), steer)
    assert with_override.item() == pytest.approx(explicit.item())
    # whatever the teacher's accel Beta was on the override frame, the loss is the same
    alpha_t2 = alpha_t.clone()
    alpha_t2[0, 0] = 9.0
    assert action_kl_loss(alpha_p, beta_p, alpha_t2, beta_t, override, steer).item() == pytest.approx(with_override.item())


def test_bev_seg_loss_by_hand():
    # logit 0 -> p = 0.5; BCE on target 1 = ln 2; dice with eps 1: 1 - (2 * 0.5 + 1) / (0.5 + 1 + 1) = 0.2
    loss = bev_seg_loss(torch.zeros(1, 1, 1, 1), torch.ones(1, 1, 1, 1))
    assert loss.item() == pytest.approx(math.log(2) + 0.2, rel=1e-6)
    target = torch.zeros(2, 3, 8, 8, dtype=torch.bool)
    target[:, 0, 2:5, 2:5] = True
    perfect = bev_seg_loss(torch.where(target, 12.0, -12.0), target)
    wrong = bev_seg_loss(torch.where(target, -12.0, 12.0), target)
    assert perfect.item() < 1e-3 < 1.0 < wrong.item()
    assert bev_seg_loss(torch.zeros(1, 1, 1, 1), torch.ones(1, 1, 1, 1), dice_weight=0).item() == pytest.approx(math.log(2))


# ---------------------------------------------------------------- distill_loss reads every sample's override flag
def _recipe(name: str = "driveadapter"):
    from distill.config import DistillConfig, load_yaml_with_base
    from schemas import configs_dir

    return DistillConfig.from_dict(load_yaml_with_base(configs_dir() / "distill" / f"{name}.yaml"), source=name)


def _out_and_batch(n: int = 4, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    taps = {"cnn5": torch.randn(n, 3, 2, 2, generator=g), "latent": torch.randn(n, 6, generator=g)}
    out = {"taps": taps, "alpha": 1 + 3 * torch.rand(n, 2, generator=g), "beta": 1 + 3 * torch.rand(n, 2, generator=g),
           "seg_logits": None}
    batch = {"teacher.cnn5": torch.randn(n, 3, 2, 2, generator=g), "teacher.latent": torch.randn(n, 6, generator=g),
             "teacher.alpha": 1 + 3 * torch.rand(n, 2, generator=g), "teacher.beta": 1 + 3 * torch.rand(n, 2, generator=g),
             "rule_override": torch.zeros(n, dtype=torch.bool)}
    return out, batch


def _align_of(out, batch, keep):
    """The alignment term over the samples in `keep` alone, none masked."""
    a = {k: v[keep] for k, v in out["taps"].items()}
    t = {k: batch[f"teacher.{k}"][keep] for k in out["taps"]}
    return masked_alignment_loss(a, t, torch.zeros(len(keep), dtype=torch.bool), _recipe().loss.tap_weights)


def test_distill_loss_flipping_one_flag_masks_that_sample_and_brakes_its_target():
    from distill.losses import distill_loss

    cfg = _recipe()
    out, batch = _out_and_batch()
    clear = distill_loss(out, batch, cfg)
    flipped = dict(batch, rule_override=torch.tensor([False, True, False, False]))
    terms = distill_loss(out, flipped, cfg)
    # alignment: sample 1 leaves the mean, the others are averaged over 3
    assert terms["align"].item() != pytest.approx(clear["align"].item(), rel=1e-3)
    assert terms["align"].item() == pytest.approx(_align_of(out, batch, [0, 2, 3]).item(), rel=1e-6)
    assert clear["align"].item() == pytest.approx(_align_of(out, batch, [0, 1, 2, 3]).item(), rel=1e-6)
    # action: sample 1's accel target is the rule's brake Beta (0.8, 5.5), its steer target the teacher's
    a_t, b_t = batch["teacher.alpha"].clone(), batch["teacher.beta"].clone()
    a_t[1, 0], b_t[1, 0] = 0.8, 5.5
    braked = action_kl_loss(out["alpha"], out["beta"], a_t, b_t, torch.zeros(4, dtype=torch.bool))
    assert terms["action"].item() != pytest.approx(clear["action"].item(), rel=1e-3)
    assert terms["action"].item() == pytest.approx(braked.item(), rel=1e-6)
    assert terms["total"].item() == pytest.approx(terms["align"].item() + terms["action"].item(), rel=1e-6)


def test_distill_loss_mask_false_counts_override_samples_in_the_alignment():
    from distill.losses import distill_loss

    out, batch = _out_and_batch()
    flagged = dict(batch, rule_override=torch.tensor([True, False, True, False]))
    masked = distill_loss(out, flagged, _recipe())
    wo_mask = _recipe("wo_mask")
    assert wo_mask.mask is False
    unmasked = distill_loss(out, flagged, wo_mask)
    assert unmasked["align"].item() != pytest.approx(masked["align"].item(), rel=1e-3)
    assert unmasked["align"].item() == pytest.approx(_align_of(out, batch, [0, 1, 2, 3]).item(), rel=1e-6)
    assert masked["align"].item() == pytest.approx(_align_of(out, batch, [1, 3]).item(), rel=1e-6)
    # the mask is about alignment only: the override frames' brake target stays
    assert unmasked["action"].item() == pytest.approx(masked["action"].item(), rel=1e-6)


def test_distill_loss_all_override_batch_zero_alignment_brake_target():
    from distill.losses import distill_loss

    cfg = _recipe()
    out, batch = _out_and_batch()
    batch["rule_override"] = torch.ones(4, dtype=torch.bool)
    terms = distill_loss(out, batch, cfg)
    assert terms["align"].item() == 0.0
    # a prediction of the brake Beta (0.8, 5.5) on accel and the teacher's steer Beta costs nothing ...
    brake = dict(out, alpha=torch.stack([torch.full((4,), 0.8), batch["teacher.alpha"][:, 1]], 1),
                 beta=torch.stack([torch.full((4,), 5.5), batch["teacher.beta"][:, 1]], 1))
    assert distill_loss(brake, batch, cfg)["action"].item() == pytest.approx(0.0, abs=1e-6)
    # ... while predicting the teacher's own accel Beta does
    teacher = dict(out, alpha=batch["teacher.alpha"].clone(), beta=batch["teacher.beta"].clone())
    assert distill_loss(teacher, batch, cfg)["action"].item() > 0.05
    assert distill_loss(teacher, dict(batch, rule_override=torch.zeros(4, dtype=torch.bool)),
                        cfg)["action"].item() == pytest.approx(0.0, abs=1e-6)


def test_override_target_null_keeps_the_teacher_accel_target_on_override_frames():
    from distill.losses import distill_loss

    cfg = _recipe("driveadapter_teacher_target")
    assert cfg.loss.override_accel_beta is None and cfg.mask is True
    out, batch = _out_and_batch()
    flagged = dict(batch, rule_override=torch.tensor([True, False, True, False]))
    clear = distill_loss(out, batch, cfg)
    terms = distill_loss(out, flagged, cfg)
    # the action term ignores the flags: the teacher's Beta is the target on every frame ...
    assert terms["action"].item() == pytest.approx(clear["action"].item(), rel=1e-6)
    # ... while the full recipe brakes on the flagged frames, and the mask still drops them from the alignment
    assert distill_loss(out, flagged, _recipe())["action"].item() != pytest.approx(clear["action"].item(), rel=1e-3)
    assert terms["align"].item() == pytest.approx(_align_of(out, batch, [1, 3]).item(), rel=1e-6)


@pytest.mark.parametrize("value", ["[0.8]", "[0.0, 5.5]", "brake"])
def test_bad_override_target_is_refused(tmp_path, value):
    from distill.config import ConfigError, DistillConfig

    (tmp_path / "r.yaml").write_text(f"loss: {{override_accel_beta: {value}}}\n")
    with pytest.raises(ConfigError, match="override_accel_beta needs"):
        DistillConfig.from_yaml(tmp_path / "r.yaml")


# ---------------------------------------------------------------- gaps the mutation run (scripts/mutation.sh) found
def test_beta_mode_on_tensors_matches_beta_mode_on_arrays_on_every_branch_and_boundary():
    import numpy as np

    from schemas.actions import beta_mode  # the one beta_mode: numpy arrays and torch tensors alike

    # both > 1 (the mode; 1.2/1.2 has alpha + beta - 2 < 1), alpha exactly 1, beta exactly 1, one side in (1, 2],
    # both <= 1 (the mean)
    pairs = [(3.0, 2.0), (1.5, 3.0), (1.2, 1.2), (2.5, 1.5), (1.0, 3.0), (0.5, 1.5), (3.0, 1.0), (1.5, 0.5),
             (0.5, 0.8), (1.0, 1.0)]
    a = torch.tensor([p[0] for p in pairs], requires_grad=True)
    b = torch.tensor([p[1] for p in pairs])
    expected = beta_mode(a.detach().numpy(), b.numpy())
    got = beta_mode(a, b)
    assert isinstance(got, torch.Tensor) and got.dtype == a.dtype
    assert np.allclose(got.detach().numpy(), expected, atol=1e-6)
    got[:4].sum().backward()  # the loss drives the mode branch: its gradient reaches alpha
    assert a.grad is not None and bool((a.grad[:4] != 0).all())
    # and by hand where the branches meet
    assert expected[:5].tolist() == pytest.approx([2 / 3, 0.5 / 2.5, 0.5, 1.5 / 2, 0.0])
    assert expected[6] == 1.0 and expected[8] == pytest.approx(0.5 / 1.3)


def test_alignment_divides_by_the_unmasked_count():
    # two samples, one masked, identical errors: the mean over the one kept sample, not the sum times the count
    a = {"latent": torch.tensor([[1.0], [1.0], [1.0]])}
    t = {"latent": torch.zeros(3, 1)}
    loss = masked_alignment_loss(a, t, torch.tensor([False, True, False]), {"latent": 1.0})
    assert loss.item() == pytest.approx(0.5)  # (0.5 + 0.5) / 2
    assert masked_alignment_loss(a, t, torch.zeros(3, dtype=torch.bool), {"latent": 1.0}).item() == pytest.approx(0.5)


def test_alignment_with_no_common_tap_is_a_float32_zero():
    a = {"cnn0": torch.ones(2, 1, 2, 2, dtype=torch.float16)}
    loss = masked_alignment_loss(a, {"latent": torch.zeros(2, 4)}, torch.zeros(2, dtype=torch.bool))
    assert loss.shape == () and loss.dtype == torch.float32 and loss.item() == 0.0
    assert masked_alignment_loss({}, {}, torch.zeros(2, dtype=torch.bool)).item() == 0.0


def test_bev_seg_dice_is_per_sample_and_class():
    # sample 0 predicts its class perfectly, sample 1 has an empty target and an empty prediction: both 0 dice;
    # pooled over the batch the intersection would not be per sample
    target = torch.zeros(2, 2, 4, 4, dtype=torch.bool)
    target[0, 0, :2, :2] = True
    logits = torch.where(target, 20.0, -20.0)
    assert bev_seg_loss(logits, target, bce_weight=0).item() == pytest.approx(0.0, abs=1e-4)
    half = torch.zeros(1, 1, 2, 2)
    one = torch.ones(1, 1, 2, 2)
    # p = 0.5 everywhere, target all ones: 1 - (2 * 2 + 1) / (2 + 4 + 1)
    assert bev_seg_loss(half, one, bce_weight=0).item() == pytest.approx(1 - 5 / 7)


def test_distill_loss_switches_and_tap_weights_of_the_recipe():
    import dataclasses

    from distill.losses import distill_loss

    cfg = _recipe()
    out, batch = _out_and_batch()
    full = distill_loss(out, batch, cfg)
    # feature_alignment off: no alignment term, even though the student has taps
    no_align = distill_loss(out, batch, _recipe("wo_feature_alignment"))
    assert "align" not in no_align and no_align["total"].item() == pytest.approx(no_align["action"].item())
    # the recipe's tap weights are the ones used
    only_cnn5 = dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, tap_weights={"cnn5": 3.0}))
    a = {"cnn5": out["taps"]["cnn5"]}
    t = {"cnn5": batch["teacher.cnn5"]}
    assert distill_loss(out, batch, only_cnn5)["align"].item() == pytest.approx(
        masked_alignment_loss(a, t, torch.zeros(4, dtype=torch.bool), {"cnn5": 3.0}).item(), rel=1e-6)
    assert distill_loss(out, batch, only_cnn5)["align"].item() != pytest.approx(full["align"].item(), rel=1e-3)


def test_distill_loss_seg_term_needs_the_switch_the_target_and_the_logits():
    import dataclasses

    from distill.losses import distill_loss

    cfg = _recipe()
    cfg = dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, seg_weight=2.0, seg_bce_weight=0.5,
                                                            seg_dice_weight=3.0))
    g = torch.Generator().manual_seed(1)
    out, batch = _out_and_batch()
    logits = torch.randn(4, 2, 3, 3, generator=g)
    target = torch.rand(4, 2, 3, 3, generator=g) > 0.5
    with_seg = dict(out, seg_logits=logits)
    terms = distill_loss(with_seg, dict(batch, seg_target=target), cfg)
    assert terms["seg"].item() == pytest.approx(2.0 * bev_seg_loss(logits, target, 0.5, 3.0).item(), rel=1e-6)
    assert terms["total"].item() == pytest.approx((terms["align"] + terms["action"] + terms["seg"]).item(), rel=1e-6)
    assert "seg" not in distill_loss(with_seg, batch, cfg)  # no target
    assert "seg" not in distill_loss(out, dict(batch, seg_target=target), cfg)  # no logits
    off = dataclasses.replace(cfg, seg_loss=False)
    assert "seg" not in distill_loss(with_seg, dict(batch, seg_target=target), off)


def test_distill_loss_with_every_term_off_is_a_zero_that_keeps_the_graph():
    import dataclasses

    from distill.losses import distill_loss

    cfg = dataclasses.replace(_recipe(), feature_alignment=False, action_loss=False, seg_loss=False)
    out, _ = _out_and_batch()
    out = dict(out, alpha=out["alpha"].clone().requires_grad_(True))
    _, batch = _out_and_batch()
    terms = distill_loss(out, batch, cfg)
    assert list(terms) == ["total"] and terms["total"].item() == 0.0
    terms["total"].backward()
    assert (out["alpha"].grad == 0).all()


def test_dice_over_present_classes_ignores_classes_the_target_never_holds():
    # class 0: a small object in sample 0 only; class 1: never drawn (as highway-env's pedestrians)
    target = torch.zeros(2, 2, 4, 4, dtype=torch.bool)
    target[0, 0, 1:3, 1:3] = True
    logits = torch.full((2, 2, 4, 4), -12.0)
    logits[0, 0, 1:3, 1:3] = 12.0  # class 0 predicted exactly
    dice_only = dict(bce_weight=0.0, dice_weight=1.0)
    assert bev_seg_loss(logits, target, **dice_only, dice_classes="present").item() == pytest.approx(0.0, abs=1e-4)
    missed = logits.clone()
    missed[0, 0] = -12.0  # the object missed: its sample's dice over present classes is 1 - 1/5
    per_sample = [1 - 1 / (4 + 1), 0.0]  # sample 1 holds no class: 0
    assert bev_seg_loss(missed, target, **dice_only, dice_classes="present").item() == pytest.approx(
        sum(per_sample) / 2, rel=1e-3)
    # "all" averages the same miss over both classes of both samples: four times weaker
    assert bev_seg_loss(missed, target, **dice_only).item() == pytest.approx(per_sample[0] / 4, rel=1e-3)
    # what the absent class predicts moves only BCE, never the present-class dice
    noisy = missed.clone()
    noisy[:, 1] = 3.0
    assert bev_seg_loss(noisy, target, **dice_only, dice_classes="present").item() == pytest.approx(
        sum(per_sample) / 2, rel=1e-3)
    assert bev_seg_loss(noisy, target, **dice_only).item() > bev_seg_loss(missed, target, **dice_only).item()


def test_distill_loss_passes_the_dice_class_choice_and_refuses_unknown_ones():
    import dataclasses

    from distill.config import ConfigError
    from distill.losses import distill_loss

    cfg = _recipe()
    present = dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, seg_dice_classes="present"))
    out, batch = _out_and_batch()
    target = torch.zeros(4, 2, 3, 3, dtype=torch.bool)
    target[:, 0, 1, 1] = True
    logits = torch.zeros(4, 2, 3, 3)
    terms = distill_loss(dict(out, seg_logits=logits), dict(batch, seg_target=target), present)
    assert terms["seg"].item() == pytest.approx(bev_seg_loss(logits, target, dice_classes="present").item(), rel=1e-6)
    assert terms["seg"].item() != pytest.approx(bev_seg_loss(logits, target).item(), rel=1e-3)
    with pytest.raises(ConfigError, match="seg_dice_classes"):
        dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, seg_dice_classes="some")).validate()


def test_alignment_takes_float16_targets_as_stored_at_float32_precision():
    # teacher features are stored as float16; a float32 student is compared with them without rounding its output
    # to float16, and the gradient reaches it in its own dtype
    g = torch.Generator().manual_seed(0)
    student = torch.randn(3, 5, generator=g, requires_grad=True)
    stored = torch.randn(3, 5, generator=g).half()
    keep = torch.tensor([False, True, False])
    loss = masked_alignment_loss({"latent": student}, {"latent": stored}, keep, {"latent": 1.0})
    exact = masked_alignment_loss({"latent": student}, {"latent": stored.float()}, keep, {"latent": 1.0})
    assert loss.dtype == torch.float32 and loss.item() == exact.item()
    rounded = masked_alignment_loss({"latent": student.half()}, {"latent": stored}, keep, {"latent": 1.0})
    assert rounded.item() != exact.item()  # the case above really differs from computing in float16
    loss.backward()
    assert student.grad.dtype == torch.float32 and student.grad[1].abs().sum() == 0 and student.grad[0].abs().sum() > 0


def test_dice_over_present_classes_counts_a_one_pixel_class_and_averages_per_sample():
    # sample 0 holds a 4-pixel class and a 1-pixel class, sample 1 one 4-pixel class; everything missed
    target = torch.zeros(2, 3, 4, 4, dtype=torch.bool)
    target[0, 0, :2, :2] = True
    target[0, 1, 3, 3] = True
    target[1, 2, 2:, 2:] = True
    logits = torch.full((2, 3, 4, 4), -12.0)
    dice_only = dict(bce_weight=0.0, dice_weight=1.0)
    four, one = 1 - 1 / 5, 1 - 1 / 2  # a missed class: 1 - eps / (|T| + eps)
    per_sample = [(four + one) / 2, four / 1]  # each sample over its own present classes
    assert bev_seg_loss(logits, target, **dice_only, dice_classes="present").item() == pytest.approx(
        sum(per_sample) / 2, rel=1e-3)
