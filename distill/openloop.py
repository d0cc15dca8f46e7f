"""Open-loop evaluation of a distillation run on stored frames: BEV mIoU, per-tap alignment error, action error.

The model reads the batches exactly as training validates (distill/train.py: DriveDataset with the student's
history windows and outcome trimming, ChunkBatchSampler in storage order, TrainCollate, model_inputs); the
dataset must have been featurized by the teacher the run was trained with. Every metric is given over all
evaluated frames and split by `rule_override` (frames where the safety rule overrode the teacher, and the rest):

    align[tap].mse   mean over frames and elements of (H_tap^Adpt - H_tap^teacher)^2, for every tap the model
                     predicts (out["taps"]) and the dataset stores
    align[tap].rel   sum_n ||H^Adpt[n] - H^teacher[n]||^2 / sum_n ||H^teacher[n]||^2
    action_vs_teacher  mean |a_pred - a_teacher| per dimension (accel, steer), both Beta modes mapped to the
                       native action in [-1, 1] (schemas.actions.beta_to_native)
    action_vs_final    mean |a_pred - action.final_native|: the applied native action (after the rule, with any
                       exploration noise the collector added)
    bev              per seg class (layout.seg_classes()) IoU of sigmoid(seg_logits) > 0.5 against the ground-truth
                     BEV, pixels summed over frames; mIoU over the classes present in the ground truth (a
                     positive target pixel); a class the ground truth never has is n/a (None), left out of the
                     mean (a class highway-env never draws would otherwise add a 0 or nothing to learn).
                     None when the recipe has no segmentation term (the seg head is not trained)

    drivekit distill eval-open RUN --data ROOT [--out DIR]      writes DIR/openloop.json and DIR/openloop.md
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from datatools.read import DriveDataset
from datatools.read.samplers import ChunkBatchSampler
from datatools.store import open_dataset
from schemas.actions import beta_mode
from schemas.errors import DrivekitError, NonFiniteValueError, SchemaError, TeacherMismatchError
from schemas.manifest import atomic_write_bytes

from .checkpoint import load_checkpoint, model_from_checkpoint
from .inputs import TrainCollate, batch_to, input_fields, model_inputs, target_fields
from .runs import StepProgress
from .train import trained_taps

FINAL_ACTION = "action.final_native"  # applied (accel, steer) in [-1, 1], after the rule (schemas/frame.py)
ACTION_DIMS = ("accel", "steer")
GROUPS = ("all", "override", "no_override")
JSON_NAME, MD_NAME = "openloop.json", "openloop.md"


class OpenLoopError(DrivekitError):
    """An open-loop evaluation cannot run as asked (episodes not in the dataset, no frames to evaluate)."""

    exit_code = 2


@dataclass
class OpenLoopResult:
    run: str
    checkpoint: str
    step: int
    config: str
    data: str
    teacher_sha256: str
    episodes: list
    episode_source: str  # "val" (the run's validation episodes), "all" (every episode of data) or "given"
    trimmed: bool
    taps: list  # taps the model predicts and the dataset stores (the keys of every group's "align")
    taps_not_stored: list  # taps the model predicts that the dataset has no teacher feature for
    bev_classes: list
    bev_note: str | None  # why "bev" is None, when it is
    groups: dict  # "all" / "override" / "no_override" -> metrics (see the module docstring)
    seconds: float = 0.0
    out_dir: str | None = None
    files: list = field(default_factory=list)

    @property
    def frames(self) -> int:
        return self.groups["all"]["frames"]

    def to_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "files"}


# ---------------------------------------------------------------------------------------------- accumulation
class _Sums:
    """Per-frame sums of one group of frames; `metrics()` turns them into the reported means."""

    def __init__(self, taps: list[str], num_classes: int | None):
        self.frames = 0
        self.sq = dict.fromkeys(taps, 0.0)  # sum over frames of ||a - t||^2
        self.norm = dict.fromkeys(taps, 0.0)  # sum over frames of ||t||^2
        self.elems = dict.fromkeys(taps, 0)  # elements of one frame's tap
        self.abs_teacher = np.zeros(2)
        self.abs_final = np.zeros(2)
        self.inter = None if num_classes is None else np.zeros(num_classes, np.int64)
        self.union = None if num_classes is None else np.zeros(num_classes, np.int64)
        self.target = None if num_classes is None else np.zeros(num_classes, np.int64)

    def add(self, keep: torch.Tensor, per_frame: dict) -> None:
        n = int(keep.sum())
        if n == 0:
            return
        self.frames += n
        for tap in self.sq:
            self.sq[tap] += float(per_frame["sq"][tap][keep].sum())
            self.norm[tap] += float(per_frame["norm"][tap][keep].sum())
            self.elems[tap] = per_frame["elems"][tap]
        self.abs_teacher += per_frame["abs_teacher"][keep].sum(0).numpy()
        self.abs_final += per_frame["abs_final"][keep].sum(0).numpy()
        if self.inter is not None:
            self.inter += per_frame["inter"][keep].sum(0).numpy()
            self.union += per_frame["union"][keep].sum(0).numpy()
            self.target += per_frame["target"][keep].sum(0).numpy()

    def metrics(self, class_names: list[str]) -> dict:
        n = self.frames
        out: dict = {"frames": n}
        if n == 0:
            out.update(align=None, action_vs_teacher=None, action_vs_final=None, bev=None)
            return out
        out["align"] = {t: {"mse": self.sq[t] / (n * self.elems[t]),
                            "rel": self.sq[t] / self.norm[t] if self.norm[t] > 0 else None} for t in self.sq}
        out["action_vs_teacher"] = dict(zip(ACTION_DIMS, (self.abs_teacher / n).tolist()))
        out["action_vs_final"] = dict(zip(ACTION_DIMS, (self.abs_final / n).tolist()))
        out["bev"] = None
        if self.inter is not None:
            iou = {c: (int(i) / int(u) if t else None)
                   for c, i, u, t in zip(class_names, self.inter, self.union, self.target)}
            present = [v for v in iou.values() if v is not None]
            out["bev"] = {"miou": float(np.mean(present)) if present else None, "iou": iou,
                          "absent": [c for c, v in iou.items() if v is None]}
        return out


@torch.no_grad()
def _per_frame(out: dict, batch: dict, taps: list[str], with_seg: bool) -> dict:
    """Per-frame quantities of one batch (on the CPU, float64 sums)."""
    pf: dict = {"sq": {}, "norm": {}, "elems": {}}
    for tap in taps:
        a = out["taps"][tap].double()
        t = batch[f"teacher.{tap}"].to(a.device, torch.float64)
        if a.shape != t.shape:
            raise SchemaError(f"adapted tap {tap} has shape {tuple(a.shape)} but the dataset's teacher.{tap} "
                              f"is {tuple(t.shape)}")
        pf["sq"][tap] = (a - t).pow(2).flatten(1).sum(1).cpu()
        pf["norm"][tap] = t.pow(2).flatten(1).sum(1).cpu()
        pf["elems"][tap] = a[0].numel()
    pred = beta_mode(out["alpha"].double(), out["beta"].double()) * 2 - 1
    teacher = beta_mode(batch["teacher.alpha"].double(), batch["teacher.beta"].double()).to(pred.device) * 2 - 1
    final = batch[FINAL_ACTION].to(pred.device, torch.float64)
    pf["abs_teacher"] = (pred - teacher).abs().cpu()
    pf["abs_final"] = (pred - final).abs().cpu()
    if with_seg:
        p = out["seg_logits"].sigmoid() > 0.5
        g = batch["seg_target"].to(p.device).bool()
        pf["inter"] = (p & g).flatten(2).sum(2).cpu()
        pf["union"] = (p | g).flatten(2).sum(2).cpu()
        pf["target"] = g.flatten(2).sum(2).cpu()
    return pf


# ---------------------------------------------------------------------------------------------- evaluation
def check_run_teacher(ckpt: dict, dataset, data) -> str:
    """Refuse a dataset featurized by a teacher other than the run's (one line); return the hash."""
    run_sha = ckpt["teacher_sha256"]
    teacher = ckpt.get("teacher", {}).get("path", "TEACHER.pt")
    data_sha = dataset.manifest.teacher_sha256
    if not data_sha:
        raise TeacherMismatchError(f"the dataset at {data} records no teacher sha256 (no teacher features yet); "
                                   f"compute them with the run's teacher: drivekit featurize {data} --teacher {teacher}")
    if data_sha != run_sha:
        raise TeacherMismatchError(f"{ckpt['path']} was trained with teacher sha256 {run_sha[:12]}... ({teacher}), "
                                   f"but the dataset at {data} was featurized with a teacher of sha256 "
                                   f"{data_sha[:12]}...; recompute its features with the run's teacher: "
                                   f"drivekit featurize {data} --teacher {teacher}")
    return run_sha


