"""Training-step benchmark: the real training loop (DataLoader workers + ChunkBatchSampler on Zarr shards) vs the
same step on one batch held in memory, measured in one run.

    python bench/train.py [--config configs/distill/driveadapter.yaml] [--batch-size N] [--steps 3]
                          [--workers 2] [--threads N] [--episodes 16] [--data ROOT --teacher PATH.pt]

Prints samples/s of a full training step (forward, the paper's losses, backward, clip, AdamW) for
  baseline  one collated batch reused from memory (no data loading at all)
  loader    distill.train.train on the dataset: the share of step time spent waiting for the next batch is
            the data-loading overhead (goal < 5 %)
  loader alone  the same DataLoader iterated with no model: how much faster than the step data could come
Without --data it first collects a dataset with the real collector (default sensors: four 160 x 96 cameras,
8192 LiDAR points, every teacher tap) driven by a randomly initialised teacher, one frame per policy step so
that an epoch outlasts the timed steps. The first step of every measurement (worker start-up) is not timed.
"""
from __future__ import annotations

import argparse
import functools
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from datatools.collect import CollectConfig, collect, plan_episodes  # noqa: E402
from datatools.read import ChunkBatchSampler, DriveDataset  # noqa: E402
from distill.config import DistillConfig  # noqa: E402
from distill.runs import read_metrics  # noqa: E402
from distill.inputs import TrainCollate, input_fields, model_inputs, target_fields  # noqa: E402
from distill.losses import distill_loss  # noqa: E402
from distill.model import build_distill_model  # noqa: E402
from distill.teacher import RoachNet, load_teacher, save_teacher  # noqa: E402
from distill.teacher.policy import TeacherPolicy  # noqa: E402
from distill.train import train, trained_taps  # noqa: E402
from schemas import ALL_TAPS, FrameSchema, FrameSchemaConfig, configs_dir  # noqa: E402


def make_dataset(root: Path, episodes: int, workers: int) -> Path:
    schema = FrameSchema(FrameSchemaConfig(taps=ALL_TAPS))
    torch.manual_seed(0)
    teacher = root / "teacher.pt"
    sha = save_teacher(teacher, RoachNet(schema.layout), schema.layout, {"data": "random init (bench)"})
    scenarios = ["highway", "merge", "intersection-straight", "roundabout"]
    plans = plan_episodes([(scenarios[i % len(scenarios)], 100 + i) for i in range(episodes)])
    s = collect(root / "ds", plans, CollectConfig(store_every=1, max_steps=60, schema=schema.config),
                functools.partial(TeacherPolicy, str(teacher), num_threads=1), workers=workers, progress=False,
                manifest_extra={"teacher_sha256": sha})
    print(f"collected {s.frames} frames in {s.done} episodes ({s.seconds:.0f} s)")
    return teacher


def in_memory_baseline(config: DistillConfig, data: Path, teacher: Path, steps: int) -> float:
    """samples/s of the training step on one batch read once and kept in memory."""
    ds0 = DriveDataset(data)
    model = build_distill_model(config, load_teacher(teacher, expected_layout=ds0.schema.layout).model,
                                ds0.schema).train()
    fields = input_fields(model.student.fields)
    fields += [n for n in target_fields(config, trained_taps(model), ds0.schema) if n not in fields]
    ds = DriveDataset(data, fields=fields, history=model.student.history_request())
    rows = list(range(min(config.batch_size, len(ds))))
    batch = TrainCollate(ds.schema.layout, fields)(ds.__getitems__(rows))
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=config.optim.lr, weight_decay=config.optim.weight_decay)
    times = []
    for _ in range(steps + 1):
        t0 = time.perf_counter()
        terms = distill_loss(model(model_inputs(batch, model.student.fields)), batch, config)
        opt.zero_grad(set_to_none=True)
        terms["total"].backward()
        torch.nn.utils.clip_grad_norm_(params, config.optim.grad_clip)
        opt.step()
        times.append(time.perf_counter() - t0)
    return len(rows) * steps / sum(times[1:])


