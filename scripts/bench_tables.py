"""The README's storage and collector tables, rendered from the benchmarks' own --json output.

    python bench/storage.py --episodes 4 --frames 64 --scale 10,100,1000 --json storage.json
    python bench/collect.py --json collect.json
    python scripts/bench_tables.py --storage storage.json --collect collect.json   # print, update README.md

Each table goes between its markers in README.md (`<!-- storage-table:start -->` ... `:end -->`, the same
for `collect-table`), with the command and the machine's load average it was measured under, so no figure
in those tables is typed by hand. A goal is marked met or not met from the figures themselves.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MARKERS = {"storage": ("<!-- storage-table:start -->", "<!-- storage-table:end -->"),
           "collect": ("<!-- collect-table:start -->", "<!-- collect-table:end -->")}


def goal(value: float, at_least: float, unit: str = "x") -> str:
    return f">= {at_least:g}{unit}" + ("" if value >= at_least else ": **not met**")


def shown_command(command: str) -> str:
    """The benchmark's command line as a reader would type it: a path after --json or --out is shown by its file
    name (where one run wrote its figures is that machine's business)."""
    words = command.split(" ")
    return " ".join(Path(w).name if i and words[i - 1] in ("--json", "--out") else w for i, w in enumerate(words))


def _conditions(res: dict) -> str:
    return (f"`{shown_command(res['command'])}`: {res['wall_s'] / 60:.0f} min, load average {res['load_before']:.1f} before and "
            f"{res['load_after']:.1f} after" + (f" on {res['cpus']} CPUs" if "cpus" in res else ""))


def storage_table(res: dict) -> str:
    out = [f"Measured by {_conditions(res)}.", ""]
    if "reads" in res:
        out += ["| measure (format v2) | result | goal |", "|---|---|---|"]
        for cache, rate in res["reads"].items():
            f, nv = rate["folder"], rate["naive"]
            u, c = rate["uniform"] / f, rate["chunk"] / f
            out.append(f"| uniform random full-sample reads (`RandomSampler`, batch {res['batch']}, {res['workers']} workers), "
                       f"torch's default collate, {cache} cache, vs the "
                       f"per-frame folder; vs naive per-item zarr | {u:.1f}x; {rate['uniform'] / nv:.1f}x "
                       f"(v1: {rate['uniform1'] / f:.1f}x; {rate['uniform1'] / nv:.1f}x) | "
                       f"{goal(u, 3)}; {goal(rate['uniform'] / nv, 20)} |")
            if "uniform_batched" in rate:  # figures measured before this row existed have no such key
                ub = rate["uniform_batched"] / f
                out.append(f"| the same uniform batches with `collate_fn=drive_collate` (the batched read is the batch), "
                           f"{cache} cache, vs the folder; vs naive | {ub:.1f}x; {rate['uniform_batched'] / nv:.1f}x | "
                           f"{goal(ub, 3)}; {goal(rate['uniform_batched'] / nv, 20)} |")
            if "uniform_loader" in rate:
                ul = rate["uniform_loader"] / f
                out.append(f"| uniform batches from `DriveDataset.loader(sampler=\"uniform\")` (a fresh permutation per "
                           f"epoch cut into batches), {cache} cache, vs the folder; vs naive | {ul:.1f}x; "
                           f"{rate['uniform_loader'] / nv:.1f}x | {goal(ul, 3)}; {goal(rate['uniform_loader'] / nv, 20)} |")
            out.append(f"| `ChunkBatchSampler` reads (`DriveDataset.loader`) vs the folder, {cache} cache | {c:.1f}x (v1: {rate['chunk1'] / f:.1f}x; "
                       f"float16 features: {rate['chunk16'] / f:.1f}x) | {goal(c, 5)} |")
            ub_rate = f" / {rate['uniform_batched']:.0f}" if "uniform_batched" in rate else ""
            ub_rate += f" / {rate['uniform_loader']:.0f}" if "uniform_loader" in rate else ""
            out.append(f"| samples/s, {cache} cache: uniform{' / uniform with drive_collate' if 'uniform_batched' in rate else ''}"
                       f"{' / uniform from DriveDataset.loader' if 'uniform_loader' in rate else ''} / "
                       f"ChunkBatchSampler / folder / naive | "
                       f"{rate['uniform']:.0f}{ub_rate} / {rate['chunk']:.0f} / {f:.0f} / {nv:.1f} | |")
        fl = res["floor_ms"]
        hot = res["reads"].get("hot") or next(iter(res["reads"].values()))
        floor_rate = res["workers"] * 1e3 / fl["total"]
        out.append(f"| decode floor per sample: zstd + crc32c {fl['inner']:.2f} ms + JPEG {fl['jpeg']:.2f} ms; {res['workers']} cores "
                   f"doing only that vs the folder | {fl['total']:.2f} ms; {floor_rate / hot['folder']:.1f}x | |")
        out.append(f"| one uniform sample read alone, `read_batch([i])` (read + decode + copy) | "
                   f"{fl['read_batch_one']:.2f} ms ({fl['read_batch_one'] / fl['total']:.1f}x the floor) | |")
        rc = res["recipe"]
        rates = rc["rates"]
        fr = rates["folder, RandomSampler"]
        uni = rates["drivekit, RandomSampler (uniform)"] / fr
        chk = rates["drivekit, the recipe's sampler (ChunkBatchSampler)"] / fr
        ubk = "drivekit, RandomSampler (uniform), drive_collate"
        ub = f"; {rates[ubk] / fr:.1f}x" if ubk in rates else ""
        out.append(f"| recipe reads ({rc['fields']} DriveAdapter fields, {rc['history']} with [-1, 0] history), hot cache, "
                   f"vs the folder: uniform{'; uniform with drive_collate' if ub else ''}; the recipe's "
                   f"`ChunkBatchSampler` | {uni:.1f}x{ub}; {chk:.1f}x | |")
        b = res["bytes_per_frame"]
        ratio = {g: v["folder"] / max(v["zarr"], 1) for g, v in b.items()}
        t = b["total (all files)"]
        out.append(f"| BEV masks vs float32 `.npy` per frame | {ratio['bev.masks']:.0f}x smaller | {goal(ratio['bev.masks'], 200)} |")
        out.append(f"| teacher features (float16 + zstd) vs float32 `.npy` | {ratio['teacher features']:.1f}x smaller | "
                   f"{goal(ratio['teacher features'], 2)} |")
        out.append(f"| total per frame, Zarr v2 ({t['folder'] / 1e6:.2f} MB -> {t['zarr'] / 1e3:.0f} KB) | "
                   f"{ratio['total (all files)']:.1f}x smaller | {goal(ratio['total (all files)'], 10)} |")
        if "mcap" in t:
            out.append(f"| total per frame, MCAP | {t['folder'] / t['mcap']:.1f}x smaller | |")
        out.append(f"| measurements, actions, meta | {ratio['measurements, actions, meta']:.1f}x smaller | |")
        w = res["writer_fps"]
        out.append(f"| writer throughput on one core, zarr v2 | {w['DatasetWriter zarr v2']:.1f} frames/s "
                   f"({w['DatasetWriter zarr v2'] / 20:.1f}x a 20 frames/s collector) | {goal(w['DatasetWriter zarr v2'] / 20, 3)} |")
    if res.get("scale"):
        first = res["scale"][0]
        out += ["", "Scale (ms per call, median of 5; N hard-linked copies of one tiny shard, indexed by finalize):", "",
                "| shards | build s | open_dataset | info | episodes --where | one random sample | growth vs "
                f"{first['shards']} shards (open / info / where / sample) |", "|---:|---:|---:|---:|---:|---:|---|"]
        for r in res["scale"]:
            grow = " / ".join(f"x{r[k] / first[k]:.1f}" for k in ("open_ms", "info_ms", "where_ms", "sample_ms"))
            out.append(f"| {r['shards']} | {r['build_s']:.1f} | {r['open_ms']:.1f} | {r['info_ms']:.1f} | "
                       f"{r['where_ms']:.1f} | {r['sample_ms']:.1f} | {grow if r is not first else ''} |")
    return "\n".join(out)


def collect_table(res: dict) -> str:
    out = [f"Measured by {_conditions(res)} ({res['episodes']} episodes of {res['steps']} steps; scaling on "
           f"{2 * res['episodes']}).", "", "| collection | measure | figures | ratio | goal |", "|---|---|---|---|---|"]
    names = {"expert": "expert, no taps",
             "distill": "distillation: teacher, every tap, all sensors (full-length episodes: the expert drives, "
                        "the teacher's outputs are stored)",
             "distill-short": "distillation, the random teacher driving (it leaves the road within 2 s: 4-17 "
                              "stored frames an episode)"}
    for kind in names:
        r = res.get(kind)
        if not r:
            continue
        if "overhead" in r:
            o = r["overhead"]
            out.append(f"| {names[kind]} | logging overhead: writer in a child process vs a null sink, same episodes | "
                       f"{o['writer_s']:.2f} s vs {o['null_s']:.2f} s | {100 * o['overhead']:+.1f}% | <= +10%"
                       f"{'' if o['overhead'] <= 0.10 else ': **not met**'} |")
            out.append(f"| {names[kind]} | the same, writer on a thread of the collector | {o['thread_s']:.2f} s vs "
                       f"{o['null_s']:.2f} s | {100 * o['thread_overhead']:+.1f}% | |")
        if "scaling" in r:
            s = r["scaling"]
            out.append(f"| {names[kind]} | 2 workers vs 1 worker encoding on a thread (one core each) | "
                       f"{s['two_workers_s']:.2f} s vs {s['one_worker_thread_s']:.2f} s | {s['speedup']:.2f}x | "
                       f"{goal(s['speedup'], 1.7)} |")
            out.append(f"| {names[kind]} | 2 workers vs 1 worker with its writer process | {s['two_workers_s']:.2f} s vs "
                       f"{s['one_worker_s']:.2f} s | {s['speedup_vs_process']:.2f}x | |")
    if "memory" in res:
        m = res["memory"]
        out.append(f"| expert | peak RSS, 50 vs 10 episodes (collector / its writer process) | {m['rss_50_mib']:.0f} / "
                   f"{m['writer_50_mib']:.0f} MiB vs {m['rss_10_mib']:.0f} / {m['writer_10_mib']:.0f} MiB | "
                   f"{100 * m['growth']:+.1f}% / {100 * m['writer_growth']:+.1f}% | within 10% |")
    return "\n".join(out)


def replace_between(text: str, markers: tuple[str, str], body: str) -> str:
    start, end = markers
    if text.count(start) != 1 or text.count(end) != 1 or text.index(start) > text.index(end):
        raise SystemExit(f"README.md must hold {start} ... {end} exactly once")
    head, rest = text.split(start, 1)
    return head + start + "\n" + body + "\n" + end + rest.split(end, 1)[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--storage", help="bench/storage.py --json output")
    ap.add_argument("--collect", help="bench/collect.py --json output")
    ap.add_argument("--readme", default=str(ROOT / "README.md"))
    ap.add_argument("--no-readme", action="store_true", help="print only")
    a = ap.parse_args(argv)
    tables = {}
    for key, path, render in (("storage", a.storage, storage_table), ("collect", a.collect, collect_table)):
        if path:
            try:
                tables[key] = render(json.loads(Path(path).read_text()))
            except (OSError, ValueError, KeyError) as e:
                print(f"error: {path}: not a bench/{key}.py --json result ({type(e).__name__}: {e})", file=sys.stderr)
                return 2
    if not tables:
        print("error: give --storage and/or --collect", file=sys.stderr)
        return 2
    for body in tables.values():
        print(body + "\n")
    if not a.no_readme:
        readme = Path(a.readme)
        text = readme.read_text()
        for key, body in tables.items():
            text = replace_between(text, MARKERS[key], body)
        readme.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
