"""Training metrics: metrics.jsonl (one JSON record per step and per validation) and one PNG curve per loss term."""
from __future__ import annotations

import io
import json
import os
from pathlib import Path

import numpy as np

from schemas.manifest import atomic_write_bytes


class MetricsLog:
    """Appends records, flushed as written; a resumed run first drops the records past its checkpoint's step.

    When TensorBoard is installed (`pip install 'drivekit[tensorboard]'`) every numeric value also goes to
    `tensorboard_dir` as the scalar `<split>/<key>` (a resumed run purges the events past its step)."""

    def __init__(self, path: Path, enabled: bool = True, tensorboard_dir: Path | None = None):
        self.path, self.enabled, self.f = Path(path), enabled, None
        self.tensorboard_dir, self.tb = tensorboard_dir, None

    def open(self, keep_until_step: int) -> None:
        if not self.enabled:
            return
        if self.path.exists():
            kept = [ln for ln in self.path.read_text().splitlines()
                    if ln.strip() and json.loads(ln).get("step", 0) <= keep_until_step]
            atomic_write_bytes(self.path, "".join(ln + "\n" for ln in kept).encode())
        self.f = open(self.path, "a")
        if self.tensorboard_dir is not None:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # TensorBoard is optional: metrics.jsonl and the PNG curves hold everything
                return
            self.tb = SummaryWriter(str(self.tensorboard_dir),
                                    purge_step=keep_until_step + 1 if keep_until_step >= 0 else None)

    def write(self, record: dict) -> None:
        if self.f is not None:
            self.f.write(json.dumps(record) + "\n")
            self.f.flush()
        if self.tb is not None:
            split, step = record.get("split", "train"), int(record.get("step", 0))
            for k, v in record.items():
                if k not in ("split", "step") and isinstance(v, (int, float)) and not isinstance(v, bool):
                    self.tb.add_scalar(f"{split}/{k}", v, step)

    def close(self) -> None:
        if self.f is not None:
            self.f.close()
            self.f = None
        if self.tb is not None:
            self.tb.close()
            self.tb = None


def read_metrics(path: str | os.PathLike) -> list[dict]:
    return [json.loads(ln) for ln in Path(path).read_text().splitlines() if ln.strip()]


def plot_curves(metrics_path: str | os.PathLike, out_dir: str | os.PathLike) -> list[Path]:
    """curves/<term>.png for every `loss/<term>`: train per step (raw and a running mean) and validation."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = read_metrics(metrics_path)
    train = [r for r in records if r.get("split") == "train"]
    val = [r for r in records if r.get("split") == "val"]
    terms = sorted({k for r in train for k in r if k.startswith("loss/")})
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for term in terms:
        name = term.split("/", 1)[1]
        steps = np.array([r["step"] for r in train if term in r])
        vals = np.array([r[term] for r in train if term in r])
        fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
        ax.plot(steps, vals, lw=0.8, alpha=0.4, label="train")
        if len(vals) >= 10:
            k = max(2, len(vals) // 20)
            ax.plot(steps[k - 1:], np.convolve(vals, np.ones(k) / k, mode="valid"), lw=1.5,
                    label=f"train (mean of {k})")
        points = [(r["step"], r[term]) for r in val if term in r]
        if points:
            ax.plot(*zip(*points), "o-", ms=3, label="validation")
        # linear axes with plain tick labels: log ticks go through mathtext, which costs seconds per figure
        ax.set(xlabel="step", ylabel=name, title=f"loss: {name}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.subplots_adjust(left=0.14, right=0.97, bottom=0.14, top=0.9)
        buf = io.BytesIO()
        fig.savefig(buf, format="png")
        plt.close(fig)
        path = out_dir / f"{name}.png"
        atomic_write_bytes(path, buf.getvalue())
        written.append(path)
    return written
