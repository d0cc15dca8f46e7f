"""Distillation checkpoints: one self-contained file per save (the trained student + adapters, the teacher they
adapt, the frame schema the student reads, the optimizer, scheduler and RNG states a resume needs).

Written atomically (temp file, fsync, rename) and loaded with ``torch.load(weights_only=True)``, so a checkpoint
can never run code. A run folder holds last.pt (the latest, with the optimizer, scheduler and RNG states a resume
needs) and best.pt (lowest validation loss: the weights and everything needed to drive, no optimizer state).
"""
from __future__ import annotations

import os
from pathlib import Path

import torch

from schemas.errors import DrivekitError, NotFoundError, short_reason

from .adapter.model import ADAPTED_TAPS
from .config import DistillConfig
from .model import DistillModel, build_distill_model
from .runs import UNREADABLE_STATE_ERRORS, RunFolder, save_state
from schemas.bev import BevLayout
from schemas.frame import FrameSchema
from .teacher.checkpoint import checkpoint_sha256
from .teacher.model import RoachConfig, RoachNet

CHECKPOINT_FORMAT = "drivekit.distill"
CHECKPOINT_VERSION = 1
LAST, BEST = RunFolder.LAST, RunFolder.BEST
# what only a resume needs: kept in last.pt, left out of best.pt (the optimizer state is twice the weights)
RESUME_ONLY = ("optimizer", "scheduler", "rng", "trained_model", "weight_average")


class DistillCheckpointError(DrivekitError):
    """A path holds no readable distillation checkpoint."""

    exit_code = 4


class MissingCheckpointError(DistillCheckpointError, NotFoundError):
    """No checkpoint file there at all: a missing input, exit 7 as every missing dataset, shard or recipe."""

    exit_code = 7


def save_checkpoint(path: str | os.PathLike, payload: dict) -> None:
    save_state(path, {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, **payload})


def checkpoint_path(path: str | os.PathLike) -> Path:
    """A checkpoint file, or a run folder's best.pt (last.pt when no validation ran)."""
    path = Path(path)
    if path.is_dir():
        path = next((path / n for n in (BEST, LAST) if (path / n).is_file()), path / LAST)
    if not path.is_file():
        raise MissingCheckpointError(f"no distillation checkpoint at {path}")
    return path


def agent_sha256(path: str | os.PathLike) -> str:
    """sha256 of the checkpoint an agent of this run (or file) drives with: best.pt, else last.pt (what
    `DistillAgent.sha256` is), without loading it."""
    return checkpoint_sha256(checkpoint_path(path))


def load_checkpoint(path: str | os.PathLike) -> dict:
    path = checkpoint_path(path)
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except UNREADABLE_STATE_ERRORS as e:
        raise DistillCheckpointError(f"{path} is not a readable distillation checkpoint ({short_reason(e)})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise DistillCheckpointError(f"{path} is not a drivekit distillation checkpoint "
                                     f"(no '{CHECKPOINT_FORMAT}' header)")
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise DistillCheckpointError(f"{path}: distillation checkpoint version {ckpt.get('version')!r} is not "
                                     f"known (this drivekit reads version {CHECKPOINT_VERSION})")
    ckpt["path"] = str(path)
    return ckpt


def model_from_checkpoint(ckpt: dict) -> DistillModel:
    """The trained DistillModel (student, adapters and the teacher they adapt), in eval mode."""

    schema = FrameSchema.from_dict(ckpt["frame_schema"])
    teacher = RoachNet(BevLayout.from_dict(ckpt["teacher"]["bev_layout"]),
                       RoachConfig(**ckpt["teacher"]["model_config"]))
    model = build_distill_model(DistillConfig.from_dict(ckpt["config"], source=ckpt.get("path", "checkpoint")),
                                teacher, schema)
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as e:
        raise DistillCheckpointError(f"{ckpt.get('path', 'checkpoint')}: weights do not fit the stored config "
                                     f"({str(e).splitlines()[0]})") from None
    return model.eval()


# the placements of Table 5 (configs `adapters: early | late`) under the names the CLI takes
ADAPTER_GROUPS = {"conv": ADAPTED_TAPS["early"], "1d": ADAPTED_TAPS["late"]}


class BypassError(DrivekitError):
    """Adapters asked to be bypassed that the checkpoint's model does not have."""

    exit_code = 2


def adapter_taps(spec: str, model: DistillModel) -> list[str]:
    """`all`, `conv` (cnn0..cnn5), `1d` (latent, policy_head) or a comma list of taps -> the taps, in model order."""
    have = list(model.drive.adapters)
    asked: list[str] = []
    for part in (p.strip() for p in spec.split(",")):
        asked += have if part == "all" else list(ADAPTER_GROUPS.get(part, (part,)))
    unknown = [t for t in asked if t not in have]
    if not asked or unknown:
        raise BypassError(f"no adapter after {', '.join(unknown) or repr(spec)} in this model (its adapters: "
                          f"{', '.join(have) or 'none'}; use all, conv, 1d or a comma list of those)")
    return [t for t in have if t in asked]


def bypass_adapters(run: str | os.PathLike, spec: str, out: str | os.PathLike) -> tuple[Path, list[str]]:
    """Write OUT/best.pt: the checkpoint of `run` with the adapters after the taps of `spec` set to the identity
    (H_i passes unchanged; every other weight as trained), so that `distill:OUT` drives the trained model without
    them. The checkpoint records what was bypassed (`bypassed_adapters`) and from which file (`bypassed_from`)."""
    dst = Path(out) / BEST
    src = checkpoint_path(run)
    if dst.resolve() == src.resolve():
        raise BypassError(f"{dst} is the checkpoint being read; write the bypassed one to another folder")
    ckpt = load_checkpoint(src)
    model = model_from_checkpoint(ckpt)
    taps = adapter_taps(spec, model)
    model.drive.set_identity(taps)
    payload = {k: v for k, v in ckpt.items() if k not in ("format", "version", "path", *RESUME_ONLY)}
    payload.update(model=model.state_dict(), bypassed_adapters=taps, bypassed_from=ckpt["path"])
    dst.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(dst, payload)
    return dst, taps
