"""DistillModel: student (sensors -> BEV segmentation + raw feature F) feeding the DriveAdapter model.

    seg, F      = Student(sensors)
    H_0         = merge(seg) with the drawn route        (target bev only; straight-through hard masks)
    alpha, beta = DriveAdapter(H_0, measurements, F, route)  (H_0 and F detached with student_gradient: seg)

With freeze_student the student runs without autograd and stays in eval mode (its weights come from
student_checkpoint, loaded by the training before its first step).

`build_distill_model(config, teacher, schema)` builds any recipe of configs/distill/*.yaml.
"""
from __future__ import annotations

import contextlib

import torch
import torch.nn as nn

from schemas.frame import FrameSchema
from schemas.errors import SchemaError

from .adapter.model import DriveAdapter
from .config import DistillConfig
from .student.model import StudentBEV, seg_to_teacher_bev
from .teacher.model import RoachNet


class DistillModel(nn.Module):
    def __init__(self, config: DistillConfig, teacher: RoachNet, schema: FrameSchema):
        super().__init__()
        if teacher.config.in_channels != schema.layout.num_channels or teacher.config.bev_size != schema.layout.size_px:
            raise SchemaError(f"teacher input {teacher.config.in_channels} x {teacher.config.bev_size} px does not "
                              f"match the dataset's BEV layout {schema.layout.name!r} {schema.layout.shape}")
        self.config = config
        self.layout = schema.layout
        self.student = StudentBEV(config.student, schema)
        self.drive = DriveAdapter(teacher, self.student.raw_channels, config)
        if config.freeze_student:
            self.student.requires_grad_(False)

    def train(self, mode: bool = True):
        super().train(mode)
        if self.config.freeze_student:  # a frozen student keeps the BatchNorm statistics it was trained with
            self.student.eval()
        return self

    @property
    def teacher(self) -> RoachNet:
        return self.drive.teacher

    def forward(self, inputs: dict) -> dict:
        """inputs: student sensor fields (B, T, ...), "measurements" (B, 6) or (B, T, 6), "route_mask" (B, S, S)."""
        route = torch.as_tensor(inputs["route_mask"])
        meas = torch.as_tensor(inputs["measurements"])
        if meas.ndim == 3:
            meas = meas[:, -1]
        with torch.no_grad() if self.config.freeze_student else contextlib.nullcontext():
            s = self.student(inputs)
            # with student_gradient: seg the BEV is detached below, so no straight-through gradient is built
            bev = (seg_to_teacher_bev(s["seg_logits"], route, self.layout,
                                      straight_through=self.config.student_gradient != "seg")
                   if self.config.target == "bev" else None)
        raw = s["raw_feature"]
        if self.config.student_gradient == "seg":  # the adapters' losses stop here: the student learns perception
            bev, raw = bev.detach(), raw.detach()
        out = self.drive(bev, meas, raw, route)
        out["seg_logits"] = s["seg_logits"]
        out["teacher_input"] = bev
        return out


def build_distill_model(config: DistillConfig, teacher: RoachNet, schema: FrameSchema | None = None) -> DistillModel:
    return DistillModel(config, teacher, schema or FrameSchema())
