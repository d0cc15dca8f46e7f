import hashlib
import os
from dataclasses import replace

import numpy as np
import pytest
import torch

from datatools.sim.policy import Observation, Policy
from distill.teacher import (CheckpointError, RoachNet, check_teacher_matches, checkpoint_sha256, count_parameters,
                             load_teacher, save_teacher)
from distill.teacher.config import TeacherTrainConfig
from distill.teacher.policy import TeacherPolicy
from schemas import DatasetManifest, FrameSchema, TeacherMismatchError, get_layout, write_manifest
from schemas.actions import beta_to_native
from schemas.bev import BevLayout
from schemas.errors import FrameValueError, SchemaError
from schemas.synthetic import synthetic_frame

LAYOUT = get_layout("roach15")


@pytest.fixture(scope="module")
def teacher():
    torch.manual_seed(0)
    return RoachNet(LAYOUT).eval()


@pytest.fixture(scope="module")
def bev_batch():
    sch = FrameSchema()
    frames = [synthetic_frame(sch, "ep", s) for s in range(3)]
    bev = torch.from_numpy(np.stack([f["bev.masks"] for f in frames]))
    meas = torch.from_numpy(np.stack([f["measurements"] for f in frames]))
    return bev, meas


def test_every_tap_has_the_facts_shape_for_192(teacher, bev_batch):
    bev, meas = bev_batch
    out = teacher(bev, meas, return_taps=True)
    facts = {"cnn0": (8, 94, 94), "cnn1": (16, 45, 45), "cnn2": (32, 21, 21), "cnn3": (64, 10, 10),
             "cnn4": (128, 4, 4), "cnn5": (256, 2, 2), "latent": (256,), "policy_head": (256,)}
    assert {k: tuple(v.shape[1:]) for k, v in out["taps"].items()} == facts
    assert out["alpha"].shape == (3, 2) and out["beta"].shape == (3, 2) and out["value"].shape == (3,)
    # ReLU after every conv and hidden linear; softplus heads are positive; the value is unconstrained
    assert all((v >= 0).all() for v in out["taps"].values())
    assert (out["alpha"] > 0).all() and (out["beta"] > 0).all()
    assert "taps" not in teacher(bev, meas)


def test_layers_match_facts_and_first_conv_reads_the_layout(teacher):
    convs = [b[0] for b in teacher.conv_blocks]
    assert [(c.in_channels, c.out_channels, c.kernel_size[0], c.stride[0]) for c in convs] == [
        (15, 8, 5, 2), (8, 16, 5, 2), (16, 32, 5, 2), (32, 64, 3, 2), (64, 128, 3, 2), (128, 256, 3, 1)]
    assert all(c.padding == (0, 0) for c in convs)
    lin = lambda seq: [(m.in_features, m.out_features) for m in seq if isinstance(m, torch.nn.Linear)]
    assert lin(teacher.measurement_encoder) == [(6, 256), (256, 256)]
    assert lin(teacher.latent_layer) == [(1024 + 256, 512), (512, 256)]
    assert lin(teacher.policy_layer) == [(256, 256), (256, 256)]
    assert lin(teacher.value_head) == [(256, 256), (256, 1)]
    assert lin(teacher.alpha_head) == [(256, 2)] and isinstance(teacher.alpha_head[1], torch.nn.Softplus)
    # parameter count from the table in docs/reference.md#roach-teacher-network, layer by layer
    convs_p = sum(i * o * k * k + o for i, o, k in [(15, 8, 5), (8, 16, 5), (16, 32, 5), (32, 64, 3), (64, 128, 3),
                                                   (128, 256, 3)])
    lins_p = sum(i * o + o for i, o in [(6, 256), (256, 256), (1280, 512), (512, 256), (256, 256), (256, 256),
                                        (256, 2), (256, 2), (256, 256), (256, 1)])
    assert count_parameters(teacher) == convs_p + lins_p
    # a smaller layout changes the first conv and the flatten size
    small = replace(LAYOUT, channels=LAYOUT.channels[:7], size_px=160)
    net = RoachNet(small)
    assert net.conv_blocks[0][0].in_channels == 7
    assert net.tap_shapes["cnn5"] == (256, 1, 1) and net.latent_layer[0].in_features == 256 + 256
    with pytest.raises(SchemaError, match="too small"):
        RoachNet(replace(LAYOUT, size_px=128))


def test_uint8_masks_are_divided_by_255(teacher, bev_batch):
    bev, meas = bev_batch
    a = teacher(bev, meas, return_taps=True)
    b = teacher(bev.float() / 255.0, meas, return_taps=True)
    torch.testing.assert_close(a["taps"]["cnn0"], b["taps"]["cnn0"])
    torch.testing.assert_close(a["alpha"], b["alpha"])
    with pytest.raises(SchemaError, match="BEV of shape"):
        teacher(bev[:, :14], meas)


