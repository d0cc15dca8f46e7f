"""A tolerant, forward-only scan of MCAP records, for files that have no footer (killed writer, truncated copy).

The python ``mcap`` readers need the footer or raise at the first short read; this scan stops quietly at
the first record that does not fit in the file and says why, so salvage can keep what came before. Record
bodies are parsed with the ``mcap`` library's own record classes.
"""
from __future__ import annotations

import io
import struct
import zlib
from dataclasses import dataclass
from typing import BinaryIO, Iterator

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Chunk, Metadata
from mcap.writer import MCAP0_MAGIC

from schemas.errors import CorruptShardError

# metadata records of a drivekit shard (the file layout is in this package's docstring)
SHARD_META = "drivekit.shard"
EPISODE_BEGIN_META = "drivekit.episode_begin"
EPISODE_META = "drivekit.episode"
EPISODE_ABORTED_META = "drivekit.episode_aborted"
EPISODES_META = "drivekit.episodes"
RECORDS_ATTACHMENT = "drivekit.frames/"  # + episode id: an episode's /frame records again, zstd JSON lines

RECORD_HEAD = struct.Struct("<BQ")  # opcode, body length
MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


@dataclass
class RawRecord:
    offset: int  # byte offset of the record's opcode in the file
    opcode: int
    body: bytes


class RecordScan:
    """Iterate the records of an MCAP file from its start; ``stop`` tells why the iteration ended."""

    def __init__(self, f: BinaryIO, size: int, name: str = "file"):
        self.f, self.size, self.name = f, size, name
        self.stop = ""

    def __iter__(self) -> Iterator[RawRecord]:
        self.f.seek(0)
        if self.f.read(len(MCAP0_MAGIC)) != MCAP0_MAGIC:
            raise CorruptShardError(f"{self.name}: not an MCAP file (bad magic bytes)")
        offset = len(MCAP0_MAGIC)
        while True:
            head = self.f.read(RECORD_HEAD.size)
            if len(head) < RECORD_HEAD.size:
                self.stop = "end of file" if not head else f"truncated record header at byte {offset}"
                return
            opcode, length = RECORD_HEAD.unpack(head)
            if offset + RECORD_HEAD.size + length > self.size:
                self.stop = f"truncated record at byte {offset} ({length} bytes announced)"
                return
            body = self.f.read(length)
            yield RawRecord(offset, opcode, body)
            offset += RECORD_HEAD.size + length
            if opcode == Opcode.FOOTER:
                self.stop = "footer"
                return


def _stream(body: bytes) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(body))


def parse_metadata(body: bytes) -> Metadata:
    return Metadata.read(_stream(body))


def parse_chunk(body: bytes) -> Chunk:
    return Chunk.read(_stream(body))


def chunk_bytes(chunk: Chunk, validate_crc: bool = True) -> bytes:
    """The decompressed records of a chunk; raises CorruptShardError on a CRC or decompression failure."""
    try:
        if chunk.compression == "zstd":
            data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
        elif chunk.compression == "lz4":
            # deferred: lz4 is needed only for chunks that another MCAP writer compressed with it
            import lz4.frame
            data = lz4.frame.decompress(chunk.data)
        elif chunk.compression == "":
            data = chunk.data
        else:
            raise CorruptShardError(f"unknown chunk compression {chunk.compression!r}")
    except CorruptShardError:
        raise
    except Exception as e:  # zstd/lz4 raise their own error types on garbled input
        raise CorruptShardError(f"chunk does not decompress ({e})") from None
    if len(data) != chunk.uncompressed_size:
        raise CorruptShardError(f"chunk decompresses to {len(data)} bytes, its header says {chunk.uncompressed_size}")
    if validate_crc and chunk.uncompressed_crc != 0:
        crc = zlib.crc32(data)
        if crc != chunk.uncompressed_crc:
            raise CorruptShardError(f"chunk CRC mismatch (stored {chunk.uncompressed_crc:#010x}, computed {crc:#010x})")
    return data


def iter_chunk_messages(data: bytes) -> Iterator[tuple[int, int, int, memoryview]]:
    """(channel id, sequence, log time, payload) of every message record in decompressed chunk bytes."""
    view = memoryview(data)
    pos, end = 0, len(data)
    while pos < end:
        opcode, length = RECORD_HEAD.unpack_from(view, pos)
        body = pos + RECORD_HEAD.size
        if body + length > end:
            raise CorruptShardError(f"record at chunk byte {pos} runs past the chunk end")
        if opcode == Opcode.MESSAGE:
            channel_id, sequence, log_time, _ = MESSAGE_HEAD.unpack_from(view, body)
            yield channel_id, sequence, log_time, view[body + MESSAGE_HEAD.size:body + length]
        pos = body + length


def message_at(data: bytes, offset: int) -> tuple[int, int, int, memoryview]:
    """The message record that starts at `offset` of decompressed chunk bytes (offsets from a message index)."""
    if offset + RECORD_HEAD.size + MESSAGE_HEAD.size > len(data):
        raise CorruptShardError(f"message index points past the chunk end (byte {offset})")
    opcode, length = RECORD_HEAD.unpack_from(data, offset)
    if opcode != Opcode.MESSAGE or offset + RECORD_HEAD.size + length > len(data):
        raise CorruptShardError(f"message index points at no message (chunk byte {offset})")
    body = offset + RECORD_HEAD.size
    channel_id, sequence, log_time, _ = MESSAGE_HEAD.unpack_from(data, body)
    return channel_id, sequence, log_time, memoryview(data)[body + MESSAGE_HEAD.size:body + length]
