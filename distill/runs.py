"""The training toolkit: what teacher BC (distill/teacher/train.py) and distillation (distill/train.py) share.

Both trainings hold out whole episodes, follow the same warmup + cosine schedule, log the same kind of records,
plot them the same way, show the same progress bar, save resumable states with the RNG states in them, and write
into the same run-folder layout. Each piece is stated once here, so the two training loops differ only in what
they compute:

    RUN/config.yaml      the recipe and every knob of the command that changes what the run computes
    RUN/metrics.jsonl    one JSON record per logged step ("split": "train") and per validation ("split": "val");
                         keys `loss/<term>` (and validation-only `error/<name>`) are plotted
    RUN/curves/<name>.png one PNG per plotted key: train per step (raw and a running mean) and validation
    RUN/last.pt          the resumable state (weights, optimizer, step, RNG states, ...), written atomically
    RUN/best.pt          distillation: the lowest validation loss (weights only)
    RUN/steps/step-NNNNNN.pt distillation with keep_every: the weights at every K-th step and the last (weights only), kept
                         for choosing a checkpoint afterwards, e.g. by driving each closed loop
    RUN/teacher.pt       teacher BC: the teacher checkpoint the other commands read
    RUN/summary.json     distillation: the run's summary
    RUN/tensorboard/     distillation, with TensorBoard installed
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import json
import math
import os
import pickle
import random
import re
import zipfile
from pathlib import Path

import numpy as np
import torch
import yaml

from schemas.manifest import atomic_write_bytes


# ---------------------------------------------------------------------------------------------- run folder
class RunFolder:
    """The files of one training run (the module docstring's layout)."""

    LAST, BEST, TEACHER = "last.pt", "best.pt", "teacher.pt"

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)

    last = property(lambda self: self.root / self.LAST)
    best = property(lambda self: self.root / self.BEST)
    teacher = property(lambda self: self.root / self.TEACHER)
    config = property(lambda self: self.root / "config.yaml")
    metrics = property(lambda self: self.root / "metrics.jsonl")
    curves = property(lambda self: self.root / "curves")
    summary = property(lambda self: self.root / "summary.json")
    tensorboard = property(lambda self: self.root / "tensorboard")
    steps = property(lambda self: self.root / "steps")

    def kept(self, step: int) -> Path:
        """The weights-only checkpoint kept at `step` (train's keep_every)."""
        return self.steps / f"step-{step:06d}.pt"

    def kept_steps(self) -> list[tuple[int, Path]]:
        """(step, path) of every checkpoint `kept` names that is there, by step."""
        found = []
        for p in self.steps.glob("step-*.pt") if self.steps.is_dir() else []:
            m = re.fullmatch(r"step-(\d+)\.pt", p.name)
            if m and p == self.kept(int(m[1])):
                found.append((int(m[1]), p))
        return sorted(found)

    def write_config(self, config: dict) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(self.config, yaml.safe_dump(config, sort_keys=False).encode())

    def write_summary(self, summary: dict) -> None:
        atomic_write_bytes(self.summary, json.dumps(summary, indent=2).encode())


# ---------------------------------------------------------------------------------------------- data split
def split_episodes(episode_ids, val_fraction: float) -> tuple[list[str], list[str]]:
    """Deterministic split by episode: an episode is validation when its id's sha256 falls below `val_fraction`
    (stable as a dataset grows: DAgger's rounds keep every episode on its side); at least one of each when there
    are two or more episodes."""
    ids = sorted(set(episode_ids))
    if val_fraction <= 0 or len(ids) < 2:
        return ids, []
    u = {e: int.from_bytes(hashlib.sha256(e.encode()).digest()[:8], "big") / 2.0 ** 64 for e in ids}
    val = {e for e in ids if u[e] < val_fraction}
    if not val:
        val = {min(ids, key=u.get)}
    if len(val) == len(ids):
        val.discard(max(val, key=u.get))
    return [e for e in ids if e not in val], sorted(val)


