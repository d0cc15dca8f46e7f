"""Behaviour cloning of the rule-based expert: the Roach teacher on privileged BEV + measurements.

Data comes from collected shards through datatools.read only. The label of a frame is the expert's action:
`action.expert` where `action.has_expert` (DAgger: the expert labelled a state the teacher drove into),
else `action.teacher_native` (expert-driven data: the driver's own action, before the safety rule, is the
expert's). With a in [-1, 1]^2 the native (accel, steer) label and (alpha, beta) the teacher's Beta:

    u      = clamp((a + 1) / 2, eps, 1 - eps)                       label in the Beta's support
    nll:   L = -1/N sum_n sum_d log Beta(u_nd; alpha_nd, beta_nd) - w_H H
    kl:    L =  1/N sum_n sum_d KL(Beta(1 + u (k - 2), 1 + (1 - u)(k - 2)) || Beta(alpha_nd, beta_nd)) - w_H H
           (a target Beta of concentration k whose mode is the label)
    H      = 1/N sum_n sum_d entropy(Beta(alpha_nd, beta_nd))        keeps the Beta from collapsing

Both losses were measured on the same real collection (36 expert episodes of the default benchmark's train
split, 2872 train / 923 held-out frames, 4 epochs, same seed, batches and schedule; then 18 held-out eval
episodes closed loop):

    loss   val |accel mode - expert|  val |steer mode - expert|  DS teacher  DS teacher + rule
    kl     0.249 0.251 0.235 0.234    0.062 0.018 0.036 0.023    47.8        35.5
    nll    0.285 0.267 0.237 0.305    0.047 0.071 0.016 0.013    29.2        50.6

KL is the default (`loss: nll` in the YAML switches): closed loop the two are level within the noise of 18
episodes (mean DS 41.7 vs 39.9), but NLL's acceleration error jumps between epochs. The likelihood of the
expert's saturated actions (full brake, clamped to eps) grows without bound as the Beta turns J-shaped
(alpha < 1), and the mode of a J-shaped Beta is the edge: the teacher then brakes or accelerates fully. KL to a
target of bounded concentration has no such reward, and matches the KL form of DriveAdapter's action loss.

Three choices make BC learn in the few thousand steps a CPU affords (each measured, see the functions):
Roach's orthogonal init (`roach_init`), the measurement encoder's first weights scaled by the data's spread
(`scale_measurement_init`), and the previous action swapped between samples (`shuffle_previous_action`).

Training is nanoGPT style and uses the toolkit it shares with distillation (distill/runs.py): AdamW, linear
warmup + cosine decay (to `optim.final_lr_fraction` of the peak), grad-norm clip, seeded, validation split by
episode, and one run folder OUT: the resumable state OUT/last.pt (weights, optimizer, step, RNG states) written
atomically every `checkpoint_every` steps and at every epoch end, the teacher checkpoint OUT/teacher.pt
(`save_teacher`, with provenance) at every epoch end, OUT/config.yaml, OUT/metrics.jsonl and OUT/curves/.
"""
from __future__ import annotations

import json
import math
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from torch.distributions import Beta, kl_divergence

from datatools.read import ChunkBatchSampler, DriveDataset
from schemas.actions import beta_mode
from schemas.config_loader import differing_keys
from schemas.errors import DrivekitError, SchemaError, disk_full, is_disk_full

from ..runs import (MetricsLog, RunFolder, StepProgress, lr_factor, plot_curves, rng_state, save_state,
                    set_rng_state, split_episodes)
from ..config import RUN_KNOBS
from .checkpoint import load_teacher, save_teacher
from .config import TeacherTrainConfig
from .model import RoachNet

FIELDS = ["bev.masks", "measurements", "action.teacher_native", "action.expert", "action.has_expert"]
STATE_FORMAT = "drivekit.teacher-train-state"
# the recipe fields that change what training computes: a resumed run must have the same
RECIPE_KEYS = ("bev_layout", "batch_size", "seed", "action_eps", "entropy_weight", "optim", "loss",
               "target_concentration", "val_fraction", "trim", "prev_action_shuffle")
PREV_ACTION = slice(0, 3)  # measurements 0-2: the previous throttle, steer, brake


class TrainStateError(DrivekitError):
    """A training state on disk belongs to another run (other data or recipe) or cannot be read."""

    exit_code = 4


