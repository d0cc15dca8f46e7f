from dataclasses import replace

import numpy as np
import pytest
import torch

from distill.adapter import Adapter1d, Adapter2d, DriveAdapter, SqueezeExcitation
from distill.config import AdapterConfig, DistillConfig
from distill.losses import action_kl_loss, masked_alignment_loss
from distill.teacher import RoachNet
from schemas import FrameSchema, get_layout, tap_shapes
from schemas.synthetic import synthetic_frame

LAYOUT = get_layout("roach15")
SHAPES = tap_shapes(192)
RAW = 6  # channels of the student's raw feature in these tests
SMALL = AdapterConfig(raw_stack_channels=(4, 4, 8, 8, 8, 8), raw_proj_dim=64, head_hidden=32)


def config(**kw) -> DistillConfig:
    return DistillConfig(adapter=SMALL, **kw)


@pytest.fixture(scope="module")
def batch():
    torch.manual_seed(0)
    sch = FrameSchema()
    frames = [synthetic_frame(sch, "ep", s) for s in range(2)]
    bev = torch.from_numpy(np.stack([f["bev.masks"] for f in frames]))
    return {"bev": bev, "meas": torch.from_numpy(np.stack([f["measurements"] for f in frames])),
            "raw": torch.randn(2, RAW, 192, 192), "route": bev[:, LAYOUT.route_channel]}


def fresh_teacher(seed: int = 0) -> RoachNet:
    torch.manual_seed(seed)
    return RoachNet(LAYOUT)


def run(model, b, bev=True):
    return model(b["bev"] if bev else None, b["meas"], b["raw"], b["route"])


def test_adapter_blocks_keep_the_teacher_shape():
    for tap in ("cnn0", "cnn3", "cnn5"):
        c, h, w = SHAPES[tap]
        ad = Adapter2d(c + 5, c)
        assert ad.conv1.out_channels == (c + 5) // 4 and ad.conv2.out_channels == c + 5
        assert ad(torch.randn(2, c + 5, h, w)).shape == (2, c, h, w)
    mlp = Adapter1d(256 + 1024)
    assert (mlp.fc1.in_features, mlp.fc1.out_features, mlp.fc2.out_features) == (1280, 2560, 256)
    assert (mlp(torch.randn(3, 1280)) >= 0).all()


def test_se_gate_pools_half_average_half_max():
    se = SqueezeExcitation(3)
    y = torch.randn(2, 3, 4, 5)
    pooled = 0.5 * y.mean((2, 3), keepdim=True) + 0.5 * y.amax((2, 3), keepdim=True)
    gate = torch.sigmoid(se.fc2(torch.relu(se.fc1(pooled))))
    torch.testing.assert_close(se(y), y * gate)


@pytest.mark.parametrize("adapters,expected", [
    ("all", ("cnn0", "cnn1", "cnn2", "cnn3", "cnn4", "cnn5", "latent", "policy_head")),
    ("early", ("cnn0", "cnn1", "cnn2", "cnn3", "cnn4", "cnn5")),
    ("late", ("latent", "policy_head")),
])
def test_adapted_taps_have_the_teacher_shapes(batch, adapters, expected):
    model = DriveAdapter(fresh_teacher(), RAW, config(adapters=adapters))
    out = run(model, batch)
    assert tuple(out["taps"]) == expected
    for tap, x in out["features"].items():
        assert tuple(x.shape[1:]) == SHAPES[tap]
    assert out["alpha"].shape == (2, 2) and (out["alpha"] > 0).all() and out["value"].shape == (2,)


def test_no_adapters_is_exactly_the_teacher(batch):
    teacher = fresh_teacher()
    model = DriveAdapter(teacher, RAW, config(adapters="none"))
    assert model.raw_pyramid is None and len(model.adapters) == 0
    out = model(batch["bev"], batch["meas"])  # needs neither raw feature nor route
    ref = teacher(batch["bev"], batch["meas"], return_taps=True)
    torch.testing.assert_close(out["alpha"], ref["alpha"], rtol=0, atol=0)
    torch.testing.assert_close(out["features"]["cnn4"], ref["taps"]["cnn4"], rtol=0, atol=0)
    assert out["taps"] == {}


def test_without_raw_feature_adapters_see_only_the_teacher(batch):
    model = DriveAdapter(fresh_teacher(), RAW, config(raw_bev_feature=False))
    assert model.raw_pyramid is None
    assert model.adapters["cnn2"].conv1.in_channels == SHAPES["cnn2"][0]
    assert model.adapters["latent"].fc1.in_features == 256
    out = model(batch["bev"], batch["meas"])
    assert set(out["taps"]) == set(SHAPES)


