"""TeacherTrainConfig: behaviour cloning of the rule-based expert on privileged BEV, with DAgger rounds.

Round 0 trains on expert-driven episodes; each DAgger round r >= 1 collects `dagger_episodes` episodes driven by
the current teacher (the expert takes the wheel with probability `expert_prob * expert_prob_decay ** r`),
labels every state with the expert's action (frame field action.expert) and retrains on the aggregate.
The BC loss (`loss`) is the KL from a target Beta around the expert's native action to the teacher's Beta,
or the negative log-likelihood of that action under the teacher's Beta (distill/teacher/train.py).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

from schemas.config_loader import ConfigError, build, load_yaml_with_base
from schemas.paths import configs_dir, resolve_config

from ..config import RUN_KNOBS, OptimConfig


@dataclass
class TeacherTrainConfig:
    name: str = "teacher_bc"
    description: str = ""
    bev_layout: str = "roach15"
    batch_size: int = 64
    epochs: int = 20  # per round
    seed: int = 0
    dagger_rounds: int = 3
    dagger_episodes: int = 40  # episodes collected per DAgger round
    expert_prob: float = 0.5  # chance the expert drives a step in round 1 (beta of DAgger)
    expert_prob_decay: float = 0.5
    action_eps: float = 1e-3  # expert actions in [0, 1] are clipped to [eps, 1 - eps] for the Beta likelihood
    entropy_weight: float = 1e-3  # keeps the Beta from collapsing onto the expert's deterministic action
    scenarios: list = field(default_factory=lambda: ["highway", "merge", "intersection", "roundabout"])
    optim: OptimConfig = field(default_factory=lambda: OptimConfig(lr=3e-4, weight_decay=1e-5, final_lr_fraction=0.1))
    # --- BC loss and data (distill/teacher/train.py)
    loss: str = "kl"  # "nll": -log Beta(expert action); "kl": KL(target Beta around the expert action || Beta)
    target_concentration: float = 20.0  # alpha + beta of the KL target Beta (its mode is the expert action)
    val_fraction: float = 0.1  # share of episodes held out for validation (split by episode id)
    trim: bool = True  # train on outcome-trimmed rows only (docs/reference.md#episode-trimming)
    # share of samples whose previous action (measurements 0-2) is swapped with another sample's: the expert
    # does not look at its previous action, and a BC teacher that does copies it (see train.py)
    prev_action_shuffle: float = 1.0
    checkpoint_every: int = 200  # optimizer steps between resumable training-state saves (and every epoch end)
    log_every: int = 10  # optimizer steps between train-loss records in metrics.jsonl
    # --- collection of teacher data (distill/teacher/dagger.py)
    expert_episodes: int = 40  # round 0: expert-driven episodes
    dagger_epochs: int | None = None  # epochs of each warm-started DAgger retrain (None: epochs)
    dagger_lr: float | None = None  # peak lr of each warm-started DAgger retrain, no warmup (None: optim.lr)
    store_every: int = 2  # store every k-th policy step of teacher data (10 Hz policy: 5 Hz)
    max_episode_steps: int | None = None  # cap on policy steps per collected episode (None: the scenario's)

    def __post_init__(self):
        if self.batch_size < 1 or self.epochs < 1:
            raise ConfigError(f"teacher config {self.name!r}: batch_size and epochs must be >= 1")
        if self.dagger_rounds < 0:
            raise ConfigError(f"teacher config {self.name!r}: dagger_rounds must be >= 0")
        if not 0.0 <= self.expert_prob <= 1.0 or not 0.0 <= self.expert_prob_decay <= 1.0:
            raise ConfigError(f"teacher config {self.name!r}: expert_prob and expert_prob_decay must lie in [0, 1]")
        if not 0.0 < self.action_eps < 0.5:
            raise ConfigError(f"teacher config {self.name!r}: action_eps must lie in (0, 0.5)")
        if self.loss not in ("nll", "kl"):
            raise ConfigError(f"teacher config {self.name!r}: loss must be nll or kl, got {self.loss!r}")
        if self.target_concentration <= 2.0:
            raise ConfigError(f"teacher config {self.name!r}: target_concentration must be > 2 (a unimodal Beta)")
        if not 0.0 <= self.prev_action_shuffle <= 1.0:
            raise ConfigError(f"teacher config {self.name!r}: prev_action_shuffle must lie in [0, 1]")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ConfigError(f"teacher config {self.name!r}: val_fraction must lie in [0, 1)")
        if min(self.checkpoint_every, self.log_every, self.store_every, self.expert_episodes) < 1:
            raise ConfigError(f"teacher config {self.name!r}: checkpoint_every, log_every, store_every and "
                              "expert_episodes must be >= 1")

    def expert_prob_at(self, round_index: int) -> float:
        """Probability that the expert drives a step during round `round_index` (round 0: always)."""
        return 1.0 if round_index == 0 else self.expert_prob * self.expert_prob_decay ** (round_index - 1)

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict, source: str = "teacher config") -> "TeacherTrainConfig":
        return build(TeacherTrainConfig, d, source)

    @staticmethod
    def from_yaml(path: str | Path | None = None) -> "TeacherTrainConfig":
        path = resolve_config("teacher", path) if path is not None else configs_dir() / "teacher" / "default.yaml"
        d = load_yaml_with_base(path)
        d.pop(RUN_KNOBS, None)  # a run folder's config.yaml: the recipe and, under `run:`, the command's knobs
        return build(TeacherTrainConfig, d, str(path))
