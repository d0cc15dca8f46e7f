"""index.parquet (one row per frame) and episodes.parquet (one row per episode): derived from the shards.

Episode trimming (reference tools delete files for it) is a query on these tables here:
`trim_mask` drops the last frames before a collision and the stuck tail of blocked / timed-out episodes,
and `filter_table` applies a small `--where` expression (parsed with `ast`, never evaluated).
"""
from __future__ import annotations

import ast
import os

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from schemas import (EPISODES_NAME, EPISODES_SCHEMA, INDEX_NAME, INDEX_SCHEMA, LABELS, SHARDS_DIR, SchemaError,
                     check_table_version)

from .base import ShardReader


class QueryError(SchemaError):
    """A --where expression that is not valid or names an unknown column."""


# ------------------------------------------------------------------------------------------ building
def _field_or(reader: ShardReader, schema, name: str, n: int, default, dtype) -> np.ndarray:
    if name in schema:
        return np.asarray(reader.read_field(name), dtype=dtype)
    return np.full(n, default, dtype=dtype)


def _or_null(step, none_below: int = 0) -> int | None:
    """A number, None where the record holds a stand-in for "none" (v1: -1 for steps, 0 for start_unix_ns)."""
    return None if step is None or int(step) < none_below else int(step)


def shard_tables(shard_id: str, reader: ShardReader, schema) -> tuple[dict, dict]:
    """Columns of the episodes and index tables for one shard (only small per-frame fields are read)."""
    n = reader.num_frames
    eps = reader.episodes
    step = _field_or(reader, schema, "step", n, 0, np.int64)
    t_ns = _field_or(reader, schema, "t_ns", n, 0, np.int64)
    final = _field_or(reader, schema, "action.final", n, 0, np.float32).reshape(n, -1) if n else np.zeros((0, 3))
    teacher = _field_or(reader, schema, "action.teacher", n, 0, np.float32).reshape(n, -1) if n else np.zeros((0, 3))
    frame = np.zeros(n, np.int64)
    to_end = np.zeros(n, np.int64)
    ep_ids = np.empty(n, dtype=object)
    outcome = np.empty(n, dtype=object)
    for rec in eps:
        s = slice(rec.start_row, rec.start_row + rec.num_frames)
        frame[s] = np.arange(rec.num_frames)
        to_end[s] = np.arange(rec.num_frames)[::-1]
        ep_ids[s] = rec.meta.episode_id
        outcome[s] = rec.outcome.outcome
    index = {
        "episode_id": ep_ids.tolist(), "frame_index": frame, "timestamp": t_ns / 1e9, "t_ns": t_ns, "step": step,
        "frame": frame,
        "shard": [shard_id] * n, "row": np.arange(n, dtype=np.int64),
        "speed": _field_or(reader, schema, "speed", n, 0, np.float32),
        "command": _field_or(reader, schema, "command", n, 0, np.int8),
        "throttle": final[:, 0], "steer": final[:, 1], "brake": final[:, 2],
        "teacher_throttle": teacher[:, 0], "teacher_steer": teacher[:, 1], "teacher_brake": teacher[:, 2],
        "rule_override": _field_or(reader, schema, "rule_override", n, False, np.bool_),
        "rule_id": _field_or(reader, schema, "rule_id", n, 0, np.int8),
        "collision": _field_or(reader, schema, "event.collision", n, False, np.bool_),
        "outcome": outcome.tolist(), "frames_to_end": to_end,
    }
    episodes = {
        "episode_id": [r.meta.episode_id for r in eps], "scenario": [r.meta.scenario for r in eps],
        "seed": [int(r.meta.seed) for r in eps], "outcome": [r.outcome.outcome for r in eps],
        "route_completion": [float(r.outcome.route_completion) for r in eps],
        "num_frames": [r.num_frames for r in eps], "num_steps": [int(r.outcome.num_steps) for r in eps],
        "shard": [shard_id] * len(eps), "shard_row": [r.start_row for r in eps],
        "policy": [r.meta.policy for r in eps], "worker": [int(r.meta.worker) for r in eps],
        "collision_step": [_or_null(r.outcome.collision_step) for r in eps],
        "last_moving_step": [_or_null(r.outcome.last_moving_step) for r in eps],
        "start_unix_ns": [_or_null(r.meta.start_unix_ns, none_below=1) for r in eps],
    }
    return episodes, index


