"""Teacher checkpoints: weights + what it takes to rebuild the net + the BEV layout + provenance.

One file, written atomically (temp file in the same folder, fsync, rename), loaded with
``torch.load(weights_only=True)`` so a checkpoint can never run code. The dataset's manifest records the
sha256 of the checkpoint file that produced its teacher features; :func:`check_teacher_matches` refuses a
different one and says how to recompute the features.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import torch

from schemas.bev import BevLayout
from schemas.errors import DrivekitError, SchemaError, TeacherMismatchError, short_reason
from schemas.manifest import DatasetManifest, atomic_write_bytes

from datatools.store.location import DatasetLocation  # a local folder or an fsspec URL (s3://...)

from ..runs import UNREADABLE_STATE_ERRORS, RunFolder
from .model import RoachConfig, RoachNet

CHECKPOINT_FORMAT = "drivekit.teacher"
CHECKPOINT_VERSION = 1


class CheckpointError(DrivekitError):
    """A file is not a readable drivekit teacher checkpoint (truncated, corrupt, or something else)."""

    exit_code = 4


@dataclass
class TeacherCheckpoint:
    model: RoachNet
    layout: BevLayout
    provenance: dict = field(default_factory=dict)  # training data, epochs, metrics; no git state
    sha256: str = ""
    path: str = ""


def teacher_path(path: str | os.PathLike) -> Path:
    """A teacher checkpoint file, or the one a teacher run folder holds (RUN/teacher.pt, distill/runs.py)."""
    path = Path(path)
    return RunFolder(path).teacher if path.is_dir() else path


def checkpoint_sha256(path: str | os.PathLike) -> str:
    """sha256 of the checkpoint file's bytes (what a dataset manifest records as teacher_sha256)."""
    path = teacher_path(path)
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    except FileNotFoundError:
        raise CheckpointError(f"teacher checkpoint {path} does not exist") from None
    return h.hexdigest()


def save_teacher(path: str | os.PathLike, model: RoachNet, layout: BevLayout,
                 provenance: dict | None = None) -> str:
    """Write a checkpoint atomically and return its sha256."""
    if model.config.in_channels != layout.num_channels or model.config.bev_size != layout.size_px:
        raise SchemaError(f"teacher built for {model.config.in_channels} x {model.config.bev_size} px BEV "
                          f"cannot be saved with layout {layout.name!r} ({layout.num_channels} x {layout.size_px})")
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "model_config": model.config.to_dict(),
        "bev_layout": layout.to_dict(),
        # plain JSON types only: weights_only loading refuses anything else (a Path, a numpy scalar)
        "provenance": json.loads(json.dumps(dict(provenance or {}), default=str)),
        "state_dict": {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()},
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.getvalue())
    return checkpoint_sha256(path)


def _layout_difference(got: BevLayout, expected: BevLayout) -> str:
    g, e = got.to_dict(), expected.to_dict()
    keys = [k for k in e if g.get(k) != e.get(k)]
    if "channels" in keys:
        names_g, names_e = got.channel_names, expected.channel_names
        if names_g != names_e:
            return f"channels {names_g} vs expected {names_e}"
    return ", ".join(f"{k}={g.get(k)!r} (expected {e.get(k)!r})" for k in keys if k != "channels") or "channel values"


def load_teacher(path: str | os.PathLike, expected_layout: BevLayout | None = None,
                 expected_sha256: str | None = None, map_location: str = "cpu") -> TeacherCheckpoint:
    """Load a teacher (a checkpoint file or a teacher run folder); refuse a layout other than `expected_layout` or
    a file whose hash is not `expected_sha256`."""
    path = teacher_path(path)
    sha = checkpoint_sha256(path)
    if expected_sha256 is not None and sha != expected_sha256:
        raise TeacherMismatchError(_mismatch_message(path, sha, expected_sha256, "the dataset"))
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except UNREADABLE_STATE_ERRORS as e:
        raise CheckpointError(f"{path} is not a readable teacher checkpoint ({short_reason(e)})") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a drivekit teacher checkpoint (no '{CHECKPOINT_FORMAT}' header)")
    if payload.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: teacher checkpoint version {payload.get('version')!r} is not known "
                              f"(this drivekit reads version {CHECKPOINT_VERSION})")
    layout = BevLayout.from_dict(payload["bev_layout"])
    if expected_layout is not None and layout != expected_layout:
        raise SchemaError(f"{path}: teacher was trained on BEV layout {layout.name!r} which differs from the "
                          f"expected {expected_layout.name!r}: {_layout_difference(layout, expected_layout)}")
    model = RoachNet(layout, RoachConfig(**payload["model_config"]))
    try:
        model.load_state_dict(payload["state_dict"])
    except RuntimeError as e:
        raise CheckpointError(f"{path}: weights do not fit the stored model config "
                              f"({str(e).splitlines()[0]})") from None
    model.eval()
    return TeacherCheckpoint(model=model, layout=layout, provenance=payload.get("provenance", {}),
                             sha256=sha, path=str(path))


def _mismatch_message(path, got: str, recorded: str, where: str, root: str = "ROOT") -> str:
    return (f"teacher checkpoint {path} has sha256 {got[:12]}..., but {where} was featurized with a teacher "
            f"of sha256 {recorded[:12]}...; recompute the features with this teacher: "
            f"drivekit featurize {root} --teacher {path}")


def check_teacher_matches(path: str | os.PathLike, dataset: DatasetManifest | str | os.PathLike) -> str:
    """Refuse a teacher whose file hash differs from the dataset manifest's `teacher_sha256`; return the hash."""
    if isinstance(dataset, DatasetManifest):
        manifest, where, root = dataset, "the dataset", "ROOT"
    else:
        manifest, where, root = DatasetLocation(dataset).read_manifest(), f"the dataset at {dataset}", str(dataset)
    sha = checkpoint_sha256(path)
    if not manifest.teacher_sha256:
        raise TeacherMismatchError(f"{where} records no teacher sha256 (no teacher features yet); compute them: "
                                   f"drivekit featurize {root} --teacher {path}")
    if sha != manifest.teacher_sha256:
        raise TeacherMismatchError(_mismatch_message(path, sha, manifest.teacher_sha256, where, root))
    return sha
