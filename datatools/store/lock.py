"""One writer per dataset root: an exclusive lock file, `ROOT/.drivekit.lock`, held by every command that
writes (collect, featurize and convert destinations, repair, index --rebuild).

The file is created with O_EXCL and holds the holder's pid, host, start time and command. A second writer
is refused in one line naming the holder. A lock left by a process that is gone (same host, pid not alive)
is stale: it is moved aside atomically (rename, which only one taker can win) and taken over. Processes the
holder starts (collect workers) inherit a token through the environment and may write under its lock; the
holder's own nested writers (collect -> finalize) re-enter it.

A remote root (an fsspec URL) has no O_EXCL and no rename: its lock object is created with a conditional
write (`pipe_file(mode="create")`, on S3 a PUT with `If-None-Match: *`, which AWS S3 and S3-compatible
servers that implement conditional writes refuse when the object exists). A lock from a dead process of this
host is taken over by whoever first creates `ROOT/.drivekit.lock.stale-<its token>` the same way: only that
taker deletes it, so two takers never both win. A remote lock from another host is never taken over (no way
to tell whether its process lives): the message names it, to be deleted by hand once that job is known gone.
A store that ignores the condition, or a filesystem without exclusive create, gives no such guarantee
(docs/design.md#remote-roots).
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import functools
import hashlib
import inspect
import json
import os
import socket
import uuid
import warnings
from pathlib import Path

from schemas.errors import RootLockedError

from .location import DatasetLocation

LOCK_NAME = ".drivekit.lock"
_HELD: dict[str, int] = {}  # lock path -> nesting depth in this process


def _env_key(path: str) -> str:
    return "DRIVEKIT_ROOT_LOCK_" + hashlib.sha1(path.encode()).hexdigest()[:12]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _read(p: Path) -> dict | None:
    try:
        d = json.loads(p.read_text())
        return d if isinstance(d, dict) else {}
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        return {}  # half-written by a killed taker: no holder to name


def describe(holder: dict) -> str:
    return (f"pid {holder.get('pid', '?')} on {holder.get('host', '?')}, running `{holder.get('command', '?')}` "
            f"since {holder.get('started', '?')}")


@contextlib.contextmanager
def root_lock(root, command: str):
    """Hold the exclusive write lock of a local dataset root (created if need be) for the `with` block."""
    loc = DatasetLocation(root)
    if not loc.is_local:
        with _remote_lock(loc, command):
            yield
        return
    root_path = loc.local_root
    p = root_path / LOCK_NAME
    key = str(p.resolve() if p.parent.exists() else p.absolute())
    if _HELD.get(key):
        with _nested(key):
            yield
        return
    created_root = not root_path.exists()
    root_path.mkdir(parents=True, exist_ok=True)
    key = str(p.resolve())
    token = uuid.uuid4().hex
    inherited = os.environ.get(_env_key(key))
    if inherited:
        holder = _read(p)
        if holder is not None and holder.get("token") == inherited:
            yield  # a worker of the holder
            return
    me = _me(command, token)
    for _ in range(3):
        try:
            fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            holder = _read(p)
            if holder is None:
                continue  # released meanwhile: try again
            stale = holder.get("host") == me["host"] and isinstance(holder.get("pid"), int) \
                and not _alive(holder["pid"])
            if not stale:
                raise RootLockedError(f"{loc.url} is being written by another drivekit ({describe(holder)}); "
                                      f"wait for it, or remove {p} if that process is gone") from None
            aside = p.with_name(f"{LOCK_NAME}.stale-{token}")
            try:
                os.rename(p, aside)  # one taker wins; the others find the fresh lock next round
            except FileNotFoundError:
                continue
            os.unlink(aside)
            continue
        with os.fdopen(fd, "w") as f:
            json.dump(me, f)
        break
    else:
        raise RootLockedError(f"{loc.url}: could not take the write lock ({p})")
    def release() -> None:
        holder = _read(p)
        if holder is not None and holder.get("token") == token:
            os.unlink(p)
        if created_root:
            with contextlib.suppress(OSError):
                root_path.rmdir()  # nothing was written: leave no empty root behind

    with _holding(key, token, release):
        yield


@contextlib.contextmanager
def _nested(key: str):
    """A `with root_lock` inside one that holds the same lock: count the depth, take nothing."""
    _HELD[key] += 1
    try:
        yield
    finally:
        _HELD[key] -= 1


@contextlib.contextmanager
def _holding(key: str, token: str, release):
    """While the block runs this process holds the lock `key` (re-entrant; its workers inherit `token` through
    the environment); then `release()` removes the lock file if it is still ours."""
    _HELD[key] = 1
    os.environ[_env_key(key)] = token
    try:
        yield
    finally:
        _HELD.pop(key, None)
        os.environ.pop(_env_key(key), None)
        release()


class _NoExclusiveCreate(Exception):
    pass


def _me(command: str, token: str) -> dict:
    return {"pid": os.getpid(), "host": socket.gethostname(), "command": command, "token": token,
            "started": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")}


@contextlib.contextmanager
def _remote_lock(loc: DatasetLocation, command: str):
    """root_lock for a remote root: conditional creates instead of O_EXCL and rename (module docstring)."""
    key = loc.join(LOCK_NAME)
    where = f"{loc.url.rstrip('/')}/{LOCK_NAME}"
    if _HELD.get(key):
        with _nested(key):
            yield
        return

    def read() -> dict | None:
        try:
            d = json.loads(loc.read_bytes(LOCK_NAME))
            return d if isinstance(d, dict) else {}
        except FileNotFoundError:
            return None
        except ValueError:
            return {}

    def create(rel: str, doc: dict) -> bool:
        try:
            loc.fs.pipe_file(loc.join(rel), json.dumps(doc).encode(), mode="create")
            return True
        except FileExistsError:
            return False
        except (NotImplementedError, TypeError, ValueError) as e:  # no exclusive create on this filesystem
            raise _NoExclusiveCreate(str(e)) from None

    inherited = os.environ.get(_env_key(key))
    if inherited:
        holder = read()
        if holder is not None and holder.get("token") == inherited:
            yield  # a worker of the holder
            return
    token = uuid.uuid4().hex
    me = _me(command, token)
    try:
        took = create(LOCK_NAME, me)
    except _NoExclusiveCreate as e:
        warnings.warn(f"{loc.url}: this filesystem cannot create a file exclusively ({e}); writing without the "
                      "root lock: make sure no other writer uses this root", stacklevel=3)
        yield
        return
    for _ in range(3):
        if took or create(LOCK_NAME, me):
            break
        took = False
        holder = read()
        if holder is None:
            continue  # released meanwhile: try again
        stale = holder.get("host") == me["host"] and isinstance(holder.get("pid"), int) \
            and not _alive(holder["pid"]) and isinstance(holder.get("token"), str)
        if not stale:
            raise RootLockedError(f"{loc.url} is being written by another drivekit ({describe(holder)}); "
                                  f"wait for it, or delete {where} if that job is gone")
        aside = f"{LOCK_NAME}.stale-{holder['token']}"
        if not create(aside, me):  # another taker is replacing this very lock: see what it left next round
            continue
        loc.fs.rm(key)
        took = create(LOCK_NAME, me)
        loc.fs.rm(loc.join(aside))
        if took:
            break
    else:
        raise RootLockedError(f"{loc.url}: could not take the write lock ({where})")
    def release() -> None:
        holder = read()
        if holder is not None and holder.get("token") == token:
            loc.fs.rm(key)

    with _holding(key, token, release):
        yield


def holds_root_lock(command: str, root_arg: int | str = 0):
    """Decorator: run the function under root_lock of its `root_arg` argument (index or keyword name)."""

    def deco(fn):
        names = list(inspect.signature(fn).parameters)
        name = root_arg if isinstance(root_arg, str) else names[root_arg]
        pos = names.index(name)

        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            root = kwargs[name] if name in kwargs else args[pos]
            with root_lock(root, command):
                return fn(*args, **kwargs)

        return wrapper

    return deco