def _labelled(values, labels, index_type=pa.int8()) -> pa.DictionaryArray:
    """A dictionary column whose codes are the stored codes (or positions in `labels` for strings)."""
    if labels is None:  # open set of labels (scenario, policy): first-seen order
        arr = pa.array(values, pa.string()).dictionary_encode()
        return pa.DictionaryArray.from_arrays(arr.indices.cast(index_type), arr.dictionary)
    values = np.asarray(values)
    if values.dtype.kind in "iub":
        codes = values.astype(np.int64)
    else:
        pos = {label: i for i, label in enumerate(labels)}
        codes = np.array([pos.get(v, -1) for v in values], np.int64)
    bad = (codes < 0) | (codes >= len(labels))
    return pa.DictionaryArray.from_arrays(pa.array(np.where(bad, 0, codes).astype(np.int8), mask=bad)
                                          .cast(index_type), pa.array(list(labels), pa.string()))


def _concat(parts: list[dict], schema: pa.Schema) -> pa.Table:
    """One table from per-shard columns: plain columns first, then the labelled ones and the global indices."""
    if not parts:
        return schema.empty_table()
    cols: dict[str, list] = {}
    for p in parts:
        for k, v in p.items():
            cols.setdefault(k, []).append(v)
    out = {}
    for f in schema:
        if f.name not in cols:
            continue
        vals = [x for chunk in cols[f.name] for x in (chunk.tolist() if isinstance(chunk, np.ndarray) else chunk)]
        if pa.types.is_dictionary(f.type):
            out[f.name] = _labelled(vals, LABELS.get(f.name), f.type.index_type)
        else:
            out[f.name] = pa.array(vals, type=f.type)
    n = len(next(iter(out.values())))
    if "episode_index" in schema.names and "episode_index" not in out:
        out["episode_index"] = pa.array(np.arange(n, dtype=np.int64))
    return pa.table({f.name: out[f.name] for f in schema if f.name in out}, schema=schema)


def build_tables(shards: list[tuple[str, ShardReader]], schema) -> tuple[pa.Table, pa.Table]:
    """(episodes, index) for shards in the given order (callers sort them by name)."""
    ep_parts, idx_parts = [], []
    for shard_id, reader in shards:
        e, i = shard_tables(shard_id, reader, schema)
        ep_parts.append(e)
        idx_parts.append(i)
    episodes = _concat(ep_parts, EPISODES_SCHEMA)
    if idx_parts:  # episode_index of every frame, from the episodes table just built
        pos = {e: k for k, e in enumerate(episodes["episode_id"].to_pylist())}
        for part in idx_parts:
            part["episode_index"] = np.array([pos[e] for e in part["episode_id"]], np.int64)
    return episodes, _concat(idx_parts, INDEX_SCHEMA)


def read_tables(loc) -> tuple[pa.Table | None, pa.Table | None]:
    """(episodes, index) as stored, None where a table is missing; refuses unknown table versions."""
    out = []
    for name, kind in ((EPISODES_NAME, "episodes"), (INDEX_NAME, "index")):
        t = loc.read_table(name)
        if t is not None:
            check_table_version(t, kind, f"{loc.url}/{name}")
        out.append(t)
    return out[0], out[1]


# ------------------------------------------------------------------------------------------ freshness
def shards_stamp(loc) -> int | None:
    """The modification time (ns) of a local root's shards/ folder: it changes whenever a shard is added,
    removed or renamed there (committing one renames it in), never when nothing there moved. None for a
    remote root (object stores have no folder times) or when there is no shards/ folder."""
    if not loc.is_local:
        return None
    try:
        return os.stat(loc.local_root / SHARDS_DIR).st_mtime_ns
    except OSError:
        return None