def test_frozen_teacher_unchanged_after_steps_and_action_loss_reaches_adapters(batch):
    teacher = fresh_teacher()
    before = {k: v.clone() for k, v in teacher.state_dict().items()}
    model = DriveAdapter(teacher, RAW, config(adapters="early")).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.1)
    ad_before = model.adapters["cnn0"].conv1.weight.detach().clone()
    override = torch.tensor([True, False])
    for step in range(2):
        out = run(model, batch)
        # the action loss alone: it must flow back through cnn1..cnn5, latent, policy head of the frozen teacher
        loss = action_kl_loss(out["alpha"], out["beta"], torch.full((2, 2), 3.0), torch.full((2, 2), 1.5), override)
        opt.zero_grad()
        loss.backward()
        if step == 0:
            assert all(p.grad is None for p in teacher.parameters())
            g = model.adapters["cnn0"].conv1.weight.grad
            assert g is not None and g.abs().sum() > 0
            assert model.raw_pyramid.stages[0][0].weight.grad.abs().sum() > 0
        opt.step()
    for k, v in teacher.state_dict().items():
        assert torch.equal(v, before[k]), k
    assert not torch.equal(model.adapters["cnn0"].conv1.weight, ad_before)
    assert not teacher.training and model.adapters["cnn0"].training


def test_unfrozen_teacher_is_trained(batch):
    teacher = fresh_teacher()
    before = teacher.conv_blocks[0][0].weight.detach().clone()
    model = DriveAdapter(teacher, RAW, config(freeze_teacher=False))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    out = run(model, batch)
    action_kl_loss(out["alpha"], out["beta"], torch.full((2, 2), 3.0), torch.full((2, 2), 1.5),
                   torch.zeros(2, dtype=torch.bool)).backward()
    opt.step()
    assert not torch.equal(teacher.conv_blocks[0][0].weight, before)


def test_alignment_loss_trains_adapters_towards_the_teacher_features(batch):
    teacher = fresh_teacher()
    gt = teacher(batch["bev"], batch["meas"], return_taps=True)["taps"]
    gt = {k: v.detach() for k, v in gt.items()}
    model = DriveAdapter(teacher, RAW, config()).train()
    opt = torch.optim.AdamW(model.trainable_parameters(), lr=3e-3)
    noisy = (batch["bev"].float() / 255 + 0.3 * torch.rand_like(batch["bev"].float())).clamp(0, 1)
    losses = []
    for _ in range(4):
        out = model(noisy, batch["meas"], batch["raw"], batch["route"])
        loss = masked_alignment_loss(out["taps"], gt, torch.zeros(2, dtype=torch.bool))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0]


@pytest.mark.parametrize("target,tap", [("cnn2", "cnn1"), ("cnn4", "cnn3"), ("cnn6", "cnn5"), ("latent", "latent")])
def test_feature_targets_regress_that_tap_and_run_the_teacher_from_there(batch, target, tap):
    teacher = fresh_teacher()
    model = DriveAdapter(teacher, RAW, config(target=target, adapters="none"))
    out = run(model, batch, bev=False)  # the student supplies everything up to the target tap
    assert list(out["taps"]) == [tap] and tuple(out["taps"][tap].shape[1:]) == SHAPES[tap]
    # downstream of the target, the frozen teacher's own layers
    x = out["taps"][tap]
    if tap == "latent":
        z = x
    else:
        for i in range(int(tap[-1]) + 1, 6):
            x = teacher.conv_blocks[i](x)
        z = teacher.latent(x, teacher.measurement_encoder(batch["meas"]))
    ref = teacher.heads(z, teacher.policy_layer(z))
    torch.testing.assert_close(out["alpha"], ref["alpha"])
    out["taps"][tap].sum().backward()
    assert model.target_head is not None and all(p.grad is None for p in teacher.parameters())


def test_targets_with_adapters_adapt_only_downstream(batch):
    model = DriveAdapter(fresh_teacher(), RAW, config(target="cnn4", adapters="all"))
    out = run(model, batch, bev=False)
    assert list(out["taps"]) == ["cnn3", "cnn4", "cnn5", "latent", "policy_head"]


def test_action_target_is_a_behaviour_cloning_head(batch):
    teacher = fresh_teacher()
    model = DriveAdapter(teacher, RAW, config(target="action", adapters="none"))
    out = run(model, batch, bev=False)
    assert out["taps"] == {} and out["alpha"].shape == (2, 2) and (out["beta"] > 0).all()
    action_kl_loss(out["alpha"], out["beta"], torch.full((2, 2), 3.0), torch.full((2, 2), 1.5),
                   torch.zeros(2, dtype=torch.bool)).backward()
    assert all(p.grad is None for p in teacher.parameters())
    assert model.target_head.alpha[0].weight.grad.abs().sum() > 0
    other = dict(batch, raw=torch.randn_like(batch["raw"]))
    assert not torch.allclose(run(model, other, bev=False)["alpha"], out["alpha"])


def test_raw_feature_required_when_used(batch):
    model = DriveAdapter(fresh_teacher(), RAW, config())
    with pytest.raises(ValueError, match="raw BEV feature"):
        model(batch["bev"], batch["meas"])


