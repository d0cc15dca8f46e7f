"""datatools.store.stats: the per-field accumulators against a plain float64 pass over the same frames."""
import numpy as np
import pytest

from datatools.store.stats import ShardStats
from schemas import FrameSchema
from schemas.synthetic import synthetic_episode


def _reference(values: list[np.ndarray], layout: str, num_points=None):
    """(count, sum, sumsq, min, max, nonzero) per channel, the obvious way: (samples, channels) in float64."""
    cols = []
    for i, a in enumerate(values):
        if layout == "scalar":
            cols.append(a.reshape(1, 1))
        elif layout == "column":
            cols.append(a[: int(num_points[i])])
        elif layout == "channel_first":
            cols.append(a.reshape(a.shape[0], -1).T)
        elif layout == "element":
            cols.append(a.reshape(1, -1))
        else:
            cols.append(a.reshape(-1, a.shape[-1]))
    x = np.concatenate(cols).astype(np.float64)
    return (np.full(x.shape[1], x.shape[0]), x.sum(0), (x * x).sum(0), x.min(0), x.max(0),
            np.count_nonzero(x, axis=0))


@pytest.mark.parametrize("binary_masks", [False, True])
def test_every_layouts_moments_match_a_float64_pass(binary_masks):
    schema = FrameSchema()
    frames = synthetic_episode(schema, "e", 6, seed=3)
    if binary_masks:  # the 0/1 fast path (sum of squares = sum = nonzero count)
        for f in frames:
            f["bev.masks"] = (f["bev.masks"] > 0).astype(np.uint8)
    st = ShardStats(schema)
    for f in frames:
        st.add_frame(f)
    got = st.to_dict()
    checked = set()
    for name, acc in st.acc.items():
        vals = [np.asarray(f[name]) for f in frames if f.get(name) is not None]
        if not vals or acc.count is None:
            continue
        n, s, ss, lo, hi, nz = _reference(vals, acc.layout, [f.get("lidar.num_points") for f in frames])
        d = got[name]
        assert d["count"] == n.tolist(), name
        exact = vals[0].dtype in (np.uint8, np.bool_)  # integer sums: exact, whatever the order
        close = (lambda a, b: np.array_equal(a, b)) if exact else (lambda a, b: np.allclose(a, b, rtol=1e-12, atol=0))
        assert close(np.asarray(d["sum"]), s) and close(np.asarray(d["sumsq"]), ss), name
        assert np.array_equal(d["min"], lo) and np.array_equal(d["max"], hi), name
        if acc.occupancy:
            assert d["nonzero"] == nz.tolist(), name
        checked.add(acc.layout)
    assert checked == {"scalar", "column", "channel_first", "element", "channel", "last_axis"} - (
        {"last_axis"} if not any(a.layout == "last_axis" for a in st.acc.values()) else set())
