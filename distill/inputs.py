"""What a DistillModel reads and learns from, built the same way from a stored batch and from a live observation.

Inputs (sensor-only): the student's sensor fields, the Roach measurements, and the route mask drawn from the
non-privileged `route.waypoints` (datatools.bev.draw_route_mask draws exactly the privileged BEV's route
channel, so training and closed-loop driving see the same route input without any ground truth).
Targets (training only): the stored teacher taps and Beta, the rule-override flag and, for the segmentation
term, the ground-truth BEV split into the layout's binary classes.
"""
from __future__ import annotations

import numpy as np
import torch
from datatools.bev import draw_route_mask, to_segmentation
from datatools.read import SkippedBatch, drive_collate, with_lease
from schemas.bev import BevLayout
from schemas.errors import SchemaError
from schemas.frame import FrameSchema

from .config import DistillConfig

ROUTE_FIELD = "route.waypoints"
SKIPPED = "skipped"  # the key of a batch the loader dropped (NaN/inf under --nan skip): its reason


def input_fields(student_fields: list[str]) -> list[str]:
    """Frame fields the model reads: the student's sensors, the measurements and the route waypoints."""
    return list(dict.fromkeys([*student_fields, "measurements", ROUTE_FIELD]))


def target_fields(config: DistillConfig, trained_taps: list[str], schema: FrameSchema) -> list[str]:
    """Frame fields the loss of `config` needs; refuses a dataset that lacks a teacher feature it aligns."""
    names = ["rule_override"]
    if config.action_loss:
        names += ["teacher.alpha", "teacher.beta"]
    if config.feature_alignment:
        weighted = [t for t in trained_taps if config.loss.tap_weights.get(t, 0.0)]
        missing = [t for t in weighted if f"teacher.{t}" not in schema]
        if missing:
            raise SchemaError(f"config {config.name!r} aligns teacher feature(s) {', '.join(missing)} which the "
                              "dataset does not store; collect with --features or featurize it: "
                              "drivekit featurize ROOT --teacher PATH.pt")
        names += [f"teacher.{t}" for t in weighted]
    if config.seg_loss:
        names.append("bev.masks")
    return names


def route_masks(waypoints, layout: BevLayout) -> torch.Tensor:
    """(B, N, 2) ego-frame waypoints -> (B, S, S) uint8 route masks, as the privileged raster draws them."""
    wp = np.asarray(waypoints, dtype=np.float32)
    return torch.from_numpy(np.stack([draw_route_mask(w, layout) for w in wp]))


def model_inputs(batch: dict, student_fields: list[str]) -> dict:
    """The model's input dict from a collated batch (which already holds "route_mask")."""
    return {**{k: batch[k] for k in student_fields}, "measurements": batch["measurements"],
            "route_mask": batch["route_mask"]}


class TrainCollate:
    """DataLoader collate: stack the samples, draw route masks and split the BEV into seg targets (in the
    loader's workers, so the training process only runs the model)."""

    def __init__(self, layout: BevLayout, keep: list[str]):
        self.layout = layout
        self.keep = list(keep)

    def __call__(self, samples) -> dict:
        if isinstance(samples, SkippedBatch):  # a batch holding NaN/inf under --nan skip: no values to stack
            return {SKIPPED: samples.reason, "size": len(samples)}
        collated = drive_collate(samples)
        # pad masks and episode ids are not model inputs; the batch keeps the collated one's shared memory, which
        # the worker reuses once the training process drops the batch
        batch = with_lease({k: collated[k] for k in self.keep}, collated)
        waypoints = batch[ROUTE_FIELD]
        if waypoints.ndim == 4:  # a history window: the route of the current frame
            waypoints = waypoints[:, -1]
        batch["route_mask"] = route_masks(waypoints, self.layout)
        if "bev.masks" in batch:
            masks = batch.pop("bev.masks")
            batch["seg_target"] = to_segmentation(masks[:, -1] if masks.ndim == 5 else masks, self.layout)
        return batch


def batch_to(batch: dict, device: torch.device) -> dict:
    if device.type == "cpu":
        return batch
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}
