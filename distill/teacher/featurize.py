"""Recompute a dataset's teacher features with another teacher checkpoint (`drivekit featurize`).

The shard work is datatools.store.featurize_dataset; this module only wires a checkpoint in: it loads the
teacher refusing one trained on another BEV layout than the dataset's, and runs it in batches.
"""
from __future__ import annotations

import os

from schemas.taps import ALL_TAPS

from ..runs import StepProgress, torch_threads
from .policy import TeacherPolicy
from datatools.store.featurize import default_featurized_root, featurize_dataset
from datatools.store.location import DatasetLocation


def featurize(root, teacher_path: str | os.PathLike, out=None, *, taps: tuple[str, ...] = ALL_TAPS,
              batch: int = 64, progress: bool = True, num_threads: int | None = None):
    """Write a copy of `root` whose teacher fields come from `teacher_path` (default: a new root beside it).
    `num_threads` sets torch's intra-op threads while it runs (the caller's count is restored after)."""

    manifest = DatasetLocation(root).read_manifest()
    with torch_threads(None):  # TeacherPolicy(num_threads=) sets the count process-wide: the caller's comes back
        teacher = TeacherPolicy(teacher_path, expected_layout=manifest.frame_schema.layout, taps=taps,
                                num_threads=num_threads)
        dst = out if out is not None else default_featurized_root(str(root), teacher.sha256)
        info = {"path": str(teacher_path), "sha256": teacher.sha256, "provenance": teacher.provenance}
        with StepProgress("featurize", progress, int(manifest.counts.get("frames", 0))) as bar:
            return featurize_dataset(root, dst, teacher.act_batch, teacher.sha256, info, taps=taps, block=batch,
                                     progress=bar.advance)
