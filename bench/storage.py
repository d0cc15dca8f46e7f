"""Storage benchmark: drivekit shards vs a DriveAdapter-style per-frame folder, measured in one run.

    python bench/storage.py [--episodes 4 --frames 64 --workers 2 --batch 32 --out DIR]

Prints three tables (every ratio is against a baseline measured in the same run):
  1. bytes per frame per field: zarr (and mcap when available) vs the folder (PNG per camera, float32 .npy
     BEV and features, JSON measurements); goals: BEV >= 200x smaller, features >= 2x, total >= 10x
  2. random reads of full training samples through DriveDataset + ChunkBatchSampler with DataLoader
     workers, vs the folder read the same way, and vs naive per-item zarr indexing; goals >= 5x, >= 10x
  3. writer throughput on one core vs a collector's stored frame rate (20 frames/s); goal >= 3x
Frames are synthetic (schemas.synthetic): post-ReLU float32 taps, BEV masks with lanes, route and boxes.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset as TorchDataset, RandomSampler

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from datatools.read import DriveDataset  # noqa: E402
from datatools.store import DatasetWriter, EpisodeMeta, EpisodeOutcome, format_available, open_dataset  # noqa: E402
from datatools.store.zarr_shard import CHUNK_BYTES, IMAGE_CODECS  # noqa: E402
from schemas import FrameSchema  # noqa: E402
from schemas.synthetic import synthetic_episode  # noqa: E402

COLLECTOR_FPS = 20.0


# ------------------------------------------------------------------------------------------ baseline
def folder_write(root: Path, schema: FrameSchema, episodes: list[list[dict]]) -> None:
    """DriveAdapter-style: one folder per frame, PNG per camera, float32 .npy per array, JSON for the rest."""
    for ep in episodes:
        for fr in ep:
            d = root / fr["episode_id"] / f"{int(fr['step']):05d}"
            d.mkdir(parents=True, exist_ok=True)
            meas = {}
            for spec in schema:
                v = fr[spec.name]
                if spec.codec in IMAGE_CODECS:
                    cv2.imwrite(str(d / f"{spec.name}.png"), cv2.cvtColor(v, cv2.COLOR_RGB2BGR))
                elif spec.name == "bev.masks" or spec.name.startswith("teacher.cnn") or spec.name == "lidar.points" \
                        or spec.name in ("teacher.latent", "teacher.policy_head"):
                    np.save(d / f"{spec.name}.npy", np.asarray(v, np.float32))
                else:
                    meas[spec.name] = v if isinstance(v, str) else np.asarray(v).tolist()
            (d / "measurements.json").write_text(json.dumps(meas))


class FolderDataset(TorchDataset):
    def __init__(self, root: Path, schema: FrameSchema):
        self.frames = sorted(p for p in root.glob("*/*") if p.is_dir())
        self.schema = schema

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, i):
        d = self.frames[i]
        meas = json.loads((d / "measurements.json").read_text())
        out = {}
        for spec in self.schema:
            if spec.codec in IMAGE_CODECS:
                bgr = cv2.imread(str(d / f"{spec.name}.png"))
                out[spec.name] = torch.from_numpy(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
            elif (d / f"{spec.name}.npy").exists():
                out[spec.name] = torch.from_numpy(np.load(d / f"{spec.name}.npy"))
            elif spec.dtype == "str":
                out[spec.name] = meas[spec.name]
            else:
                out[spec.name] = torch.as_tensor(np.asarray(meas[spec.name], dtype=spec.np_dtype))
        return out


class NaiveZarrDataset(TorchDataset):
    """What a first zarr loader does: `array[row]` per field per sample."""

    def __init__(self, root: str):
        self.ds = open_dataset(root)
        self.root = root
        self._arrays = None

    def __len__(self):
        return len(self.ds)

    def __getitem__(self, i):
        import zarr
        from datatools.store.zarr_shard import decode_image
        if self._arrays is None:
            self._arrays = {}
        shard, row = self.ds.shard_names[self.ds.shard_of[i]], int(self.ds.row[i])
        if shard not in self._arrays:
            self._arrays[shard] = zarr.open_group(str(Path(self.root) / "shards" / shard), mode="r")
        g = self._arrays[shard]
        out = {}
        for spec in self.ds.schema:
            v = g[spec.name][row]
            if isinstance(v, np.ndarray) and v.dtype == object:
                v = v.item()
            if spec.codec in IMAGE_CODECS:
                v = decode_image(bytes(v), spec.shape)
            if spec.dtype == "str":
                out[spec.name] = str(v)
            else:
                out[spec.name] = torch.as_tensor(np.asarray(v).astype(spec.np_dtype))
        return out


# ------------------------------------------------------------------------------------------ measures
def dir_bytes(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())


def field_bytes_zarr(root: Path) -> dict[str, int]:
    out: dict[str, int] = {}
    for shard in (root / "shards").glob("*.zarr"):
        for arr in shard.iterdir():
            if arr.is_dir():
                out[arr.name] = out.get(arr.name, 0) + dir_bytes(arr)
    return out


def field_bytes_folder(root: Path, schema: FrameSchema) -> dict[str, int]:
    out = {s.name: 0 for s in schema}
    for f in root.rglob("*"):
        if f.is_file():
            name = f.name.rsplit(".", 1)[0]
            out[name if name in out else "measurements.json"] = out.get(
                name if name in out else "measurements.json", 0) + f.stat().st_size
    return out


def codec_table(episodes: list[list[dict]]) -> None:
    """The codec alternatives for the big fields, measured on these frames (what zarr_shard.py chose from)."""
    from numcodecs import Blosc, Zstd
    frames = episodes[0][:16]
    fields = {"bev.masks": np.stack([f["bev.masks"] for f in frames[:4]]),
              "teacher.cnn0 (f16)": np.stack([f["teacher.cnn0"] for f in frames]).astype(np.float16),
              "lidar.points": np.stack([f["lidar.points"] for f in frames])}
    codecs = {"zstd 1": Zstd(1), "zstd 3": Zstd(3), "blosc zstd bitshuffle": Blosc("zstd", 3, Blosc.BITSHUFFLE),
              "blosc zstd shuffle": Blosc("zstd", 3, Blosc.SHUFFLE),
              "blosc lz4 shuffle": Blosc("lz4", 5, Blosc.SHUFFLE)}
    chosen = {"bev.masks": "zstd 3", "teacher.cnn0 (f16)": "zstd 1", "lidar.points": "zstd 1"}
    print("\n1b. codec alternatives (encode and decode time per frame, median of 5; * = used)")
    print(f"{'field':20s} {'codec':24s} {'ratio':>8s} {'encode ms':>10s} {'decode ms':>10s}")
    for name, x in fields.items():
        for cname, c in codecs.items():
            t_enc, t_dec = [], []
            for _ in range(5):
                t = time.perf_counter()
                enc = c.encode(x)
                t_enc.append(time.perf_counter() - t)
                t = time.perf_counter()
                c.decode(enc)
                t_dec.append(time.perf_counter() - t)
            mark = "*" if chosen[name] == cname else " "
            print(f"{name:20s} {mark}{cname:23s} {x.nbytes / len(enc):7.1f}x "
                  f"{np.median(t_enc) / len(x) * 1e3:10.3f} {np.median(t_dec) / len(x) * 1e3:10.3f}")


def write_dataset(root: str, schema, episodes, fmt: str) -> float:
    t = time.perf_counter()
    with DatasetWriter(root, schema, format=fmt, max_shard_frames=4096) as w:
        for i, ep in enumerate(episodes):
            w.begin_episode(EpisodeMeta(ep[0]["episode_id"], "synthetic", i))
            for fr in ep:
                w.write_frame(fr)
            w.end_episode(EpisodeOutcome("success", 1.0, len(ep)))
    return time.perf_counter() - t


def drop_from_page_cache(root: Path) -> None:
    """Evict this benchmark's own files from the page cache (posix_fadvise DONTNEED): a cold read."""
    for f in root.rglob("*"):
        if f.is_file():
            fd = os.open(f, os.O_RDONLY)
            try:
                os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
            finally:
                os.close(fd)


