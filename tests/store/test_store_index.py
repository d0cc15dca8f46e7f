"""index.parquet / episodes.parquet: rebuilt from shards, trimming as a query, the --where filter."""
from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from datatools.store import (EpisodeOutcome, QueryError, filter_table, finalize_dataset, open_dataset, parse_where,
                             trim_mask, trimmed_index)
from datatools.store.synth import synthetic_outcome
from schemas import EPISODES_SCHEMA
from helpers.store import episodes, small_schema, write


@pytest.fixture(scope="module")
def trimmed_ds(tmp_path_factory):
    """Four 20-frame episodes: success, collision (on frame 15), timeout (still from frame 14), stuck (never moves)."""
    root = tmp_path_factory.mktemp("trim")
    schema = small_schema()
    eps = episodes(schema, 4, 20)
    eps = [ep[:20] for ep in eps]
    outs = [synthetic_outcome(eps[0], "success"),
            EpisodeOutcome("collision", 0.5, 20, collision_step=15),
            synthetic_outcome(eps[2], "timeout"),
            EpisodeOutcome("stuck", 0.0, 20, last_moving_step=-1)]
    for f in eps[3]:
        f["speed"] = np.float32(0.0)
    write(root, schema, eps, outcomes=outs, max_shard_frames=30)
    return root, eps


def test_tables_rebuild_from_shards(trimmed_ds):
    root, eps = trimmed_ds
    ds = open_dataset(root)
    assert ds.index.num_rows == 80 and ds.episodes.num_rows == 4
    assert ds.index["frame"].to_pylist()[:3] == [0, 1, 2] and ds.index["frames_to_end"][19].as_py() == 0
    assert ds.index["throttle"].to_numpy()[5] == pytest.approx(float(eps[0][5]["action.final"][0]))
    before = ds.index
    (root / "index.parquet").unlink()
    finalize_dataset(root)
    assert open_dataset(root).index.equals(before)


def test_trimming_is_a_filter(trimmed_ds):
    root, _ = trimmed_ds
    ds = open_dataset(root)
    keep = trim_mask(ds.index, ds.episodes, drop_before_collision=10, stuck_tail=5)
    per_ep = {e: int(keep[np.asarray(ds.index["episode_id"].to_pylist()) == e].sum())
              for e in ds.episodes["episode_id"].to_pylist()}
    ids = ds.episodes["episode_id"].to_pylist()
    assert per_ep[ids[0]] == 20  # success: whole
    assert per_ep[ids[1]] == 5  # collision at frame 15: frames 5..19 go
    assert per_ep[ids[2]] == 19  # timeout, still from frame 14: last moving frame 13, + 5 -> frames 0..18
    assert per_ep[ids[3]] == 5  # stuck, never moved: 0 + 5 frames of tail
    t = trimmed_index(root, drop_before_collision=2, stuck_tail=1)
    assert t.num_rows == 20 + 13 + 15 + 1
    assert t["global_row"].to_pylist() == np.flatnonzero(trim_mask(ds.index, ds.episodes, 2, 1)).tolist()
    assert len(list((root / "shards").iterdir())) == len(ds.shard_names) == 2 and len(open_dataset(root)) == 80


def test_where_filter_on_episodes(trimmed_ds):
    root, _ = trimmed_ds
    eps = open_dataset(root).episodes
    assert filter_table(eps, "outcome == 'collision' and route_completion > 0.4").num_rows == 1
    assert filter_table(eps, "outcome in ['stuck', 'timeout']").num_rows == 2
    assert filter_table(eps, "not (outcome == 'success') and num_frames >= 20").num_rows == 3
    assert filter_table(eps, "-1 < collision_step").num_rows == 1
    assert filter_table(eps, "outcome != 'success' or route_completion == 1.0").num_rows == 4
    assert filter_table(eps, None).num_rows == 4


@pytest.mark.parametrize("expr, msg", [
    ("__import__('os').system('true')", "not a comparison"),
    ("outcome == 'a'; 1", "not a valid expression"),
    ("color == 'red'", "unknown column 'color'"),
    ("outcome == seed.real", "expected a literal"),
    ("outcome in seed", "column in"),
    ("outcome is None", "not supported"),
    ("seed == 'abc'", "--where"),
])
def test_where_refuses_anything_but_comparisons(expr, msg):
    table = EPISODES_SCHEMA.empty_table()
    with pytest.raises(QueryError, match=msg):
        filter_table(table, expr)


def test_parse_where_builds_an_expression_without_eval():
    expr = parse_where("outcome == 'x' and seed > 3", ["outcome", "seed"])
    t = pa.table({"outcome": ["x", "x", "y"], "seed": [1, 5, 9]})
    assert t.filter(expr)["seed"].to_pylist() == [5]


def test_open_info_where_and_a_sample_neither_list_nor_open_other_shards(tmp_path, monkeypatch):
    """open_dataset trusts the tables while shards/ is unchanged since finalize (one stat): no listing, no
    shard opened; info takes the stored bytes from the manifest; a sample opens only its own shard. A shard
    committed behind the tables' back is still noticed."""
    from datatools.inspect import dataset_info
    from datatools.store import location, reader
    from datatools.store.index import storage_summary
    root = tmp_path / "ds"
    schema = small_schema()
    eps = episodes(schema, 3, 4)
    write(root, schema, eps, max_shard_frames=4)
    on_disk = sum(p.stat().st_size for p in (root / "shards").rglob("*") if p.is_file())
    speed_bytes = 0
    for shard in sorted((root / "shards").iterdir()):
        r = reader.open_shard(shard, schema)
        speed_bytes += r.field_nbytes()["speed"]
        r.close()
    opened = []
    real_open = reader.open_shard
    monkeypatch.setattr(location.DatasetLocation, "committed_shards",
                        lambda self: pytest.fail("open listed shards/"))
    monkeypatch.setattr(reader, "open_shard", lambda path, s: opened.append(path.name) or real_open(path, s))
    ds = open_dataset(root)
    assert ds.tables_checked == "stamp" and len(ds.shard_names) == 3 and opened == []
    info = dataset_info(ds)
    assert opened == [] and info.shards == 3 and info.frames == len(ds)
    assert info.stored_bytes == on_disk > 0
    assert {f["name"]: f["bytes"] for f in info.fields}["speed"] == speed_bytes > 0
    assert filter_table(ds.episodes, "outcome == 'success' and seed >= 0").num_rows == 3 and opened == []
    row = len(ds) - 1
    got = ds.read_fields(["speed"], [row])["speed"]
    assert opened == [ds.shard_names[-1]] and got[0] == eps[-1][-1]["speed"]
    monkeypatch.undo()
    # a shard committed after finalize (by a writer of this dataset that left the tables alone) changes
    # shards/ and is found by the listing (rebuilt in memory); a shard of another dataset would be refused
    write(root, schema, episodes(schema, 1, 4, seed=5), worker=1, finalize_on_close=False)
    with pytest.warns(UserWarning, match="out of date"):
        ds = open_dataset(root)
    assert ds.tables_checked == "rebuilt" and ds.episodes.num_rows == 4
    assert storage_summary(ds.loc, [])["field_bytes"] is None