def _check_inputs(model, schema) -> None:
    """The dataset must hold what the student reads, with the shapes it was built for."""
    if schema.layout != model.layout:
        raise SchemaError(f"the dataset's BEV layout {schema.layout.name!r} {schema.layout.shape} differs from the "
                          f"run's {model.layout.name!r} {model.layout.shape}")
    for name in model.student.fields:
        if name not in schema:
            raise SchemaError(f"the student reads {name!r}, which the dataset does not store")
        if tuple(schema[name].shape) != tuple(model.student.schema[name].shape):
            raise SchemaError(f"the student reads {name!r} of shape {tuple(model.student.schema[name].shape)}, "
                              f"the dataset stores {tuple(schema[name].shape)}")
    for name in ("teacher.alpha", "teacher.beta", FINAL_ACTION, "rule_override"):
        if name not in schema:
            raise SchemaError(f"the dataset does not store {name!r}; open-loop evaluation needs a featurized "
                              "dataset (drivekit featurize ROOT --teacher PATH.pt)")


def evaluate_open_loop(run, data, *, episodes=None, batch_size: int = 16, workers: int = 0, device: str = "cpu",
                       progress: bool = True, trimmed: bool = True, out=None) -> OpenLoopResult:
    """Run the trained model of `run` (a run folder: its best.pt, else last.pt; or a checkpoint file) over the
    frames of `episodes` in the featurized dataset at `data` (default: the run's validation episodes, or every
    episode when the run held none out). `trimmed`: outcome-trimmed frames, as training reads them.
    `out`: also write openloop.json and openloop.md there."""
    if batch_size < 1:
        raise OpenLoopError(f"batch size must be >= 1 (got {batch_size})")
    t0 = time.perf_counter()
    ckpt = load_checkpoint(run)
    dataset = open_dataset(data)
    teacher_sha = check_run_teacher(ckpt, dataset, data)
    schema = dataset.schema
    model = model_from_checkpoint(ckpt)
    bad = [k for k, v in model.state_dict().items() if v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:
        raise NonFiniteValueError(f"{ckpt['path']}: the weights hold NaN/inf ({', '.join(bad[:3])}"
                                  f"{', ...' if len(bad) > 3 else ''}); evaluate another checkpoint of the run")
    _check_inputs(model, schema)
    dev = torch.device(device)
    model.to(dev).eval()
    config = model.config

    # ----------------------------------------------------------------- which frames
    in_data = dataset.episodes["episode_id"].to_pylist()
    if episodes is not None:
        episodes, source = sorted(set(episodes)), "given"
    elif ckpt["dataset"]["val_episodes"]:
        episodes, source = list(ckpt["dataset"]["val_episodes"]), "val"
    else:
        episodes, source = sorted(set(in_data)), "all"
    missing = sorted(set(episodes) - set(in_data))
    if missing:
        what = "validation episodes of the run" if source == "val" else "episodes asked for"
        hint = "; evaluate every episode of it instead (--all-episodes)" if source == "val" else ""
        raise OpenLoopError(f"{len(missing)} of the {len(episodes)} {what} are not in the dataset at {data} "
                            f"(e.g. {missing[0]}){hint}")

    # ----------------------------------------------------------------- the batches, as training validates
    predicted = trained_taps(model)
    fields = input_fields(model.student.fields)
    fields += [n for n in target_fields(config, predicted, schema) if n not in fields]
    taps = [t for t in predicted if f"teacher.{t}" in schema]
    taps_not_stored = [t for t in predicted if t not in taps]
    extra = [f"teacher.{t}" for t in taps] + ["teacher.alpha", "teacher.beta", FINAL_ACTION]
    fields += [n for n in extra if n not in fields]
    ds = DriveDataset(dataset, fields=fields, history=model.student.history_request(), trimmed=trimmed,
                      episodes=episodes)
    if len(ds) == 0:
        raise OpenLoopError(f"{data}: no frames to evaluate in {len(episodes)} episode(s)"
                            f"{' after outcome trimming' if trimmed else ''}")
    loader = DataLoader(ds, batch_sampler=ChunkBatchSampler(ds, batch_size, shuffle=False),
                        num_workers=workers, collate_fn=TrainCollate(schema.layout, fields),
                        prefetch_factor=4 if workers > 0 else None)
    with_seg = "bev.masks" in fields
    bev_note = None if with_seg else (f"recipe {config.name!r} has no segmentation loss: its seg head is not "
                                      "trained, so no BEV mIoU")
    class_names = [c.name for c in schema.layout.seg_classes()]
    sums = {g: _Sums(taps, len(class_names) if with_seg else None) for g in GROUPS}

    # ----------------------------------------------------------------- the pass
    done = 0
    with torch.no_grad(), StepProgress("open loop", progress, len(loader)) as bar:
        for batch in loader:
            batch = batch_to(batch, dev)
            out_ = model(model_inputs(batch, model.student.fields))
            if set(out_["taps"]) != set(predicted):
                raise OpenLoopError(f"the model predicted taps {sorted(out_['taps'])}, expected {predicted}")
            if with_seg and out_.get("seg_logits") is None:
                raise OpenLoopError("the batch holds a BEV target but the model has no segmentation head")
            pf = _per_frame(out_, batch, taps, with_seg)
            override = torch.as_tensor(batch["rule_override"]).bool().cpu()
            for g, keep in zip(GROUPS, (torch.ones_like(override), override, ~override)):
                sums[g].add(keep, pf)
            done += len(override)
            bar.update(f"{done / max(1e-9, time.perf_counter() - t0):.1f} frames/s")

    res = OpenLoopResult(
        run=str(run), checkpoint=ckpt["path"], step=int(ckpt["step"]), config=config.name, data=str(data),
        teacher_sha256=teacher_sha, episodes=episodes, episode_source=source, trimmed=bool(trimmed), taps=taps,
        taps_not_stored=taps_not_stored, bev_classes=class_names if with_seg else [], bev_note=bev_note,
        groups={g: s.metrics(class_names) for g, s in sums.items()}, seconds=time.perf_counter() - t0)
    _check_metrics_finite(res)
    if out is not None:
        write_open_loop(res, out)
    return res


def _check_metrics_finite(res: OpenLoopResult) -> None:
    """A NaN metric is never printed as a number: name the first one (the inputs were checked per batch, so
    the model itself produced it)."""
    def walk(v, path):
        if isinstance(v, dict):
            for k, x in v.items():
                yield from walk(x, f"{path}.{k}" if path else str(k))
        elif isinstance(v, float) and not np.isfinite(v):
            yield path
    bad = next(walk(res.groups, ""), None)
    if bad is not None:
        raise NonFiniteValueError(f"{res.checkpoint}: open-loop metric {bad} is NaN/inf although every input "
                                  "batch was finite (the model's output overflowed); nothing was written")


# ---------------------------------------------------------------------------------------------- reports
def write_open_loop(res: OpenLoopResult, out: str | os.PathLike) -> list[Path]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    res.out_dir = str(out)
    files = [out / JSON_NAME, out / MD_NAME]
    atomic_write_bytes(files[0], json.dumps(res.to_dict(), indent=2).encode())
    atomic_write_bytes(files[1], markdown_table(res).encode())
    res.files = [str(p) for p in files]
    return files


def _fmt(v, digits: int = 4) -> str:
    return "-" if v is None else f"{v:.{digits}g}"


def metric_rows(res: OpenLoopResult) -> list[tuple[str, list[str]]]:
    """(metric, [all, override, no override]) rows, shared by the markdown and the rich table."""
    g = [res.groups[k] for k in GROUPS]

    def get(fn):
        return [_fmt(fn(x)) if x["frames"] else "-" for x in g]

    rows = [("frames", [str(x["frames"]) for x in g])]
    for tap in res.taps:
        rows.append((f"align MSE {tap}", get(lambda x: x["align"][tap]["mse"])))
        rows.append((f"align rel {tap}", get(lambda x: x["align"][tap]["rel"])))
    for d in ACTION_DIMS:
        rows.append((f"action MAE vs teacher, {d}", get(lambda x: x["action_vs_teacher"][d])))
    for d in ACTION_DIMS:
        rows.append((f"action MAE vs final, {d}", get(lambda x: x["action_vs_final"][d])))
    if res.bev_note is None:
        rows.append(("BEV mIoU", get(lambda x: x["bev"]["miou"])))
    return rows


def markdown_table(res: OpenLoopResult) -> str:
    lines = [f"open loop: {res.checkpoint} (step {res.step}, recipe {res.config}) on {res.data}, "
             f"{len(res.episodes)} {res.episode_source} episode(s)", "",
             "| metric | all | override | no override |", "|---|---|---|---|"]
    lines += [f"| {name} | " + " | ".join(vals) + " |" for name, vals in metric_rows(res)]
    lines.append("")
    if res.bev_note is not None:
        lines.append(f"BEV mIoU: none ({res.bev_note}).")
    elif res.groups["all"]["bev"] is not None:
        lines += ["| BEV class | IoU (all frames) |", "|---|---|"]
        lines += [f"| {c} | {'n/a' if v is None else _fmt(v)} |" for c, v in res.groups["all"]["bev"]["iou"].items()]
        lines.append("\n(n/a: the class never occurs in the ground truth of these frames; mIoU is the mean over "
                     "the classes that do)")
    if res.taps_not_stored:
        lines.append(f"\nNo teacher feature stored for tap(s) {', '.join(res.taps_not_stored)}: not aligned.")
    lines.append("\nActions in the native [-1, 1] convention; override: frames where the safety rule changed the "
                 "action.")
    return "\n".join(lines) + "\n"


def rich_table(res: OpenLoopResult):
    from rich.table import Table

    t = Table(title=f"open loop: {res.config} step {res.step}, {len(res.episodes)} {res.episode_source} episode(s)")
    t.add_column("metric")
    for c in ("all", "override", "no override"):
        t.add_column(c, justify="right")
    for name, vals in metric_rows(res):
        t.add_row(name, *vals)
    return t