# ---------------------------------------------------------------------------------------------- data
def expert_labels(batch: dict) -> torch.Tensor:
    """(B, 2) native (accel, steer) labels: the expert's where it labelled the frame, else the driver's own."""
    throttle, steer, brake = batch["action.expert"].float().unbind(-1)
    expert_native = torch.stack([torch.where(brake > 0, -brake, throttle), steer], dim=-1)
    has = batch["action.has_expert"].bool().unsqueeze(-1)
    return torch.where(has, expert_native, batch["action.teacher_native"].float()).clamp(-1, 1)


@dataclass
class BCData:
    """Train / validation views of every data root, split by episode."""

    roots: list[str]
    train: list[DriveDataset]
    val: list[DriveDataset]
    layout: object
    val_episodes: int = 0
    train_episodes: int = 0

    @staticmethod
    def open(roots, cfg: TeacherTrainConfig) -> "BCData":
        roots = [str(r) for r in roots]
        if not roots:
            raise SchemaError("teacher training needs at least one --data ROOT")
        train, val, layout = [], [], None
        n_val = n_train = 0
        for root in roots:
            ds = DriveDataset(root, fields=FIELDS, trimmed=cfg.trim)
            if layout is None:
                layout = ds.schema.layout
            elif ds.schema.layout != layout:
                raise SchemaError(f"{root}: BEV layout {ds.schema.layout.name!r} differs from {layout.name!r} of "
                                  f"{roots[0]}; train on data of one layout")
            if len(ds) == 0:
                raise SchemaError(f"{root}: no frames to train on (empty dataset, or every row trimmed)")
            ids = ds.ds.index["episode_id"].to_numpy(zero_copy_only=False)[ds.anchors]
            episodes = sorted(set(ids))
            # the split distillation uses: the same episode is held out in every round of DAgger
            held = set(split_episodes(episodes, cfg.val_fraction)[1])
            train.append(DriveDataset(ds.ds, fields=FIELDS, trimmed=cfg.trim, episodes=set(episodes) - held))
            if held:
                val.append(DriveDataset(ds.ds, fields=FIELDS, trimmed=cfg.trim, episodes=held))
            n_val += len(held)
            n_train += len(episodes) - len(held)
        return BCData(roots, train, val, layout, n_val, n_train)

    @property
    def train_frames(self) -> int:
        return sum(len(d) for d in self.train)

    @property
    def val_frames(self) -> int:
        return sum(len(d) for d in self.val)

    def train_batches(self, epoch: int, batch_size: int, seed: int) -> list[tuple[int, list[int]]]:
        """This epoch's batches of every root, interleaved in a seeded order (the same on a resumed run)."""
        out = []
        for i, ds in enumerate(self.train):
            sampler = ChunkBatchSampler(ds, batch_size, shuffle=True, seed=seed + 7919 * i)
            sampler.set_epoch(epoch)
            out += [(i, b) for b in sampler]
        order = np.random.default_rng([seed, epoch, 1]).permutation(len(out))
        return [out[j] for j in order]

    def val_batches(self, batch_size: int) -> list[tuple[int, list[int]]]:
        return [(i, b) for i, ds in enumerate(self.val) for b in ChunkBatchSampler(ds, batch_size, shuffle=False)]


def _prefetched(datasets: list[DriveDataset], batches):
    """Read batch k + 1 on a thread while batch k trains (shard decoding and torch both release the GIL)."""
    with ThreadPoolExecutor(1, thread_name_prefix="drivekit-bc-read") as pool:
        pending = None
        for which, rows in batches:
            fut = pool.submit(datasets[which].read_batch, rows)
            if pending is not None:
                yield pending.result()
            pending = fut
        if pending is not None:
            yield pending.result()


def roach_init(model: RoachNet) -> None:
    """Roach's own initialisation (stable-baselines3 PPO): orthogonal weights, gain sqrt(2) for every hidden
    conv and linear, 0.01 for the Beta heads, 1 for the value output; zero biases.

    PyTorch's default init shrinks a ReLU stack's activations about 2x per layer: after Roach's six convs the
    BEV feature is ~30x smaller than the measurement feature (rms 0.014 vs 0.43 measured on real frames) and
    BC barely moves the conv stack in the steps a CPU affords; orthogonal sqrt(2) keeps every tap at rms ~0.5."""
    heads = {id(m) for h in (model.alpha_head, model.beta_head) for m in h.modules()}
    value_out = model.value_head[-1]
    for m in model.modules():
        if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear)):
            gain = 0.01 if id(m) in heads else 1.0 if m is value_out else math.sqrt(2)
            torch.nn.init.orthogonal_(m.weight, gain)
            torch.nn.init.zeros_(m.bias)