def storage_summary(loc, readers: list[tuple[str, ShardReader]]) -> dict:
    """Bytes the shards take on disk and per field (None where a shard cannot say), for `drivekit info`."""
    stored, per_field, known = 0, {}, True
    for name, r in readers:
        path = loc.shard_path(name)
        files = path.rglob("*") if path.is_dir() else [path]
        stored += sum(p.stat().st_size for p in files if p.is_file())
        sizes = r.field_nbytes()
        if sizes is None:
            known = False
            continue
        for k, v in sizes.items():
            per_field[k] = per_field.get(k, 0) + int(v)
    return {"stored_bytes": stored, "field_bytes": per_field if known and readers else None}


# ------------------------------------------------------------------------------------------ trimming
def trim_mask(index: pa.Table, episodes: pa.Table, drop_before_collision: int = 10, stuck_tail: int = 5,
              moving_speed: float = 0.1) -> np.ndarray:
    """Rows of `index` kept after trimming (docs/reference.md#episode-trimming): for a collision, drop the
    collision frame, what follows, and the `drop_before_collision` frames before it; for a stuck or timed-out
    episode keep frames up to the last moving frame + `stuck_tail`. Other episodes are kept whole."""
    keep = np.ones(index.num_rows, dtype=bool)
    if index.num_rows == 0:
        return keep
    ep_of_row = index["episode_id"].to_numpy(zero_copy_only=False)
    frame = index["frame"].to_numpy()
    step = index["step"].to_numpy()
    speed = index["speed"].to_numpy()
    collided = index["collision"].to_numpy(zero_copy_only=False)
    order = np.argsort(ep_of_row, kind="stable")
    bounds = np.flatnonzero(np.r_[True, ep_of_row[order][1:] != ep_of_row[order][:-1], True])
    info = {e: (o, cs, lm) for e, o, cs, lm in zip(episodes["episode_id"].to_pylist(), episodes["outcome"].to_pylist(),
                                                   episodes["collision_step"].to_pylist(),
                                                   episodes["last_moving_step"].to_pylist())}
    for a, b in zip(bounds[:-1], bounds[1:]):
        rows = order[a:b]
        rows = rows[np.argsort(frame[rows])]
        outcome, coll_step, last_moving = info.get(ep_of_row[rows[0]], ("success", -1, -1))
        coll_step = -1 if coll_step is None else coll_step  # v2 tables: null for none, v1: -1
        last_moving = -1 if last_moving is None else last_moving
        if outcome == "collision":
            if coll_step >= 0 and (step[rows] >= coll_step).any():
                cf = int(np.argmax(step[rows] >= coll_step))
            elif collided[rows].any():
                cf = int(np.argmax(collided[rows]))
            else:
                cf = len(rows) - 1
            keep[rows[max(cf - drop_before_collision, 0):]] = False
        elif outcome in ("stuck", "timeout"):
            if last_moving >= 0:
                moved = np.flatnonzero(step[rows] <= last_moving)
            else:
                moved = np.flatnonzero(speed[rows] > moving_speed)
            last = int(moved[-1]) if moved.size else -1
            keep[rows[last + stuck_tail + 1:]] = False
    return keep


# ------------------------------------------------------------------------------------------ --where
_CMP = {ast.Eq: pc.equal, ast.NotEq: pc.not_equal, ast.Lt: pc.less, ast.LtE: pc.less_equal,
        ast.Gt: pc.greater, ast.GtE: pc.greater_equal}


MAX_WHERE_CHARS = 10_000
MAX_WHERE_DEPTH = 64


def _short(expr: str, limit: int = 80) -> str:
    return repr(expr if len(expr) <= limit else expr[:limit - 3] + "...")


