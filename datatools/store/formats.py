"""Shard formats by name, and shard ids.

`FORMATS["zarr"]` / `FORMATS["mcap"]` give `(Writer, open_shard, salvage)`:
  Writer(shards_dir, shard_id, schema, **opts)  writes `shards_dir/.tmp-<uuid>-<shard_id>`, renames on commit()
  open_shard(path, schema=None) -> ShardReader  raises CorruptShardError for a bad file
  salvage(bad_or_tmp_path, shards_dir, new_shard_id, schema) -> ShardInfo | None

The MCAP package (store/mcap) is imported on first use, so everything else works before (or without) it.
"""
from __future__ import annotations

import importlib
import importlib.util
import re
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import Callable, NamedTuple

from schemas import SchemaError, TMP_PREFIX


class ShardFormat(NamedTuple):
    writer: type
    open: Callable
    salvage: Callable


SUFFIXES = {"zarr": ".zarr", "mcap": ".mcap"}

# module, then its writer class, reader entry point and salvage function
_MODULES = {
    "zarr": ("datatools.store.zarr", "ZarrShardWriter", "open_zarr_shard", "salvage_zarr_shard"),
    "mcap": ("datatools.store.mcap", "McapShardWriter", "open_mcap_shard", "salvage_mcap_shard"),
}


class _Formats(Mapping):
    def __init__(self):
        self._loaded: dict[str, ShardFormat] = {}

    def __getitem__(self, name: str) -> ShardFormat:
        if name not in _MODULES:
            raise SchemaError(f"unknown shard format {name!r}; known: {', '.join(_MODULES)}")
        if name not in self._loaded:
            mod_name, writer, reader, salvage = _MODULES[name]
            if importlib.util.find_spec(mod_name) is None:
                raise SchemaError(f"shard format {name!r} is not available in this drivekit build")
            mod = importlib.import_module(mod_name)
            self._loaded[name] = ShardFormat(getattr(mod, writer), getattr(mod, reader), getattr(mod, salvage))
        return self._loaded[name]

    def __contains__(self, name) -> bool:
        return name in _MODULES

    def __iter__(self):
        return iter(_MODULES)

    def __len__(self) -> int:
        return len(_MODULES)


FORMATS: Mapping[str, ShardFormat] = _Formats()


def format_available(name: str) -> bool:
    return name in _MODULES and importlib.util.find_spec(_MODULES[name][0]) is not None


# ------------------------------------------------------------------------------------------ shard ids
SHARD_ID_RE = re.compile(r"^w(?P<worker>\d{2,})-(?P<seq>\d{6,})-(?P<uid>[0-9a-f]{8})(?P<suffix>\.zarr|\.mcap)$")
TMP_RE = re.compile(r"^" + re.escape(TMP_PREFIX) + r"[0-9a-f]+-(?P<shard_id>.+)$")


def new_shard_id(worker: int, seq: int, fmt: str, uid: str | None = None) -> str:
    return f"w{worker:02d}-{seq:06d}-{uid or uuid.uuid4().hex[:8]}{SUFFIXES[fmt]}"


def parse_shard_id(shard_id: str) -> tuple[int, int] | None:
    """(worker, seq) of a shard id, None when the name is not one."""
    m = SHARD_ID_RE.match(shard_id)
    return (int(m["worker"]), int(m["seq"])) if m else None


def tmp_name(shard_id: str) -> str:
    return f"{TMP_PREFIX}{uuid.uuid4().hex}-{shard_id}"


def shard_id_of_tmp(name: str) -> str | None:
    """The shard id a `.tmp-<uuid>-<shard_id>` entry was going to become."""
    m = TMP_RE.match(name)
    return m["shard_id"] if m else None


def format_of(name: str | Path) -> str | None:
    """The format of a shard (or temp shard) from its name; None for anything else."""
    name = Path(name).name
    for fmt, suffix in SUFFIXES.items():
        if name.endswith(suffix):
            return fmt
    return None


def open_shard(path: str | Path, schema=None):
    """A ShardReader for a committed shard of any format, chosen by its name."""
    fmt = format_of(path)
    if fmt is None:
        raise SchemaError(f"{path}: not a shard name (expected .zarr or .mcap)")
    return FORMATS[fmt].open(path, schema)
