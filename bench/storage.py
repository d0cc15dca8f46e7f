"""Storage benchmark: drivekit shards vs a DriveAdapter-style per-frame folder, measured in one run.

    python bench/storage.py [--episodes 4 --frames 64 --workers 2 --batch 32 --out DIR] [--scale 10,100,1000]
                            [--json results.json]   (then: python scripts/bench_tables.py --storage results.json)
    python bench/storage.py --quick                 (every table at toy size, a minute or two: a smoke run)

Prints (every ratio is against a baseline measured in the same run):
  1. bytes per frame per field: zarr format v2 (and v1, and mcap when available) vs the folder (PNG per
     camera, float32 .npy BEV and features, JSON measurements); goals: masks >= 200x smaller, features >= 2x,
     total >= 10x
  2. random reads of full training samples with 2 DataLoader workers: uniform random batches (torch
     RandomSampler, what a user does) first, with torch's default collate and then with drive_collate (the same
     batches; the batched read is handed over as the batch), then DriveDataset.loader (ChunkBatchSampler), for format v2 and
     v1, vs the folder read the same way and vs naive per-item zarr indexing; goals: uniform >= 3x the folder
     and >= 20x naive, ChunkBatchSampler >= 5x the folder. Hot page cache, then cold: this benchmark's own
     files evicted with posix_fadvise(POSIX_FADV_DONTNEED) before each cold measurement (not
     /proc/sys/vm/drop_caches, which would empty the cache of everything else running on the machine),
     each cold measurement reading at most one epoch so that no sample is read twice. Beside the read rows:
     the decode floor, `workers` cores doing nothing but decode (zstd + crc32c, JPEG) of full samples.
  2c. the decode floor per step: decoding one full sample alone (zstd + crc32c of its inner chunks, JPEG of
     its cameras), no I/O, no DataLoader: the most a core can read
  2d. recipe reads: the fields (and [-1, 0] history) the DriveAdapter recipe trains on (what
     distill.inputs.input_fields and target_fields name for configs/distill/driveadapter.yaml), from drivekit
     (uniform, and the recipe's own ChunkBatchSampler) and from the folder
  3. writer throughput on one core vs a collector's stored frame rate (20 frames/s); goal >= 3x
  4. (--scale) open_dataset, info, episodes --where and one random sample on synthetic datasets of 10, 100
     and 1000 shards: time per call and how it grows. The N shards are hard-linked copies of one tiny
     shard (one episode of 8 frames, one 64x48 camera, 64 LiDAR points), each with its own zarr.json (episode
     ids made unique), indexed by finalize_dataset: only metadata is written, so 1000 shards cost seconds.
Frames are synthetic (schemas.synthetic): post-ReLU float32 taps, BEV masks with lanes, route and boxes.
--json writes every figure; scripts/bench_tables.py renders them into README.md between markers.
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

import zarr  # noqa: E402

from datatools.inspect import dataset_info  # noqa: E402
from datatools.read import DriveDataset, drive_collate  # noqa: E402
from datatools.store import (DatasetWriter, EpisodeMeta, EpisodeOutcome, filter_table, finalize_dataset,  # noqa: E402
                             format_available, open_dataset)
from datatools.store.base import IMAGE_CODECS  # noqa: E402
from datatools.store.images import decode_image  # noqa: E402
from datatools.store.zarr import ZarrShardReaderV2  # noqa: E402
from datatools.store.zarr.v1_writer import CHUNK_BYTES  # noqa: E402
from datatools.store.zarr.v2_layout import chunk_key, decode_inner  # noqa: E402
from distill.config import DistillConfig  # noqa: E402
from distill.inputs import input_fields, target_fields  # noqa: E402
from distill.student.model import student_fields  # noqa: E402
from schemas import FrameSchema, FrameSchemaConfig  # noqa: E402
from schemas.frame import CameraConfig  # noqa: E402
from schemas.synthetic import synthetic_episode  # noqa: E402

from benchutil import parse_args_with_quick  # noqa: E402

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
    def __init__(self, root: Path, schema: FrameSchema, fields=None, history=None):
        self.frames = sorted(p for p in root.glob("*/*") if p.is_dir())
        self.schema = schema
        self.fields = list(fields or schema.names)
        self.history = history or {}

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, i):
        out = self._frame(i, self.fields)
        hist = [n for n in self.fields if self.history.get(n)]
        if hist:  # the previous frame of the same episode (the edge frame repeated at the start)
            j = i - 1 if i > 0 and self.frames[i - 1].parent == self.frames[i].parent else i
            prev = self._frame(j, hist)
            for n in hist:
                out[n] = [prev[n], out[n]] if isinstance(out[n], str) else torch.stack([prev[n], out[n]])
        return out

    def _frame(self, i, names):
        d = self.frames[i]
        meas = json.loads((d / "measurements.json").read_text())
        out = {}
        for spec in (self.schema[n] for n in names):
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
        if self._arrays is None:
            self._arrays = {}
        shard, row = self.ds.shard_names[self.ds.shard_of[i]], int(self.ds.row[i])
        if shard not in self._arrays:
            self._arrays[shard] = zarr.open_group(str(Path(self.root) / "shards" / shard), mode="r")
        g = self._arrays[shard]
        out = {}
        v2 = g.attrs["drivekit"]["shard_version"] == 2
        for spec in self.ds.schema:
            v = g[spec.name][row]
            if isinstance(v, np.ndarray) and v.dtype == object:
                v = v.item()
            if v2 and spec.codec in IMAGE_CODECS:  # the JPEG bytes: slot[:length]
                v = np.asarray(v)[: int(g[spec.name + ".length"][row])]
            if spec.codec in IMAGE_CODECS:
                v = decode_image(bytes(v), spec.shape)
            if spec.dtype == "str":
                out[spec.name] = g.attrs["drivekit"]["categories"][spec.name][int(v)] if v2 else str(v)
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
            if arr.is_dir():  # a v2 image's `.length` array counts with its image
                name = arr.name[:-len(".length")] if arr.name.endswith(".image.length") else arr.name
                out[name] = out.get(name, 0) + dir_bytes(arr)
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
    """The codec alternatives for the big fields, measured on these frames (what the Zarr shards chose from)."""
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


def write_dataset(root: str, schema, episodes, fmt: str, **shard_options) -> float:
    t = time.perf_counter()
    with DatasetWriter(root, schema, format=fmt, max_shard_frames=4096, shard_options=shard_options) as w:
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


def loader_rate(make_loader, batches: int, cold_root: Path | None = None, warm: int = 2,
                epoch: int | None = None) -> float:
    """Samples per second over `batches` batches after `warm` warm-up batches (worker start-up excluded);
    epochs repeat as needed (hot cache). cold_root: evict those files from the page cache before the loader
    starts, warm up one batch, and time at most the rest of that first epoch (`epoch` samples), so every
    timed sample comes from disk (the workers' prefetched batches were read after the eviction too)."""
    if cold_root is not None:
        drop_from_page_cache(cold_root)
        warm = 1
    loader = make_loader()
    if cold_root is not None and epoch is not None:
        batch = loader.batch_size or len(next(iter(loader.batch_sampler)))
        batches = max(1, min(batches, epoch // batch - warm))
    n, seen, t0 = 0, 0, None
    while t0 is None or seen < warm + batches:
        for b in loader:
            seen += 1
            if seen == warm:
                t0 = time.perf_counter()
            elif seen > warm:
                n += len(next(v for v in b.values() if not isinstance(v, str)))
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


def recipe_fields(schema: FrameSchema) -> tuple[list[str], dict]:
    """The fields and history windows distill trains the DriveAdapter recipe on (configs/distill/driveadapter.yaml)."""
    cfg = DistillConfig.from_yaml(Path(__file__).resolve().parent.parent / "configs" / "distill" / "driveadapter.yaml")
    st = cfg.student
    sf = student_fields(schema, st.use_lidar, st.use_cameras)
    fields = input_fields(sf)
    taps = [t for t in schema.config.taps]
    fields += [n for n in target_fields(cfg, taps, schema) if n not in fields]
    static = (".intrinsics", ".extrinsics", ".distortion")
    history = {n: [-1, 0] for n in sf if not n.endswith(static)} if st.history else {}
    return fields, history


def decode_floor(root: Path, rows: np.ndarray) -> tuple[float, float, float]:
    """ms per full sample to decode its stored bytes alone, (inner chunks: crc32c + zstd, JPEG, total):
    the bytes are read into memory first, so no I/O, no DataLoader, no copy into the batch is counted."""
    ds = open_dataset(str(root))
    blobs = []  # per sample: [(plan, inner chunk bytes)], jpeg fields marked
    for g in rows:
        r = ds.reader(int(ds.shard_of[g]))
        assert isinstance(r, ZarrShardReaderV2)
        row = int(ds.row[g])
        items = []
        for name, plan in r.plans.items():
            o = row // plan.outer_rows
            idx = r._outer_index(name, o)
            off, nb = (int(x) for x in idx[row - o * plan.outer_rows])
            with open(Path(r.path) / name / chunk_key(plan, o), "rb") as f:
                f.seek(off)
                items.append((plan, f.read(nb)))
        blobs.append(items)
    t0 = time.perf_counter()
    decoded = [[(p, decode_inner(p, b)) for p, b in items] for items in blobs]
    t1 = time.perf_counter()
    lengths = [{p.field: int(v) for p, v in items if p.role == "length"} for items in decoded]
    t2 = time.perf_counter()
    for items, ln in zip(decoded, lengths):
        for p, v in items:
            if p.role == "image":
                cv2.imdecode(v[: ln[p.field]], cv2.IMREAD_COLOR)
    t3 = time.perf_counter()
    n = len(rows)
    return (t1 - t0) / n * 1e3, (t3 - t2) / n * 1e3, (t1 - t0 + t3 - t2) / n * 1e3


def scale_table(work: Path, counts: list[int]) -> list[dict]:
    """Time per call of open / info / episodes --where / one random sample on datasets of N shards, built
    from hard-linked copies of one tiny shard (each copy's zarr.json its own file, with unique episode ids)."""
    schema = FrameSchema(FrameSchemaConfig(cameras=(CameraConfig("front", 64, 48),), lidar_max_points=64,
                                           taps=("latent",)))
    base = work / "scale-template"
    shutil.rmtree(base, ignore_errors=True)
    write_dataset(str(base), schema, [synthetic_episode(schema, "tpl", 8, seed=1)], "zarr")
    (template,) = (base / "shards").iterdir()
    print("\n4. scale: per call, on synthetic datasets of N shards (hard-linked copies of one shard of 1 episode "
          "x 8 frames; median of 5 calls)")
    print(f"{'shards':>7s} {'build s':>8s} {'open_dataset ms':>16s} {'info ms':>9s} {'episodes --where ms':>20s} "
          f"{'one random sample ms':>21s}")
    rows: list[dict] = []
    for n in counts:
        root = work / f"scale-{n}"
        shutil.rmtree(root, ignore_errors=True)
        t_build = time.perf_counter()
        (root / "shards").mkdir(parents=True)
        shutil.copy(base / "dataset.json", root / "dataset.json")
        doc = json.loads((template / "zarr.json").read_text())
        for k in range(n):
            dst = root / "shards" / f"w00-{k:06d}-{k:08x}.zarr"
            shutil.copytree(template, dst, copy_function=os.link)  # chunk files shared, no bytes copied
            meta = doc["attributes"]["drivekit"]
            for e in meta["episodes"]:
                e["meta"]["episode_id"] = f"ep{k:06d}"
            meta["categories"]["episode_id"] = [f"ep{k:06d}"]
            (dst / "zarr.json").unlink()  # a link to the template's: replace it, never write through it
            (dst / "zarr.json").write_text(json.dumps(doc))
        finalize_dataset(str(root))
        t_build = time.perf_counter() - t_build
        rng = np.random.default_rng(0)

        def med(fn):
            ts = []
            for _ in range(5):
                t = time.perf_counter()
                fn()
                ts.append(time.perf_counter() - t)
            return float(np.median(ts)) * 1e3
        t_open = med(lambda: open_dataset(str(root)))
        t_info = med(lambda: dataset_info(str(root)))
        t_where = med(lambda: filter_table(open_dataset(str(root)).episodes, "seed >= 0 and outcome == 'success'"))
        ds = open_dataset(str(root))
        assert ds.tables_checked == "stamp" and len(ds) == 8 * n, (ds.tables_checked, len(ds))
        t_sample = med(lambda: ds.read_fields(schema.names, [int(rng.integers(len(ds)))]))
        row = {"shards": n, "build_s": t_build, "open_ms": t_open, "info_ms": t_info, "where_ms": t_where,
               "sample_ms": t_sample}
        rows.append(row)
        first = rows[0]
        grow = "" if n == first["shards"] else "   " + " / ".join(
            f"x{row[k] / first[k]:.1f}" for k in ("open_ms", "info_ms", "where_ms", "sample_ms")) + \
            f" for x{n // first['shards']} shards"
        print(f"{n:7d} {t_build:8.1f} {t_open:16.1f} {t_info:9.1f} {t_where:20.1f} {t_sample:21.2f}{grow}", flush=True)
        shutil.rmtree(root, ignore_errors=True)
    shutil.rmtree(base, ignore_errors=True)
    return rows


QUICK = dict(episodes=2, frames=12, batch=4, read_batches=2, rounds=1, scale="10")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--frames", type=int, default=64, help="frames per episode")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--read-batches", type=int, default=12, help="batches timed per read measurement")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved repetitions of the read measurements")
    ap.add_argument("--caches", default="hot,cold", help="page-cache states to measure reads in")
    ap.add_argument("--scale", default="", help="shard counts for the scale table, e.g. 10,100,1000 (default: skip)")
    ap.add_argument("--out", default=None, help="work folder (default: a temp folder, removed afterwards)")
    ap.add_argument("--only-scale", action="store_true", help="print the scale table only")
    ap.add_argument("--json", default=None, help="write every figure to this JSON file (for scripts/bench_tables.py)")
    a = parse_args_with_quick(ap, QUICK, argv)

    t_start = time.perf_counter()
    work = Path(a.out or tempfile.mkdtemp(prefix="drivekit-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    res: dict = {"command": " ".join(["python bench/storage.py"] + list(sys.argv[1:] if argv is None else argv)),
                 "cpus": len(os.sched_getaffinity(0)), "load_before": os.getloadavg()[0]}
    if a.only_scale:
        res["scale"] = scale_table(work, [int(x) for x in (a.scale or "10,100,1000").split(",")])
        finish(res, a, work, t_start)
        return
    schema = FrameSchema()
    print(f"generating {a.episodes} x {a.frames} synthetic frames ...", flush=True)
    episodes = [synthetic_episode(schema, f"ep{i:03d}", a.frames, seed=i) for i in range(a.episodes)]
    n = a.episodes * a.frames
    res.update(frames=n, batch=a.batch, workers=a.workers)
    for d in ("zarr", "zarr-v1", "mcap", "folder"):
        shutil.rmtree(work / d, ignore_errors=True)

    # --- 3. writer throughput, one core
    cpus = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(cpus)})
    try:
        t_zarr = write_dataset(str(work / "zarr"), schema, episodes, "zarr")
        t_zarr1 = write_dataset(str(work / "zarr-v1"), schema, episodes, "zarr", format_version=1)
        t_mcap = write_dataset(str(work / "mcap"), schema, episodes, "mcap") if format_available("mcap") else None
        t0 = time.perf_counter()
        folder_write(work / "folder", schema, episodes)
        t_folder = time.perf_counter() - t0
    finally:
        os.sched_setaffinity(0, cpus)

    # --- 1. bytes
    zb = field_bytes_zarr(work / "zarr")
    zb1 = field_bytes_zarr(work / "zarr-v1")
    fb = field_bytes_folder(work / "folder", schema)
    mb_total = dir_bytes(work / "mcap") if t_mcap is not None else None
    groups: dict[str, list[int]] = {}
    for spec in schema:
        g = groups.setdefault(group_of(spec.name), [0, 0, 0])
        g[0] += zb.get(spec.name, 0)
        g[1] += fb.get(spec.name, 0)
        g[2] += zb1.get(spec.name, 0)
    groups["measurements, actions, meta"][1] += fb.get("measurements.json", 0)
    z_total, f_total, z1_total = dir_bytes(work / "zarr"), dir_bytes(work / "folder"), dir_bytes(work / "zarr-v1")
    groups["total (all files)"] = [z_total, f_total, z1_total]
    res["bytes_per_frame"] = {g: {"zarr": zv / n, "folder": fv / n, "zarr_v1": z1 / n} for g, (zv, fv, z1) in groups.items()}
    if mb_total is not None:
        res["bytes_per_frame"]["total (all files)"]["mcap"] = mb_total / n
    print(f"\n1. bytes per frame ({n} frames; zarr v2: one frame per inner chunk, v1: chunks ~{CHUNK_BYTES >> 20} MiB)")
    print(f"{'field':32s} {'folder':>12s} {'zarr v2':>12s} {'ratio':>9s} {'zarr v1':>12s} {'ratio':>9s}")
    for g, (zv, fv, z1) in groups.items():
        print(f"{g:32s} {fv / n:12,.0f} {zv / n:12,.0f} {fv / max(zv, 1):8.1f}x {z1 / n:12,.0f} {fv / max(z1, 1):8.1f}x")
    if mb_total is not None:
        print(f"{'total mcap':32s} {f_total / n:12,.0f} {mb_total / n:12,.0f} {f_total / mb_total:8.1f}x")
    codec_table(episodes)

    # --- 2c first: the decode floor, printed beside the read rows
    torch.set_num_threads(1)
    rows = np.random.default_rng(1).choice(n, size=min(n, 64), replace=False)
    inner, jpeg, total = decode_floor(work / "zarr", rows)
    one = DriveDataset(str(work / "zarr"))
    for r in rows[:4]:
        one.read_batch([int(r)])  # readers opened, indexes parsed: what a worker has done after its first batch
    t = time.perf_counter()
    for r in rows:
        one.read_batch([int(r)])
    full = (time.perf_counter() - t) / len(rows) * 1e3
    floor_rate = a.workers * 1e3 / total
    res["floor_ms"] = {"inner": inner, "jpeg": jpeg, "total": total, "read_batch_one": full}

    # --- 2. random reads
    kw = dict(num_workers=a.workers, persistent_workers=a.workers > 0)
    batches = max(2, int(a.read_batches))
    dd = DriveDataset(str(work / "zarr"))
    dd1 = DriveDataset(str(work / "zarr-v1"))
    dd16 = DriveDataset(str(work / "zarr"), keep_float16=True)
    fd = FolderDataset(work / "folder", schema)
    nz = NaiveZarrDataset(str(work / "zarr"))
    readers = {
        "uniform": lambda: DataLoader(dd, batch_size=a.batch, sampler=RandomSampler(dd), **kw),
        "uniform_batched": lambda: DataLoader(dd, batch_size=a.batch, sampler=RandomSampler(dd),
                                              collate_fn=drive_collate, **kw),
        "uniform_loader": lambda: dd.loader(a.batch, num_workers=a.workers, sampler="uniform", seed=0),
        "uniform1": lambda: DataLoader(dd1, batch_size=a.batch, sampler=RandomSampler(dd1), **kw),
        "chunk": lambda: dd.loader(a.batch, num_workers=a.workers, seed=0),
        "chunk1": lambda: dd1.loader(a.batch, num_workers=a.workers, seed=0),
        "chunk16": lambda: dd16.loader(a.batch, num_workers=a.workers, seed=0),
        "folder": lambda: DataLoader(fd, batch_size=a.batch, sampler=RandomSampler(fd), **kw),
        "naive": lambda: DataLoader(nz, batch_size=a.batch, sampler=RandomSampler(nz), **kw),
    }
    roots = {"folder": work / "folder", "naive": work / "zarr", "uniform": work / "zarr",
             "uniform_batched": work / "zarr", "uniform_loader": work / "zarr", "chunk": work / "zarr",
             "chunk16": work / "zarr", "uniform1": work / "zarr-v1", "chunk1": work / "zarr-v1"}
    labels = {"uniform": "v2 DriveDataset, RandomSampler (uniform), default collate",
              "uniform_batched": "v2 DriveDataset, RandomSampler (uniform), drive_collate",
              "uniform_loader": "v2 DriveDataset.loader, uniform batches (UniformBatchSampler)",
              "uniform1": "v1 DriveDataset, RandomSampler (uniform), default collate",
              "chunk": "v2 DriveDataset.loader (ChunkBatchSampler)",
              "chunk1": "v1 DriveDataset.loader (ChunkBatchSampler)",
              "chunk16": "v2 DriveDataset.loader, float16 features",
              "folder": "per-frame folder (PNG + .npy + JSON), RandomSampler",
              "naive": "naive zarr v2, array[row] per field, RandomSampler"}
    res["reads"] = {}
    for cache in a.caches.split(","):
        # rounds interleave the readers so that load from other processes hits them alike; median per reader
        runs: dict[str, list[float]] = {k: [] for k in readers}
        for _ in range(a.rounds):
            for k, f in readers.items():
                runs[k].append(loader_rate(f, batches if k != "naive" else max(2, batches // 4),
                                           cold_root=roots[k] if cache == "cold" else None, epoch=n))
        rate = {k: float(np.median(v)) for k, v in runs.items()}
        res["reads"][cache] = rate
        how = ("hot page cache" if cache == "hot" else
               "cold page cache: the reader's files evicted (posix_fadvise DONTNEED) before it starts, "
               "at most one epoch timed")
        print(f"\n2{'ab'[cache == 'cold']}. random reads of full training samples, {how} ({len(schema.names)} "
              f"fields, batch {a.batch}, {a.workers} DataLoader workers, median of {a.rounds} interleaved rounds)")
        print(f"{'reader':60s} {'samples/s':>10s} {'vs folder':>10s} {'vs naive':>9s}")
        for k, v in rate.items():
            print(f"{labels[k]:60s} {v:10.1f} {v / rate['folder']:9.1f}x {v / rate['naive']:8.1f}x")
        print(f"{'decode floor: ' + str(a.workers) + ' cores only decoding (zstd + JPEG, no I/O)':60s} {floor_rate:10.1f} "
              f"{floor_rate / rate['folder']:9.1f}x {floor_rate / rate['naive']:8.1f}x")

    print(f"\n2c. decode floor, one process, one sample at a time ({len(rows)} random samples)")
    print(f"{'step':60s} {'ms/sample':>10s} {'samples/s/core':>15s}")
    for label, ms in (("inner chunks: crc32c + zstd (every field)", inner), ("JPEG decode (4 cameras)", jpeg),
                      ("decode floor (the two)", total), ("DriveDataset.read_batch([i]) (read + decode + copy)", full)):
        print(f"{label:60s} {ms:10.2f} {1e3 / ms:15.0f}")

    # --- 2d. recipe reads
    fields, history = recipe_fields(schema)
    rd = DriveDataset(str(work / "zarr"), fields=fields, history=history)
    rf = FolderDataset(work / "folder", schema, fields=fields, history=history)
    rr = {"drivekit, RandomSampler (uniform)":
          lambda: DataLoader(rd, batch_size=a.batch, sampler=RandomSampler(rd), **kw),
          "drivekit, RandomSampler (uniform), drive_collate":
          lambda: DataLoader(rd, batch_size=a.batch, sampler=RandomSampler(rd), collate_fn=drive_collate, **kw),
          "drivekit, the recipe's sampler (ChunkBatchSampler)": lambda: rd.loader(a.batch, num_workers=a.workers, seed=0),
          "folder, RandomSampler": lambda: DataLoader(rf, batch_size=a.batch, sampler=RandomSampler(rf), **kw)}
    runs = {k: [] for k in rr}
    for _ in range(a.rounds):
        for k, f in rr.items():
            runs[k].append(loader_rate(f, batches))
    rates = {k: float(np.median(v)) for k, v in runs.items()}
    base = rates["folder, RandomSampler"]
    res["recipe"] = {"fields": len(fields), "history": len(history), "rates": rates}
    print(f"\n2d. recipe reads, hot cache: the {len(fields)} fields the DriveAdapter recipe trains on, "
          f"{len(history)} with [-1, 0] history ({a.workers} workers, median of {a.rounds} interleaved rounds)")
    print(f"{'reader':60s} {'samples/s':>10s} {'vs folder':>10s}")
    for k, v in rates.items():
        print(f"{k:60s} {v:10.1f} {v / base:9.1f}x")

    # --- 3.
    res["writer_fps"] = {label: n / t for label, t in (("per-frame folder", t_folder), ("DatasetWriter zarr v2", t_zarr),
                                                       ("DatasetWriter zarr v1", t_zarr1), ("DatasetWriter mcap", t_mcap))
                         if t is not None}
    print(f"\n3. writer throughput, one core ({n} frames, with validation, encoding, statistics, commit and index)")
    print(f"{'writer':32s} {'frames/s':>10s} {'vs collector ' + str(int(COLLECTOR_FPS)) + ' fps':>20s}")
    for label, fps in res["writer_fps"].items():
        print(f"{label:32s} {fps:10.1f} {fps / COLLECTOR_FPS:19.1f}x")

    if a.scale:
        res["scale"] = scale_table(work, [int(x) for x in a.scale.split(",")])
    finish(res, a, work, t_start)


def finish(res: dict, a, work: Path, t_start: float) -> None:
    res["wall_s"] = time.perf_counter() - t_start
    res["load_after"] = os.getloadavg()[0]
    print(f"\n{res['wall_s']:.0f} s; load average {res['load_before']:.1f} before, {res['load_after']:.1f} after "
          f"({res['cpus']} CPUs)")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    if a.out is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