def loader_rate(make_loader, batches: int, cold_root: Path | None = None, warm: int = 2) -> float:
    """Samples per second over `batches` batches after `warm` warm-up batches (worker start-up excluded);
    epochs repeat as needed. cold_root: evict those files from the page cache after the warm-up."""
    loader = make_loader()
    n, seen, t0 = 0, 0, None
    while t0 is None or seen < warm + batches:
        for batch in loader:
            seen += 1
            if seen == warm:
                if cold_root is not None:
                    drop_from_page_cache(cold_root)
                t0 = time.perf_counter()
            elif seen > warm:
                n += len(batch["step"])
            if seen >= warm + batches:
                break
    return n / (time.perf_counter() - t0)


def group_of(name: str) -> str:
    if name.startswith("camera.") and name.endswith(".image"):
        return "cameras (4 x RGB)"
    if name == "bev.masks":
        return "bev.masks"
    if name.startswith("teacher.cnn") or name in ("teacher.latent", "teacher.policy_head"):
        return "teacher features"
    if name == "lidar.points":
        return "lidar.points"
    return "measurements, actions, meta"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--frames", type=int, default=64, help="frames per episode")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--read-batches", type=int, default=12, help="batches timed per read measurement")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved repetitions of the read measurements")
    ap.add_argument("--out", default=None, help="work folder (default: a temp folder, removed afterwards)")
    a = ap.parse_args(argv)

    work = Path(a.out or tempfile.mkdtemp(prefix="drivekit-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    schema = FrameSchema()
    print(f"generating {a.episodes} x {a.frames} synthetic frames ...", flush=True)
    episodes = [synthetic_episode(schema, f"ep{i:03d}", a.frames, seed=i) for i in range(a.episodes)]
    n = a.episodes * a.frames
    for d in ("zarr", "mcap", "folder"):
        shutil.rmtree(work / d, ignore_errors=True)

    # --- 3. writer throughput, one core
    cpus = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(cpus)})
    try:
        t_zarr = write_dataset(str(work / "zarr"), schema, episodes, "zarr")
        t_mcap = write_dataset(str(work / "mcap"), schema, episodes, "mcap") if format_available("mcap") else None
        t0 = time.perf_counter()
        folder_write(work / "folder", schema, episodes)
        t_folder = time.perf_counter() - t0
    finally:
        os.sched_setaffinity(0, cpus)

    # --- 1. bytes
    zb = field_bytes_zarr(work / "zarr")
    fb = field_bytes_folder(work / "folder", schema)
    mb_total = dir_bytes(work / "mcap") if t_mcap is not None else None
    groups: dict[str, list[int]] = {}
    for spec in schema:
        g = groups.setdefault(group_of(spec.name), [0, 0])
        g[0] += zb.get(spec.name, 0)
        g[1] += fb.get(spec.name, 0)
    groups["measurements, actions, meta"][1] += fb.get("measurements.json", 0)
    z_total, f_total = dir_bytes(work / "zarr"), dir_bytes(work / "folder")
    print(f"\n1. bytes per frame ({n} frames; zarr chunks ~{CHUNK_BYTES >> 20} MiB decoded)")
    print(f"{'field':32s} {'folder':>12s} {'zarr':>12s} {'ratio':>9s}")
    for g, (zv, fv) in groups.items():
        print(f"{g:32s} {fv / n:12,.0f} {zv / n:12,.0f} {fv / max(zv, 1):8.1f}x")
    print(f"{'total (all files)':32s} {f_total / n:12,.0f} {z_total / n:12,.0f} {f_total / z_total:8.1f}x")
    if mb_total is not None:
        print(f"{'total mcap':32s} {f_total / n:12,.0f} {mb_total / n:12,.0f} {f_total / mb_total:8.1f}x")
    codec_table(episodes)

    # --- 2. random reads
    torch.set_num_threads(1)
    kw = dict(num_workers=a.workers, persistent_workers=a.workers > 0)
    batches = max(4, int(a.read_batches))
    dd = DriveDataset(str(work / "zarr"))
    dd16 = DriveDataset(str(work / "zarr"), keep_float16=True)
    fd = FolderDataset(work / "folder", schema)
    nz = NaiveZarrDataset(str(work / "zarr"))
    readers = {
        "folder": lambda: DataLoader(fd, batch_size=a.batch, sampler=RandomSampler(fd), **kw),
        "naive": lambda: DataLoader(nz, batch_size=a.batch, sampler=RandomSampler(nz), **kw),
        "uniform": lambda: DataLoader(dd, batch_size=a.batch, sampler=RandomSampler(dd), **kw),
        "chunk": lambda: dd.loader(a.batch, num_workers=a.workers, seed=0),
        "chunk16": lambda: dd16.loader(a.batch, num_workers=a.workers, seed=0),
    }
    roots = {"folder": work / "folder", "naive": work / "zarr", "uniform": work / "zarr", "chunk": work / "zarr",
             "chunk16": work / "zarr"}
    labels = {"folder": "per-frame folder (PNG + .npy + JSON), RandomSampler",
              "naive": "naive zarr, array[row] per field, RandomSampler",
              "uniform": "DriveDataset, RandomSampler, default collate",
              "chunk": "DriveDataset.loader (ChunkBatchSampler, drive_collate)",
              "chunk16": "DriveDataset.loader, float16 features"}
    for cache in ("hot", "cold"):
        # rounds interleave the readers so that load from other processes hits them alike; median per reader
        runs: dict[str, list[float]] = {k: [] for k in readers}
        for _ in range(a.rounds):
            for k, f in readers.items():
                runs[k].append(loader_rate(f, batches if k != "naive" else max(2, batches // 4),
                                           cold_root=roots[k] if cache == "cold" else None))
        rate = {k: float(np.median(v)) for k, v in runs.items()}
        print(f"\n2{'ab'[cache == 'cold']}. random reads of full training samples, {cache} page cache "
              f"({len(schema.names)} fields, batch {a.batch}, {a.workers} DataLoader workers, "
              f"median of {a.rounds} interleaved rounds)")
        print(f"{'reader':56s} {'samples/s':>10s} {'vs folder':>10s} {'vs naive':>9s}")
        for k, v in rate.items():
            print(f"{labels[k]:56s} {v:10.1f} {v / rate['folder']:9.1f}x {v / rate['naive']:8.1f}x")

    # --- 3.
    print(f"\n3. writer throughput, one core ({n} frames, with validation, encoding, commit and index)")
    print(f"{'writer':32s} {'frames/s':>10s} {'vs collector ' + str(int(COLLECTOR_FPS)) + ' fps':>20s}")
    for label, t in (("per-frame folder", t_folder), ("DatasetWriter zarr", t_zarr), ("DatasetWriter mcap", t_mcap)):
        if t is not None:
            print(f"{label:32s} {n / t:10.1f} {n / t / COLLECTOR_FPS:19.1f}x")
    if a.out is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
