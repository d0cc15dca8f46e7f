"""Distillation training: a student + adapters on a featurized dataset (nanoGPT style, one readable file).

Per batch (paper Sec. 3, losses in distill/losses.py):
    seg, F                   = Student(cameras, LiDAR, odometry)                 frames [-1, 0]
    alpha, beta, {H_i^Adpt}  = DriveAdapter(merge(seg) + route, measurements, F)  frozen teacher + adapters
    L = sum_i w_i sum_n (1 - o_n) SmoothL1(H_i^Adpt[n], H_i^gt[n]) / sum_n (1 - o_n)   masked feature alignment
      + 2.0 mean_n (1 + |s_n|)^3 / 2 KL(Beta_target[n] || Beta_pred[n])                action, through the teacher
      + BCE + dice(seg, ground-truth BEV classes)                                      student BEV
    AdamW(lr 1e-4, weight decay 1e-7), cosine decay over the configured epochs, grad-norm clip 35.

    drivekit distill train CONFIG --data ROOT --teacher PATH.pt --out DIR [--epochs N] [--max-steps N] [--resume]
    torchrun --nproc-per-node 2 -m cli.main distill train CONFIG ...      DDP (gloo on CPU): each rank trains on
                                                                          its share of the batches

The output folder is a run folder of distill/runs.py, the layout teacher BC writes too: last.pt (everything a
resume needs: model, optimizer, scheduler, step, RNG states, config, teacher sha256, frame schema), best.pt
(lowest validation loss; weights only, no optimizer state), config.yaml (the recipe and, under `run:`, the
command's knobs), metrics.jsonl (one record per step, plus validation records), curves/<term>.png, summary.json
and, with TensorBoard installed, tensorboard/ (`tensorboard --logdir <out>/tensorboard`). Checkpoints are
written atomically.
The schedule follows the configured epochs (or `optim.schedule_steps`); --max-steps only stops early, so a run
stopped by --max-steps and resumed takes exactly the steps of an uninterrupted one.
"""
from __future__ import annotations

import hashlib
import math
import os
import sys
import time
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch
import torch.distributed as dist
from torch.optim.swa_utils import AveragedModel
from torch.utils.data import DataLoader, Sampler

from datatools.read import DriveDataset
from datatools.read.samplers import BATCH_SAMPLERS, ChunkBatchSampler
from datatools.store import open_dataset
from schemas.config_loader import differing_keys
from schemas.errors import DrivekitError, NonFiniteValueError

from .checkpoint import RESUME_ONLY, load_checkpoint, save_checkpoint
from .config import RUN_KNOBS, DistillConfig
from .inputs import SKIPPED, TrainCollate, batch_to, input_fields, model_inputs, target_fields
from .losses import distill_loss
from .model import DistillModel, build_distill_model
from .runs import (MetricsLog, RunFolder, StepProgress, cosine_lr_factor, lr_factor, plot_curves, rng_state,
                   seed_everything, set_rng_state, split_episodes, torch_threads)
from .teacher.checkpoint import check_teacher_matches, checkpoint_sha256, load_teacher

__all__ = ["EpochBatches", "TrainError", "TrainSummary", "cosine_lr_factor", "split_episodes", "train",
           "weights_sha256"]


class TrainError(DrivekitError):
    """A training run cannot start or continue as asked (out folder in use, resume mismatch, no data)."""

    exit_code = 2


@dataclass
class TrainSummary:
    out: str
    step: int
    epochs: int
    steps_per_epoch: int
    world_size: int
    train_episodes: list = field(default_factory=list)
    val_episodes: list = field(default_factory=list)
    train_samples: int = 0
    last_train: dict = field(default_factory=dict)  # loss terms of the last step
    last_val: dict = field(default_factory=dict)
    best_val: float | None = None
    samples_per_s: float = 0.0
    data_wait_share: float = 0.0  # share of step time spent waiting for the next batch (first step excluded)
    rank_weight_sha256: list = field(default_factory=list)  # every rank's weights at the end (DDP: all equal)
    skipped_batches: int = 0  # training batches holding NaN/inf, dropped under nonfinite="skip"
    skipped_val_batches: int = 0  # validation batches dropped the same way (summed over validations)
    first_skip: str | None = None  # why the first one was dropped (field, episode, frame)

    def to_dict(self) -> dict:
        return dict(self.__dict__)


