"""The shard-level half of a DatasetWriter, and the encoders that run it.

`ShardSink` opens, writes, rolls and commits the shards of one writer; it knows nothing of validation or of
the dataset's tables. An encoder runs a sink where the caller asked: `InlineEncoder` in the caller,
`EncoderThread` on a background thread, `writer_process.EncoderProcess` in a child process. All three take
the same calls (begin, frame, end, abort_episode, close, wait, stop), so a frame's trip to disk reads
DatasetWriter.write_frame -> encoder.frame -> ShardSink.frame -> the format's ShardWriter.write_frame.
The sink sits below both the dataset writer and the encoder process, which each import it.
"""
from __future__ import annotations

import errno
import queue
import threading
from pathlib import Path

from schemas import TMP_PREFIX, FrameSchema, StorageFullError

from .base import EpisodeMeta, EpisodeOutcome, ShardInfo, ShardWriter
from .formats import FORMATS, new_shard_id
from .location import remove_path


def is_enospc(e: BaseException) -> bool:
    while e is not None:
        if isinstance(e, OSError) and e.errno == errno.ENOSPC:
            return True
        e = e.__cause__ or e.__context__
    return False


class ShardSink:
    """The shard-level work of a DatasetWriter: open, write, roll and commit shards (one thread runs it)."""

    def __init__(self, shards_dir: Path, schema: FrameSchema, fmt: str, worker: int, seq: int,
                 max_frames: int, max_bytes: int | None, options: dict, on_commit):
        self.shards_dir, self.schema, self.fmt, self.worker, self.seq = shards_dir, schema, fmt, worker, seq
        self.max_frames, self.max_bytes, self.options, self.on_commit = max_frames, max_bytes, options, on_commit
        self.shard: ShardWriter | None = None
        self._opening: str | None = None  # the id of the shard being created (named in a disk-full error)
        self.committed: list[ShardInfo] = []

    def _guard(self, fn, *args):
        try:
            return fn(*args)
        except BaseException as e:
            if not is_enospc(e):
                raise
            lost = self.shard
            self.shard = None
            if lost is not None:
                lost.abort()  # frees the space the partial shard took
            name = lost.shard_id if lost is not None else self._opening
            try:
                kept = sum(1 for p in self.shards_dir.iterdir() if not p.name.startswith("."))
            except OSError:
                kept = len(self.committed)
            raise StorageFullError(f"disk full while writing shard {name or '(not yet named)'} in {self.shards_dir}; "
                                   f"that partial shard was discarded, the {kept} committed shard(s) there "
                                   "are intact") from None

    def begin(self, meta: EpisodeMeta) -> None:
        def run():
            if self.shard is None:
                shard_id = new_shard_id(self.worker, self.seq, self.fmt)
                self._opening = shard_id
                self.seq += 1
                try:
                    self.shard = FORMATS[self.fmt].writer(self.shards_dir, shard_id, self.schema, **self.options)
                except BaseException:  # a writer that failed half-way through creating its temp shard
                    for p in self.shards_dir.glob(f"{TMP_PREFIX}*-{shard_id}"):
                        remove_path(p)
                    raise
            self.shard.begin_episode(meta)
        self._guard(run)

    def frame(self, frame: dict) -> None:
        self._guard(self.shard.write_frame, frame)

    def end(self, outcome: EpisodeOutcome) -> None:
        def run():
            self.shard.end_episode(outcome)
            if self.shard.num_frames >= self.max_frames or (self.max_bytes and self.shard.nbytes >= self.max_bytes):
                self._commit()
        self._guard(run)

    def abort_episode(self) -> None:
        if self.shard is not None:
            self._guard(self.shard.abort_episode)

    def _commit(self) -> None:
        info = self.shard.commit()
        self.shard = None
        self.on_commit(info)
        self.committed.append(info)

    def close(self) -> None:
        """Commit the current shard if it holds a complete episode, else discard it."""
        if self.shard is None:
            return
        if self.shard.num_frames or self.shard.episodes:
            self._guard(self._commit)
        else:
            self.shard.abort()
            self.shard = None

    def discard(self) -> None:
        if self.shard is not None:
            self.shard.abort()
            self.shard = None


class InlineEncoder:
    """Runs a ShardSink in the caller: each call encodes and writes before it returns."""

    copies_frames = False  # the frame is written before the call returns: the caller's buffers are free again

    def __init__(self, sink: ShardSink):
        self.sink = sink

    def begin(self, meta: EpisodeMeta) -> None:
        self.sink.begin(meta)

    def frame(self, frame: dict) -> None:
        self.sink.frame(frame)

    def end(self, outcome: EpisodeOutcome) -> None:
        self.sink.end(outcome)

    def abort_episode(self) -> None:
        self.sink.abort_episode()

    def close(self) -> None:
        self.sink.close()

    def wait(self) -> None:
        pass

    def stop(self) -> None:
        pass


class EncoderThread:
    """Runs a ShardSink on a background thread so compression and I/O leave the collector's hot path.

    Calls are queued in order; an error on the thread is raised by the next call from the caller."""

    copies_frames = True  # a queued frame must not share the caller's buffers, which it reuses

    def __init__(self, sink: ShardSink, max_queued: int):
        self.sink = sink
        self.q: queue.Queue = queue.Queue(maxsize=max_queued)
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, name="drivekit-shard-writer", daemon=True)
        self.thread.start()

    def _run(self):
        while True:
            fn, args = self.q.get()
            try:
                if fn is None:
                    return
                if self.error is None:
                    fn(*args)
            except BaseException as e:  # kept for the caller
                self.error = e
            finally:
                self.q.task_done()

    def raise_error(self):
        if self.error is not None:
            e, self.error = self.error, None
            raise e

    def _queue(self, fn, *args):
        self.raise_error()
        self.q.put((fn, args))

    def begin(self, meta: EpisodeMeta) -> None:
        self._queue(self.sink.begin, meta)

    def frame(self, frame: dict) -> None:
        self._queue(self.sink.frame, frame)

    def end(self, outcome: EpisodeOutcome) -> None:
        self._queue(self.sink.end, outcome)

    def abort_episode(self) -> None:
        self._queue(self.sink.abort_episode)

    def close(self) -> None:
        self._queue(self.sink.close)

    def wait(self):
        self.q.join()
        self.raise_error()

    def stop(self):
        self.q.put((None, ()))
        self.thread.join()
