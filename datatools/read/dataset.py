"""DriveDataset: a torch Dataset over open_dataset with history windows and pad masks.

History follows LeRobot's delta indices: `history={"lidar.points": [-1, 0]}` gives that field a leading
time axis of 2 frames and a `lidar.points_is_pad` bool mask; frames before the episode's first (or after
its last) repeat the edge frame and are marked as padding. Windows never cross an episode boundary.
"""
from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset as TorchDataset

from datatools.store.reader import Dataset, open_dataset
from schemas import SchemaError

PAD_SUFFIX = "_is_pad"


class DriveDataset(TorchDataset):
    """Samples of a drivekit dataset as dicts of tensors (strings stay str).

    fields     which fields to load (default: all; `exclude_privileged=True` drops ground-truth-only ones)
    history    {field: [delta, ...]} frame offsets relative to the sample, 0 = the sample itself
    trimmed    True (FACTS.md defaults) or {"drop_before_collision": n, "stuck_tail": k}: sample only rows
               kept by outcome trimming; history windows may still reach trimmed frames
    keep_float16  return f16-coded fields (teacher features) as their stored float16, not float32
    episodes   sample only rows of these episode ids (e.g. a train / validation split by episode)
    """

    def __init__(self, root, fields: list[str] | None = None, history: dict[str, list[int]] | None = None,
                 trimmed: bool | dict = False, exclude_privileged: bool = False, keep_float16: bool = False,
                 cache_dir=None, episodes=None):
        self.ds: Dataset = root if isinstance(root, Dataset) else open_dataset(root, cache_dir)
        schema = self.ds.schema
        if fields is None:
            fields = [f.name for f in schema if not (exclude_privileged and f.privileged)]
        for name in fields:
            schema[name]  # SchemaError for an unknown field
        self.fields = list(fields)
        self.keep_float16 = keep_float16
        self.history = {k: [int(d) for d in v] for k, v in (history or {}).items()}
        for name in self.history:
            if name not in self.fields:
                raise SchemaError(f"history for {name!r}, which is not among the loaded fields")
            if not self.history[name]:
                raise SchemaError(f"history for {name!r} is empty")
        if trimmed:
            opts = trimmed if isinstance(trimmed, dict) else {}
            self.anchors = self.ds.trimmed_rows(**opts)
        else:
            self.anchors = np.arange(len(self.ds))
        if episodes is not None:
            ids = self.ds.index["episode_id"].to_numpy(zero_copy_only=False)
            self.anchors = self.anchors[np.isin(ids[self.anchors], np.asarray(list(episodes), dtype=object))]
        # episode bounds of every global row, for clamping history windows
        self._first = np.arange(len(self.ds)) - self.ds.frame
        self._last = np.arange(len(self.ds)) + self.ds.frames_to_end
        groups: dict[tuple[int, ...], list[str]] = {}
        for name in self.fields:
            groups.setdefault(tuple(self.history.get(name, [0])), []).append(name)
        self._groups = groups

    def __len__(self) -> int:
        return len(self.anchors)

    @property
    def schema(self):
        return self.ds.schema

    def global_rows(self, indices) -> np.ndarray:
        return self.anchors[np.asarray(indices, dtype=np.int64)]

    def _read(self, indices) -> tuple[dict, dict, int]:
        """Read every needed frame once, in storage order (whole-chunk copies), and say where each sample's
        frames are: returns (values of the unique rows, per-field row positions per sample, batch size)."""
        g = self.global_rows(indices)
        vals: dict = {}
        where: dict = {}
        for deltas, names in self._groups.items():
            d = np.asarray(deltas)
            want = g[:, None] + d[None, :]
            rows = np.clip(want, self._first[g][:, None], self._last[g][:, None])
            unique, inverse = np.unique(rows.reshape(-1), return_inverse=True)
            got = self.ds.read_fields(names, unique, keep_float16=self.keep_float16)
            windowed = deltas != (0,) or any(n in self.history for n in names)
            inv = inverse.reshape(rows.shape) if windowed else inverse.reshape(-1)
            for n in names:
                v = got[n]
                vals[n] = v if isinstance(v, list) else torch.from_numpy(v)
                where[n] = inv
                if windowed:
                    vals[n + PAD_SUFFIX] = torch.from_numpy(rows != want)
                    where[n + PAD_SUFFIX] = None
        return vals, where, len(g)

    @staticmethod
    def _sample(vals: dict, where: dict, i: int) -> dict:
        out = {}
        for k, v in vals.items():
            w = where[k]
            if w is None:  # pad masks are already per sample
                out[k] = v[i]
            elif isinstance(v, list):
                out[k] = [v[j] for j in w[i]] if np.ndim(w[i]) else v[w[i]]
            elif np.ndim(w[i]):
                out[k] = v[torch.from_numpy(w[i])]
            else:
                out[k] = v[int(w[i])]  # a view: the collate function makes the only copy
        return out

    def read_batch(self, indices) -> dict:
        """A collated batch: tensors with a leading batch axis (lists for strings), in the order asked."""
        vals, where, n = self._read(indices)
        out = {}
        for k, v in vals.items():
            w = where[k]
            if w is None:
                out[k] = v
            elif isinstance(v, list):
                out[k] = [[v[j] for j in row] if np.ndim(row) else v[row] for row in w]
            else:
                out[k] = v[torch.from_numpy(np.asarray(w))]
        return out

    def __getitems__(self, indices) -> list[dict]:
        # the DataLoader fast path: one batched read, then per-sample views for the collate function
        vals, where, n = self._read(indices)
        return [self._sample(vals, where, i) for i in range(n)]

    def __getitem__(self, i: int) -> dict:
        return self.__getitems__([i])[0]