# ---------------------------------------------------------------------------------------------- helpers
def weights_sha256(model: torch.nn.Module) -> str:
    """Fingerprint of every parameter and buffer (DDP ranks must end with the same one)."""
    h = hashlib.sha256()
    for name, t in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def parameters_without_gradient(model: DistillModel, batch: dict, config: DistillConfig) -> list[str]:
    """Trainable parameters the recipe's loss never reaches (e.g. the seg head when seg_loss is off): DDP must
    look for unused parameters every step exactly when there are some. Probed in eval mode, so no BatchNorm
    statistic moves."""
    was_training = model.training
    model.eval()
    distill_loss(model(model_inputs(batch, model.student.fields)), batch, config)["total"].backward()
    unused = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    model.zero_grad(set_to_none=True)
    model.train(was_training)
    return unused


def init_student(model: DistillModel, config: DistillConfig) -> dict | None:
    """Copy the trained student of `config.student_checkpoint` (a run folder or checkpoint) into `model.student`;
    returns what was loaded ({path, sha256, step}) for the run's checkpoints, or None without one. One line
    (TrainError) when it is missing, unreadable or of another student architecture."""
    if not config.student_checkpoint:
        return None
    try:
        src = load_checkpoint(config.student_checkpoint)
    except DrivekitError as e:
        raise TrainError(f"student_checkpoint: {e}") from None
    prefix = "student."
    weights = {k[len(prefix):]: v for k, v in src["model"].items() if k.startswith(prefix)}
    try:
        model.student.load_state_dict(weights)
    except RuntimeError as e:
        raise TrainError(f"student_checkpoint {src['path']}: its student does not fit this recipe's "
                         f"({str(e).splitlines()[0]}); the student settings must be the same") from None
    return {"path": src["path"], "sha256": checkpoint_sha256(src["path"]), "step": int(src.get("step", 0))}


class EpochBatches(Sampler[list[int]]):
    """One epoch of a rank's batches: equal counts on every rank (DDP needs it) and `skip` first batches
    (a resumed run starts mid-epoch without reading the batches it already trained on)."""

    def __init__(self, sampler: ChunkBatchSampler, take: int):
        self.sampler, self.take, self.skip = sampler, take, 0

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        self.sampler.set_epoch(epoch)
        self.skip = skip

    def __iter__(self):
        for i, b in enumerate(self.sampler):
            if i >= self.take:
                return
            if i >= self.skip:
                yield b

    def __len__(self) -> int:
        return self.take - self.skip


def trained_taps(model: DistillModel) -> list[str]:
    """Taps the model outputs from a trainable module: the feature-alignment targets."""
    target = [model.config.target_tap] if model.config.target_tap else []
    return list(dict.fromkeys([*target, *model.drive.adapted]))


