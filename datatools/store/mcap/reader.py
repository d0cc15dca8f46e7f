"""MCAP shards: the reader, through the file's summary (the file layout is in this package's docstring)."""
from __future__ import annotations

import json
import os
import struct
import zlib
from collections import OrderedDict
from pathlib import Path

import numpy as np
import zstandard
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Chunk, DataEnd
from mcap.stream_reader import CRCValidationError, StreamReader
from mcap.writer import MCAP0_MAGIC

from schemas.errors import CorruptShardError, DatasetNotFoundError, DrivekitError, SchemaError, UnknownVersionError
from schemas.frame import FrameSchema
from schemas.manifest import SHARD_VERSION
from ..base import IMAGE_CODECS, EncodedImage, EpisodeRecord
from ..identity import identity_fields
from ..values import BLOCK_ROWS, place_values
from .channels import FRAME_TOPIC, ChannelPlan, ImageTopic
from .scan import (EPISODE_META, EPISODES_META, RECORDS_ATTACHMENT, SHARD_META, chunk_bytes, iter_chunk_messages,
                   message_at, parse_chunk)

FOOTER_TAIL = 8 + 4  # magic + summary CRC: the bytes after what the summary CRC covers


class RowIndexError(DrivekitError, IndexError):
    """A row outside the shard was asked for."""


def _rows_array(rows, n: int) -> np.ndarray:
    """Row numbers as an int64 array; an int gives one row (with its leading axis, as every format does)."""
    if rows is None:
        return np.arange(n)
    if isinstance(rows, slice):
        return np.arange(n)[rows]
    idx = np.asarray(rows)
    if idx.dtype == bool:
        if idx.shape != (n,):
            raise RowIndexError(f"boolean row mask of shape {idx.shape} for a shard of {n} frames")
        return np.flatnonzero(idx)
    if idx.size and idx.dtype.kind not in "iu":
        raise RowIndexError(f"rows must be integers, got dtype {idx.dtype}")
    idx = idx.astype(np.int64).ravel()
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        raise RowIndexError(f"row {int(idx[(idx < 0) | (idx >= n)][0])} is outside the shard's {n} frames")
    return idx


