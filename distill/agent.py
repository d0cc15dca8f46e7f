"""DistillAgent: a trained distillation checkpoint as a sensor-only datatools Policy (closed-loop driving).

    window      = [sensors 0.5 s ago, sensors now]      its own history: the stored rate's frame offset [-1, 0]
                                                        (2 Hz data, 10 Hz policy: 5 steps back; the oldest
                                                        frame it has while the episode is younger)
    route mask  = draw_route_mask(route.waypoints)      the navigation input, drawn as the teacher's route channel
    alpha, beta = DistillModel(window, measurements, route mask)
    action      = Beta mode rescaled to [-1, 1]         schemas.actions.beta_to_native

It reads obs.sensors and obs.measurements only: never obs.bev or obs.scene (both are None for a sensor-only
policy). Camera frames pass through the codec their training data was stored with (JPEG at the schema's quality)
before the student sees them, so it drives on the pixels it was trained on, artefacts included
(`stored_codecs=False`: the raw rendered frames). `use_predicted_bev=False` is the oracle diagnostic of a `target: bev` recipe: the ground-truth BEV
(obs.bev, privileged) replaces the student's prediction in front of the adapted teacher.
"""
from __future__ import annotations

import os
from collections import deque

import numpy as np
import torch

from datatools.sim.policy import Observation, PolicyOutput
from datatools.store.images import decode_image, encode_image
from schemas.actions import beta_to_native
from schemas.errors import FrameValueError
from schemas.frame import IMAGE_CODECS

from .checkpoint import load_checkpoint, model_from_checkpoint
from .config import ConfigError
from .inputs import ROUTE_FIELD, route_masks
from .student.model import check_sensor_only
from .teacher.checkpoint import checkpoint_sha256

POLICY_HZ = 10.0  # the collector's closed-loop policy rate


class DistillAgent:
    def __init__(self, checkpoint: str | os.PathLike, use_predicted_bev: bool = True, policy_hz: float = POLICY_HZ,
                 num_threads: int | None = None, stored_codecs: bool = True):
        """`checkpoint`: a run folder (its best.pt, else last.pt) or a checkpoint file. `num_threads` sets torch's
        intra-op threads (process-wide); 1 suits one evaluation worker per core. `stored_codecs`: camera frames
        go through the codec of the training data (see the module docstring)."""
        if num_threads is not None:
            torch.set_num_threads(num_threads)
        ckpt = load_checkpoint(checkpoint)
        self.model = model_from_checkpoint(ckpt)
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.config = self.model.config
        self.schema = self.model.student.schema
        self.layout = self.model.layout
        self.use_predicted_bev = use_predicted_bev
        self.privileged = not use_predicted_bev
        self.needs_sensors = True  # the student reads sensors even when the ground-truth BEV feeds the teacher
        if not use_predicted_bev and self.config.target != "bev":
            raise ConfigError(f"{ckpt['path']}: recipe {self.config.name!r} (target {self.config.target}) feeds no "
                              "BEV to the teacher, so there is no predicted BEV to replace; use_predicted_bev=False "
                              "needs a `target: bev` recipe")
        self.fields = list(self.model.student.fields)
        check_sensor_only(self.schema, [*self.fields, ROUTE_FIELD])
        self.codecs = {n: self.schema[n].codec for n in self.fields
                       if stored_codecs and self.schema[n].codec in IMAGE_CODECS}
        self.jpeg_quality = int(self.schema.config.jpeg_quality)
        self.windowed = set(self.model.student.history_request())
        fps = float(ckpt.get("dataset", {}).get("fps") or 2.0)
        self.history_steps = max(1, round(policy_hz / fps))  # policy steps between the stored frames [-1, 0]
        self.dt_ns = int(round(1e9 / policy_hz))
        self.sha256 = checkpoint_sha256(ckpt["path"])
        self.path = ckpt["path"]
        self.step_trained = int(ckpt.get("step", 0))
        self.name = f"distill:{self.config.name}:{self.sha256[:12]}"
        self._frames: deque = deque(maxlen=self.history_steps + 1)
        self._step = 0
        self.last_seg_logits: torch.Tensor | None = None

    def reset(self, seed: int) -> None:
        """A new episode: forget the sensor history, restart the clock (the model itself is deterministic)."""
        self._frames.clear()
        self._step = 0

    # ------------------------------------------------------------------ inputs
    def _sensor_frame(self, obs: Observation) -> dict:
        sensors = obs.sensors
        frame = {"t_ns": np.int64(self._step * self.dt_ns),
                 # Roach measurements end with the ego-frame velocity (vx, vy): the same sensor reading
                 "ego.velocity": np.asarray(sensors.get("ego.velocity", np.asarray(obs.measurements)[4:6]),
                                            np.float32)}
        for name in self.fields:
            if name in frame:
                continue
            if name not in sensors:
                raise FrameValueError(f"agent {self.name}: the observation carries no sensor field {name!r}")
            frame[name] = np.asarray(sensors[name], dtype=self.schema[name].np_dtype)
            if name in self.codecs:  # the pixels training read back from the dataset
                frame[name] = decode_image(encode_image(frame[name], self.codecs[name], self.jpeg_quality),
                                           frame[name].shape)
        if ROUTE_FIELD not in sensors:
            raise FrameValueError(f"agent {self.name}: the observation carries no {ROUTE_FIELD!r} (navigation input)")
        frame[ROUTE_FIELD] = np.asarray(sensors[ROUTE_FIELD], np.float32)
        return frame

    def _inputs(self, obs: Observation) -> dict:
        now = self._sensor_frame(obs)
        self._frames.append(now)
        window = [self._frames[0], now]  # the frame `history_steps` back, or the oldest one this episode
        inputs = {}
        for name in self.fields:
            if name in self.windowed:
                inputs[name] = torch.from_numpy(np.stack([f[name] for f in window]))[None]
            else:
                inputs[name] = torch.from_numpy(np.asarray(now[name]))[None]
        meas = np.asarray(obs.measurements, np.float32).reshape(1, -1)
        if not np.isfinite(meas).all():
            raise FrameValueError(f"agent {self.name}: measurements hold NaN/inf")
        inputs["measurements"] = torch.from_numpy(meas)
        inputs["route_mask"] = route_masks(now[ROUTE_FIELD][None], self.layout)
        return inputs

    # ------------------------------------------------------------------ acting
    @torch.inference_mode()
    def act(self, obs: Observation) -> PolicyOutput:
        inputs = self._inputs(obs)
        self._step += 1
        if self.use_predicted_bev:
            out = self.model(inputs)
        else:
            if obs.bev is None:
                raise FrameValueError(f"agent {self.name} with use_predicted_bev=False needs the ground-truth "
                                      "BEV (obs.bev)")
            s = self.model.student(inputs)
            bev = torch.from_numpy(np.ascontiguousarray(obs.bev))[None]
            out = self.model.drive(bev, inputs["measurements"], s["raw_feature"], inputs["route_mask"])
        # the student's segmentation of this step, for probes that score it (distill/closed_loop_bev.py)
        self.last_seg_logits = out.get("seg_logits") if self.use_predicted_bev else s.get("seg_logits")
        alpha = out["alpha"][0].numpy().astype(np.float32)
        beta = out["beta"][0].numpy().astype(np.float32)
        return PolicyOutput(native=beta_to_native(alpha, beta), alpha=alpha, beta=beta,
                            value=float(out["value"][0]))