# ---------------------------------------------------------------------------------------------- training
def train(config: DistillConfig, data: str | os.PathLike, teacher: str | os.PathLike, out: str | os.PathLike, *,
          epochs: int | None = None, max_steps: int | None = None, resume: bool = False, workers: int = 2,
          batch_size: int | None = None, val_fraction: float = 0.1, eval_every: int | None = None,
          checkpoint_every: int | None = None, keep_every: int | None = None, trimmed: bool = True,
          device: str = "cpu", threads: int | None = None, progress: bool = True,
          nonfinite: str = "stop") -> TrainSummary:
    """Train `config` on the dataset at `data` with the frozen `teacher` checkpoint; write into `out`.

    Under torchrun (WORLD_SIZE > 1) every rank runs this function; the global batch (config.batch_size) is
    split between the ranks and rank 0 writes every file. `threads`: torch intra-op threads for the run (on a
    shared or oversubscribed CPU, 1 per process is often several times faster than the default).
    `nonfinite`: a batch holding NaN/inf stops the run ("stop": NonFiniteValueError naming the field, the
    episode and the frame, after saying which checkpoint is kept) or is dropped ("skip": the step is counted,
    the weights are not updated; validation leaves it out); under DDP every rank takes the same decision.
    `keep_every`: also keep the weights of every K-th step and of the last as RUN/steps/step-NNNNNN.pt (weights
    only, as best.pt; an agent drives any of them), to choose a checkpoint afterwards by something other than
    validation loss."""
    if nonfinite not in ("stop", "skip"):
        raise TrainError(f"nonfinite must be 'stop' or 'skip', got {nonfinite!r}")
    if keep_every is not None and keep_every < 1:
        raise TrainError(f"keep_every must be >= 1, got {keep_every}")
    if epochs is not None:
        config = replace(config, epochs=epochs)
    if batch_size is not None:
        config = replace(config, batch_size=batch_size)
    config.validate()
    out = Path(out)

    # ----------------------------------------------------------------- processes
    world = int(os.environ.get("WORLD_SIZE", "1"))
    own_group = world > 1 and not dist.is_initialized()
    if own_group:
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    rank = dist.get_rank() if world > 1 else 0
    main = rank == 0
    dev = torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if device == "cuda" and world > 1 else device)
    try:
        with torch_threads(threads):
            return _train(config, os.fspath(data), Path(teacher), out, epochs=config.epochs, max_steps=max_steps,
                          resume=resume, workers=workers, val_fraction=val_fraction, eval_every=eval_every,
                          checkpoint_every=checkpoint_every, keep_every=keep_every, trimmed=trimmed, dev=dev,
                          progress=progress and main,
                          world=world, rank=rank, nonfinite=nonfinite)
    finally:
        if own_group and dist.is_initialized():
            dist.destroy_process_group()


class _Ranks:
    """The DDP collectives the loop needs, each a no-op in a single process; every rank calls them in the same
    order."""

    def __init__(self, world: int, rank: int):
        self.world, self.rank, self.main = world, rank, rank == 0

    def barrier(self) -> None:
        if self.world > 1:
            dist.barrier()

    def gather(self, obj) -> list:
        if self.world == 1:
            return [obj]
        out = [None] * self.world
        dist.all_gather_object(out, obj)
        return out

    def first_reason(self, reason: str | None) -> str | None:
        """Any rank's reason (the first rank's that has one), the same on every rank."""
        if self.world > 1:
            flag = torch.tensor([1.0 if reason else 0.0])
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
            if flag.item():
                reason = next(r for r in self.gather(reason) if r)
        return reason

    def mean(self, values: dict) -> dict:
        if self.world == 1:
            return values
        keys = sorted(values)
        t = torch.tensor([values[k] for k in keys] + [1.0], dtype=torch.float64)
        dist.all_reduce(t)
        return {k: float(v) for k, v in zip(keys, (t[:-1] / t[-1]).tolist())}

    def sum(self, values: list[float]) -> list[float]:
        if self.world == 1:
            return values
        t = torch.tensor(values, dtype=torch.float64)
        dist.all_reduce(t)
        return t.tolist()

    def sync_buffers(self, model: torch.nn.Module) -> None:
        # DDP broadcasts rank 0's buffers (BatchNorm statistics) before each forward; every rank's own last
        # update is dropped here the same way, so validation and the final weights agree on every rank
        if self.world > 1:
            for b in model.buffers():
                dist.broadcast(b, 0)