def test_checkpoint_round_trip_hash_and_atomic_write(tmp_path, teacher, bev_batch):
    path = tmp_path / "t" / "teacher.pt"
    sha = save_teacher(path, teacher, LAYOUT, provenance={"data": "bc-round-3", "epochs": 20})
    assert sha == hashlib.sha256(path.read_bytes()).hexdigest() == checkpoint_sha256(path)
    assert os.listdir(path.parent) == ["teacher.pt"]  # no temp file left behind
    ck = load_teacher(path, expected_layout=LAYOUT, expected_sha256=sha)
    assert ck.provenance == {"data": "bc-round-3", "epochs": 20} and ck.layout == LAYOUT and ck.sha256 == sha
    bev, meas = bev_batch
    torch.testing.assert_close(ck.model(bev, meas)["alpha"], teacher(bev, meas)["alpha"], rtol=0, atol=0)
    # the same weights saved again give the same bytes: the hash is a function of the content
    assert save_teacher(tmp_path / "again.pt", teacher, LAYOUT, {"data": "bc-round-3", "epochs": 20}) == sha
    # provenance of any type is stored as plain JSON, so the checkpoint stays loadable with weights_only
    save_teacher(tmp_path / "odd.pt", teacher, LAYOUT, {"data": tmp_path, "loss": np.float32(0.5), "n": 3})
    assert load_teacher(tmp_path / "odd.pt").provenance == {"data": str(tmp_path), "loss": "0.5", "n": 3}


def test_checkpoint_refuses_another_layout_and_a_wrong_hash(tmp_path, teacher):
    path = tmp_path / "teacher.pt"
    sha = save_teacher(path, teacher, LAYOUT)
    other = BevLayout.from_dict({**LAYOUT.to_dict(), "px_per_m": 4.0, "name": "roach15-4ppm"})
    with pytest.raises(SchemaError, match="px_per_m=5.0 \\(expected 4.0\\)"):
        load_teacher(path, expected_layout=other)
    with pytest.raises(TeacherMismatchError, match="drivekit featurize ROOT --teacher"):
        load_teacher(path, expected_sha256="0" * 64)
    with pytest.raises(SchemaError, match="cannot be saved with layout"):
        save_teacher(tmp_path / "x.pt", teacher, replace(LAYOUT, channels=LAYOUT.channels[:3]))


def test_teacher_hash_checked_against_the_dataset_manifest(tmp_path, teacher):
    path = tmp_path / "teacher.pt"
    sha = save_teacher(path, teacher, LAYOUT)
    root = tmp_path / "ds"
    root.mkdir()
    write_manifest(root, DatasetManifest(format="zarr", schema=FrameSchema().to_dict(), teacher_sha256=sha))
    assert check_teacher_matches(path, root) == sha
    with torch.no_grad():
        teacher.alpha_head[0].bias += 1.0
    other = tmp_path / "retrained.pt"
    save_teacher(other, teacher, LAYOUT)
    with torch.no_grad():
        teacher.alpha_head[0].bias -= 1.0
    with pytest.raises(TeacherMismatchError) as e:
        check_teacher_matches(other, root)
    msg = str(e.value)
    assert "\n" not in msg and f"drivekit featurize {root} --teacher {other}" in msg and sha[:12] in msg


def test_corrupt_and_foreign_files_are_refused_with_one_line(tmp_path, teacher):
    path = tmp_path / "teacher.pt"
    save_teacher(path, teacher, LAYOUT)
    data = path.read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="not a readable teacher checkpoint"):
        load_teacher(tmp_path / "cut.pt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not a drivekit teacher checkpoint"):
        load_teacher(tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="does not exist"):
        load_teacher(tmp_path / "missing.pt")


