"""dataset_info: what a dataset holds, as rich tables (counts, fields with dtype/shape/codec/bytes, outcomes)."""
from __future__ import annotations

from dataclasses import dataclass, field

from rich.table import Table

from datatools.store.index import storage_summary
from datatools.store.reader import DatasetReader, open_dataset


@dataclass
class DatasetInfo:
    root: str
    format: str
    fps: float
    teacher_sha256: str | None
    episodes: int
    frames: int
    shards: int
    stored_bytes: int
    fields: list[dict] = field(default_factory=list)  # name, dtype, shape, codec, unit, bytes, bytes_per_frame
    outcomes: dict[str, int] = field(default_factory=dict)

    def tables(self) -> list[Table]:
        # the root is a row, not the title: rich wraps a title to the table's width, which would break a long
        # path across lines even in a pipe
        summary = Table(title="dataset", show_header=False)
        summary.add_column("key", style="bold")
        summary.add_column("value", overflow="fold")
        per_frame = self.stored_bytes / self.frames if self.frames else 0
        for k, v in (("root", str(self.root)), ("format", self.format), ("episodes", f"{self.episodes:,}"), ("frames", f"{self.frames:,}"),
                     ("shards", f"{self.shards:,}"), ("stored", f"{self.stored_bytes / 2**20:,.1f} MiB "
                                                                f"({per_frame / 1024:,.1f} KiB/frame)"),
                     ("fps", f"{self.fps:g}"), ("teacher sha256", self.teacher_sha256 or "-")):
            summary.add_row(k, v)
        fields = Table(title="fields")
        for col, kw in (("name", {}), ("dtype", {}), ("shape", {}), ("codec", {}), ("unit", {}),
                        ("bytes/frame", {"justify": "right"}), ("share", {"justify": "right"})):
            fields.add_column(col, **kw)
        total = sum(f["bytes"] for f in self.fields if f["bytes"] is not None) or 1
        for f in self.fields:
            b = f["bytes"]
            fields.add_row(f["name"], f["dtype"], "x".join(map(str, f["shape"])) or "scalar", f["codec"], f["unit"],
                           "-" if b is None else f"{f['bytes_per_frame']:,.0f}",
                           "-" if b is None else f"{100 * b / total:.1f}%")
        outcomes = Table(title="episode outcomes")
        outcomes.add_column("outcome")
        outcomes.add_column("episodes", justify="right")
        for k, v in sorted(self.outcomes.items()):
            outcomes.add_row(k, str(v))
        return [summary, fields, outcomes]


def dataset_info(root) -> DatasetInfo:
    ds = root if isinstance(root, DatasetReader) else open_dataset(root)
    recorded = ds.manifest.stats.get("index") or {}
    if getattr(ds, "tables_checked", None) == "stamp" and "stored_bytes" in recorded:
        storage = recorded  # written by finalize with the tables: no shard opened or walked
    else:
        storage = storage_summary(ds.loc, [(name, ds.reader(name)) for name in ds.shard_names])
    stored, per_field = int(storage["stored_bytes"]), storage.get("field_bytes")
    n = len(ds)
    fields = []
    for spec in ds.schema:
        b = per_field.get(spec.name) if per_field is not None and ds.shard_names else None
        fields.append({"name": spec.name, "dtype": spec.dtype, "shape": list(spec.shape), "codec": spec.codec,
                       "unit": spec.unit, "bytes": b, "bytes_per_frame": (b / n) if b is not None and n else 0.0})
    outcomes: dict[str, int] = {}
    for o in ds.episodes["outcome"].to_pylist():
        outcomes[o] = outcomes.get(o, 0) + 1
    return DatasetInfo(ds.root, ds.manifest.format, ds.manifest.fps, ds.manifest.teacher_sha256,
                       ds.episodes.num_rows, n, len(ds.shard_names), stored, fields, outcomes)
