"""Shared pieces of the storage tests: a small schema, synthetic episodes, field comparison."""
from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from datatools.store import DatasetWriter, EncodedImage, EpisodeMeta, EpisodeOutcome
from schemas import CameraConfig, FrameSchema, FrameSchemaConfig
from schemas.synthetic import synthetic_episode

MCAP_AVAILABLE = importlib.util.find_spec("datatools.store.mcap") is not None
FORMATS = ["zarr", pytest.param("mcap", marks=pytest.mark.skipif(not MCAP_AVAILABLE, reason="no MCAP module yet"))]


def small_schema(**kw) -> FrameSchema:
    """One small camera and a short LiDAR budget; BEV and teacher taps keep their real shapes."""
    cfg = dict(cameras=(CameraConfig("front", 64, 48),), lidar_max_points=64)
    cfg.update(kw)
    return FrameSchema(FrameSchemaConfig(**cfg))


def episodes(schema, n: int, frames: int, seed: int = 0, prefix: str = "ep") -> list[list[dict]]:
    return [synthetic_episode(schema, f"{prefix}{seed}-{i}", frames + (i % 3), seed=seed * 1000 + i) for i in range(n)]


def write(root, schema, eps, fmt="zarr", outcomes=None, **kw):
    with DatasetWriter(root, schema, format=fmt, **kw) as w:
        for i, ep in enumerate(eps):
            w.begin_episode(EpisodeMeta(ep[0]["episode_id"], "synthetic", int(ep[0]["seed"])))
            for fr in ep:
                w.write_frame(fr)
            w.end_episode(outcomes[i] if outcomes else EpisodeOutcome("success", 1.0, len(ep)))
    return w


def assert_field_equal(spec, got, want):
    """Bit-exact for lossless codecs; within the schema's stated bound for lossy ones."""
    if isinstance(got, EncodedImage):
        raise AssertionError(f"{spec.name}: got encoded bytes, expected decoded values")
    if spec.dtype == "str":
        assert got == want, spec.name
        return
    got, want = np.asarray(got), np.asarray(want)
    assert got.shape == want.shape, (spec.name, got.shape, want.shape)
    if spec.codec == "jpeg":
        err = np.abs(got.astype(np.float64) - want).mean()
        assert err <= spec.lossy_tol, (spec.name, err)
    elif spec.codec == "f16" and spec.lossy_tol < 0:
        # float16 rounding: relative error <= 2**-11, absolute below float16's smallest normal
        assert np.all(np.abs(got - want) <= np.abs(want) * 2.0 ** -11 + 6e-8), spec.name
        assert got.dtype == spec.np_dtype, spec.name
    else:
        assert got.dtype == spec.np_dtype, (spec.name, got.dtype)
        assert np.array_equal(got, want), spec.name
