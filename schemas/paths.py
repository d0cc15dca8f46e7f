from __future__ import annotations

import os
from pathlib import Path


def configs_dir() -> Path:
    """The project's configs/ folder (override with DRIVEKIT_CONFIGS)."""
    env = os.environ.get("DRIVEKIT_CONFIGS")
    if env:
        return Path(env)
    return Path(__file__).resolve().parent.parent / "configs"