def loader_alone(config: DistillConfig, data: Path, teacher: Path, batches: int, workers: int) -> float:
    """samples/s of the training DataLoader with no model behind it."""
    from torch.utils.data import DataLoader

    ds0 = DriveDataset(data)
    model = build_distill_model(config, load_teacher(teacher).model, ds0.schema)
    fields = input_fields(model.student.fields)
    fields += [n for n in target_fields(config, trained_taps(model), ds0.schema) if n not in fields]
    ds = DriveDataset(data, fields=fields, history=model.student.history_request())
    loader = DataLoader(ds, batch_sampler=ChunkBatchSampler(ds, config.batch_size, seed=config.seed),
                        num_workers=workers, collate_fn=TrainCollate(ds.schema.layout, fields),
                        prefetch_factor=4 if workers else None)
    n, t0 = 0, None
    for i, batch in enumerate(loader):
        if i == 0:
            t0 = time.perf_counter()  # after worker start-up
        elif i <= batches:
            n += len(batch["rule_override"])
        else:
            break
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(configs_dir() / "distill" / "driveadapter.yaml"))
    ap.add_argument("--batch-size", type=int, default=None, help="default: the config's")
    ap.add_argument("--steps", type=int, default=3, help="timed steps per measurement (after one untimed)")
    ap.add_argument("--workers", type=int, default=2, help="DataLoader workers")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own)")
    ap.add_argument("--episodes", type=int, default=16, help="episodes to collect when --data is not given")
    ap.add_argument("--data", default=None, help="an existing featurized dataset (needs --teacher)")
    ap.add_argument("--teacher", default=None)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    config = DistillConfig.from_yaml(args.config)
    if args.batch_size:
        config.batch_size = args.batch_size
    with tempfile.TemporaryDirectory(prefix="drivekit-bench-train-") as tmp:
        tmp = Path(tmp)
        if args.data:
            data, teacher = Path(args.data), Path(args.teacher)
        else:
            teacher, data = make_dataset(tmp, args.episodes, args.workers), tmp / "ds"
        frames = len(DriveDataset(data))
        if frames < (args.steps + 1) * config.batch_size:
            print(f"note: {frames} frames < {(args.steps + 1) * config.batch_size} for one epoch of the timed "
                  "steps; epoch restarts add data waits")
        s = train(config, data, teacher, tmp / "run", max_steps=args.steps + 1, workers=args.workers,
                  val_fraction=0.0, trimmed=False, threads=args.threads, progress=False)
        recs = [r for r in read_metrics(tmp / "run" / "metrics.jsonl") if r["split"] == "train"][1:]
        step_s = np.array([r["step_s"] for r in recs])
        data_s = np.array([r["data_s"] for r in recs])
        loader_sps = sum(r["batch"] for r in recs) / step_s.sum()
        base_sps = in_memory_baseline(config, data, teacher, args.steps)
        alone_sps = loader_alone(config, data, teacher, max(args.steps, 4), args.workers)

    print(f"\nconfig {config.name}, batch {config.batch_size}, {args.workers} workers, torch threads "
          f"{torch.get_num_threads()}, {frames} frames, {args.steps} timed steps each")
    print(f"{'measure':<44}{'samples/s':>12}{'vs baseline':>14}")
    print(f"{'train step, one in-memory batch (baseline)':<44}{base_sps:>12.2f}{1.0:>13.2f}x")
    print(f"{'train step, DataLoader on Zarr shards':<44}{loader_sps:>12.2f}{loader_sps / base_sps:>13.2f}x")
    print(f"{'DataLoader alone (no model)':<44}{alone_sps:>12.2f}{alone_sps / base_sps:>13.2f}x")
    share = data_s.sum() / step_s.sum()
    print(f"\nshare of step time waiting for data: {100 * share:.2f} % (goal < 5 %; "
          f"max single wait {data_s.max() * 1e3:.0f} ms of {step_s.mean():.1f} s steps) "
          f"[{'ok' if share < 0.05 else 'MISSED'}]; train() summary: {100 * s.data_wait_share:.2f} %")


if __name__ == "__main__":
    main()