def scale_measurement_init(model: RoachNet, data: BCData) -> list[float]:
    """Divide the measurement encoder's first weights by each measurement's spread in the training data.

    The teacher reads raw measurements (speed in m/s up to ~25, previous steer within +-0.2): at the default
    init the speed alone sets the measurement feature, which then drowns the BEV features in the latent and
    makes BC learn steering from the route slowly. Scaling the initial weights is input normalisation
    folded into the first layer, so the network and its inputs stay exactly Roach's."""
    vals = np.concatenate([d.ds.read_field("measurements", d.anchors) for d in data.train])
    std = np.clip(vals.std(0), 0.05, None).astype(np.float32)
    with torch.no_grad():
        model.measurement_encoder[0].weight.div_(torch.from_numpy(std))
    return [float(x) for x in std]


def shuffle_previous_action(meas: torch.Tensor, share: float, seed: int) -> torch.Tensor:
    """Give `share` of the samples another sample's previous action (seeded: a resumed run draws the same).

    The rule-based expert never reads its previous action, yet consecutive actions are close, so a BC teacher
    that sees the previous action learns to copy it and, driving itself, feeds its own steer back until it
    leaves the road (measured: steer 0.01 -> 0.41 in 12 steps on intersection-left). Swapping the previous
    action between samples keeps its marginal distribution, so the input stays in range, and removes the
    information, so the teacher reads the BEV and the speed instead."""
    if share <= 0:
        return meas
    g = torch.Generator().manual_seed(seed)
    n = meas.shape[0]
    take = torch.rand(n, generator=g) < share
    donor = torch.randperm(n, generator=g)
    out = meas.clone()
    out[take, PREV_ACTION] = meas[donor[take], PREV_ACTION]
    return out


# ---------------------------------------------------------------------------------------------- loss
def bc_loss(alpha: torch.Tensor, beta: torch.Tensor, native: torch.Tensor, cfg: TeacherTrainConfig) -> dict:
    """The BC terms of the module docstring for (B, 2) Beta parameters and (B, 2) native labels."""
    u = ((native + 1) / 2).clamp(cfg.action_eps, 1 - cfg.action_eps)
    dist = Beta(alpha, beta)
    if cfg.loss == "nll":
        main = -dist.log_prob(u).sum(-1).mean()
    else:
        k = cfg.target_concentration
        target = Beta(1 + u * (k - 2), 1 + (1 - u) * (k - 2))
        main = kl_divergence(target, dist).sum(-1).mean()
    entropy = dist.entropy().sum(-1).mean()
    return {"loss": main - cfg.entropy_weight * entropy, "main": main, "entropy": entropy}