class _NonFinite:
    """The `--nan stop|skip` policy: a batch holding NaN/inf stops the run naming the checkpoint kept, or is
    counted and left out."""

    def __init__(self, policy: str, last: Path, saved_step: int | None):
        self.policy, self.last, self.saved_step = policy, last, saved_step
        self.skips = {"training": 0, "validation": 0}
        self.first: str | None = None

    def check(self, reason: str | None, where: str, step: int) -> str | None:
        """`reason` back when the batch is to be left out (None: train on it); raises under "stop"."""
        if reason is None:
            return None
        if self.policy == "stop":
            kept = (f"{self.last} holds step {self.saved_step}" if self.saved_step is not None
                    else "no checkpoint was written")
            raise NonFiniteValueError(f"{reason}; training stopped in the {where} batch after step {step} "
                                      f"({kept}); pass --nan skip to leave such batches out") from None
        self.skips[where] += 1
        self.first = self.first or reason
        return reason


@torch.no_grad()
def validate(model: DistillModel, loader, config: DistillConfig, dev, term_names, ranks: _Ranks,
             nonfinite: _NonFinite, step: int) -> dict:
    """Mean loss terms over the validation batches of every rank ({} without any); batches holding NaN/inf
    follow the run's policy."""
    ranks.sync_buffers(model)
    if loader is None:
        return {}
    model.eval()  # the bare module: ranks may hold different numbers of validation batches
    sums = dict.fromkeys(sorted(term_names), 0.0)  # the same keys on every rank, even one with no batch
    n, bad = 0, None
    for batch in loader:
        if SKIPPED in batch:
            bad = bad or batch[SKIPPED]
            nonfinite.skips["validation"] += nonfinite.policy == "skip"
            continue
        batch = batch_to(batch, dev)
        terms = distill_loss(model(model_inputs(batch, model.student.fields)), batch, config)
        b = len(batch["rule_override"])
        for k, v in terms.items():
            sums[k] += float(v) * b
        n += b
    model.train()
    if bad is not None and nonfinite.policy == "skip":
        nonfinite.first = nonfinite.first or bad
    elif nonfinite.policy == "stop":
        nonfinite.check(ranks.first_reason(bad), "validation", step)
    *totals, n = ranks.sum([*sums.values(), n])
    sums = dict(zip(sums, totals))
    return {k: v / n for k, v in sums.items()} if n else {}


