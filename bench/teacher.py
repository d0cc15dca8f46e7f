"""CPU figures of the Roach teacher, each beside a trivial baseline measured in the same run.

    python bench/teacher.py [--threads N] [--repeat R] [--layout NAME] [--data ROOT] [--compare-losses --epochs E
                            [--eval-episodes N --max-steps S --workers W --out DIR]]

- the teacher's training step and forward with its input channels-last (the default) beside the same network
  with the input left in the default contiguous layout (what it ran before), the same weights, interleaved;
- forward ms/frame at batch 1 and 64 (all taps returned, as the collector and the featurizer run it) beside a
  single conv (Roach's first, 15 -> 8, k5 s2: the layer that dominates the teacher's cost) on the same input;
- training step frames/s (forward + backward + AdamW, batch 64) beside the same single conv + linear head;
- with --data: end-to-end BC throughput (shard reads on the prefetch thread + steps) over one epoch,
  beside reading alone (the ceiling the data path sets);
- with --compare-losses: the two BC losses (Beta NLL vs KL to a target Beta) trained on the same data for
  the same steps, held-out action error after every epoch side by side, and with --eval-episodes N each
  teacher's driving score on N eval episodes without and with the rule.
"""
from __future__ import annotations

import argparse
import functools
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from distill.teacher.config import TeacherTrainConfig  # noqa: E402
from distill.teacher.model import RoachNet, count_parameters  # noqa: E402
from distill.teacher.train import BCData, _prefetched, bc_loss, train_teacher  # noqa: E402
from schemas import FrameSchema, FrameSchemaConfig, get_layout  # noqa: E402
from schemas.synthetic import synthetic_frame  # noqa: E402

from benchutil import timed  # noqa: E402


class SingleConv(nn.Module):
    """The baseline: Roach's first conv and a linear head to (alpha, beta)."""

    def __init__(self, in_ch: int, size: int):
        super().__init__()
        self.conv = nn.Sequential(nn.Conv2d(in_ch, 8, 5, 2), nn.ReLU())
        self.head = nn.Linear(8, 4)

    def forward(self, bev, meas):
        x = self.conv(bev.float().mul_(1 / 255.0) if bev.dtype == torch.uint8 else bev)
        y = nn.functional.softplus(self.head(x.mean((2, 3))))
        return {"alpha": y[:, :2], "beta": y[:, 2:]}


def inputs(batch: int, layout: str = "roach15"):
    sch = FrameSchema(FrameSchemaConfig(bev_layout=layout))
    frames = [synthetic_frame(sch, "bench", s) for s in range(min(batch, 8))]
    bev = np.stack([frames[i % len(frames)]["bev.masks"] for i in range(batch)])
    meas = np.stack([frames[i % len(frames)]["measurements"] for i in range(batch)])
    return torch.from_numpy(bev), torch.from_numpy(meas)


def forward_figures(teacher, base, repeat: int) -> list[tuple]:
    rows = []
    for b in (1, 64):
        bev, meas = inputs(b, teacher.layout.name)
        with torch.inference_mode():
            t = timed(lambda: teacher(bev, meas, return_taps=True), repeat) / b
            s = timed(lambda: base(bev, meas), repeat) / b
        rows.append((f"forward batch {b} (ms/frame)", s * 1e3, t * 1e3))
    return rows


def train_rate(model, batch: int, layout: str, repeat: int) -> float:
    """Frames/s of a BC training step (forward, the recipe's loss, backward, AdamW) on one batch of `batch`."""
    cfg = TeacherTrainConfig()
    bev, meas = inputs(batch, layout)
    label = torch.rand(batch, 2) * 2 - 1
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)

    def step():
        o = model(bev, meas)
        loss = bc_loss(o["alpha"], o["beta"], label, cfg)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()

    return batch / timed(step, repeat)


def train_figures(teacher, base, repeat: int) -> list[tuple]:
    out = [train_rate(model, 64, teacher.layout.name, repeat) for model in (base, teacher)]
    return [("train step batch 64 (frames/s)", out[0], out[1])]


class ContiguousInput(RoachNet):
    """The teacher as it ran before its input went channels-last: the same network and weights, NCHW input."""

    @staticmethod
    def bev_to_input(bev: torch.Tensor) -> torch.Tensor:
        return bev.float().mul_(1.0 / 255.0) if bev.dtype == torch.uint8 else bev


def memory_format_figures(teacher: RoachNet, repeat: int, rounds: int = 3) -> list[tuple]:
    """Train step (batch 32, the teacher recipe's) and forward (batch 64) frames/s: NCHW input vs channels-last,
    each the median of `rounds` interleaved measurements."""
    before = ContiguousInput(teacher.layout)
    before.load_state_dict(teacher.state_dict())
    got = {("train", k): [] for k in (0, 1)} | {("forward", k): [] for k in (0, 1)}
    for _ in range(rounds):
        for k, model in enumerate((before, teacher)):
            model.train()
            got[("train", k)].append(train_rate(model, 32, teacher.layout.name, repeat))
            bev64, meas64 = inputs(64, teacher.layout.name)
            model.eval()
            with torch.inference_mode():
                got[("forward", k)].append(64 / timed(lambda: model(bev64, meas64, return_taps=True), repeat))
    med = {key: float(np.median(v)) for key, v in got.items()}
    return [("train step batch 32 (frames/s)", med[("train", 0)], med[("train", 1)]),
            ("forward batch 64, all taps (frames/s)", med[("forward", 0)], med[("forward", 1)])]


