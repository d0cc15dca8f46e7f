"""TeacherPolicy: a teacher checkpoint as a datatools Policy (privileged: it reads obs.bev + obs.measurements).

The action is the mode of the Beta distribution (schemas.actions.beta_to_native); alpha, beta, value and every
tap come back as float32 numpy arrays in the frame schema's shapes, ready to be stored.
"""
from __future__ import annotations

import os

import numpy as np
import torch

from datatools.sim.policy import Observation, PolicyOutput
from schemas.actions import beta_to_native
from schemas.bev import BevLayout
from schemas.errors import FrameValueError
from schemas.taps import ALL_TAPS, MEASUREMENT_DIM

from .checkpoint import load_teacher


class TeacherPolicy:
    privileged = True

    def __init__(self, checkpoint_path: str | os.PathLike, expected_layout: BevLayout | None = None,
                 expected_sha256: str | None = None, taps: tuple[str, ...] = ALL_TAPS,
                 num_threads: int | None = None):
        """`num_threads`: set torch's intra-op threads (process-wide); 1 suits one collector worker per core."""
        if num_threads is not None:
            torch.set_num_threads(num_threads)
        ckpt = load_teacher(checkpoint_path, expected_layout=expected_layout, expected_sha256=expected_sha256)
        self.model = ckpt.model.eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.layout = ckpt.layout
        self.sha256 = ckpt.sha256
        self.provenance = ckpt.provenance
        self.taps = tuple(taps)
        self.name = f"teacher:{self.sha256[:12]}"

    def reset(self, seed: int) -> None:
        """The teacher is deterministic (Beta mode) and stateless between steps."""

    def _check(self, bev: np.ndarray, measurements: np.ndarray) -> None:
        if bev.shape[1:] != self.layout.shape:
            raise FrameValueError(f"teacher {self.name} expects BEV of shape {self.layout.shape} "
                                  f"(layout {self.layout.name}), got {bev.shape[1:]}")
        if bev.dtype != np.uint8:
            raise FrameValueError(f"teacher {self.name} expects uint8 BEV masks, got {bev.dtype}")
        if measurements.shape[1:] != (MEASUREMENT_DIM,):
            raise FrameValueError(f"teacher {self.name} expects measurements of shape ({MEASUREMENT_DIM},), "
                                  f"got {measurements.shape[1:]}")
        if not np.isfinite(measurements).all():
            raise FrameValueError(f"teacher {self.name}: measurements hold NaN/inf")

    def act_batch(self, bev: np.ndarray, measurements: np.ndarray) -> dict[str, np.ndarray]:
        """(B, C, H, W) uint8 + (B, 6) -> native (B, 2), alpha, beta (B, 2), value (B,), every tap (B, ...)."""
        bev = np.asarray(bev)
        measurements = np.asarray(measurements, dtype=np.float32)
        self._check(bev, measurements)
        with torch.inference_mode():
            out = self.model(torch.from_numpy(np.ascontiguousarray(bev)), torch.from_numpy(measurements),
                             return_taps=True)
        res = {k: out[k].numpy().astype(np.float32, copy=False) for k in ("alpha", "beta", "value")}
        # C order: the conv taps come out of the network channels-last (RoachNet.bev_to_input)
        res["taps"] = {t: np.ascontiguousarray(out["taps"][t].numpy(), dtype=np.float32) for t in self.taps}
        res["native"] = beta_to_native(res["alpha"], res["beta"])
        return res

    def act(self, obs: Observation) -> PolicyOutput:
        if obs.bev is None:
            raise FrameValueError(f"teacher {self.name} is privileged: the observation carries no BEV")
        r = self.act_batch(np.asarray(obs.bev)[None], np.asarray(obs.measurements, dtype=np.float32)[None])
        return PolicyOutput(native=r["native"][0], alpha=r["alpha"][0], beta=r["beta"][0],
                            value=float(r["value"][0]), taps={t: v[0] for t, v in r["taps"].items()})