def weight_average(model: torch.nn.Module, decay: float) -> AveragedModel | None:
    """The exponential moving average of `model`'s weights (parameters and buffers; torch's AveragedModel): the
    first update copies the weights, each later one moves the average by (1 - decay) towards them. None when
    `decay` is 0 (off). Integer buffers (BatchNorm's batch counts) take the trained model's value."""
    if not decay:
        return None

    def ema(avg: torch.Tensor, new: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
        if not avg.is_floating_point():
            return new
        return avg + (new - avg) * (1.0 - decay)

    return AveragedModel(model, avg_fn=ema, use_buffers=True)


def resumable_checkpoint(run: RunFolder, config: DistillConfig, teacher_sha: str, teacher_path: Path, world: int,
                         resume: bool, main: bool) -> dict | None:
    """The run's last.pt to continue from (None: a new run); refuses one of another config, teacher or world."""
    if not run.last.exists():
        if resume and main:
            # a status line, on stderr: stdout may be a command's --json answer (drivekit study --json)
            print(f"nothing to resume in {run.root}: starting a new run", file=sys.stderr)
        return None
    out = run.root
    if not resume:
        raise TrainError(f"{out} already holds a training run ({run.LAST}); pass --resume to continue it or "
                         "choose another --out")
    ckpt = load_checkpoint(run.last)
    if not config.same_recipe(ckpt["config"]):
        diff = differing_keys(ckpt["config"], config.to_dict())
        raise TrainError(f"{out} holds a run of another config (differs in {', '.join(diff)}); resume with "
                         "the same config and --epochs, or choose another --out")
    if ckpt["teacher_sha256"] != teacher_sha:
        raise TrainError(f"{out} was trained with teacher sha256 {ckpt['teacher_sha256'][:12]}..., not "
                         f"{teacher_sha[:12]}... ({teacher_path}); resume with that teacher")
    if ckpt["world_size"] != world:
        raise TrainError(f"{out} was trained with {ckpt['world_size']} process(es); resume it with the same "
                         f"number (got {world}) so the batches follow the same order")
    return ckpt


def _train(config, data: str, teacher_path: Path, out: Path, *, epochs, max_steps, resume, workers, val_fraction,
           eval_every, checkpoint_every, trimmed, dev, progress, world, rank, nonfinite="stop",
           keep_every=None) -> TrainSummary:
    run, ranks = RunFolder(out), _Ranks(world, rank)

    # ----------------------------------------------------------------- refuse what cannot work, before writing
    teacher_sha = check_teacher_matches(teacher_path, data)  # one line naming `drivekit featurize` on mismatch
    ckpt = resumable_checkpoint(run, config, teacher_sha, teacher_path, world, resume, ranks.main)
    dataset = open_dataset(data)
    schema = dataset.schema
    loaded = load_teacher(teacher_path, expected_layout=schema.layout)

    # ----------------------------------------------------------------- model and data
    seed_everything(config.seed)
    model = build_distill_model(config, loaded.model, schema).to(dev)
    student_init = init_student(model, config)
    if ckpt is not None and ckpt.get("student_init", {}).get("sha256") != (student_init or {}).get("sha256"):
        raise TrainError(f"{out} started its student from another checkpoint than {config.student_checkpoint} holds "
                         f"now; resume with that one, or choose another --out")
    fields = input_fields(model.student.fields)
    fields += [n for n in target_fields(config, trained_taps(model), schema) if n not in fields]
    history = model.student.history_request()
    train_eps, val_eps = split_episodes(dataset.episodes["episode_id"].to_pylist(), val_fraction)
    if ckpt is not None:
        train_eps, val_eps = ckpt["dataset"]["train_episodes"], ckpt["dataset"]["val_episodes"]
    # the loader hands a batch holding NaN/inf over as a marker; the loop decides (the same on every rank)
    train_ds, val_ds = (DriveDataset(dataset, fields=fields, history=history, trimmed=trimmed, episodes=eps,
                                     nonfinite="skip") for eps in (train_eps, val_eps))
    if len(train_ds) == 0:
        raise TrainError(f"{data}: no training frames ({len(train_eps)} training episodes"
                         f"{', after outcome trimming' if trimmed else ''})")
    rank_batch = max(1, config.batch_size // world)
    batches = BATCH_SAMPLERS[config.sampler]  # chunk blocks (cheap reads) or uniform (the plain baseline)
    sampler = batches(train_ds, rank_batch, shuffle=True, seed=config.seed, num_replicas=world, rank=rank)
    steps_per_epoch = len(batches(train_ds, rank_batch, shuffle=True, seed=config.seed)) // world
    if steps_per_epoch == 0:
        raise TrainError(f"{data}: {len(train_ds)} training frames make fewer batches than the {world} processes")
    epoch_batches = EpochBatches(sampler, steps_per_epoch)
    collate = TrainCollate(schema.layout, fields)
    loader_kw = dict(num_workers=workers, collate_fn=collate, persistent_workers=workers > 0,
                     prefetch_factor=4 if workers > 0 else None)
    loader = DataLoader(train_ds, batch_sampler=epoch_batches, **loader_kw)
    val_loader = None
    if len(val_ds):
        val_loader = DataLoader(val_ds, batch_sampler=ChunkBatchSampler(val_ds, rank_batch, shuffle=False,
                                                                        num_replicas=world, rank=rank), **loader_kw)

    # ----------------------------------------------------------------- optimizer, schedule, DDP, resume
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=config.optim.lr, weight_decay=config.optim.weight_decay)
    total_steps = config.optim.schedule_steps or epochs * steps_per_epoch
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, total_steps, config.optim))
    averaged = weight_average(model, config.optim.ema_decay)
    net = model
    if world > 1:
        probe = collate(train_ds.__getitems__(next(iter(sampler))))
        net = torch.nn.parallel.DistributedDataParallel(
            model, find_unused_parameters=bool(parameters_without_gradient(model, batch_to(probe, dev), config)))
    step, best_val = 0, None
    if ckpt is not None:
        model.load_state_dict(ckpt.get("trained_model", ckpt["model"]))
        if averaged is not None:
            averaged.load_state_dict(ckpt["weight_average"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        set_rng_state(ckpt["rng"][rank] if isinstance(ckpt["rng"], list) else ckpt["rng"])
        step, best_val = int(ckpt["step"]), ckpt.get("best_val")
    stop = total_steps if max_steps is None else min(total_steps, max_steps)

    # ----------------------------------------------------------------- the run folder
    ranks.barrier()  # every rank has passed the checks above before rank 0 writes anything
    log = MetricsLog(run.metrics, enabled=ranks.main, tensorboard_dir=run.tensorboard)
    # the command's knobs that change what the run computes or reads, beside the recipe (and in last.pt)
    knobs = {"val_fraction": val_fraction, "eval_every": eval_every, "checkpoint_every": checkpoint_every,
             "trimmed": trimmed, "workers": workers, "max_steps": max_steps, "nonfinite": nonfinite,
             "world_size": world, "device": str(dev)}
    if ranks.main:
        run.write_config({**config.to_dict(), RUN_KNOBS: knobs})
    log.open(keep_until_step=step if ckpt is not None else -1)
    nan = _NonFinite(nonfinite, run.last, int(ckpt["step"]) if ckpt is not None else None)
    fixed = {"config": config.to_dict(), "teacher_sha256": teacher_sha,
             "teacher": {"path": str(teacher_path), "model_config": loaded.model.config.to_dict(),
                         "bev_layout": loaded.layout.to_dict()},
             "frame_schema": schema.to_dict(), "world_size": world, "run": knobs,
             "dataset": {"root": str(data), "fps": float(dataset.manifest.fps), "train_episodes": train_eps,
                         "val_episodes": val_eps}}
    if student_init is not None:
        fixed["student_init"] = student_init

    def save(best: bool, keep: bool = False) -> None:
        trained = {k: v.detach().cpu() for k, v in model.state_dict().items()}
        state = {"step": step, "epoch": step // steps_per_epoch, **fixed, "best_val": best_val,
                 "model": trained, "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
                 "rng": ranks.gather(rng_state()) if world > 1 else rng_state()}  # a collective: every rank
        if averaged is not None:  # what drives is the average; the trained weights stay for a resume
            state.update(model={k: v.detach().cpu() for k, v in averaged.module.state_dict().items()},
                         trained_model=trained, weight_average=averaged.state_dict())
        if ranks.main:
            save_checkpoint(run.last, state)
            weights = {k: v for k, v in state.items() if k not in RESUME_ONLY}
            if best:
                save_checkpoint(run.best, weights)
            if keep:
                run.steps.mkdir(exist_ok=True)
                save_checkpoint(run.kept(step), weights)
        nan.saved_step = step

    # ----------------------------------------------------------------- the loop
    eval_every = eval_every or steps_per_epoch
    checkpoint_every = checkpoint_every or min(steps_per_epoch, 1000)
    last_train, last_val = {}, {}
    term_names = None  # the loss terms, known after the first step that ran
    wait_s = busy_s = 0.0
    timed_samples = 0
    first_batch = True
    plotted_at = time.monotonic()
    net.train()
    with StepProgress("train", progress, stop, step) as bar:
        while step < stop:
            epoch, skip = divmod(step, steps_per_epoch)
            epoch_batches.set_epoch(epoch, skip)
            it = iter(loader)
            t_ready = time.perf_counter()
            for batch in it:
                t_data = time.perf_counter()
                reason = nan.check(ranks.first_reason(batch.get(SKIPPED)), "training", step)
                if reason is not None:  # dropped: the step is counted (resume and the schedule stay aligned)
                    step += 1
                    with warnings.catch_warnings():  # the scheduler steps without an optimizer step
                        warnings.simplefilter("ignore")
                        scheduler.step()
                    log.write({"split": "skipped", "step": step, "epoch": epoch, "reason": reason})
                else:
                    batch = batch_to(batch, dev)
                    terms = distill_loss(net(model_inputs(batch, model.student.fields)), batch, config)
                    term_names = list(terms)
                    optimizer.zero_grad(set_to_none=True)
                    terms["total"].backward()
                    grad_norm = (torch.nn.utils.clip_grad_norm_(params, config.optim.grad_clip) if params
                                 else torch.zeros(()))
                    lr = scheduler.get_last_lr()[0]
                    optimizer.step()
                    if averaged is not None:
                        averaged.update_parameters(model)
                    scheduler.step()
                    step += 1
                    t_done = time.perf_counter()
                    samples = len(batch["rule_override"]) * world
                    rec_terms = ranks.mean({f"loss/{k}": float(v.detach()) for k, v in terms.items()})
                    data_s, step_s = t_data - t_ready, t_done - t_ready
                    if not first_batch:  # the run's first batch waits for the loader's workers to start
                        wait_s += data_s
                        busy_s += step_s
                        timed_samples += samples
                    first_batch = False
                    last_train = {k.split("/", 1)[1]: v for k, v in rec_terms.items()}
                    log.write({"split": "train", "step": step, "epoch": epoch, "lr": lr, **rec_terms,
                               "grad_norm": float(grad_norm), "batch": samples, "data_s": data_s,
                               "step_s": step_s, "samples_per_s": samples / step_s})
                    bar.update(f"loss {last_train['total']:.4g}  {samples / step_s:.1f} samples/s")
                end_of_epoch = step % steps_per_epoch == 0
                finished = step >= stop
                improved = False
                if (step % eval_every == 0 or end_of_epoch or finished) and term_names is not None:
                    last_val = validate(model if averaged is None else averaged.module, val_loader, config, dev,
                                        term_names, ranks, nan, step)
                    if last_val:
                        log.write({"split": "val", "step": step, "epoch": epoch,
                                   **{f"loss/{k}": v for k, v in last_val.items()}})
                        # a NaN validation loss is never the best (NaN < x is False, but None < NaN was taken)
                        improved = math.isfinite(last_val["total"]) and (best_val is None
                                                                         or last_val["total"] < best_val)
                        best_val = last_val["total"] if improved else best_val
                keep = keep_every is not None and (step % keep_every == 0 or finished)
                if step % checkpoint_every == 0 or end_of_epoch or finished or improved or keep:
                    save(best=improved, keep=keep)
                    # plotting costs about a second: at the end, and at checkpoints a minute apart
                    if ranks.main and (finished or time.monotonic() - plotted_at > 60):
                        plot_curves(run.metrics, run.curves)
                        plotted_at = time.monotonic()
                if finished:
                    break
                t_ready = time.perf_counter()
            del it
    log.close()

    # ----------------------------------------------------------------- every rank ends with the same weights
    ranks.sync_buffers(model)
    hashes = ranks.gather(weights_sha256(model))
    summary = TrainSummary(out=str(out), step=step, epochs=epochs, steps_per_epoch=steps_per_epoch,
                           world_size=world, train_episodes=train_eps, val_episodes=val_eps,
                           train_samples=len(train_ds), last_train=last_train, last_val=last_val, best_val=best_val,
                           samples_per_s=timed_samples / busy_s if busy_s else 0.0,
                           data_wait_share=wait_s / busy_s if busy_s else 0.0, rank_weight_sha256=hashes,
                           skipped_batches=nan.skips["training"], skipped_val_batches=nan.skips["validation"],
                           first_skip=nan.first)
    if ranks.main:
        run.write_summary(summary.to_dict())
    if len(set(hashes)) != 1:
        raise TrainError(f"DDP ranks ended with different weights ({', '.join(h[:12] for h in hashes)})")
    return summary
