"""dataset.json (the manifest), episodes.parquet and index.parquet: each versioned.

A dataset root holds::

    dataset.json        manifest: schema version, full field list, configs, teacher sha256, counts
    episodes.parquet    one row per episode (derived: rebuildable from the shards)
    index.parquet       one row per frame (derived: rebuildable from the shards)
    shards/             <shard_id>.zarr directories or <shard_id>.mcap files; .tmp-* while being written
"""
from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field, asdict
from pathlib import Path

import pyarrow as pa

from .errors import DatasetNotFoundError, SchemaError, UnknownVersionError
from .frame import COMMANDS, RULE_IDS, FrameSchema, FRAME_SCHEMA_VERSION
from .manifest_model import check_manifest

# The dataset format version is the manifest's: 2 (Zarr core types + sharding, labelled tables, stats) for
# every new dataset; 1 for datasets written before, which stay readable and extendable as they are, and which
# `drivekit migrate` rewrites as version 2 (docs/format-v2.md).
MANIFEST_VERSION = 2
READABLE_MANIFEST_VERSIONS = (1, 2)
EPISODES_TABLE_VERSION = 2
INDEX_TABLE_VERSION = 2
READABLE_TABLE_VERSIONS = (1, 2)
SHARD_VERSION = 1  # MCAP shards (unchanged in format 2); Zarr shards carry their own (datatools/store/zarr)

MANIFEST_NAME = "dataset.json"
EPISODES_NAME = "episodes.parquet"
INDEX_NAME = "index.parquet"
SHARDS_DIR = "shards"
TMP_PREFIX = ".tmp-"

OUTCOMES = ("success", "collision", "off_road", "timeout", "stuck", "running")


@dataclass
class DatasetManifest:
    format: str  # "zarr" | "mcap"
    schema: dict  # FrameSchema.to_dict()
    teacher_sha256: str | None = None
    teacher: dict = field(default_factory=dict)  # provenance of the teacher checkpoint (path, config)
    sim: dict = field(default_factory=dict)  # simulator / scenario config
    collector: dict = field(default_factory=dict)  # collector version, store_every, policy name, ...
    counts: dict = field(default_factory=lambda: {"episodes": 0, "frames": 0, "shards": 0})
    stats: dict = field(default_factory=dict)  # per-field summary statistics (optional)
    fps: float = 2.0  # stored frame rate
    version: int = MANIFEST_VERSION
    description: str = ""
    dataset_id: str | None = None  # given when the manifest is created; every shard carries it (None: older)

    @property
    def frame_schema(self) -> FrameSchema:
        return FrameSchema.from_dict(self.schema)

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2, sort_keys=False)

    @staticmethod
    def from_dict(d: dict, source: str = "dataset.json") -> "DatasetManifest":
        if not isinstance(d, dict) or "version" not in d:
            raise SchemaError(f"{source}: not a drivekit manifest (no 'version' key)")
        if d["version"] not in READABLE_MANIFEST_VERSIONS:
            raise UnknownVersionError(f"{source}: manifest version {d['version']!r} is not known "
                                      f"(this drivekit reads versions {', '.join(map(str, READABLE_MANIFEST_VERSIONS))}); "
                                      "upgrade drivekit")
        schema = d.get("schema")
        sv = schema.get("version") if isinstance(schema, dict) else FRAME_SCHEMA_VERSION
        if sv != FRAME_SCHEMA_VERSION:
            raise UnknownVersionError(f"{source}: frame schema version {sv!r} is not known "
                                      f"(this drivekit reads version {FRAME_SCHEMA_VERSION}); upgrade drivekit")
        check_manifest(d, source)  # every member's type, in one place
        known = set(DatasetManifest.__dataclass_fields__)
        return DatasetManifest(**{k: v for k, v in d.items() if k in known})


