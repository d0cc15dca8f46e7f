import json

import numpy as np
import pytest

from schemas import (FrameSchema, FrameSchemaConfig, FrameValueError, UnknownVersionError, DatasetManifest,
                     tap_shapes, get_layout, beta_mode, native_to_triple, triple_to_native, write_manifest)
from schemas.manifest import read_manifest
from schemas.synthetic import synthetic_frame


def test_tap_shapes_match_facts():
    s = tap_shapes(192)
    assert s["cnn0"] == (8, 94, 94) and s["cnn1"] == (16, 45, 45) and s["cnn2"] == (32, 21, 21)
    assert s["cnn3"] == (64, 10, 10) and s["cnn4"] == (128, 4, 4) and s["cnn5"] == (256, 2, 2)
    assert s["latent"] == (256,) and s["policy_head"] == (256,)
    # about 495 KiB of float32 per frame for the six conv maps (docs/reference.md#roach-teacher-network)
    nbytes = sum(int(np.prod(s[f"cnn{i}"])) * 4 for i in range(6))
    assert 480 * 1024 < nbytes < 510 * 1024


def test_roach15_layout():
    lay = get_layout("roach15")
    assert lay.shape == (15, 192, 192)
    assert lay.extent_m == {"behind": 8.0, "ahead": 30.4, "side": 19.2}
    assert lay.channel_names[:3] == ["road", "route", "lane"]
    assert lay.channel_index("vehicle.t-1") == 6
    assert not lay.channels[7].produced and not lay.channels[14].produced
    # 24 Roach types (paper supplement) = route + 23 segmentation classes
    assert len(lay.seg_classes()) == 23


def test_synthetic_frame_validates_and_nan_is_named():
    sch = FrameSchema()
    fr = synthetic_frame(sch, "ep0", 3)
    sch.validate(fr)
    fr["teacher.cnn3"] = fr["teacher.cnn3"].copy()
    fr["teacher.cnn3"][0, 1, 1] = np.nan
    with pytest.raises(FrameValueError, match="teacher.cnn3.*NaN"):
        sch.validate(fr)


def test_wrong_shape_refused():
    sch = FrameSchema(FrameSchemaConfig(lidar_max_points=100))
    fr = synthetic_frame(sch, "ep0", 0)
    fr["lidar.points"] = np.zeros((99, 5), np.float32)
    with pytest.raises(FrameValueError, match="lidar.points.*shape"):
        sch.validate(fr)


def test_manifest_round_trip_and_unknown_version(tmp_path):
    m = DatasetManifest(format="zarr", schema=FrameSchema().to_dict(), teacher_sha256="ab" * 32)
    write_manifest(tmp_path, m)
    back = read_manifest(tmp_path)
    assert back.teacher_sha256 == m.teacher_sha256
    assert back.frame_schema.names == FrameSchema().names
    d = json.loads((tmp_path / "dataset.json").read_text())
    d["version"] = 99
    (tmp_path / "dataset.json").write_text(json.dumps(d))
    with pytest.raises(UnknownVersionError, match="version 99"):
        read_manifest(tmp_path)


def test_beta_mode_fallbacks_and_action_forms():
    m = beta_mode(np.array([3.0, 0.5, 2.0, 0.8]), np.array([3.0, 2.0, 0.9, 0.8]))
    np.testing.assert_allclose(m, [0.5, 0.0, 1.0, 0.5], atol=1e-6)
    assert native_to_triple([-0.4, 0.2]).tolist() == pytest.approx([0.0, 0.2, 0.4])
    np.testing.assert_allclose(triple_to_native(native_to_triple([0.3, -0.5])), [0.3, -0.5], atol=1e-6)


def test_short_reason_keeps_one_sentence_on_one_line():
    from schemas.errors import short_reason
    e = RuntimeError("Weights only load failed. In PyTorch 2.6, we changed the default ...\nsecond line")
    assert short_reason(e) == "RuntimeError: Weights only load failed"
    assert short_reason(ValueError("x" * 500), limit=50) == "ValueError: " + "x" * 47 + "..."
    assert short_reason(EOFError()) == "EOFError: truncated"