def _depth(tree: ast.AST) -> int:
    """Nesting depth of a syntax tree, without recursion."""
    deepest, todo = 0, [(tree, 1)]
    while todo:
        node, d = todo.pop()
        deepest = max(deepest, d)
        todo += [(c, d + 1) for c in ast.iter_child_nodes(node)]
    return deepest


def parse_where(expr: str, columns: list[str]) -> pc.Expression:
    """A pyarrow expression from a small Python-like filter: comparisons (== != < <= > >=, in, not in)
    of columns with literals, joined by and / or / not. Nothing is evaluated: the syntax tree is walked
    and anything else is refused."""
    if len(expr) > MAX_WHERE_CHARS:
        raise QueryError(f"--where: the filter is {len(expr)} characters long; at most {MAX_WHERE_CHARS} are read")
    try:
        tree = ast.parse(expr.strip(), mode="eval")
    except SyntaxError as e:
        raise QueryError(f"--where {_short(expr)}: not a valid expression ({e.msg})") from None
    except (RecursionError, MemoryError):
        raise QueryError(f"--where {_short(expr)}: nested too deeply") from None
    depth = _depth(tree)
    if depth > MAX_WHERE_DEPTH:
        raise QueryError(f"--where {_short(expr)}: nested {depth} levels deep; at most {MAX_WHERE_DEPTH}")

    def literal(node):
        value = None
        if isinstance(node, ast.Constant) and isinstance(node.value, (str, int, float, bool)):
            value = node.value
        elif isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub) \
                and isinstance(node.operand, ast.Constant) and isinstance(node.operand.value, (int, float)):
            value = -node.operand.value
        if value is not None:
            if isinstance(value, int) and not isinstance(value, bool) and not -2 ** 63 <= value < 2 ** 63:
                raise QueryError(f"--where {_short(expr)}: {value} does not fit a 64-bit integer column")
            return value
        raise QueryError(f"--where {expr!r}: expected a literal, got {ast.unparse(node)!r}")

    def column(node):
        if isinstance(node, ast.Name):
            if node.id not in columns:
                raise QueryError(f"--where {expr!r}: unknown column {node.id!r}; columns: {', '.join(columns)}")
            return pc.field(node.id)
        return None

    def operand(node):
        c = column(node)
        return c if c is not None else pc.scalar(literal(node))

    def walk(node):
        if isinstance(node, ast.BoolOp):
            parts = [walk(v) for v in node.values]
            out = parts[0]
            for p in parts[1:]:
                out = (out & p) if isinstance(node.op, ast.And) else (out | p)
            return out
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.Not):
            return ~walk(node.operand)
        if isinstance(node, ast.Compare):
            out, left = None, node.left
            for op, right in zip(node.ops, node.comparators):
                if isinstance(op, (ast.In, ast.NotIn)):
                    col = column(left)
                    if col is None or not isinstance(right, (ast.List, ast.Tuple, ast.Set)):
                        raise QueryError(f"--where {expr!r}: use `column in [literal, ...]`")
                    term = col.isin([literal(e) for e in right.elts])
                    term = ~term if isinstance(op, ast.NotIn) else term
                elif type(op) in _CMP:
                    term = _CMP[type(op)](operand(left), operand(right))
                else:
                    raise QueryError(f"--where {expr!r}: operator {type(op).__name__} is not supported")
                out = term if out is None else out & term
                left = right
            return out
        if isinstance(node, ast.Name):  # a bare boolean column
            return column(node)
        raise QueryError(f"--where {expr!r}: {ast.unparse(node)!r} is not a comparison")

    return walk(tree.body)


def filter_table(table: pa.Table, where: str | None) -> pa.Table:
    if not where:
        return table
    try:
        return table.filter(parse_where(where, table.column_names))
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError, pa.ArrowTypeError) as e:
        raise QueryError(f"--where {where!r}: {str(e).splitlines()[0]}") from None