def data_figures(roots: list[str], batch: int) -> list[tuple]:

    cfg = replace(TeacherTrainConfig(), batch_size=batch, val_fraction=0.0, trim=False)
    data = BCData.open(roots, cfg)
    batches = data.train_batches(0, batch, 0)
    t0 = time.perf_counter()
    n = sum(len(b["measurements"]) for b in _prefetched(data.train, batches))
    read_fps = n / (time.perf_counter() - t0)
    with tempfile.TemporaryDirectory() as tmp:
        r = train_teacher(roots, Path(tmp) / "t", cfg, epochs=1, progress=False)
    return [(f"BC epoch ({n} frames, frames/s)", read_fps, r.train_frames / r.seconds)]


def compare_losses(roots: list[str], epochs: int, out: str | None, eval_episodes: int, max_steps: int | None,
                   workers: int) -> None:
    """Both losses from the same seed, batches and schedule; the validation action error after every epoch, and
    with eval_episodes > 0 each teacher driven closed loop on the default benchmark's eval split, without and
    with the rule (the same seeds for both)."""
    # deferred: only --eval-episodes drives the simulator (highway-env), which the other figures never start
    from distill.evaluate import evaluate_policy
    from distill.study_summary import bootstrap_ci, paired_delta
    from distill.teacher.policy import TeacherPolicy

    print(f"\nBC loss comparison on {', '.join(roots)}: {epochs} epochs each, same seed, batches and schedule"
          + (f"; closed loop: {eval_episodes} eval episodes, mean DS [95% bootstrap interval]" if eval_episodes else ""))
    print(f"{'loss':<6} {'val accel |mode-expert| per epoch':>40} {'val steer, last':>16} {'seconds':>8}"
          + (f" {'DS teacher':>20} {'DS + rule':>20}" if eval_episodes else ""))
    driven = {}
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(out) if out else Path(tmp)
        for loss in ("nll", "kl"):
            cfg = replace(TeacherTrainConfig.from_yaml(), loss=loss, val_fraction=0.2)
            r = train_teacher(roots, base / loss, cfg, epochs=epochs, progress=False)  # resumes a finished run
            accel = " ".join(f"{h['error/accel_l1']:.3f}" for h in r.history if "error/accel_l1" in h)
            line = f"{loss:<6} {accel:>40} {r.final['error/steer_l1']:>16.4f} {r.seconds:>8.0f}"
            if eval_episodes:
                for rule in (False, True):
                    e = evaluate_policy(functools.partial(TeacherPolicy, r.checkpoint, num_threads=1), "default",
                                        "eval", use_rule=rule, workers=workers, episodes=eval_episodes,
                                        max_steps=max_steps, progress=False)
                    driven[(loss, rule)] = e.episodes
                    ds = [100 * x.driving_score for x in e.episodes]
                    lo, hi = bootstrap_ci(ds)
                    line += f" {np.mean(ds):>6.1f} [{lo:5.1f}, {hi:5.1f}]"
            print(line, flush=True)
    for rule in (False, True):
        if driven:
            d = paired_delta(driven[("kl", rule)], driven[("nll", rule)])
            print(f"kl - nll, {'with' if rule else 'without'} the rule, paired over {d['episodes']} episodes: "
                  f"{100 * d['mean']:+.1f} [{100 * d['ci95'][0]:+.1f}, {100 * d['ci95'][1]:+.1f}] DS ({d['verdict']})")

def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--layout", default="roach15", help="BEV layout (the study's: roach15-144)")
    ap.add_argument("--data", action="append", default=None, help="collected dataset root (BEV-only expert data); "
                    "repeat for several")
    ap.add_argument("--compare-losses", action="store_true")
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--out", default=None, help="keep the two teachers here (default: a temp folder)")
    ap.add_argument("--eval-episodes", type=int, default=0, help="drive each teacher this many eval episodes, "
                    "without and with the rule (0: no closed loop)")
    ap.add_argument("--max-steps", type=int, default=None, help="closed-loop step cap (default: the scenarios')")
    ap.add_argument("--workers", type=int, default=2, help="closed-loop simulator processes")
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    layout = get_layout(a.layout)
    torch.manual_seed(0)
    teacher, base = RoachNet(layout), SingleConv(layout.num_channels, layout.size_px)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; BEV layout {layout.name}; teacher "
          f"{count_parameters(teacher):,} parameters, baseline {count_parameters(base):,}")
    print(f"\n{'input memory format':<44} {'NCHW before':>12} {'chan-last':>12} {'chan-last/NCHW':>17}")
    for name, b, t in memory_format_figures(teacher, a.repeat):
        print(f"{name:<44} {b:>12.1f} {t:>12.1f} {t / b:>17.2f}", flush=True)
    rows = forward_figures(teacher.eval(), base.eval(), a.repeat) + train_figures(teacher.train(), base.train(), a.repeat)
    print(f"\n{'figure':<44} {'baseline':>12} {'teacher':>12} {'teacher/baseline':>17}")
    for name, b, t in rows:
        print(f"{name:<44} {b:>12.3f} {t:>12.3f} {t / b:>17.2f}")
    if a.data:
        for name, r, t in data_figures(a.data, 64):
            print(f"\n{'figure':<44} {'read only':>12} {'read+train':>12} {'ratio':>17}")
            print(f"{name:<44} {r:>12.1f} {t:>12.1f} {t / r:>17.2f}")
        if a.compare_losses:
            compare_losses(a.data, a.epochs, a.out, a.eval_episodes, a.max_steps, a.workers)


if __name__ == "__main__":
    main()