# ---------------------------------------------------------------------------------------------- schedule
def cosine_lr_factor(step: int, total: int, warmup: int = 0, schedule: str = "cosine", final: float = 0.0) -> float:
    """lr multiplier at `step` (counted from 0): linear warmup, then cosine from 1 to `final` over the remaining
    steps (`optim.final_lr_fraction`), or constant."""
    if warmup and step < warmup:
        return (step + 1) / warmup
    if schedule == "constant":
        return 1.0
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return final + (1.0 - final) * 0.5 * (1.0 + math.cos(math.pi * progress))


def lr_factor(step: int, total: int, optim) -> float:
    """`cosine_lr_factor` for an OptimConfig (distill/config.py)."""
    return cosine_lr_factor(step, total, optim.warmup_steps, optim.schedule, optim.final_lr_fraction)


# ---------------------------------------------------------------------------------------------- metrics
def read_metrics(path: str | os.PathLike) -> list[dict]:
    """The records of a metrics.jsonl (none when it does not exist; a line cut by a killed run is left out)."""
    path = Path(path)
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


class MetricsLog:
    """Appends records, flushed as written, never half a record (a full disk truncates the line it cut); a resumed
    run first drops the records past its state's step, which it trains again.

    When TensorBoard is installed (`pip install 'drivekit[tensorboard]'`) every numeric value also goes to
    `tensorboard_dir` as the scalar `<split>/<key>` (a resumed run purges the events past its step)."""

    def __init__(self, path: Path, enabled: bool = True, tensorboard_dir: Path | None = None):
        self.path, self.enabled, self.f = Path(path), enabled, None
        self.tensorboard_dir, self.tb = tensorboard_dir, None

    def open(self, keep_until_step: int) -> list[dict]:
        """Start appending (keep_until_step -1: a fresh run, no record kept); returns the records kept."""
        if not self.enabled:
            return []
        kept = [r for r in read_metrics(self.path) if r.get("step", 0) <= keep_until_step]
        if self.path.exists():
            atomic_write_bytes(self.path, "".join(json.dumps(r) + "\n" for r in kept).encode())
        self.f = open(self.path, "ab")
        if self.tensorboard_dir is not None:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # TensorBoard is optional: metrics.jsonl and the PNG curves hold everything
                return kept
            self.tb = SummaryWriter(str(self.tensorboard_dir),
                                    purge_step=keep_until_step + 1 if keep_until_step >= 0 else None)
        return kept

    def write(self, record: dict) -> None:
        if self.f is not None:
            at = self.f.tell()
            try:
                self.f.write((json.dumps(record) + "\n").encode())
                self.f.flush()
            except OSError:
                self.f.truncate(at)  # no half record
                raise
        if self.tb is not None:
            split, step = record.get("split", "train"), int(record.get("step", 0))
            for k, v in record.items():
                if k not in ("split", "step") and isinstance(v, (int, float)) and not isinstance(v, bool):
                    self.tb.add_scalar(f"{split}/{k}", v, step)

    def close(self, drop_if_empty: bool = False) -> None:
        if self.f is not None:
            try:
                self.f.close()
            except OSError:
                pass  # a full disk: what was flushed is on disk, the rest was truncated
            self.f = None
        if drop_if_empty and self.enabled and self.path.exists() and self.path.stat().st_size == 0:
            self.path.unlink()  # never leave an empty metrics file behind
        if self.tb is not None:
            self.tb.close()
            self.tb = None


def _plotted(key: str) -> bool:
    return key.startswith(("loss/", "error/"))