class McapShardReader:
    """Reads a committed MCAP shard through its summary: chunks are read once per call and only the asked
    channel's messages are decoded. Values match what was written (bit-exact, or within the field's
    lossy_tol). Rows of an optional field that a frame did not hold read back as zeros."""

    format = "mcap"

    def __init__(self, path, schema: FrameSchema | None = None, *, validate_crcs: bool = True, cache_chunks: int = 4):
        self.path = str(path)
        self.name = Path(path).name
        self.validate_crcs = validate_crcs
        self._cache: OrderedDict[int, bytes] = OrderedDict()
        self._cache_size = max(1, cache_chunks)
        self._records_cache: list[dict] | None = None
        try:
            self._file = open(path, "rb")
        except FileNotFoundError:
            raise DatasetNotFoundError(f"no MCAP shard at {path}") from None
        try:
            self._load(schema)
        except DrivekitError:
            self._file.close()
            raise
        except (McapError, ValueError, KeyError, TypeError, struct.error, OSError, UnicodeDecodeError) as e:
            self._file.close()
            raise CorruptShardError(f"{self.name}: truncated or garbled MCAP shard ({type(e).__name__}: {e}); "
                                    "repair salvages its complete episodes") from None

    # ------------------------------------------------------------------ loading the summary
    def _load(self, schema: FrameSchema | None) -> None:
        self._size = os.fstat(self._file.fileno()).st_size
        if self._size < 2 * len(MCAP0_MAGIC) or self._file.read(len(MCAP0_MAGIC)) != MCAP0_MAGIC:
            raise CorruptShardError(f"{self.name}: not an MCAP file (bad magic bytes)")
        self._file.seek(self._size - len(MCAP0_MAGIC))
        if self._file.read(len(MCAP0_MAGIC)) != MCAP0_MAGIC:
            raise CorruptShardError(f"{self.name}: MCAP file has no footer (truncated, or its writer never "
                                    "committed it); repair salvages its complete episodes")
        self._file.seek(0)
        reader = make_reader(self._file)
        summary = reader.get_summary()
        if summary is None:
            raise CorruptShardError(f"{self.name}: MCAP file has no summary section (not written by drivekit?)")
        self._check_summary_crc()
        metas: dict[str, list[dict]] = {}
        for m in reader.iter_metadata():
            metas.setdefault(m.name, []).append(m.metadata)
        if SHARD_META not in metas or EPISODES_META not in metas:
            raise CorruptShardError(f"{self.name}: no {SHARD_META}/{EPISODES_META} metadata (not a drivekit shard)")
        shard = metas[SHARD_META][0]
        self.shard_meta = shard
        if shard.get("shard_version") != str(SHARD_VERSION):
            raise UnknownVersionError(f"{self.name}: shard version {shard.get('shard_version')!r} is not known "
                                      f"(this drivekit reads {SHARD_VERSION})")
        stored = FrameSchema.from_dict(json.loads(shard["frame_schema"]))
        if schema is not None and schema.to_dict() != stored.to_dict():
            raise SchemaError(f"{self.name} was written with a different frame schema than the one given")
        self.schema = stored
        self.plan = ChannelPlan(stored)
        self.episodes = [EpisodeRecord.from_dict(d) for d in json.loads(metas[EPISODES_META][-1]["episodes"])]
        self._episode_records = [json.loads(m["record"]) for m in metas.get(EPISODE_META, [])]
        self._num_frames = sum(e.num_frames for e in self.episodes)

        self._topic_of_channel = {cid: ch.topic for cid, ch in summary.channels.items()}
        self._channel_of_topic = {t: cid for cid, t in self._topic_of_channel.items()}
        # view-only channels carry no field: a shard written before one existed lacks it
        self.plan.topics = [t for t in self.plan.topics if not (t.view_only and t.topic not in self._channel_of_topic)]
        for t in self.plan.topics:
            if t.topic not in self._channel_of_topic:
                raise CorruptShardError(f"{self.name}: channel {t.topic} is missing")
        self._chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        self._statistics = summary.statistics
        self._record_attachments = {a.name[len(RECORDS_ATTACHMENT):]: a for a in summary.attachment_indexes
                                    if a.name.startswith(RECORDS_ATTACHMENT)}
        self._index_messages()

    def _check_summary_crc(self) -> None:
        self._file.seek(self._size - FOOTER_TAIL - 16)
        summary_start, _, crc = struct.unpack("<QQI", self._file.read(20))
        if crc == 0 or summary_start == 0:
            return
        self._file.seek(summary_start)
        computed = zlib.crc32(self._file.read(self._size - FOOTER_TAIL - summary_start))
        if computed != crc:
            raise CorruptShardError(f"{self.name}: summary CRC mismatch (the shard's index is garbled); "
                                    "repair salvages its complete episodes")

    def _index_messages(self) -> None:
        """Per topic: for every row, which chunk holds its message and at which offset (-1: none)."""
        per_channel: dict[int, list[np.ndarray]] = {}
        entry = np.dtype([("t", "<u8"), ("o", "<u8")])
        for ci_num, ci in enumerate(self._chunks):
            self._file.seek(ci.chunk_start_offset + ci.chunk_length)
            buf = self._file.read(ci.message_index_length)
            pos = 0
            while pos < len(buf):
                opcode, length = struct.unpack_from("<BQ", buf, pos)
                if opcode == Opcode.MESSAGE_INDEX:
                    channel_id, nbytes = struct.unpack_from("<HI", buf, pos + 9)
                    recs = np.frombuffer(buf, entry, nbytes // entry.itemsize, pos + 15)
                    arr = np.empty(len(recs), [("t", "<u8"), ("chunk", "<i8"), ("o", "<i8")])
                    arr["t"], arr["chunk"], arr["o"] = recs["t"], ci_num, recs["o"]
                    per_channel.setdefault(channel_id, []).append(arr)
                pos += 9 + length

        def entries(topic):
            parts = per_channel.get(self._channel_of_topic[topic], [])
            a = np.concatenate(parts) if parts else np.empty(0, [("t", "<u8"), ("chunk", "<i8"), ("o", "<i8")])
            return a[np.argsort(a["t"], kind="stable")]

        frames = entries(FRAME_TOPIC)
        n = self._num_frames
        if len(frames) != n:
            raise CorruptShardError(f"{self.name}: {len(frames)} frame records, but its episodes hold {n} frames")
        if n and np.any(np.diff(frames["t"].astype(np.int64)) <= 0):
            raise CorruptShardError(f"{self.name}: two frames share a log time")
        self._frame_times = frames["t"]
        self._where: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for t in self.plan.topics:
            e = frames if t.topic == FRAME_TOPIC else entries(t.topic)
            rows = np.searchsorted(self._frame_times, e["t"])
            if len(e) and (rows.max() >= n or np.any(self._frame_times[rows] != e["t"])):
                raise CorruptShardError(f"{self.name}: channel {t.topic} has messages at times no frame has")
            if t.required and len(e) != n:
                raise CorruptShardError(f"{self.name}: channel {t.topic} holds {len(e)} messages for {n} frames")
            chunk = np.full(n, -1, np.int64)
            off = np.zeros(n, np.int64)
            chunk[rows], off[rows] = e["chunk"], e["o"]
            self._where[t.topic] = (chunk, off)

    # ------------------------------------------------------------------ chunks and messages
    def _chunk_data(self, ci_num: int) -> bytes:
        data = self._cache.get(ci_num)
        if data is not None:
            self._cache.move_to_end(ci_num)
            return data
        ci = self._chunks[ci_num]
        self._file.seek(ci.chunk_start_offset)
        raw = self._file.read(ci.chunk_length)
        try:
            if len(raw) != ci.chunk_length or raw[0] != Opcode.CHUNK:
                raise CorruptShardError("chunk index points at no chunk")
            data = chunk_bytes(parse_chunk(raw[9:]), validate_crc=self.validate_crcs)
        except CorruptShardError as e:
            raise CorruptShardError(f"{self.name}: chunk {ci_num} at byte {ci.chunk_start_offset}: {e}") from None
        except (McapError, struct.error, UnicodeDecodeError) as e:
            raise CorruptShardError(f"{self.name}: chunk {ci_num} at byte {ci.chunk_start_offset} is garbled "
                                    f"({type(e).__name__})") from None
        self._cache[ci_num] = data
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return data

    def _collect(self, topics: list, rows: np.ndarray, decode) -> dict[str, list]:
        """decode(topic, payload) for every message of `topics` at `rows` (None where a row has none).

        Messages are visited in file order across all the topics, so each chunk is decompressed once and
        dropped once its messages are decoded (memory: the output plus a few chunks)."""
        out = {t.topic: [None] * len(rows) for t in topics}
        parts = []
        for k, t in enumerate(topics):
            chunk, off = self._where[t.topic]
            have = np.flatnonzero(chunk[rows] >= 0)
            parts.append(np.stack([chunk[rows][have], off[rows][have], np.full(len(have), k), have]))
        if not parts:
            return out
        jobs = np.concatenate(parts, axis=1)
        for c, o, k, i in jobs[:, np.lexsort((jobs[1], jobs[0]))].T.tolist():
            t = topics[k]
            try:
                channel_id, sequence, _, payload = message_at(self._chunk_data(c), o)
            except CorruptShardError as e:
                raise CorruptShardError(f"{self.name}: {t.topic} row {int(rows[i])}: {e}") from None
            if channel_id != self._channel_of_topic[t.topic] or sequence != rows[i]:
                raise CorruptShardError(f"{self.name}: {t.topic} row {int(rows[i])}: the index points at another "
                                        "message (garbled index)")
            out[t.topic][i] = decode(t, payload)
        return out

    def _attached_records(self) -> list | None:
        """The /frame records from the per-episode attachments (None: a shard written before they existed)."""
        if not self.episodes or any(e.meta.episode_id not in self._record_attachments for e in self.episodes):
            return None
        fr = self.plan.frame_record
        out = []
        for e in self.episodes:
            a = self._record_attachments[e.meta.episode_id]
            self._file.seek(a.offset)
            raw = self._file.read(a.length)
            try:
                # opcode, length, log_time, create_time, name, media type, data, crc
                pos = 1 + 8 + 16
                for _ in range(2):
                    pos += 4 + struct.unpack_from("<I", raw, pos)[0]
                size = struct.unpack_from("<Q", raw, pos)[0]
                data = raw[pos + 8:pos + 8 + size]
                crc = struct.unpack_from("<I", raw, pos + 8 + size)[0]
                if len(data) != size or (crc and zlib.crc32(raw[9:pos + 8 + size]) != crc):
                    raise CorruptShardError("CRC mismatch")
                lines = zstandard.decompress(data).split(b"\n") if e.num_frames else []
            except (struct.error, zstandard.ZstdError, CorruptShardError) as err:
                raise CorruptShardError(f"{self.name}: frame records of episode {e.meta.episode_id} are garbled "
                                        f"({err}); repair salvages its complete episodes") from None
            if len(lines) != e.num_frames:
                raise CorruptShardError(f"{self.name}: episode {e.meta.episode_id} attaches {len(lines)} frame "
                                        f"records for {e.num_frames} frames")
            out += [fr.decode(line) for line in lines]
        return out

    def _records(self) -> list[dict]:
        """Every decoded /frame record, in row order (small: read once and kept)."""
        if self._records_cache is None:
            rows = np.arange(self._num_frames)
            fr = self.plan.frame_record
            recs = self._attached_records()
            if recs is None:
                recs = self._collect([fr], rows, lambda t, p: t.decode(p))[fr.topic]
            for r, rec in zip(rows, recs):
                if rec.get("row") != r:
                    raise CorruptShardError(f"{self.name}: frame record {r} says it is row {rec.get('row')}")
            self._records_cache = recs
        return self._records_cache

    # ------------------------------------------------------------------ the ShardReader API
    @property
    def num_frames(self) -> int:
        return self._num_frames

    @property
    def block_rows(self) -> int:
        """Rows a batch reads together: messages of consecutive frames share chunks."""
        return BLOCK_ROWS

    @property
    def identity(self) -> dict:
        """The dataset id and schema hash of the `drivekit.shard` metadata record ({} when not stamped)."""
        return identity_fields(self.shard_meta)

    @property
    def stats(self) -> None:
        """None: an MCAP shard stores no statistics (finalize computes them in a streaming pass)."""
        return None

    def field_nbytes(self) -> None:
        """None: a chunk holds the messages of many fields, compressed together."""
        return None

    def chunk_tasks(self, names, rows) -> list:
        """Nothing to fetch ahead: read_fields decompresses each chunk once, in file order."""
        return []

    def fill_tasks(self, names, rows, out: dict, out_pos) -> None:
        """None: read_fields does the whole read (chunk_tasks has nothing to fetch ahead)."""
        return None

    def read_fields(self, names, rows=None, *, encoded: bool = False, out: dict | None = None,
                    out_pos: np.ndarray | None = None) -> dict:
        """Values of several fields at `rows` (None: all; a slice, an int array or a bool mask), stacked on a
        leading axis; strings as list[str]; with `encoded`, image fields as list[EncodedImage] (stored bytes).
        Each chunk the rows need is decompressed once for all the fields. out/out_pos: fill preallocated
        outputs at positions out_pos (see ShardReader.read_fields)."""
        vals = self._read_values(names, rows, encoded)
        if out is None:
            return vals
        for name, v in vals.items():
            place_values(self.schema[name], out[name], out_pos, v)
        return out

    def _read_values(self, names, rows, encoded: bool) -> dict:
        idx = _rows_array(rows, self._num_frames)
        names = list(names)
        topics: dict[str, list[str]] = {}
        for name in names:
            self.schema[name]  # an unknown name fails here, with its name
            topics.setdefault(self.plan.topic_of(name).topic, []).append(name)
        values: dict[str, list] = {}
        if FRAME_TOPIC in topics:
            recs = self._records()
            for name in topics.pop(FRAME_TOPIC):
                values[name] = [recs[i].get(name) for i in idx]

        def decode(t, payload):
            if encoded and isinstance(t, ImageTopic):
                return {t.spec.name: EncodedImage(t.encoded_bytes(payload), t.format)}
            return t.decode(payload)  # a view into the chunk: protobuf parses it without a copy

        decoded = self._collect([self.plan.by_topic[t] for t in topics], idx, decode)
        for topic_name, fields in topics.items():
            for name in fields:
                values[name] = [None if d is None else d[name] for d in decoded[topic_name]]
        return {name: self._stack(name, values[name], encoded) for name in names}

    def _stack(self, name: str, values: list, encoded: bool):
        spec = self.schema[name]
        if spec.dtype == "str":
            return ["" if v is None else v for v in values]
        if encoded and spec.codec in IMAGE_CODECS:
            return values
        if not values:
            return np.empty((0, *spec.shape), spec.np_dtype)
        return np.stack([np.zeros(spec.shape, spec.np_dtype) if v is None else v for v in values])

    def read_field(self, name: str, rows=None, *, encoded: bool = False):
        return self.read_fields([name], rows, encoded=encoded)[name]

    def read_encoded(self, name: str, rows=None) -> list[EncodedImage]:
        """The stored jpeg/png bytes of an image field, as they are (conversion copies them unchanged)."""
        if not isinstance(self.plan.topic_of(name), ImageTopic):
            raise SchemaError(f"field {name!r} is not an encoded image")
        return self.read_field(name, rows, encoded=True)

    def read_frame(self, row: int, *, encoded: bool = False) -> dict:
        """Every field of one frame; optional fields the frame did not hold are left out."""
        idx = _rows_array([row], self._num_frames)
        vals = self.read_fields(self.schema.names, idx, encoded=encoded)
        absent = self._absent_optional(int(idx[0]))
        return {k: v[0] for k, v in vals.items() if k not in absent}

    def _absent_optional(self, row: int) -> set[str]:
        out = set()
        for t in self.plan.topics:
            if not t.required and t.fields and self._where[t.topic][0][row] < 0:
                out.update(t.fields)
        rec = self._records()[row]
        out.update(n for n in self.plan.frame_record.fields if n not in rec)
        return out

    def iter_frames(self, *, encoded: bool = False, block: int | None = None):
        """Frames in row order, `block` rows per read (default 32; the chunks of a block are decompressed once)."""
        block = block or 32
        for start in range(0, self._num_frames, block):
            rows = np.arange(start, min(start + block, self._num_frames))
            vals = self.read_fields(self.schema.names, rows, encoded=encoded)
            for i, row in enumerate(rows):
                absent = self._absent_optional(int(row))
                yield {k: v[i] for k, v in vals.items() if k not in absent}

    def verify(self) -> list[str]:
        """Chunk CRCs, the data-section CRC, message counts against the episode records, row numbering."""
        problems: list[str] = []
        p = lambda msg: problems.append(f"{self.name}: {msg}")  # noqa: E731
        counts: dict[int, int] = {}
        frame_cid = self._channel_of_topic[FRAME_TOPIC]
        ep_of_row = np.repeat(np.arange(len(self.episodes)), [e.num_frames for e in self.episodes])
        chunk_num = 0
        self._verified_docs: dict[int, dict] = {}
        with open(self.path, "rb") as f:
            try:
                for record in StreamReader(f, validate_crcs=True, emit_chunks=True).records:
                    if not isinstance(record, Chunk):
                        continue
                    chunk_num += 1
                    try:
                        data = chunk_bytes(record, validate_crc=True)
                        for cid, seq, _, payload in iter_chunk_messages(data):
                            counts[cid] = counts.get(cid, 0) + 1
                            if cid == frame_cid:
                                self._verify_record(seq, payload, ep_of_row, p)
                    except CorruptShardError as e:
                        p(f"chunk {chunk_num - 1}: {e}")
            except CRCValidationError as e:
                p(f"data section CRC mismatch ({e})" if isinstance(e.record, DataEnd) else str(e))
            except (McapError, ValueError, struct.error, UnicodeDecodeError) as e:
                p(f"unreadable record after chunk {chunk_num - 1} ({type(e).__name__}: {e})")
        n = self._num_frames
        for t in self.plan.topics:
            c = counts.get(self._channel_of_topic[t.topic], 0)
            if (c != n) if t.required else (c > n):
                p(f"channel {t.topic} holds {c} messages, its episodes hold {n} frames")
        start = 0
        for e in self.episodes:
            if e.start_row != start:
                p(f"episode {e.meta.episode_id} starts at row {e.start_row}, expected {start}")
            start = e.start_row + e.num_frames
        try:
            attached = self._attached_records()
        except CorruptShardError as e:
            attached = None
            p(str(e).removeprefix(f"{self.name}: "))
        if attached is not None:
            fr = self.plan.frame_record
            for row, doc in self._verified_docs.items():
                if row < len(attached) and not _same_record(fr.decode(json.dumps(doc).encode()), attached[row]):
                    p(f"row {row}: the attached frame record differs from the /frame message")
                    break
        if self._episode_records != [e.to_dict() for e in self.episodes]:
            p("per-episode records differ from the final episode list")
        return problems

    def _verify_record(self, seq: int, payload, ep_of_row: np.ndarray, p) -> None:
        try:
            doc = json.loads(bytes(payload))
        except ValueError:
            p(f"frame record {seq} is not JSON")
            return
        self._verified_docs[seq] = doc
        if doc.get("row") != seq:
            p(f"frame record with sequence {seq} says row {doc.get('row')}")
        elif seq >= len(ep_of_row):
            p(f"frame record row {seq} is beyond the episodes' {len(ep_of_row)} frames")
        elif doc.get("episode_id") != self.episodes[ep_of_row[seq]].meta.episode_id:
            p(f"row {seq} belongs to episode {doc.get('episode_id')!r}, the records say "
              f"{self.episodes[ep_of_row[seq]].meta.episode_id!r}")

    def close(self) -> None:
        self._cache.clear()
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _same_record(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(
        (x == y) if isinstance(x, (str, int)) or x is None else np.array_equal(x, y) for x, y in
        ((a[k], b[k]) for k in a))


def open_mcap_shard(path, schema: FrameSchema | None = None) -> McapShardReader:
    return McapShardReader(path, schema)