@pytest.mark.parametrize("target", ["bev", "action"])
def test_previous_action_input_off_makes_the_model_blind_to_the_last_action(batch, target):
    meas2 = batch["meas"].clone()
    meas2[:, :3] = torch.tensor([0.9, -0.7, 1.0])  # another previous throttle, steer, brake
    faster = batch["meas"].clone()
    faster[:, 4] += 5.0  # another ego speed
    outputs = {}
    for flag in (True, False):
        model = DriveAdapter(fresh_teacher(), RAW, config(target=target, previous_action_input=flag)).eval()
        with torch.no_grad():
            outputs[flag] = [model(batch["bev"], m, batch["raw"], batch["route"])["alpha"] for m in
                             (batch["meas"], meas2, faster)]
    same, prev_changed, speed_changed = outputs[False]
    torch.testing.assert_close(prev_changed, same, rtol=0, atol=0)
    assert not torch.allclose(speed_changed, same)  # the rest of the measurements is still read
    assert not torch.allclose(outputs[True][1], outputs[True][0])  # the default reads the previous action


@pytest.mark.parametrize("raw_bev_feature", [True, False])
def test_identity_init_starts_as_the_frozen_teacher_and_still_learns(batch, raw_bev_feature):
    teacher = fresh_teacher()
    ident = AdapterConfig(**{**SMALL.__dict__, "init": "identity"})
    model = DriveAdapter(teacher, RAW, DistillConfig(adapter=ident, raw_bev_feature=raw_bev_feature))
    ref = teacher(batch["bev"], batch["meas"], return_taps=True)
    for mode in ("train", "eval"):  # BatchNorm reads batch statistics in one, running ones in the other
        model.train(mode == "train")
        with torch.no_grad():
            out = run(model, batch)
        torch.testing.assert_close(out["alpha"], ref["alpha"], rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(out["beta"], ref["beta"], rtol=1e-5, atol=1e-6)
        for tap in ("cnn0", "cnn3", "cnn5", "latent", "policy_head"):
            torch.testing.assert_close(out["taps"][tap], ref["taps"][tap], rtol=1e-5, atol=1e-6)
    # torch's default initialisation does not start at the teacher
    default = DriveAdapter(fresh_teacher(), RAW, config(raw_bev_feature=raw_bev_feature)).eval()
    with torch.no_grad():
        assert not torch.allclose(run(default, batch)["alpha"], ref["alpha"], rtol=1e-3, atol=1e-4)
    # one step of the action loss moves the adapters off the identity (the zeroed parts get gradient)
    model.train()
    opt = torch.optim.SGD(model.trainable_parameters(), lr=0.1)
    loss = run(model, batch)["alpha"].sum() + run(model, batch)["beta"].sum()
    loss.backward()
    assert model.adapters["cnn2"].bn2.weight.grad.abs().sum() > 0
    assert model.adapters["latent"].fc2.weight.grad[:, 256:].abs().sum() > 0
    opt.step()
    with torch.no_grad():
        assert not torch.allclose(run(model.eval(), batch)["alpha"], ref["alpha"], rtol=1e-3, atol=1e-4)


def test_adapter_init_refuses_an_unknown_value():
    from distill.config import ConfigError
    with pytest.raises(ConfigError, match="adapter.init"):
        DistillConfig(adapter=AdapterConfig(init="zeros")).validate()


def test_set_identity_bypasses_exactly_the_named_trained_adapters(batch):
    """set_identity on adapters with trained-looking weights (torch's default init, BN statistics moved by a
    forward in train mode): all of them gives the teacher itself; one of them changes only what it adapts."""
    teacher = fresh_teacher()
    model = DriveAdapter(teacher, RAW, config())
    with torch.no_grad():
        run(model.train(), batch)  # running statistics off their initial values, as after training
        for p in model.adapters.parameters():
            p.add_(0.05 * torch.randn_like(p))
    model.eval()
    ref = teacher(batch["bev"], batch["meas"], return_taps=True)
    with torch.no_grad():
        before = run(model, batch)
        assert not torch.allclose(before["alpha"], ref["alpha"], rtol=1e-3, atol=1e-4)
        model.set_identity(["policy_head"])
        ph = run(model, batch)
        # the policy tap is now the teacher's policy layer on the (still adapted) latent
        torch.testing.assert_close(ph["features"]["policy_head"], teacher.policy_layer(before["features"]["latent"]))
        torch.testing.assert_close(ph["features"]["cnn5"], before["features"]["cnn5"])
        assert not torch.allclose(ph["alpha"], before["alpha"])
        model.set_identity(list(model.adapters))
        out = run(model, batch)
    torch.testing.assert_close(out["alpha"], ref["alpha"], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["beta"], ref["beta"], rtol=1e-5, atol=1e-6)
    for tap in ("cnn0", "cnn3", "cnn5", "latent", "policy_head"):
        torch.testing.assert_close(out["taps"][tap], ref["taps"][tap], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="no adapter after value"):
        model.set_identity(["value"])
