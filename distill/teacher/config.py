"""TeacherTrainConfig: behaviour cloning of the rule-based expert on privileged BEV, with DAgger rounds.

Round 0 trains on expert-driven episodes; each DAgger round r >= 1 collects `dagger_episodes` episodes driven by
the current teacher (the expert takes the wheel with probability `expert_prob * expert_prob_decay ** r`),
labels every state with the expert's action (frame field action.expert) and retrains on the aggregate.
The BC loss is the negative log-likelihood of the expert's native action under the teacher's Beta.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from schemas.paths import configs_dir

from ..config import ConfigError, OptimConfig, _build, load_yaml_with_base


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
    optim: OptimConfig = field(default_factory=lambda: OptimConfig(lr=3e-4, weight_decay=1e-5))

    def __post_init__(self):
        if self.batch_size < 1 or self.epochs < 1:
            raise ConfigError(f"teacher config {self.name!r}: batch_size and epochs must be >= 1")
        if self.dagger_rounds < 0:
            raise ConfigError(f"teacher config {self.name!r}: dagger_rounds must be >= 0")
        if not 0.0 <= self.expert_prob <= 1.0 or not 0.0 <= self.expert_prob_decay <= 1.0:
            raise ConfigError(f"teacher config {self.name!r}: expert_prob and expert_prob_decay must lie in [0, 1]")
        if not 0.0 < self.action_eps < 0.5:
            raise ConfigError(f"teacher config {self.name!r}: action_eps must lie in (0, 0.5)")

    def expert_prob_at(self, round_index: int) -> float:
        """Probability that the expert drives a step during round `round_index` (round 0: always)."""
        return 1.0 if round_index == 0 else self.expert_prob * self.expert_prob_decay ** (round_index - 1)

    @staticmethod
    def from_yaml(path: str | Path | None = None) -> "TeacherTrainConfig":
        path = Path(path) if path is not None else configs_dir() / "teacher" / "default.yaml"
        return _build(TeacherTrainConfig, load_yaml_with_base(path), str(path))
