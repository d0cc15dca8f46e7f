"""Field values on their way out of a shard: output buffers, the chunk-task pool, the field-list check.

Every format's reader and the dataset reader above them use these, so they live here, below all of them,
rather than in one format's module: `alloc_output` makes the arrays a read across shards fills (each
reader writes its rows into them at `out_pos`), `run_tasks` decodes the chunks every shard needs
concurrently, `copy_into` casts float16 storage on the way.
"""
from __future__ import annotations

import os
import warnings
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from schemas import FieldSpec, FrameSchema, SchemaError

from .base import IMAGE_CODECS

BLOCK_ROWS = 16  # frames per chunk of the big fields in a format-v1 shard, the default read block


def output_dtype(spec: FieldSpec, keep_float16: bool = False) -> np.dtype:
    """The dtype a read gives a numeric field: float16 for f16 fields when keep_float16, else the field's own."""
    return np.dtype(np.float16 if keep_float16 and spec.codec == "f16" else spec.np_dtype)


def alloc_output(spec: FieldSpec, n: int, encoded: bool = False, keep_float16: bool = False):
    """An empty result for n values of a field: an array in output_dtype, or a list for strings and (encoded)
    images."""
    if spec.dtype == "str" or (encoded and spec.codec in IMAGE_CODECS):
        return [None] * n
    return np.empty((n,) + spec.shape, output_dtype(spec, keep_float16))


def place_values(spec: FieldSpec, dst, pos: np.ndarray, vals) -> None:
    """dst[pos] = vals for an output of alloc_output: a list item by item, an array in one copy."""
    if isinstance(dst, list):
        for p, v in zip(pos, vals):
            dst[p] = v
    else:
        dst[pos] = vals


def copy_into(dst: np.ndarray, pos, vals: np.ndarray) -> None:
    """dst[pos] = vals, casting float16 storage to float32 with torch (numpy's float16 cast is ~5x slower)."""
    if vals.dtype == dst.dtype or vals.dtype != np.float16:
        dst[pos] = vals
        return
    # deferred: torch is a heavy import that only readers which cast float16 storage pay for
    import torch
    with warnings.catch_warnings():  # decoded chunks are read-only buffers; torch only reads them here
        warnings.simplefilter("ignore", UserWarning)
        src = torch.from_numpy(np.ascontiguousarray(vals))
    if isinstance(pos, slice):
        torch.from_numpy(dst[pos]).copy_(src)
    else:
        dst[pos] = src.to(torch.from_numpy(dst[:0]).dtype).numpy()


def consecutive(a: np.ndarray) -> bool:
    return len(a) > 0 and int(a[-1]) - int(a[0]) == len(a) - 1 and bool(np.all(np.diff(a) == 1))


_POOL: tuple[int, ThreadPoolExecutor] | None = None


def run_tasks(tasks: list, return_exceptions: bool = False) -> list:
    """Run chunk loads on a small thread pool (the codecs release the GIL); every task finishes before
    this returns, and the first error is raised after (unless return_exceptions)."""
    global _POOL
    if not tasks:
        return []
    if len(tasks) == 1:
        try:
            return [tasks[0]()]
        except Exception as e:
            if return_exceptions:
                return [e]
            raise
    if _POOL is None or _POOL[0] != os.getpid():  # a forked DataLoader worker makes its own
        _POOL = (os.getpid(), ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 1),
                                                 thread_name_prefix="drivekit-chunks"))
    futures = [_POOL[1].submit(t) for t in tasks]
    results = []
    for f in futures:
        try:
            results.append(f.result())
        except Exception as e:
            results.append(e)
    if not return_exceptions:
        for r in results:
            if isinstance(r, Exception):
                raise r
    return results


def check_field_list(stored_dict: dict, schema: FrameSchema, source: str) -> None:
    """The frame schema is rebuilt from its config; data written when that config built other fields
    (same schema version, older code) cannot be read field by field, so say so instead of failing later."""
    written = [f["name"] for f in stored_dict.get("fields", [])]
    if written and written != schema.names:
        missing = sorted(set(schema.names) - set(written))
        extra = sorted(set(written) - set(schema.names))
        raise SchemaError(f"{source}: written with another field list than this drivekit builds for frame schema "
                          f"v{stored_dict.get('version')} (not written: {', '.join(missing) or '-'}; "
                          f"unknown: {', '.join(extra) or '-'}); re-collect or convert with the drivekit that wrote it")
