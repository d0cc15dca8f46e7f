"""Storage contracts: what a writer takes and what every shard records about its episodes."""
from __future__ import annotations

from dataclasses import dataclass, asdict, field
from typing import Callable, Protocol

import numpy as np

from schemas import FrameSchema
from schemas.frame import IMAGE_CODECS  # noqa: F401  (re-exported: the store's modules import it from here)


@dataclass
class EpisodeMeta:
    episode_id: str
    scenario: str
    seed: int
    policy: str = ""
    worker: int = 0
    start_unix_ns: int = 0  # collection wall clock at the episode's first step (0: not recorded)


@dataclass
class EpisodeOutcome:
    outcome: str  # schemas.OUTCOMES
    route_completion: float
    num_steps: int
    collision_step: int = -1
    last_moving_step: int = -1
    extras: dict = field(default_factory=dict)


@dataclass
class EpisodeRecord:
    """What a shard stores about each complete episode it holds (enough to rebuild episodes.parquet)."""

    meta: EpisodeMeta
    outcome: EpisodeOutcome
    start_row: int
    num_frames: int

    def to_dict(self) -> dict:
        return {"meta": asdict(self.meta), "outcome": asdict(self.outcome),
                "start_row": self.start_row, "num_frames": self.num_frames}

    @staticmethod
    def from_dict(d: dict) -> "EpisodeRecord":
        return EpisodeRecord(EpisodeMeta(**d["meta"]), EpisodeOutcome(**d["outcome"]), d["start_row"], d["num_frames"])


@dataclass
class ShardInfo:
    shard_id: str  # file/dir name under shards/, e.g. "w00-000003.zarr"
    format: str
    num_frames: int
    nbytes: int
    episodes: list[EpisodeRecord]


class ShardWriter(Protocol):
    """Writes whole episodes into one shard. Nothing is visible to readers before commit().

    Every format's writer is created as `Writer(shards_dir, shard_id, schema, **options)` (formats.FORMATS)
    and writes a temp shard `shards_dir/.tmp-<uuid>-<shard_id>` that commit() renames into place."""

    format: str
    shard_id: str

    def begin_episode(self, meta: EpisodeMeta) -> None: ...

    def write_frame(self, frame: dict) -> None:
        """One frame of the open episode; image fields also take an EncodedImage (stored as it is when its
        codec is the field's)."""
        ...

    def end_episode(self, outcome: EpisodeOutcome) -> EpisodeRecord: ...

    def abort_episode(self) -> None:
        """Drop the open episode's frames; the shard is as it was after the last end_episode."""
        ...

    @property
    def num_frames(self) -> int: ...

    @property
    def nbytes(self) -> int: ...

    @property
    def episodes(self) -> list[EpisodeRecord]:
        """The complete episodes written so far."""
        ...

    def commit(self) -> ShardInfo: ...

    def abort(self) -> None:
        """Discard the whole temp shard (safe to call twice)."""
        ...


class ShardReader(Protocol):
    """Reads one committed shard. Every format's reader returns the same values for the same frames.

    Opened by `formats.open_shard(path, schema)` (CorruptShardError for a bad shard); everything the dataset
    layer (reader, index, stats, transfer, validate) calls is declared here, so no caller asks a reader
    what it can do."""

    format: str
    path: str
    schema: FrameSchema
    episodes: list[EpisodeRecord]  # complete episodes in row order

    @property
    def num_frames(self) -> int: ...

    @property
    def block_rows(self) -> int:
        """Consecutive rows a batch should read together (ChunkBatchSampler groups by it)."""
        ...

    @property
    def stats(self) -> dict | None:
        """Per-field statistics stored with the shard (stats.ShardStats.to_dict()); None: not stored."""
        ...

    def field_nbytes(self) -> dict[str, int] | None:
        """Stored bytes per field; None when the format cannot tell them apart."""
        ...

    @property
    def identity(self) -> dict:
        """What the writer stamped into the shard to say whose it is (datatools.store.identity: the dataset's
        `dataset_id` and its frame schema's `schema_sha256`, as strings); {} for a shard written without one."""
        ...

    def chunk_tasks(self, names, rows) -> list[Callable[[], object]]:
        """Callables that fetch and decode what reading `rows` of `names` needs, for values.run_tasks to run
        concurrently across shards before read_fields; empty when there is nothing to fetch ahead."""
        ...

    def fill_tasks(self, names, rows, out: dict, out_pos: np.ndarray) -> list[Callable[[], object]] | None:
        """Callables that each read part of `rows` of `names` into out[name][out_pos] (the whole read, run
        concurrently across shards instead of chunk_tasks + read_fields); None: this format reads through
        chunk_tasks then read_fields."""
        ...

    def read_fields(self, names, rows=None, *, encoded: bool = False, out: dict | None = None,
                    out_pos: np.ndarray | None = None) -> dict:
        """{name: values for `rows`} (None: all; a slice or an int array), stacked on a leading axis; strings
        as list[str]; with `encoded`, image fields as list[EncodedImage] (the stored bytes).
        out/out_pos: fill preallocated outputs (values.alloc_output) at positions out_pos instead of new ones,
        so a read across shards copies each value once."""
        ...

    def read_field(self, name: str, rows=None, *, encoded: bool = False): ...

    def read_encoded(self, name: str, rows=None) -> list["EncodedImage"]: ...

    def read_frame(self, row: int, *, encoded: bool = False) -> dict: ...

    def iter_frames(self, *, encoded: bool = False, block: int | None = None): ...

    def verify(self) -> list[str]:
        """Checksum and structure problems, one line each; empty when the shard is whole."""
        ...

    def close(self) -> None: ...

    def __enter__(self) -> "ShardReader": ...

    def __exit__(self, *exc) -> None: ...


@dataclass(frozen=True)
class EncodedImage:
    """An image field's stored bytes (codec "jpeg" or "png"), passed through without decoding.

    Readers hand these out when asked for encoded values (`read_encoded`); writers that see one for a field
    of the same codec store the bytes as they are, so conversion and salvage never re-encode a JPEG.
    """

    data: bytes
    codec: str