def _umask() -> int:
    """The process umask, read without changing it where the OS tells (os.umask would set it for a moment,
    under every thread that creates a file meanwhile)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write a small file atomically: temp file in the same folder, fsync, rename."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=TMP_PREFIX + path.name + ".")
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600; the file gets the mode an open() would give
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def write_manifest(root: str | os.PathLike, m: DatasetManifest) -> None:
    atomic_write_bytes(Path(root) / MANIFEST_NAME, m.to_json().encode())


def read_manifest(root: str | os.PathLike) -> DatasetManifest:
    root = Path(root)
    if not root.exists():
        raise DatasetNotFoundError(f"no dataset at {root}: path does not exist")
    p = root / MANIFEST_NAME
    if not p.is_file():
        raise DatasetNotFoundError(f"no dataset at {root}: {MANIFEST_NAME} not found")
    try:
        d = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise SchemaError(f"{p}: not valid JSON ({e.msg if hasattr(e, 'msg') else e})") from None
    return DatasetManifest.from_dict(d, source=str(p))


# ---------------------------------------------------------------------------------------------- tables
COMMAND_LABELS = tuple(COMMANDS[i] for i in range(len(COMMANDS)))
RULE_LABELS = tuple(RULE_IDS[i] for i in range(len(RULE_IDS)))


def _label_type(index_type=pa.int8()) -> pa.DataType:
    return pa.dictionary(index_type, pa.string())


# version 2 tables, LeRobot-style: integer episode_index / frame_index, float `timestamp` seconds next to the
# exact `t_ns`, labelled categoricals as dictionary columns (their codes are the stored int8 codes), nulls
# where a value does not exist. Every version-1 column keeps its name (and, but for the categoricals, its type).
EPISODES_SCHEMA = pa.schema([
    ("episode_index", pa.int64()),  # row of this table: 0..n-1 in shard order
    ("episode_id", pa.string()),
    ("scenario", _label_type(pa.int32())),
    ("seed", pa.int64()),
    ("outcome", _label_type()),  # dictionary: OUTCOMES
    ("route_completion", pa.float32()),
    ("num_frames", pa.int64()),
    ("num_steps", pa.int64()),  # policy steps driven (frames are every store_every-th step)
    ("shard", pa.string()),
    ("shard_row", pa.int64()),  # first row of the episode in its shard
    ("policy", _label_type(pa.int32())),
    ("worker", pa.int32()),
    pa.field("collision_step", pa.int64(), metadata={b"null": b"no collision"}),
    pa.field("last_moving_step", pa.int64(), metadata={b"null": b"not recorded"}),
    pa.field("start_unix_ns", pa.int64(), metadata={b"unit": b"ns since 1970 (collection wall clock)", b"null": b"not recorded"}),
], metadata={b"drivekit.table": b"episodes", b"drivekit.version": str(EPISODES_TABLE_VERSION).encode()})

INDEX_SCHEMA = pa.schema([
    ("episode_id", pa.string()),
    ("episode_index", pa.int64()),  # episodes.parquet episode_index
    ("frame_index", pa.int64()),  # frame number within the episode (also as `frame`, its v1 name)
    pa.field("timestamp", pa.float64(), metadata={b"unit": b"s", b"description": b"time since episode start"}),
    pa.field("t_ns", pa.int64(), metadata={b"unit": b"ns", b"description": b"time since episode start"}),
    ("step", pa.int64()),
    ("frame", pa.int64()),
    ("shard", pa.string()),
    ("row", pa.int64()),  # row within the shard
    pa.field("speed", pa.float32(), metadata={b"unit": b"m/s"}),
    ("command", _label_type()),  # dictionary: COMMAND_LABELS, codes as stored
    ("throttle", pa.float32()),
    ("steer", pa.float32()),
    ("brake", pa.float32()),
    ("teacher_throttle", pa.float32()),
    ("teacher_steer", pa.float32()),
    ("teacher_brake", pa.float32()),
    ("rule_override", pa.bool_()),
    ("rule_id", _label_type()),  # dictionary: RULE_LABELS
    ("collision", pa.bool_()),
    ("outcome", _label_type()),  # the episode's outcome, repeated for filtering
    ("frames_to_end", pa.int64()),  # frames left until the episode's last frame
], metadata={b"drivekit.table": b"index", b"drivekit.version": str(INDEX_TABLE_VERSION).encode()})

LABELS = {"outcome": OUTCOMES, "command": COMMAND_LABELS, "rule_id": RULE_LABELS}


def check_table_version(table: pa.Table, kind: str, source: str) -> None:
    md = table.schema.metadata or {}
    expected = {"episodes": EPISODES_TABLE_VERSION, "index": INDEX_TABLE_VERSION}[kind]
    got_kind = md.get(b"drivekit.table", b"").decode()
    if got_kind != kind:
        raise SchemaError(f"{source}: not a drivekit {kind} table")
    v = md.get(b"drivekit.version", b"").decode()
    if v not in {str(x) for x in READABLE_TABLE_VERSIONS} or int(v) > expected:
        raise UnknownVersionError(f"{source}: {kind} table version {v!r} is not known "
                                  f"(this drivekit reads version {expected}); run `drivekit index ROOT --rebuild`")
