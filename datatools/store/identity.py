"""Which dataset a shard belongs to: every shard carries its dataset's id and the hash of its frame schema.

A shard copied in from another dataset under an existing shard's name is a perfectly valid file, and a train
and an eval collection with the same sensors have the same fields, so neither the format nor the schema check
tells it from the shard it replaced; read through the old index it would show another episode's frames under
the old episode id, and repair would adopt its episodes. Its identity tells: the manifest's `dataset_id`
(given to a dataset when its manifest is created) and the sha256 of the manifest's frame schema, which the
dataset's writer puts into every shard (Zarr group attributes `drivekit.dataset`, MCAP `drivekit.shard`
metadata). validate reports a shard whose identity differs, finalize leaves it out of the index, reading it
is refused in one line, and repair quarantines it whole.

A shard or a manifest written before shards carried an identity has none; it is checked as before (format,
fields). A shard with an identity in a dataset whose manifest has no id is checked by its schema hash only.
"""
from __future__ import annotations

import hashlib
import json
import uuid

IDENTITY_KEYS = ("dataset_id", "schema_sha256")


def new_dataset_id() -> str:
    return uuid.uuid4().hex


def schema_sha256(schema: dict) -> str:
    """The sha256 of a frame schema dict in canonical JSON (sorted keys, no spaces)."""
    return hashlib.sha256(json.dumps(schema, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def dataset_identity(manifest) -> dict[str, str]:
    """What the writers of `manifest`'s dataset put into each shard."""
    out = {"schema_sha256": schema_sha256(manifest.schema)}
    if manifest.dataset_id:
        out["dataset_id"] = manifest.dataset_id
    return out


def identity_fields(found) -> dict[str, str]:
    """The identity keys of a shard's stamped record (Zarr group attribute or MCAP metadata); {} for none."""
    if not isinstance(found, dict):
        return {}
    return {k: found[k] for k in IDENTITY_KEYS if isinstance(found.get(k), str)}


def shard_identity(reader) -> dict[str, str]:
    """The identity a shard reader found in its shard (ShardReader.identity); {} for a shard written without one."""
    return reader.identity


def identity_mismatch(manifest, reader) -> str | None:
    """Why the shard of `reader` is not this dataset's, in a few words; None when it is (or cannot tell)."""
    have = shard_identity(reader)
    want = dataset_identity(manifest)
    if have.get("dataset_id") and want.get("dataset_id") and have["dataset_id"] != want["dataset_id"]:
        return (f"belongs to another dataset (dataset id {have['dataset_id'][:12]}, this dataset is "
                f"{want['dataset_id'][:12]})")
    if have.get("schema_sha256") and have["schema_sha256"] != want["schema_sha256"]:
        return (f"was written for another frame schema (schema sha256 {have['schema_sha256'][:12]}, this "
                f"dataset's is {want['schema_sha256'][:12]})")
    return None
