"""The shard writer in a child process: `DatasetWriter(..., encoder="process")`.

A collector's process then only validates and pickles frames; compression, checksums, I/O and zarr's own
Python overhead (which holds the GIL, so even a writer thread slows the simulator: bench/collect.py) run on
another core. The child is a fresh `python` running this module's main, started with two inherited pipes, so
nothing of the caller's __main__ is re-imported (as multiprocessing's spawn would) and it needs no fork of a
process that runs threads. A frame's arrays are copied into one of a ring of slots in a memfd shared with the
child (a pipe moves only ~300 MB/s on a small VM: 3 ms per 1 MB frame), and only their layout travels on the
pipe; the child copies them out and frees the slot at once. Requests are ordered; an error in the child reaches the caller at its next call,
as with the writer thread. When the caller dies (a killed collector), the request pipe closes and the child
leaves at once, without committing: its temp shard stays for `drivekit repair`.
"""
from __future__ import annotations

import mmap
import os
import queue
import subprocess
import sys
import threading
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np

from schemas import FrameSchema

from .base import EpisodeMeta, EpisodeOutcome
from .sink import ShardSink

_EOF = ("__eof__", ())
MIN_SHARED_BYTES = 4096  # arrays smaller than this travel pickled on the pipe
MAX_SHARED_RING_BYTES = 256 << 20


def _widen_pipe(fd: int) -> None:
    """A pipe buffer of a whole frame or more (Linux: up to fs.pipe-max-size), so that sending a frame is one
    copy into the kernel, not a ping-pong of 64 KiB writes with the child's reader."""
    try:
        # deferred: fcntl exists only on POSIX systems; elsewhere the default pipe buffer is kept
        import fcntl
        with open("/proc/sys/fs/pipe-max-size") as f:
            size = min(int(f.read()), 8 << 20)
        fcntl.fcntl(fd, fcntl.F_SETPIPE_SZ, size)
    except (ImportError, AttributeError, OSError, ValueError):
        pass  # not Linux, or a limit: the default buffer works, only slower


class EncoderProcess:
    """Runs a ShardSink in a child process; the calls of sink.EncoderThread (local roots only)."""

    copies_frames = False  # frame() copies the arrays into the ring (or pickles them) before it returns

    def __init__(self, sink: ShardSink, max_queued: int):
        self.sink = sink
        req_r, req_w = os.pipe()
        rep_r, rep_w = os.pipe()
        _widen_pipe(req_w)
        # the shared ring: one slot per queued frame, each as big as a frame's fixed-shape arrays
        sizes = [_field_nbytes(f) for f in sink.schema]
        self._slot_bytes = sum(_aligned(n) for n in sizes if n >= MIN_SHARED_BYTES)
        slots = min(max(1, max_queued), MAX_SHARED_RING_BYTES // max(self._slot_bytes, 1))
        self._shm, self._free, shm_fd = None, [], -1
        if self._slot_bytes and slots and hasattr(os, "memfd_create"):
            shm_fd = os.memfd_create("drivekit-shard-writer")
            os.ftruncate(shm_fd, slots * self._slot_bytes)
            self._shm = mmap.mmap(shm_fd, slots * self._slot_bytes)
            self._free = list(range(slots))
        project = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (project, env.get("PYTHONPATH")) if p)
        fds = (req_r, rep_w) + ((shm_fd,) if shm_fd >= 0 else ())
        try:
            # `-c`, not `-m datatools.store.writer_process`: the package imports this module before runpy would
            # run it as __main__, and Python then warns on stderr once per child
            self.proc = subprocess.Popen([sys.executable, "-c", CHILD_MAIN, str(req_r),
                                          str(rep_w), str(max_queued), str(shm_fd), str(self._slot_bytes)],
                                         pass_fds=fds, env=env, stdin=subprocess.DEVNULL)
        finally:
            for fd in fds:
                os.close(fd)
        self.requests = Connection(req_w, readable=False)
        self.replies = Connection(rep_r, writable=False)
        self.error: BaseException | None = None
        self.requests.send(("__init__", ({"shards_dir": str(sink.shards_dir), "schema": sink.schema.to_dict(),
                                          "fmt": sink.fmt, "worker": sink.worker, "seq": sink.seq,
                                          "max_frames": sink.max_frames, "max_bytes": sink.max_bytes,
                                          "options": sink.options},)))

    def _died(self) -> RuntimeError:
        code = self.proc.poll()
        return RuntimeError(f"the shard writer process died (exit code {code}); committed shards are intact")

    def _take_replies(self, until: str | None = None) -> None:
        """Read what the child said; with `until`, block until a reply of that kind ("synced", "free")."""
        while True:
            if until is None and not self.replies.poll(0):
                return
            try:
                kind, payload = self.replies.recv()
            except EOFError:
                raise self._died() from None
            if kind == "error":
                self.error = self.error or payload
            elif kind == "free":
                self._free.append(payload)
            elif kind == "synced":
                self.sink.committed[:] = payload
            if kind == until:
                return

    def _pack(self, frame: dict):
        """Copy the frame's big arrays into a free slot of the ring: (slot, {name: (offset, dtype, shape)}, rest)."""
        if not self._free:
            self._take_replies(until="free")
        slot = self._free.pop()
        base, off, layout, rest = slot * self._slot_bytes, 0, {}, {}
        for k, v in frame.items():
            if isinstance(v, np.ndarray) and v.dtype != object and v.nbytes >= MIN_SHARED_BYTES \
                    and off + v.nbytes <= self._slot_bytes:
                np.ndarray(v.shape, v.dtype, buffer=self._shm, offset=base + off)[...] = v
                layout[k] = (off, v.dtype.str, v.shape)
                off += _aligned(v.nbytes)
            else:
                rest[k] = v
        return slot, layout, rest

    def _send(self, msg) -> None:
        try:
            self.requests.send(msg)
        except (BrokenPipeError, OSError):
            raise self._died() from None

    def raise_error(self) -> None:
        self._take_replies()
        if self.error is not None:
            e, self.error = self.error, None
            self._send(("__clear__", ()))
            raise e

    def _request(self, op: str, *args) -> None:
        self.raise_error()
        self._send((op, args))

    def begin(self, meta: EpisodeMeta) -> None:
        self._request("begin", meta)

    def frame(self, frame: dict) -> None:
        if self._shm is None:
            self._request("frame", frame)
            return
        self.raise_error()
        self._send(("__frame_shm__", self._pack(frame)))

    def end(self, outcome: EpisodeOutcome) -> None:
        self._request("end", outcome)

    def abort_episode(self) -> None:
        self._request("abort_episode")

    def close(self) -> None:
        self._request("close")

    def wait(self) -> None:
        self._send(("__sync__", ()))
        self._take_replies(until="synced")
        self.raise_error()

    def stop(self) -> None:
        try:
            self.requests.send((None, ()))
        except OSError:
            pass
        self.requests.close()
        try:
            self.proc.wait(timeout=120)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.replies.close()
        if self._shm is not None:
            self._shm.close()