def plot_curves(metrics_path: str | os.PathLike, out_dir: str | os.PathLike) -> list[Path]:
    """curves/<name>.png for every plotted key (`loss/<name>`; `error/<name>` as error-<name>): train per step
    (raw and a running mean) and validation."""
    # deferred: matplotlib costs a second to import and only a plot needs it
    import matplotlib

    matplotlib.use("Agg")
    # deferred: pyplot must come after matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = read_metrics(metrics_path)
    train = [r for r in records if r.get("split") == "train"]
    val = [r for r in records if r.get("split") == "val"]
    keys = sorted({k for r in train + val for k in r if _plotted(k)})
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for key in keys:
        group, name = key.split("/", 1)
        steps = np.array([r["step"] for r in train if key in r])
        vals = np.array([r[key] for r in train if key in r])
        fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
        if len(vals):
            ax.plot(steps, vals, lw=0.8, alpha=0.4, label="train")
        if len(vals) >= 10:
            k = max(2, len(vals) // 20)
            ax.plot(steps[k - 1:], np.convolve(vals, np.ones(k) / k, mode="valid"), lw=1.5,
                    label=f"train (mean of {k})")
        points = [(r["step"], r[key]) for r in val if key in r]
        if points:
            ax.plot(*zip(*points), "o-", ms=3, label="validation")
        # linear axes with plain tick labels: log ticks go through mathtext, which costs seconds per figure
        ax.set(xlabel="step", ylabel=name, title=f"{group}: {name}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.subplots_adjust(left=0.14, right=0.97, bottom=0.14, top=0.9)
        buf = io.BytesIO()
        fig.savefig(buf, format="png")
        plt.close(fig)
        path = out_dir / (f"{name}.png" if group == "loss" else f"{group}-{name}.png")
        atomic_write_bytes(path, buf.getvalue())
        written.append(path)
    return written


# ---------------------------------------------------------------------------------------------- progress
class StepProgress:
    """`with StepProgress("train", enabled, total, start) as bar: bar.update("loss 0.12")`; a no-op when disabled.

    One rich bar for every long loop (training steps, evaluation batches, featurized frames): elapsed and remaining
    time and a free-text info column (None keeps the last one)."""

    def __init__(self, label: str, enabled: bool, total: int | None, start: int = 0):
        self.bar = None
        if enabled:
            # deferred: rich's progress machinery is only needed when a bar is shown
            from rich.console import Console
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                                       TimeRemainingColumn)

            # elapsed and remaining both: remaining alone reads 0:00:00 once a run is done
            self.bar = Progress(TextColumn(label), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                                TextColumn("left"), TimeRemainingColumn(), TextColumn("{task.fields[info]}"),
                                console=Console(stderr=True))
            self.task = self.bar.add_task(label, total=total or None, completed=start, info="")

    def __enter__(self):
        if self.bar is not None:
            self.bar.start()
        return self

    def update(self, info: str | None = None, advance: int = 1) -> None:
        if self.bar is not None:
            self.bar.update(self.task, advance=advance, **({"info": info} if info is not None else {}))

    def advance(self, n: int) -> None:
        self.update(advance=n)

    def __exit__(self, *exc):
        if self.bar is not None:
            self.bar.stop()


# ---------------------------------------------------------------------------------------------- states
@contextlib.contextmanager
def torch_threads(n: int | None):
    """torch's intra-op thread count is n inside the block (None: left as it is) and the caller's after it.
    torch.set_num_threads is process-wide, so a library call that sets it must give it back."""
    before = torch.get_num_threads()
    try:
        if n is not None:
            torch.set_num_threads(n)
        yield
    finally:
        torch.set_num_threads(before)


def rng_state() -> dict:
    """torch, python and numpy RNG states in types weights_only loading accepts."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    return {"torch": torch.get_rng_state(), "python": list(random.getstate()),
            "numpy": [kind, torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, gauss]}


def set_rng_state(s: dict) -> None:
    torch.set_rng_state(s["torch"])
    version, internal, gauss = s["python"]
    random.setstate((version, tuple(internal), gauss))
    kind, keys, pos, has_gauss, gauss = s["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, gauss))


def seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


# what torch.load(weights_only=True) raises on a file that is not a torch save: random bytes can end its
# unpickler in any of these (IndexError and KeyError in about 7% of 2 KiB garbage files)
UNREADABLE_STATE_ERRORS = (RuntimeError, EOFError, pickle.UnpicklingError, zipfile.BadZipFile, ValueError,
                           IndexError, KeyError)


def save_state(path: str | os.PathLike, payload: dict) -> None:
    """torch.save, atomically (temp file, fsync, rename): a killed run leaves the previous state whole."""
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(Path(path), buf.getvalue())
