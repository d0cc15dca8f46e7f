"""DriveAdapter losses (docs/reference.md#driveadapter-losses, paper Sec. 3.2).

Masked feature alignment, per tap i with weight w_i and per sample n with the rule-override flag o_n:
    L_align = sum_i w_i * sum_n (1 - o_n) * SmoothL1(H_i^Adpt[n], H_i^gt[n]) / max(1, sum_n (1 - o_n))
    (SmoothL1 averaged over the tap's elements; w = 50, 20, 10, 5, 2, 1 for cnn0..cnn5, 2.5 for latent)
Action loss, per sample n with target steer s_n in [-1, 1]:
    L_action = 2.0 * mean_n (1 + |s_n|)^3 / 2 * 0.5 * (KL(B_t,acc || B_p,acc) + KL(B_t,steer || B_p,steer))
    on override frames the target acceleration Beta is (alpha, beta) = (0.8, 5.5): the brake the rule applied.
BEV segmentation: per-class binary cross-entropy + dice over the layout's seg classes.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch.distributions import Beta, kl_divergence

from schemas.actions import beta_mode

from .config import LossConfig

# the loss constants are stated once, as the recipe's defaults (distill/config.py: LossConfig); these are the
# defaults of the functions below when called without a recipe
_RECIPE = LossConfig()
DEFAULT_TAP_WEIGHTS = {tap: w for tap, w in _RECIPE.tap_weights.items() if w > 0}  # the taps the recipe aligns
OVERRIDE_ACCEL_BETA = _RECIPE.override_accel_beta
ACTION_WEIGHT = _RECIPE.action_weight


def masked_alignment_loss(adapted: dict, target: dict, override: torch.Tensor,
                          weights: dict | None = None, mask: bool = True) -> torch.Tensor:
    """Weighted smooth L1 over the taps present in `adapted`, `target` and `weights`; override frames masked.

    mask=False (the ablation "w/o mask") weights every sample alike.
    """
    weights = DEFAULT_TAP_WEIGHTS if weights is None else weights
    keep = (~override.bool()).float() if mask else torch.ones(override.shape[0], device=override.device)
    denom = keep.sum().clamp(min=1.0)
    total = None
    for tap, w in weights.items():
        if tap not in adapted or tap not in target or not w:
            continue
        # torch promotes mixed dtypes (float16 targets as stored, a float32 student) to the wider one
        per_sample = F.smooth_l1_loss(adapted[tap], target[tap], reduction="none").flatten(1).mean(1)
        term = float(w) * (per_sample * keep).sum() / denom
        total = term if total is None else total + term
    if total is None:
        ref = next(iter(adapted.values()), override)
        return ref.new_zeros((), dtype=torch.float32)
    return total


def override_target_beta(alpha_t: torch.Tensor, beta_t: torch.Tensor, override: torch.Tensor,
                         accel_beta: tuple | None = OVERRIDE_ACCEL_BETA) -> tuple[torch.Tensor, torch.Tensor]:
    """Replace the acceleration Beta (dim 0) of override frames by the rule's brake distribution.

    accel_beta None keeps the teacher's own acceleration Beta on every frame.
    """
    if accel_beta is None:
        return alpha_t, beta_t
    o = override.bool()
    alpha_t, beta_t = alpha_t.clone(), beta_t.clone()
    alpha_t[o, 0] = accel_beta[0]
    beta_t[o, 0] = accel_beta[1]
    return alpha_t, beta_t


def action_kl_loss(alpha_p: torch.Tensor, beta_p: torch.Tensor, alpha_t: torch.Tensor, beta_t: torch.Tensor,
                   override: torch.Tensor, steer: torch.Tensor | None = None, weight: float = ACTION_WEIGHT,
                   accel_beta: tuple | None = OVERRIDE_ACCEL_BETA) -> torch.Tensor:
    """KL(target Beta || predicted Beta) per dim, turn-weighted per sample.

    alpha/beta: (B, 2) (dim 0 accel, dim 1 steer). `steer` (B,) in [-1, 1] is the steer that weights a sample;
    None: the target Beta's mode steer (what the public release uses). The weight (1 + |steer|)^3 / 2 is
    applied per sample: the public release multiplies the steer KL by a (B, 1) weight, which broadcasts to a
    (B, B) matrix and averages every sample's KL with every other sample's weight.
    """
    alpha_t, beta_t = override_target_beta(alpha_t.float(), beta_t.float(), override, accel_beta)
    if steer is None:
        steer = beta_mode(alpha_t[:, 1], beta_t[:, 1]) * 2 - 1
    w = (1 + steer.float().abs()) ** 3 / 2.0  # (B,)
    kl = kl_divergence(Beta(alpha_t, beta_t), Beta(alpha_p.float(), beta_p.float()))  # (B, 2)
    per_sample = 0.5 * kl[:, 0] + 0.5 * kl[:, 1]
    return weight * (w.detach() * per_sample).mean()


def bev_seg_loss(logits: torch.Tensor, target: torch.Tensor, bce_weight: float = 1.0, dice_weight: float = 1.0,
                 eps: float = 1.0, dice_classes: str = "all") -> torch.Tensor:
    """Per-class BCE (mean over pixels) + dice (1 - (2 |P T| + eps) / (|P| + |T| + eps) per class and sample).

    logits, target: (B, K, H, W); target binary (bool or 0/1). eps = 1 keeps an empty class with an empty
    prediction at zero dice loss (highway-env never draws pedestrians or traffic lights). dice_classes
    "present": the dice term of each sample averages over the classes its target holds (none: 0).
    """
    t = target.float()
    bce = F.binary_cross_entropy_with_logits(logits, t, reduction="none").mean((2, 3))  # (B, K)
    p = logits.sigmoid()
    inter = (p * t).sum((2, 3))
    dice = 1 - (2 * inter + eps) / (p.sum((2, 3)) + t.sum((2, 3)) + eps)  # (B, K)
    if dice_classes == "present":
        present = (t.sum((2, 3)) > 0).float()
        dice_term = ((dice * present).sum(1) / present.sum(1).clamp(min=1)).mean()
    else:
        dice_term = dice.mean()
    return bce_weight * bce.mean() + dice_weight * dice_term


def distill_loss(out: dict, batch: dict, config) -> dict[str, torch.Tensor]:
    """All terms of a DistillConfig recipe for one batch.

    batch: "teacher.<tap>" ground-truth teacher features, "teacher.alpha"/"teacher.beta" (B, 2),
    "rule_override" (B,) bool and, for the segmentation term, "seg_target" (B, K, H, W). Samples are
    turn-weighted by the target Beta's mode steer, as in the public release. Returns each term and their sum under "total".
    """
    lc = config.loss
    override = torch.as_tensor(batch["rule_override"]).bool()
    terms: dict[str, torch.Tensor] = {}
    if config.feature_alignment and out["taps"]:
        target = {k[len("teacher."):]: v for k, v in batch.items() if k.startswith("teacher.")}
        terms["align"] = masked_alignment_loss(out["taps"], target, override, lc.tap_weights, mask=config.mask)
    if config.action_loss:
        terms["action"] = action_kl_loss(out["alpha"], out["beta"], batch["teacher.alpha"], batch["teacher.beta"],
                                         override, None, lc.action_weight, lc.override_accel_beta)
    if config.seg_loss and "seg_target" in batch and out.get("seg_logits") is not None:
        terms["seg"] = lc.seg_weight * bev_seg_loss(out["seg_logits"], batch["seg_target"], lc.seg_bce_weight,
                                                    lc.seg_dice_weight, dice_classes=lc.seg_dice_classes)
    if not terms:
        ref = out["alpha"]
        terms["total"] = ref.sum() * 0.0
        return terms
    terms["total"] = sum(terms.values())
    return terms
