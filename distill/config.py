"""DistillConfig: every switch of the DriveAdapter recipe and its ablations (paper Tables 4-6) in one dataclass.

A YAML file may name a `base:` YAML (relative to itself) and override only what differs, so each ablation
file says exactly what it changes. Unknown keys and bad values are refused with one clear line.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from schemas.config_loader import ConfigError, build, load_yaml_with_base
from schemas.paths import resolve_config
from schemas.taps import CONV_TAPS

__all__ = ["ConfigError", "DistillConfig", "LossConfig", "OptimConfig", "load_yaml_with_base"]
# a run folder's config.yaml (distill/runs.py) records the recipe and, under this key, the command's knobs
RUN_KNOBS = "run"

TARGETS = ("bev", "cnn2", "cnn4", "cnn6", "latent", "action")
# The paper's CNN-i counts Roach's convs from 1; our taps count from 0 (cnn0..cnn5).
TARGET_TAP = {"cnn2": "cnn1", "cnn4": "cnn3", "cnn6": "cnn5", "latent": "latent"}
ADAPTERS = ("all", "early", "late", "none")
ADAPTER_INITS = ("default", "identity")
CAMERA_LIFTS = ("ipm", "lss")


@dataclass
class OptimConfig:
    lr: float = 1e-4
    weight_decay: float = 1e-7
    schedule: str = "cosine"  # "cosine" | "constant"
    warmup_steps: int = 0
    final_lr_fraction: float = 0.0  # the cosine decays from lr to lr * final_lr_fraction (distill/runs.py)
    grad_clip: float = 35.0  # L2 norm
    # the schedule's (and the run's) length in optimizer steps; 0: the recipe's epochs x steps per epoch. A short
    # run (the study's) sets it, so that its cosine reaches the end instead of stopping near the peak lr
    schedule_steps: int = 0
    # an exponential moving average of the weights (parameters and buffers, e.g. BatchNorm's statistics), updated
    # after every optimizer step; 0: off. With it on, validation, best.pt, the kept steps and the weights an agent
    # loads from last.pt are the average; last.pt keeps the trained weights too, for a resume. The first update
    # copies the weights, so after n steps the first step's weights weigh ema_decay^(n-1) (0.98 over 240: 0.8%)
    ema_decay: float = 0.0


@dataclass
class LossConfig:
    # feature alignment: smooth L1 per tap on cnn0..cnn5 and latent (docs/reference.md#driveadapter-losses). The
    # public release aligns no policy_head feature, so its weight is 0 (its adapter learns from the action loss only).
    tap_weights: dict = field(default_factory=lambda: {**dict(zip(CONV_TAPS, (50.0, 20.0, 10.0, 5.0, 2.0, 1.0))),
                                                       "latent": 2.5, "policy_head": 0.0})
    action_weight: float = 2.0
    # target accel Beta on rule-override frames (a firm brake); null: keep the teacher's own accel Beta there
    override_accel_beta: tuple | None = (0.8, 5.5)
    seg_weight: float = 1.0
    seg_bce_weight: float = 1.0
    seg_dice_weight: float = 1.0
    # which classes the dice term averages over, per sample: "all" of the layout's seg classes, or only those
    # "present" in that sample's ground truth (a class never drawn, e.g. highway-env's pedestrians and traffic
    # lights, then no longer dilutes the small vehicle classes' gradient; BCE still sees every class)
    seg_dice_classes: str = "all"


@dataclass
class StudentConfig:
    # student grid cell; the teacher's window is 0.2 m/px and F is upsampled to it. 0.2 m/cell costs 4.5x the
    # student forward of 0.4 m/cell on CPU (bench/bench_models.py)
    bev_res_m: float = 0.4
    margin_m: float = 0.0  # student grid extends this far beyond the teacher window on every side (cropped)
    use_lidar: bool = True
    use_cameras: bool = True
    history: bool = True  # one history frame [-1, 0] for LiDAR (stacked sweeps) and cameras (warped BEV)
    lidar_channels: int = 32
    camera_channels: int = 32
    image_stride: int = 4
    camera_lift: str = "ipm"  # "ipm" (bilinear sampling at fixed heights) | "lss" (lift-splat); see student/camera.py
    ipm_heights_m: tuple = (0.0, 1.0)
    lss_depth_bins: int = 24
    lss_depth_m: tuple = (2.0, 40.0)
    raw_channels: int = 64  # channels of the fused raw BEV feature F


@dataclass
class AdapterConfig:
    # channels of the raw-feature conv stack, one per teacher conv (the public release uses 256..1024; scaled
    # down by default so CPU training is practical)
    raw_stack_channels: tuple = (32, 32, 64, 64, 128, 128)
    raw_proj_dim: int = 1024  # projection of the flattened last raw feature, fed to the 1D adapters
    head_hidden: int = 256  # hidden size of the student's own heads (latent / action targets)
    # how a new adapter starts: "default" (torch's initialisation: at step 0 an adapter's output is a random
    # projection of [H_i; F_i]) | "identity" (its output is H_i exactly, so at step 0 DriveAdapter drives as the
    # student + frozen teacher; the residual branch's last BatchNorm starts at 0, the output projection at [I, 0])
    init: str = "default"


@dataclass
class DistillConfig:
    name: str = "driveadapter"
    description: str = ""
    target: str = "bev"  # what the student predicts: bev | cnn2 | cnn4 | cnn6 | latent | action (paper Table 6)
    adapters: str = "all"  # all | early (2D maps only) | late (1D features only) | none
    raw_bev_feature: bool = True  # adapters see the student's raw BEV feature F
    freeze_teacher: bool = True
    feature_alignment: bool = True
    mask: bool = True  # mask feature alignment on rule-override frames
    action_loss: bool = True
    seg_loss: bool = True
    batch_size: int = 96
    epochs: int = 60
    seed: int = 0
    # the Roach measurements' first three entries are the previous action (throttle, steer, brake). False: the
    # model reads them as 0 in training and in closed loop (the copycat / inertia check: a policy that sees its
    # own last brake can learn to keep braking)
    previous_action_input: bool = True
    sampler: str = "chunk"  # training batches: "chunk" (ChunkBatchSampler, a few chunk blocks each) | "uniform"
    # which losses train the student: "all" (the paper: alignment and action losses reach it through the adapters,
    # straight through its predicted BEV and through its raw feature F) | "seg" (only its segmentation loss: the
    # predicted BEV and F enter the adapters detached, so the student learns perception alone, as the student +
    # frozen teacher's does, and the adapters learn on top of it)
    student_gradient: str = "all"
    # a distillation run (its folder: best.pt, else last.pt) or checkpoint whose trained student this recipe's
    # student starts from, e.g. a student + frozen teacher run: its weights are copied in before the first step
    # (the architectures must match; the teacher and adapters start as usual)
    student_checkpoint: str | None = None
    # the student is not trained at all: no gradient, its BatchNorm statistics kept, run without autograd. With a
    # student_checkpoint, several recipes then share one trained perception (a study's shared student stage)
    freeze_student: bool = False
    teacher_checkpoint: str | None = None
    optim: OptimConfig = field(default_factory=OptimConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    student: StudentConfig = field(default_factory=StudentConfig)
    adapter: AdapterConfig = field(default_factory=AdapterConfig)

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        def one_of(name, value, options):
            if value not in options:
                raise ConfigError(f"config {self.name!r}: {name} must be one of {', '.join(options)}, got {value!r}")

        one_of("target", self.target, TARGETS)
        one_of("adapters", self.adapters, ADAPTERS)
        one_of("student.camera_lift", self.student.camera_lift, CAMERA_LIFTS)
        one_of("optim.schedule", self.optim.schedule, ("cosine", "constant"))
        one_of("sampler", self.sampler, ("chunk", "uniform"))
        one_of("adapter.init", self.adapter.init, ADAPTER_INITS)
        one_of("loss.seg_dice_classes", self.loss.seg_dice_classes, ("all", "present"))
        one_of("student_gradient", self.student_gradient, ("all", "seg"))
        if self.student_gradient == "seg" and not (self.target == "bev" and self.seg_loss):
            raise ConfigError(f"config {self.name!r}: student_gradient: seg trains the student by its segmentation "
                              f"loss alone; it needs target: bev and seg_loss: true")
        if self.freeze_student and not self.student_checkpoint:
            raise ConfigError(f"config {self.name!r}: freeze_student keeps the student as it starts; it needs a "
                              f"student_checkpoint (a trained student) to start from")
        if len(self.adapter.raw_stack_channels) != len(CONV_TAPS):
            raise ConfigError(f"config {self.name!r}: adapter.raw_stack_channels needs {len(CONV_TAPS)} entries")
        if not (self.student.use_lidar or self.student.use_cameras):
            raise ConfigError(f"config {self.name!r}: the student needs LiDAR or cameras (both are off)")
        bad = set(self.loss.tap_weights) - set(CONV_TAPS) - {"latent", "policy_head"}
        if bad:
            raise ConfigError(f"config {self.name!r}: loss.tap_weights has unknown taps {sorted(bad)}")
        try:
            self.loss.tap_weights = {k: float(v) for k, v in self.loss.tap_weights.items()}
        except (TypeError, ValueError):
            raise ConfigError(f"config {self.name!r}: loss.tap_weights must map taps to numbers") from None
        beta = self.loss.override_accel_beta
        if beta is not None:
            try:
                beta = tuple(float(v) for v in beta)
            except (TypeError, ValueError):
                beta = ()
            if len(beta) != 2 or min(beta) <= 0:
                raise ConfigError(f"config {self.name!r}: loss.override_accel_beta needs (alpha, beta) > 0, or null")
            self.loss.override_accel_beta = beta
        for k in ("batch_size", "epochs"):
            if getattr(self, k) < 1:
                raise ConfigError(f"config {self.name!r}: {k} must be >= 1")
        if self.optim.lr <= 0:
            raise ConfigError(f"config {self.name!r}: optim.lr must be > 0")
        if not 0.0 <= self.optim.final_lr_fraction <= 1.0:
            raise ConfigError(f"config {self.name!r}: optim.final_lr_fraction must lie in [0, 1]")
        if not 0.0 <= self.optim.ema_decay < 1.0:
            raise ConfigError(f"config {self.name!r}: optim.ema_decay must lie in [0, 1) (0: off)")
        for k in ("warmup_steps", "schedule_steps"):
            if getattr(self.optim, k) < 0:
                raise ConfigError(f"config {self.name!r}: optim.{k} must be >= 0")

    @property
    def target_tap(self) -> str | None:
        """The teacher tap the student regresses (None for bev / action)."""
        return TARGET_TAP.get(self.target)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        return _plain(d)

    def same_recipe(self, stored: dict) -> bool:
        """Whether a config dict stored by a run (its checkpoint) is this recipe. Fields added to the recipe after
        the run was made are read at their defaults, so a run from an older drivekit still matches."""
        try:
            return DistillConfig.from_dict(stored).to_dict() == self.to_dict()
        except ConfigError:
            return False

    @staticmethod
    def from_dict(d: dict, source: str = "config") -> "DistillConfig":
        return build(DistillConfig, d, source)

    @staticmethod
    def from_yaml(path: str | Path) -> "DistillConfig":
        """A recipe YAML path, a shipped recipe's name (`driveadapter` = configs/distill/driveadapter.yaml), or a run
        folder's config.yaml (its `run:` knobs left aside)."""
        path = resolve_config("distill", path)
        d = load_yaml_with_base(path)
        d.pop(RUN_KNOBS, None)
        return DistillConfig.from_dict(d, source=str(path))


# ---------------------------------------------------------------------------------------------- YAML plumbing
def _plain(x):
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x
