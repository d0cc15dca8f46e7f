"""featurize: taps recomputed from stored BEV + measurements match the collector's; every other field bit-exact."""
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from cli.main import app
from datatools.collect import CollectConfig, EpisodeRunner, plan_episodes
from datatools.store import DatasetWriter, open_dataset, validate_dataset
from distill.teacher import RoachNet, checkpoint_sha256, save_teacher
from distill.teacher.featurize import featurize
from distill.teacher.policy import TeacherPolicy
from schemas import FrameSchemaConfig, get_layout
from schemas.bev import BevLayout
from schemas.taps import ALL_TAPS

LAYOUT = get_layout("roach15")
F16_REL = 2.0 ** -10  # two float16 roundings of nearly equal float32 values differ by at most one f16 ulp


def _teacher(path, seed: int) -> str:
    torch.manual_seed(seed)
    return save_teacher(path, RoachNet(LAYOUT), LAYOUT, {"seed": seed})


def _collect(root, policy, taps, sha=None):
    """Two short real episodes, BEV-only frames, rule on, written by the real DatasetWriter."""
    cfg = CollectConfig(max_steps=16, store_every=4, sensors=False,
                        schema=FrameSchemaConfig(cameras=(), lidar_max_points=1, taps=taps))
    runner = EpisodeRunner(cfg, policy)
    with DatasetWriter(root, runner.schema, teacher_sha256=sha) as w:
        for plan in plan_episodes([("highway", 3), ("merge", 5)]):
            runner.run(plan, w)


@pytest.fixture(scope="module")
def teacher_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("featurize")
    a, b = tmp / "a.pt", tmp / "b.pt"
    sha_a, sha_b = _teacher(a, 0), _teacher(b, 1)
    root = tmp / "driven"
    _collect(root, TeacherPolicy(a), ALL_TAPS, sha_a)
    return tmp, root, (a, sha_a), (b, sha_b)


def _fields(root):
    ds = open_dataset(root)
    rows = np.arange(len(ds))
    order = np.lexsort((ds.index["frame"].to_numpy(), ds.index["episode_id"].to_numpy(zero_copy_only=False)))
    return ds, ds.read_fields(ds.schema.names, rows[order])


def test_same_teacher_gives_the_collected_taps_and_keeps_every_other_field(teacher_run):
    tmp, root, (a, sha_a), _ = teacher_run
    rep = featurize(root, a, tmp / "same", progress=False)
    assert rep.frames == 8 and rep.episodes == 2 and rep.teacher_sha256 == sha_a
    assert validate_dataset(tmp / "same").ok
    src, f_src = _fields(root)
    dst, f_dst = _fields(tmp / "same")
    assert dst.manifest.teacher_sha256 == sha_a and dst.manifest.teacher["featurized_from"].endswith("driven")
    assert dst.schema.names == src.schema.names
    for name in src.schema.names:
        if name.startswith("teacher."):
            continue
        a_, b_ = f_src[name], f_dst[name]
        assert (a_ == b_) if isinstance(a_, list) else np.array_equal(a_, b_), name
    for tap in ALL_TAPS:
        x, y = f_src[f"teacher.{tap}"], f_dst[f"teacher.{tap}"]
        assert x.any(), tap  # real activations, not an all-zero field
        np.testing.assert_allclose(y, x, rtol=F16_REL, atol=1e-4, err_msg=tap)
    for k in ("teacher.alpha", "teacher.beta", "teacher.value"):
        np.testing.assert_allclose(f_dst[k], f_src[k], rtol=1e-4, atol=1e-5, err_msg=k)


def test_another_teacher_records_its_sha_and_changes_the_taps(teacher_run):
    tmp, root, (_, sha_a), (b, sha_b) = teacher_run
    rep = featurize(root, b, None, progress=False)  # default: a new root beside ROOT
    new = open_dataset(rep.dst)
    assert rep.dst.endswith(f"driven-teacher-{sha_b[:12]}")
    assert new.manifest.teacher_sha256 == sha_b == checkpoint_sha256(b) != sha_a
    assert open_dataset(root).manifest.teacher_sha256 == sha_a  # the source is untouched
    _, f_src = _fields(root)
    _, f_new = _fields(rep.dst)
    assert not np.allclose(f_src["teacher.latent"], f_new["teacher.latent"], rtol=1e-2)
    np.testing.assert_array_equal(f_src["bev.masks"], f_new["bev.masks"])


def test_expert_data_without_taps_gains_them(tmp_path, teacher_run):
    from datatools.sim.expert import RuleBasedExpert

    _, _, (a, sha_a), _ = teacher_run
    _collect(tmp_path / "expert", RuleBasedExpert(), ())
    assert not any(n.startswith("teacher.cnn") for n in open_dataset(tmp_path / "expert").schema.names)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        featurize(tmp_path / "expert", a, tmp_path / "feat", progress=False, num_threads=1)
        assert torch.get_num_threads() == 2  # the caller's thread count comes back
    finally:
        torch.set_num_threads(before)
    ds = open_dataset(tmp_path / "feat")
    assert {f"teacher.{t}" for t in ALL_TAPS} <= set(ds.schema.names)
    got = ds.read_fields(["teacher.cnn5", "bev.masks", "measurements"], [0])
    ref = TeacherPolicy(a).act_batch(got["bev.masks"], got["measurements"])
    np.testing.assert_allclose(got["teacher.cnn5"], ref["taps"]["cnn5"], rtol=F16_REL, atol=1e-4)


def test_cli_refuses_a_teacher_of_another_layout_with_one_line(tmp_path, teacher_run):
    _, root, _, _ = teacher_run
    other = BevLayout.from_dict({**LAYOUT.to_dict(), "px_per_m": 4.0, "name": "roach15-4ppm"})
    save_teacher(tmp_path / "other.pt", RoachNet(other), other)
    res = CliRunner().invoke(app, ["featurize", str(root), "--teacher", str(tmp_path / "other.pt"),
                                   "--out", str(tmp_path / "x"), "--quiet"])
    assert res.exit_code != 0
    lines = [ln for ln in res.output.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "roach15-4ppm" in lines[0] and "px_per_m" in lines[0], res.output
    assert "Traceback" not in res.output and not (tmp_path / "x").exists()


def test_every_stored_tap_is_a_direct_roachnet_forward(teacher_run):
    """The collector's and featurize's stored taps against RoachNet(bev, measurements, return_taps=True) itself,
    not against TeacherPolicy (which both of them use): an H/W swap or a wrong tap there shows here."""
    from distill.teacher import load_teacher

    tmp, root, (a, _), _ = teacher_run
    same = tmp / "direct"
    featurize(root, a, same, progress=False)
    net = load_teacher(a).model.eval()
    for where in (root, same):
        _, f = _fields(where)
        with torch.no_grad():
            ref = net(torch.from_numpy(f["bev.masks"]), torch.from_numpy(f["measurements"].astype(np.float32)),
                      return_taps=True)
        assert set(ALL_TAPS) <= set(ref["taps"])
        for tap in ALL_TAPS:
            want = ref["taps"][tap].numpy()
            got = f[f"teacher.{tap}"]
            assert got.shape == want.shape, (where.name, tap)
            assert np.abs(want).max() > 0, tap
            np.testing.assert_allclose(got.astype(np.float32), want, rtol=F16_REL, atol=1e-4,
                                       err_msg=f"{where.name} {tap}")
        for k in ("alpha", "beta", "value"):
            np.testing.assert_allclose(f[f"teacher.{k}"], ref[k].numpy(), rtol=1e-4, atol=1e-5, err_msg=k)
