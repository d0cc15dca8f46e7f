"""DriveAdapter: the frozen teacher run layer by layer with an adapter after every tap (paper Eq. 1-2).

    H_0 = predicted BEV (merged back to the teacher's channels, route drawn)
    H_i = Teacher_i(H_{i-1}^Adpt),     H_i^Adpt = Adapter_i([H_i; F_i])       i = cnn0..cnn5, latent, policy_head
    alpha, beta = Teacher heads(H_policy_head^Adpt),  value = value head(H_latent^Adpt)

Every ablation of Tables 4-6 is a switch of one code path (DistillConfig):
  adapters        all | early (cnn0..cnn5) | late (latent, policy_head) | none
  raw_bev_feature adapters see [H_i; F_i] or H_i alone
  freeze_teacher  teacher parameters get no gradient (the action loss still flows *through* them)
  target          bev: the student's BEV enters at layer 0; cnn2 / cnn4 / cnn6 / latent: the student regresses
                  that tap (the paper counts convs from 1: CNN-2 is tap cnn1) from F and the rest of the frozen
                  teacher runs from there; action: a behaviour-cloning student with its own head (no teacher)
`forward` returns alpha, beta, value, `taps` (every output of a trainable module, the feature-alignment targets)
and `features` (every tap reached, adapted or not).
"""
from __future__ import annotations

import torch
import torch.nn as nn

from schemas.taps import CONV_TAPS, HIDDEN, PREVIOUS_ACTION_DIMS, tap_shapes

from ..config import DistillConfig
from ..teacher.model import RoachNet
from .modules import Adapter1d, Adapter2d, RawFeaturePyramid

ADAPTED_TAPS = {"all": CONV_TAPS + ("latent", "policy_head"), "early": CONV_TAPS,
                "late": ("latent", "policy_head"), "none": ()}
STAGES = CONV_TAPS + ("latent", "policy_head")


class TapRegressionHead(nn.Module):
    """Student head for a conv target: F_i -> the teacher tap's channels (post-ReLU, like the tap)."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.net = nn.Sequential(nn.Conv2d(in_channels, in_channels, 3, padding=1), nn.BatchNorm2d(in_channels),
                                 nn.ReLU(), nn.Conv2d(in_channels, out_channels, 1), nn.ReLU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class BehaviourCloningHead(nn.Module):
    """The `action` target: Roach-shaped MLP heads of the student's own on [P(flatten(F_5)); measurements]."""

    def __init__(self, raw_dim: int, measurement_dim: int = 6, hidden: int = HIDDEN):
        super().__init__()
        self.measurement_encoder = nn.Sequential(nn.Linear(measurement_dim, hidden), nn.ReLU(),
                                                 nn.Linear(hidden, hidden), nn.ReLU())
        self.latent = nn.Sequential(nn.Linear(raw_dim + hidden, 2 * hidden), nn.ReLU(),
                                    nn.Linear(2 * hidden, hidden), nn.ReLU())
        self.policy = nn.Sequential(nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
        self.alpha = nn.Sequential(nn.Linear(hidden, 2), nn.Softplus())
        self.beta = nn.Sequential(nn.Linear(hidden, 2), nn.Softplus())
        self.value = nn.Sequential(nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 1))

    def forward(self, raw_flat: torch.Tensor, measurements: torch.Tensor) -> dict[str, torch.Tensor]:
        z = self.latent(torch.cat([raw_flat, self.measurement_encoder(measurements)], 1))
        p = self.policy(z)
        return {"alpha": self.alpha(p), "beta": self.beta(p), "value": self.value(z).squeeze(-1)}