def _field_nbytes(spec) -> int:
    return 0 if spec.np_dtype is None else int(np.prod(spec.shape, dtype=np.int64)) * spec.np_dtype.itemsize


def _aligned(n: int) -> int:
    return (int(n) + 63) // 64 * 64


def _reader(conn: Connection, q: queue.Queue) -> None:
    """Moves requests from the pipe into a bounded queue, so the caller rarely waits on the encoder."""
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            q.put(_EOF)
            return
        q.put(msg)
        if msg[0] is None:
            return


CHILD_MAIN = "import sys; from datatools.store.writer_process import main; sys.exit(main(sys.argv[1:]))"


def main(argv: list[str]) -> int:
    sys.setswitchinterval(5e-4)  # the reader thread gets the GIL soon, so the caller's write rarely waits
    requests = Connection(int(argv[0]), writable=False)
    replies = Connection(int(argv[1]), readable=False)
    q: queue.Queue = queue.Queue(maxsize=max(1, int(argv[2])))
    shm_fd, slot_bytes = int(argv[3]), int(argv[4])
    shm = None
    if shm_fd >= 0:
        shm = mmap.mmap(shm_fd, 0, access=mmap.ACCESS_READ)
        os.close(shm_fd)
    op, (args,) = requests.recv()
    assert op == "__init__", op
    sink = ShardSink(Path(args.pop("shards_dir")), FrameSchema.from_dict(args.pop("schema")),
                     on_commit=lambda info: None, **args)
    calls = {"begin": sink.begin, "frame": sink.frame, "end": sink.end, "abort_episode": sink.abort_episode,
             "close": sink.close}
    threading.Thread(target=_reader, args=(requests, q), daemon=True).start()
    failed = False
    while True:
        op, args = q.get()
        if op == "__eof__":  # the caller is gone without closing: leave the temp shard as a killed writer would
            return 3
        if op is None:
            if failed:  # as a caller does after a failed close: drop the half-written shard
                sink.discard()
            return 0
        if op == "__frame_shm__":  # copy the arrays out of the slot and hand it back before encoding
            slot, layout, rest = args
            base = slot * slot_bytes
            for k, (off, dtype, shape) in layout.items():
                rest[k] = np.ndarray(shape, np.dtype(dtype), buffer=shm, offset=base + off).copy()
            replies.send(("free", slot))
            op, args = "frame", (rest,)
        if op == "__sync__":
            replies.send(("synced", list(sink.committed)))
            continue
        if op == "__clear__":  # the caller has raised the error: later calls run again
            failed = False
            continue
        if failed:  # calls queued behind an error are skipped, as on the writer thread
            continue
        try:
            calls[op](*args)
        except BaseException as e:
            failed = True
            try:
                replies.send(("error", e))
            except Exception:  # an exception that does not pickle
                replies.send(("error", RuntimeError(f"{type(e).__name__}: {e}")))


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