def test_teacher_policy_outputs_match_the_frame_schema(tmp_path, teacher):
    path = tmp_path / "teacher.pt"
    sha = save_teacher(path, teacher, LAYOUT)
    pol = TeacherPolicy(path, expected_layout=LAYOUT, expected_sha256=sha)
    assert isinstance(pol, Policy) and pol.privileged and sha[:12] in pol.name
    sch = FrameSchema()
    frames = [synthetic_frame(sch, "ep", s) for s in range(4)]
    outs = []
    for f in frames:
        o = pol.act(Observation(measurements=f["measurements"], command=0, target_point=np.zeros(2, np.float32),
                                bev=f["bev.masks"]))
        outs.append(o)
        stored = {f"teacher.{t}": v for t, v in o.taps.items()}
        stored.update({"teacher.alpha": o.alpha, "teacher.beta": o.beta, "teacher.value": np.float32(o.value),
                       "action.teacher_native": o.native})
        sch.validate(stored, partial=True)
        assert all(v.dtype == np.float32 for v in stored.values())
        np.testing.assert_allclose(o.native, beta_to_native(o.alpha, o.beta))
        assert np.all(np.abs(o.native) <= 1)
    batch = pol.act_batch(np.stack([f["bev.masks"] for f in frames]), np.stack([f["measurements"] for f in frames]))
    np.testing.assert_allclose(batch["alpha"], np.stack([o.alpha for o in outs]), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(batch["taps"]["cnn3"], np.stack([o.taps["cnn3"] for o in outs]), rtol=1e-5, atol=1e-6)
    # distinct BEVs give distinct features (the network does read its input)
    assert not np.allclose(outs[0].taps["cnn0"], outs[1].taps["cnn0"])
    with pytest.raises(FrameValueError, match="expects BEV of shape"):
        pol.act(Observation(measurements=frames[0]["measurements"], command=0, target_point=np.zeros(2),
                            bev=frames[0]["bev.masks"][:5]))
    with pytest.raises(FrameValueError, match="no BEV"):
        pol.act(Observation(measurements=frames[0]["measurements"], command=0, target_point=np.zeros(2)))


def test_teacher_train_config_loads_default_yaml(tmp_path):
    cfg = TeacherTrainConfig.from_yaml()
    assert cfg.dagger_rounds >= 1 and cfg.optim.grad_clip == 35.0 and cfg.bev_layout == "roach15"
    assert cfg.expert_prob_at(0) == 1.0 and cfg.expert_prob_at(2) == pytest.approx(cfg.expert_prob * cfg.expert_prob_decay)
    bad = tmp_path / "bad.yaml"
    bad.write_text("base: missing.yaml\n")
    from distill.config import ConfigError
    with pytest.raises(ConfigError, match="does not exist"):
        TeacherTrainConfig.from_yaml(bad)
    bad.write_text("epochs: 0\n")
    with pytest.raises(ConfigError, match="epochs must be >= 1"):
        TeacherTrainConfig.from_yaml(bad)


def test_teacher_policy_drives_a_real_highway_env_episode(tmp_path, teacher):
    from datatools.bev.rasterize import BevHistory, rasterize_bev
    from datatools.sensors import measurements
    from datatools.sim.scenarios import make_scenario
    from schemas.actions import native_to_triple

    path = tmp_path / "teacher.pt"
    save_teacher(path, teacher, LAYOUT)
    pol = TeacherPolicy(path, expected_layout=LAYOUT)
    pol.reset(0)
    sim = make_scenario("highway", seed=2)
    scene = sim.reset()
    hist = BevHistory(LAYOUT)
    prev = np.zeros(3, np.float32)
    seen = []
    for _ in range(6):
        hist.push(scene)
        bev = rasterize_bev(scene, hist, LAYOUT)
        out = pol.act(Observation(measurements=measurements(prev, scene), command=scene.command,
                                  target_point=scene.target_point, bev=bev, scene=scene))
        assert out.native.shape == (2,) and np.isfinite(out.native).all() and np.all(np.abs(out.native) <= 1)
        seen.append(out.taps["cnn0"])
        prev = native_to_triple(out.native)
        scene = sim.step(out.native)
        if scene.done:
            break
    sim.close()
    assert len(seen) >= 2 and not np.allclose(seen[0], seen[-1])  # the scene moved, and so did the features


def test_random_bytes_are_refused_as_a_checkpoint_by_both_loaders(tmp_path):
    """torch's weights_only unpickler ends random input in IndexError or KeyError about 7% of the time: both
    loaders turn every such file into their one-line checkpoint error (300 seeded files each)."""
    import numpy as np

    from distill.checkpoint import DistillCheckpointError, load_checkpoint
    from distill.teacher.checkpoint import CheckpointError, load_teacher

    p = tmp_path / "c.pt"
    for seed in range(300):
        p.write_bytes(np.random.default_rng(seed).bytes(2048))
        with pytest.raises(CheckpointError):
            load_teacher(p)
        with pytest.raises(DistillCheckpointError):
            load_checkpoint(p)


def test_teacher_policy_is_frozen_checks_its_sha_and_names_what_is_wrong(tmp_path, teacher, bev_batch):
    path = tmp_path / "teacher.pt"
    sha = save_teacher(path, teacher, LAYOUT)
    with pytest.raises(TeacherMismatchError, match="sha256 000000000000"):
        TeacherPolicy(path, expected_sha256="0" * 64)  # a checkpoint other than the one a dataset names
    pol = TeacherPolicy(path, expected_sha256=sha)
    assert not any(p.requires_grad for p in pol.model.parameters()) and pol.name == f"teacher:{sha[:12]}"
    assert pol.provenance == load_teacher(path).provenance
    bev, meas = (x.numpy() for x in bev_batch)
    with pytest.raises(FrameValueError, match=r"expects BEV of shape .* got \(5, 192, 192\)"):
        pol.act_batch(bev[:, :5], meas)
    with pytest.raises(FrameValueError, match="expects uint8 BEV masks, got float32"):
        pol.act_batch(bev.astype(np.float32), meas)
    with pytest.raises(FrameValueError, match=r"measurements of shape \(6,\), got \(5,\)"):
        pol.act_batch(bev, meas[:, :5])
    bad = meas.copy()
    bad[1, 0] = np.nan
    with pytest.raises(FrameValueError, match="measurements hold NaN/inf"):
        pol.act_batch(bev, bad)
    # float64 measurements (a caller's numpy default) are taken as float32, with the same result
    np.testing.assert_array_equal(pol.act_batch(bev, meas.astype(np.float64))["alpha"], pol.act_batch(bev, meas)["alpha"])