class DriveAdapter(nn.Module):
    def __init__(self, teacher: RoachNet, raw_channels: int, config: DistillConfig):
        super().__init__()
        self.teacher = teacher
        self.config = config
        self.target = config.target
        target_tap = config.target_tap
        # the first stage the teacher computes itself; the student supplies everything before it
        first = {"bev": 0, "action": len(STAGES)}.get(self.target)
        self.first_stage = first if first is not None else STAGES.index(target_tap) + 1
        self.adapted = tuple(t for t in ADAPTED_TAPS[config.adapters] if STAGES.index(t) >= self.first_stage)
        self.use_raw_in_adapters = config.raw_bev_feature and bool(self.adapted)
        needs_raw = self.use_raw_in_adapters or self.target != "bev"
        shapes = tap_shapes(teacher.config.bev_size)
        raw_ch = tuple(config.adapter.raw_stack_channels)
        proj = config.adapter.raw_proj_dim
        self.raw_pyramid = None
        if needs_raw:
            last_hw = shapes[CONV_TAPS[-1]][1] * shapes[CONV_TAPS[-1]][2]
            self.raw_pyramid = RawFeaturePyramid(raw_channels + 1, raw_ch, raw_ch[-1] * last_hw, proj)
        self.adapters = nn.ModuleDict()
        identity = config.adapter.init == "identity"
        for tap in self.adapted:
            if tap in CONV_TAPS:
                c = shapes[tap][0]
                extra = raw_ch[CONV_TAPS.index(tap)] if self.use_raw_in_adapters else 0
                self.adapters[tap] = Adapter2d(c + extra, c, identity)
            else:
                self.adapters[tap] = Adapter1d(HIDDEN + (proj if self.use_raw_in_adapters else 0), HIDDEN, identity)
        self.target_head = None
        if target_tap in CONV_TAPS:
            i = CONV_TAPS.index(target_tap)
            self.target_head = TapRegressionHead(raw_ch[i], shapes[target_tap][0])
        elif target_tap == "latent":
            # the frozen measurement encoder still reads the measurements: it sees sensors with no error
            self.target_head = nn.Sequential(nn.Linear(proj + HIDDEN, 2 * HIDDEN), nn.ReLU(),
                                             nn.Linear(2 * HIDDEN, HIDDEN), nn.ReLU())
        elif self.target == "action":
            self.target_head = BehaviourCloningHead(proj, teacher.config.measurement_dim,
                                                    config.adapter.head_hidden)
        self.teacher.requires_grad_(not config.freeze_teacher)

    def train(self, mode: bool = True):
        super().train(mode)
        if self.config.freeze_teacher:
            self.teacher.eval()
        return self

    def trainable_parameters(self):
        return [p for p in self.parameters() if p.requires_grad]

    def set_identity(self, taps) -> None:
        """Set the adapters after `taps` to the identity (H_i passes unchanged; the rest of the model as trained).
        A tap without an adapter in this model is refused."""
        unknown = [t for t in taps if t not in self.adapters]
        if unknown:
            raise ValueError(f"no adapter after {', '.join(unknown)} in this model (adapters after: "
                             f"{', '.join(self.adapters) or 'none'})")
        for t in taps:
            self.adapters[t].set_identity()

    def _adapt(self, tap: str, h: torch.Tensor, raw: torch.Tensor | None) -> torch.Tensor:
        return self.adapters[tap](torch.cat([h, raw], 1) if raw is not None and self.use_raw_in_adapters else h)

    def forward(self, bev: torch.Tensor | None, measurements: torch.Tensor, raw_feature: torch.Tensor | None = None,
                route_mask: torch.Tensor | None = None) -> dict:
        t = self.teacher
        raw_maps, raw_flat = [None] * len(CONV_TAPS), None
        if self.raw_pyramid is not None:
            if raw_feature is None or route_mask is None:
                raise ValueError("this DriveAdapter variant needs the student's raw BEV feature and the route mask")
            raw_maps, raw_flat = self.raw_pyramid(raw_feature, route_mask)
        measurements = measurements.float()
        if not self.config.previous_action_input:
            measurements = torch.cat([torch.zeros_like(measurements[:, :PREVIOUS_ACTION_DIMS]),
                                      measurements[:, PREVIOUS_ACTION_DIMS:]], 1)
        if self.target == "action":
            return {**self.target_head(raw_flat, measurements), "taps": {}, "features": {}}

        taps, features = {}, {}
        x = None
        if self.target == "bev":
            x = t.bev_to_input(bev)
        elif self.config.target_tap in CONV_TAPS:
            i = CONV_TAPS.index(self.config.target_tap)
            x = taps[CONV_TAPS[i]] = features[CONV_TAPS[i]] = self.target_head(raw_maps[i])
        for i, name in enumerate(CONV_TAPS):
            if i < self.first_stage:
                continue
            x = t.conv_blocks[i](x)
            if name in self.adapters:
                x = taps[name] = self._adapt(name, x, raw_maps[i])
            features[name] = x

        m = t.measurement_encoder(measurements)
        if self.config.target_tap == "latent":
            z = taps["latent"] = self.target_head(torch.cat([raw_flat, m], 1))
        else:
            z = t.latent(x, m)
            if "latent" in self.adapters:
                z = taps["latent"] = self._adapt("latent", z, raw_flat)
        features["latent"] = z
        p = t.policy_layer(z)
        if "policy_head" in self.adapters:
            p = taps["policy_head"] = self._adapt("policy_head", p, raw_flat)
        features["policy_head"] = p
        return {**t.heads(z, p), "taps": taps, "features": features}
