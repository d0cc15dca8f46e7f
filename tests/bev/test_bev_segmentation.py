import numpy as np
import pytest
import torch

from schemas import get_layout
from schemas.errors import DrivekitError
from datatools.bev.rasterize import BevRasterizer
from datatools.bev.segmentation import from_segmentation, to_segmentation
from datatools.bev.synthetic_scene import make_actors, make_scene, straight_road

LAYOUT = get_layout("roach15")


def scene_masks() -> np.ndarray:
    rows = [(i, 0, 4.0 * i - 10, -4.0 * (i % 3), 0.05 * i, 4.5, 1.8, 1.5, 0, 0) for i in range(8)]
    m = BevRasterizer().rasterize(make_scene(straight_road(), (0.0, -2.0, 0.1), make_actors(rows)))
    # traffic-light values the simulator cannot produce, so the tl split is exercised too
    m[11, 10:20, 10:20] = 80
    m[12, 30:40, 10:20] = 170
    m[14, 50:60, 10:20] = 255
    return m


def test_split_classes_and_exact_round_trip():
    m = scene_masks()
    seg = to_segmentation(m, LAYOUT)
    names = [c.name for c in LAYOUT.seg_classes()]
    assert seg.shape == (23, 192, 192) and seg.dtype == bool
    assert seg[names.index("lane.solid")].any() and seg[names.index("lane.broken")].any()
    assert not (seg[names.index("lane.solid")] & seg[names.index("lane.broken")]).any()
    assert seg[names.index("tl.t-16.green")].sum() == 100 and seg[names.index("tl.t-11.yellow")].sum() == 100
    back = from_segmentation(seg, m[LAYOUT.route_channel], LAYOUT)
    assert back.dtype == np.uint8 and np.array_equal(back, m)


def test_batched_torch_matches_numpy_and_round_trips():
    m = np.stack([scene_masks(), scene_masks()[:, ::-1].copy()])
    seg_np = to_segmentation(m, LAYOUT)
    seg_t = to_segmentation(torch.from_numpy(m), LAYOUT)
    assert seg_t.dtype == torch.bool and np.array_equal(seg_t.numpy(), seg_np)
    back = from_segmentation(seg_t, torch.from_numpy(m[:, 1]), LAYOUT)
    assert back.dtype == torch.uint8 and np.array_equal(back.numpy(), m)


def test_probabilities_hard_threshold_and_most_probable_value():
    m = scene_masks()
    seg = to_segmentation(m, LAYOUT).astype(np.float32)
    rng = np.random.default_rng(0)
    probs = np.clip(seg * 0.7 + rng.uniform(0, 0.3, seg.shape).astype(np.float32), 0, 1)  # on >= 0.7, off < 0.3
    route = m[1].astype(np.float32) / 255
    assert np.array_equal(from_segmentation(probs, route, LAYOUT), m)
    assert np.array_equal(from_segmentation(torch.from_numpy(probs), torch.from_numpy(route), LAYOUT).numpy(), m)
    # two lane classes both above 0.5: the more probable one wins
    names = [c.name for c in LAYOUT.seg_classes()]
    p = np.zeros((23, 2, 2), np.float32)
    p[names.index("lane.broken"), 0, 0], p[names.index("lane.solid"), 0, 0] = 0.9, 0.6
    p[names.index("lane.broken"), 0, 1], p[names.index("lane.solid"), 0, 1] = 0.6, 0.8
    p[names.index("lane.broken"), 1, 0] = 0.49
    out = from_segmentation(p, np.zeros((2, 2), np.float32), LAYOUT)
    assert out[2, 0, 0] == 120 and out[2, 0, 1] == 255 and out[2, 1, 0] == 0


def test_soft_merge_is_expected_value_and_differentiable():
    m = scene_masks()
    seg = to_segmentation(m, LAYOUT)
    soft = from_segmentation(seg.astype(np.float32), m[1], LAYOUT, mode="soft")
    assert soft.dtype == np.float32 and np.array_equal(soft.astype(np.uint8), m)  # one-hot: same as hard
    logits = torch.zeros((1, 23, 8, 8), requires_grad=True)
    out = from_segmentation(torch.sigmoid(logits), torch.zeros((1, 8, 8)), LAYOUT, mode="soft")
    names = [c.name for c in LAYOUT.seg_classes()]
    assert torch.allclose(out[0, 2], torch.full((8, 8), 0.5 * 120 + 0.5 * 255))  # p = 0.5 each lane class
    (out / 255).sum().backward()
    assert logits.grad is not None and float(logits.grad[0, names.index("lane.solid")].abs().sum()) > 0


def test_wrong_shapes_are_clear_errors():
    with pytest.raises(DrivekitError, match="15"):
        to_segmentation(np.zeros((14, 192, 192), np.uint8), LAYOUT)
    with pytest.raises(DrivekitError, match="23 classes"):
        from_segmentation(np.zeros((22, 8, 8), bool), np.zeros((8, 8), np.uint8), LAYOUT)
    with pytest.raises(DrivekitError, match="route_mask"):
        from_segmentation(np.zeros((23, 8, 8), bool), np.zeros((7, 8), np.uint8), LAYOUT)
    with pytest.raises(DrivekitError, match="merge mode"):
        from_segmentation(np.zeros((23, 8, 8), bool), np.zeros((8, 8), np.uint8), LAYOUT, mode="mean")
