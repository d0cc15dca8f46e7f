"""Scenario recipes: which highway-env family, how much traffic, where the ego goes, for how long.

A scenario is a YAML file configs/scenarios/<name>.yaml holding the fields of ``ScenarioConfig``
(datatools/sim/scenario_config.py); ``make_scenario(name_or_config, seed)`` turns it into a ``DrivingSim``.
"""
from __future__ import annotations

from pathlib import Path

from datatools.sim.env import DrivingSim
from datatools.sim.scenario_config import DEFAULT_DESTINATIONS, FAMILIES, ScenarioConfig, ScenarioError
from schemas.config_loader import load_yaml_with_base
from schemas.paths import configs_dir

__all__ = ["DEFAULT_DESTINATIONS", "FAMILIES", "ScenarioConfig", "ScenarioError", "list_scenarios", "load_scenario",
           "make_scenario", "scenarios_dir"]


def scenarios_dir() -> Path:
    return configs_dir() / "scenarios"


def list_scenarios() -> list[str]:
    return sorted(p.stem for p in scenarios_dir().glob("*.yaml"))


def load_scenario(name_or_path: str | Path) -> ScenarioConfig:
    p = Path(name_or_path)
    if p.suffix not in (".yaml", ".yml"):
        p = scenarios_dir() / f"{name_or_path}.yaml"
    if not p.is_file():
        known = ", ".join(list_scenarios()) or "none"
        raise ScenarioError(f"unknown scenario {str(name_or_path)!r} (known: {known})")
    data = load_yaml_with_base(p, ScenarioError)  # a scenario may name a `base:` scenario and change a few fields
    return ScenarioConfig.from_dict(data, name=p.stem)


def make_scenario(name_or_config: str | ScenarioConfig, seed: int = 0):
    """A DrivingSim for a scenario name (configs/scenarios/<name>.yaml) or a ScenarioConfig; call reset()."""
    cfg = name_or_config if isinstance(name_or_config, ScenarioConfig) else load_scenario(name_or_config)
    return DrivingSim(cfg, seed=seed)