def beta_mode_native(alpha: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """The action the teacher drives with (schemas.actions.beta_to_native), in torch."""
    return beta_mode(alpha, beta) * 2 - 1


# ---------------------------------------------------------------------------------------------- state
def _save_state(path: Path, model, opt, step: int, run_key: dict) -> None:
    save_state(path, {"format": STATE_FORMAT, "run": run_key, "step": step, "rng": rng_state(),
                      "model": model.state_dict(), "optimizer": opt.state_dict()})


def _load_state(path: Path, run_key: dict) -> dict:
    try:
        st = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a truncated or foreign file
        raise TrainStateError(f"{path}: not a readable training state ({type(e).__name__}); delete it or train "
                              "with --no-resume") from None
    if not isinstance(st, dict) or st.get("format") != STATE_FORMAT:
        raise TrainStateError(f"{path}: not a drivekit teacher training state; delete it or use --no-resume")
    if st["run"] != run_key:
        diff = differing_keys(st["run"], run_key)
        raise TrainStateError(f"{path}: belongs to a run with other {', '.join(diff)}; pass --no-resume to start "
                              "over or choose another --out")
    return st


# ---------------------------------------------------------------------------------------------- training
@dataclass
class TrainResult:
    checkpoint: str
    sha256: str
    steps: int
    epochs: int
    train_frames: int
    val_frames: int
    seconds: float
    resumed_from: int = 0  # the step a resumed run started at (0: fresh)
    finished: bool = True  # False when stopped by max_steps
    history: list = field(default_factory=list)  # the epoch records (also in metrics.jsonl)

    @property
    def run(self) -> RunFolder:
        return RunFolder(Path(self.checkpoint).parent)

    @property
    def metrics(self) -> str:
        return str(self.run.metrics)

    @property
    def curves(self) -> str:
        return str(self.run.curves)

    @property
    def final(self) -> dict:
        return self.history[-1] if self.history else {}

    @property
    def validation(self) -> dict:
        """The last epoch's validation figures (loss/main, error/accel_l1, error/steer_l1), {} without any."""
        return {k: v for k, v in self.final.items() if k.startswith(("loss/", "error/"))}


@torch.no_grad()
def evaluate_bc(model: RoachNet, data: BCData, cfg: TeacherTrainConfig) -> dict:
    """Held-out loss and mean |mode - label| per action dim."""
    if not data.val:
        return {}
    was_training = model.training
    model.eval()
    n, loss, err = 0, 0.0, torch.zeros(2)
    for batch in _prefetched(data.val, data.val_batches(cfg.batch_size)):
        out = model(batch["bev.masks"], batch["measurements"])
        label = expert_labels(batch)
        b = label.shape[0]
        loss += float(bc_loss(out["alpha"], out["beta"], label, cfg)["main"]) * b
        err += (beta_mode_native(out["alpha"], out["beta"]) - label).abs().sum(0)
        n += b
    model.train(was_training)
    return {"loss/main": loss / n, "error/accel_l1": float(err[0]) / n, "error/steer_l1": float(err[1]) / n}


def train_teacher(data_roots, out, cfg: TeacherTrainConfig | None = None, *, epochs: int | None = None,
                  init_from=None, resume: bool = True, max_steps: int | None = None, progress: bool = True,
                  num_threads: int | None = None) -> TrainResult:
    """Train (or continue training) a teacher on `data_roots` into the run folder `out` (OUT/teacher.pt).

    init_from   a teacher checkpoint to start from (DAgger's warm start); its optimizer state is not kept
    resume      continue from OUT/last.pt when it exists (same data, recipe and epochs), at its step
    max_steps   stop after this many optimizer steps in total (the state is saved; a later call resumes)
    """
    t0 = time.perf_counter()
    cfg = cfg or TeacherTrainConfig.from_yaml()
    epochs = int(epochs or cfg.epochs)
    if epochs < 1:
        raise SchemaError("--epochs must be >= 1")
    if num_threads:
        torch.set_num_threads(num_threads)
    run = RunFolder(out)
    if run.root.is_file():
        raise SchemaError(f"--out {run.root} is a file; the teacher is trained into a run folder "
                          f"(its checkpoint is {run.root}/{run.TEACHER})")

    # ----------------------------------------------------------------- data, model, optimizer
    data = BCData.open(data_roots, cfg)
    torch.manual_seed(cfg.seed)
    model = RoachNet(data.layout)
    meas_scale = None
    if init_from is not None:
        model.load_state_dict(load_teacher(init_from, expected_layout=data.layout).model.state_dict())
    else:
        roach_init(model)
        meas_scale = scale_measurement_init(model, data)
    model.train()
    o = cfg.optim
    opt = torch.optim.AdamW(model.parameters(), lr=o.lr, weight_decay=o.weight_decay)
    steps_per_epoch = len(data.train_batches(0, cfg.batch_size, cfg.seed))
    total = epochs * steps_per_epoch

    # ----------------------------------------------------------------- resume or start over
    recipe = {k: v for k, v in json.loads(json.dumps(cfg.to_dict())).items() if k in RECIPE_KEYS}
    run_key = {"data": [str(Path(r).resolve()) if "://" not in r else r for r in data.roots], "recipe": recipe,
               "epochs": epochs, "steps_per_epoch": steps_per_epoch, "init_from": str(init_from) if init_from else None}
    step = resumed_from = 0
    if resume and run.last.exists():
        st = _load_state(run.last, run_key)
        model.load_state_dict(st["model"])
        opt.load_state_dict(st["optimizer"])
        set_rng_state(st["rng"])
        step = resumed_from = int(st["step"])
    provenance = {"data_roots": run_key["data"], "epochs": epochs, "steps_per_epoch": steps_per_epoch,
                  "train_frames": data.train_frames, "val_frames": data.val_frames,
                  "train_episodes": data.train_episodes, "val_episodes": data.val_episodes,
                  "config": json.loads(json.dumps(cfg.to_dict())), "init_from": run_key["init_from"], "loss": cfg.loss,
                  "measurement_init_scale": meas_scale}
    kept = {"state": resumed_from if resumed_from else None, "checkpoint": None}

    def save_checkpoint(epoch_record: dict | None) -> str:
        sha_ = save_teacher(run.teacher, model, data.layout, {**provenance, "step": step,
                                                              "metrics": epoch_record or {}})
        kept["checkpoint"] = f" (epoch {epoch_record['epoch']})" if epoch_record else ""
        return sha_

    def save_training_state() -> None:
        _save_state(run.last, model, opt, step, run_key)
        kept["state"] = step

    # ----------------------------------------------------------------- the loop
    sha, stopped = "", False
    log = MetricsLog(run.metrics)
    try:
        run.write_config({**replace(cfg, epochs=epochs).to_dict(),
                          RUN_KNOBS: {"data": run_key["data"], "init_from": run_key["init_from"], "max_steps": max_steps,
                                      "steps_per_epoch": steps_per_epoch}})
        # records a killed run wrote after its last saved state are trained again: dropped; a fresh run starts over
        history = [r for r in log.open(keep_until_step=step if resumed_from else -1) if r.get("split") == "val"]
        with StepProgress("train teacher", progress, total, resumed_from) as bar:
            seen, t_log = 0, time.perf_counter()
            for epoch in range(step // steps_per_epoch if steps_per_epoch else 0, epochs):
                batches = data.train_batches(epoch, cfg.batch_size, cfg.seed)[step - epoch * steps_per_epoch:]
                for batch in _prefetched(data.train, batches):
                    if max_steps is not None and step >= max_steps:
                        stopped = True
                        break
                    for g in opt.param_groups:
                        g["lr"] = o.lr * lr_factor(step, total, o)
                    meas = shuffle_previous_action(batch["measurements"].float(), cfg.prev_action_shuffle,
                                                   cfg.seed * 1_000_003 + step)
                    out_ = model(batch["bev.masks"], meas)
                    terms = bc_loss(out_["alpha"], out_["beta"], expert_labels(batch), cfg)
                    opt.zero_grad(set_to_none=True)
                    terms["loss"].backward()
                    grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), o.grad_clip)
                    opt.step()
                    step += 1
                    seen += len(batch["measurements"])
                    info = None
                    if step % cfg.log_every == 0 or step == total:
                        now = time.perf_counter()
                        fps = seen / max(1e-9, now - t_log)
                        seen, t_log = 0, now
                        log.write({"split": "train", "step": step, "epoch": epoch, "lr": opt.param_groups[0]["lr"],
                                   "loss/total": terms["loss"].item(), "loss/main": terms["main"].item(),
                                   "loss/entropy": terms["entropy"].item(), "grad_norm": float(grad_norm),
                                   "frames_per_s": fps})
                        info = f"loss {terms['loss'].item():.3f}  {fps:.0f} frames/s"
                    bar.update(info)
                    if step % cfg.checkpoint_every == 0:
                        save_training_state()
                if stopped:
                    save_training_state()
                    sha = save_checkpoint(history[-1] if history else None)
                    break
                record = {"split": "val", "step": step, "epoch": epoch + 1, **evaluate_bc(model, data, cfg)}
                log.write(record)
                history.append(record)
                sha = save_checkpoint(record)
                save_training_state()
                plot_curves(run.metrics, run.curves)
        if not sha:  # a resumed run that had nothing left to do
            sha = save_checkpoint(history[-1] if history else None)
        log.close()
        plot_curves(run.metrics, run.curves)
    except BaseException as e:
        log.close(drop_if_empty=True)
        if not is_disk_full(e):
            raise
        what = [f"the training state of step {kept['state']} ({run.last})" if kept["state"] is not None else None,
                f"the teacher checkpoint {run.teacher}{kept['checkpoint']}" if kept["checkpoint"] is not None else None]
        what = [w for w in what if w]
        raise disk_full("teacher train", e, ("kept " + " and ".join(what) + ", which the same command resumes")
                        if what else "nothing was saved yet (no training state, no checkpoint)") from None
    return TrainResult(str(run.teacher), sha, step, epochs, data.train_frames, data.val_frames,
                       time.perf_counter() - t0, resumed_from, not stopped, history)
