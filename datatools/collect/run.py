"""Parallel, resumable collection: one simulator per process, each process writing its own shards.

Episode ids come from the plan, so workers never coordinate; `finalize_dataset` merges the index at the end.
`resume=True` discards the temp shards of a killed run, skips the episodes already in committed shards and
drives the rest, so a resumed run ends with exactly the planned episodes.
"""
from __future__ import annotations

import json
import logging
import multiprocessing as mp
import os
import queue as queue_mod
import sys
import threading
import time
import traceback
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Callable

from schemas import SHARDS_DIR, MANIFEST_NAME, EPISODES_NAME
from schemas.errors import DrivekitError
from datatools.collect.collector import COLLECTOR_VERSION, CollectConfig, EpisodeRunner, NullSink
from datatools.collect.plan import EpisodePlan, split_by_family
from datatools.store.lock import holds_root_lock
from datatools.store.location import DatasetLocation
from datatools.store.writer import DatasetWriter, finalize_dataset
from datatools.store.formats import parse_shard_id

log = logging.getLogger(__name__)

PolicyFactory = Callable[[], object]


# The third-party modules a simulator worker imports, loaded once by the fork server, so that a worker task
# starts in about 0.3 s (drivekit's own modules, imported by the task itself) instead of the 3-4 s a fresh
# interpreter takes. drivekit's modules are not preloaded: the server imports with its own sys.path (Python 3.11
# hands it the caller's but does not apply it), and a task must import the code its caller runs, which the
# task's own sys.path gives.
WORKER_PRELOAD = ("numpy", "torch", "highway_env", "gymnasium", "zarr", "numcodecs", "cv2", "pyarrow",
                  "pyarrow.parquet", "fsspec", "crc32c")


def worker_context():
    """The multiprocessing context of the simulator pools: on Linux a fork server that has imported
    WORKER_PRELOAD (a module it cannot import is left to the task), elsewhere spawn. Every task still runs in a
    process of its own, forked from the server, which has only imported modules (no simulator, no torch op; the
    only threads are those numpy's BLAS, OpenCV and pyarrow start on import, as in any process a torch DataLoader
    forks its workers from), so a task starts from the state a fresh interpreter reaches by importing them
    (highway-env's IntersectionEnv changes IDM constants process-wide when it runs: that stays inside the task's
    process). The server starts on first use, once per process, and ends with it."""
    # Linux only: on macOS a fork without exec of a process that has loaded system frameworks can crash, which is
    # why Python spawns there by default
    if not sys.platform.startswith("linux") or "forkserver" not in mp.get_all_start_methods():
        return mp.get_context("spawn")
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(list(WORKER_PRELOAD))
    return ctx


def start_worker_context() -> None:
    """Start the fork server and let it finish its imports now (a benchmark does, so that no timed run pays
    for them): one process forked from it that does nothing."""
    ctx = worker_context()
    if ctx.get_start_method() == "forkserver":
        p = ctx.Process(target=int)
        p.start()
        p.join()


def _start_time(pid: int) -> str | None:
    """The start time of a running process (/proc/PID/stat field 22, clock ticks since boot), None when there is
    no such process or it has exited and waits to be reaped (a zombie): with the pid, it names one process."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return None if fields[0] in ("Z", "X") else fields[19]


def exit_with_parent(parent: int | None = None, poll_s: float = 0.5, forked_by_server: bool = False) -> None:
    """Make this process (a pool worker: a simulator, a study's training run) end when its parent is gone.

    A collector, an evaluation or a study killed without cleanup (SIGKILL, or SIGTERM's default) leaves its
    pool's workers orphaned. They would go on driving (a killed `collect --resume` would then have two writers
    of the same episodes) or training into a study's OUT and mark their run done. A daemon thread watches the
    parent pid and leaves the process (exit 1) once it has been handed to another parent; a collection
    worker's temp shard stays for `--resume` or `drivekit repair`, as after any kill.

    `parent`: the pid of the process that started this one; the pool passes it (`initargs=(os.getpid(),)`).
    A spawned worker runs its initializer only after its imports, seconds on a loaded machine: a parent killed
    in that time has already handed it to another, so the worker leaves at once. Without it the parent is
    whichever this process has when the initializer runs, and such a worker would wait for work forever.
    `forked_by_server`: the worker's parent is the pool's fork server (worker_context, Linux only). That parent
    never changes: every process the server forks holds the server's liveness pipe open (so that it could ask
    the server for processes of its own), so the server outlives the collector while any worker lives. Such a
    worker watches the collector itself (`parent`) through /proc: gone, a zombie, or its pid taken by a process
    that started at another time."""
    if forked_by_server:
        started = _start_time(parent) if parent is not None else None
        if started is None:
            os._exit(1)

        def gone() -> bool:
            return _start_time(parent) != started
    else:
        if parent is None:
            parent = os.getppid()
        elif os.getppid() != parent:
            os._exit(1)

        def gone() -> bool:
            return os.getppid() != parent

    def watch() -> None:
        while True:
            time.sleep(poll_s)
            if gone():
                os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


@dataclass
class CollectSummary:
    root: str
    planned: int
    skipped: int  # already present (resume)
    done: int
    failed: int
    frames: int
    seconds: float
    outcomes: dict = field(default_factory=dict)
    failures: list = field(default_factory=list)
    episodes: list = field(default_factory=list)  # one dict per driven episode (outcome, RC, rule share, ...)

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0


def episodes_present(root: str) -> set[str]:
    """Episode ids held by committed shards (temp shards do not count); rebuilds the index first."""

    loc = DatasetLocation(root)
    if not loc.exists(MANIFEST_NAME):
        return set()
    finalize_dataset(root)
    eps = loc.read_table(EPISODES_NAME)
    return set() if eps is None else set(eps["episode_id"].to_pylist())


_RUN_KEYS = ("collector", "sim", "teacher_sha256")


def config_differences(have, extra: dict) -> list[str]:
    """What differs between the config a root was collected with and this run's (split, max_steps, sensors,
    teacher, ...), one `key: old -> new` each."""
    out = []
    for key in _RUN_KEYS:
        old, new = json.loads(json.dumps(getattr(have, key))), json.loads(json.dumps(extra.get(key)))
        if isinstance(old, dict) or isinstance(new, dict):
            old, new = dict(old or {}), dict(new or {})
            old.pop("runs", None)
            for k in sorted(set(old) | set(new)):
                if old.get(k) != new.get(k):
                    out.append(f"{key}.{k}: {old.get(k)!r} -> {new.get(k)!r}")
        elif old != new:
            out.append(f"{key}: {old!r} -> {new!r}")
    return out


def _record_run(loc, m, previous, extra: dict, summary, resume: bool) -> None:
    """The manifest keeps one record per collect run into the root (config and episodes driven)."""
    runs = list((previous.collector if previous else m.collector).get("runs", []))
    runs.append({"collector": {k: v for k, v in extra.get("collector", {}).items() if k != "runs"},
                 "sim": extra.get("sim", {}), "teacher_sha256": extra.get("teacher_sha256"),
                 "episodes_done": summary.done, "resume": resume,
                 "finished": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())})
    m.collector = {**m.collector, "runs": runs}
    loc.write_manifest(m)


def discard_temp_shards(root: str) -> int:
    """Remove the temp shards of a killed run (their episodes are driven again)."""

    loc = DatasetLocation(root)
    names = loc.temp_shards()
    for name in names:
        p = loc.join(SHARDS_DIR, name)
        loc.fs.rm(p, recursive=loc.fs.isdir(p))
    return len(names)


def _worker_task(task_idx: int, plans: list[EpisodePlan], cfg: CollectConfig, root: str | None, fmt: str,
                 policy_factory: PolicyFactory, expert_factory: PolicyFactory | None, manifest_extra: dict,
                 max_shard_frames: int, events, encoder: str = "thread", retried: bool = False) -> dict:
    """Runs in a fresh process: drives `plans` (one env family) and writes this worker's shards
    (root None: a NullSink, for closed-loop evaluation and overhead measurements). encoder: where the
    shards are encoded, "process" (a child process, for a spare core) or "thread" (a DatasetWriter encoder).
    retried: the task may be a rerun of one whose process died (Ray); its predecessor's temp shards go first."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # a torch policy imported later starts with one thread
    if "torch" in sys.modules:  # (importing torch here would cost an expert-only worker about a second)
        sys.modules["torch"].set_num_threads(1)
    from contextlib import nullcontext

    policy = policy_factory()
    expert = expert_factory() if expert_factory is not None else None
    runner = EpisodeRunner(cfg, policy, expert)
    results = {"done": 0, "failed": 0, "frames": 0, "outcomes": {}, "failures": [], "episodes": []}
    if root is not None and retried:

        for name in DatasetLocation(root).discard_temp_shards(task_idx):
            log.info("discarded %s: the partial shard of an earlier attempt of this task", name)
    if root is None:
        sink_ctx = nullcontext(NullSink())
    else:
        sink_ctx = DatasetWriter(root, runner.schema, format=fmt, worker=task_idx, max_shard_frames=max_shard_frames,
                                 encoder=encoder, finalize_on_close=False, **manifest_extra)
    with sink_ctx as writer:
        for plan in plans:
            frames = [0]

            def on_frame():
                frames[0] += 1
                if events is not None:
                    events.put(("frame", 1))

            t0 = time.perf_counter()
            try:
                out = runner.run(plan, writer, worker=task_idx, on_frame=on_frame)
            except DrivekitError:
                raise
            except Exception as e:  # a simulator crash loses this episode only
                results["failed"] += 1
                results["failures"].append(f"{plan.episode_id}: {type(e).__name__}: {e}")
                if events is not None:
                    events.put(("failed", plan.episode_id))
                if os.environ.get("DRIVEKIT_DEBUG"):
                    traceback.print_exc()
                continue
            results["done"] += 1
            results["frames"] += frames[0]
            results["outcomes"][out.outcome] = results["outcomes"].get(out.outcome, 0) + 1
            results["episodes"].append({"episode_id": plan.episode_id, "scenario": plan.scenario, "seed": plan.seed,
                                        "outcome": out.outcome, "route_completion": out.route_completion,
                                        "num_steps": out.num_steps, "seconds": time.perf_counter() - t0,
                                        **out.extras})
            if events is not None:
                events.put(("episode", out.outcome))
    return results


@holds_root_lock("collect")
def collect(root: str, plans: list[EpisodePlan], cfg: CollectConfig, policy_factory: PolicyFactory, *,
            fmt: str = "zarr", workers: int = 1, resume: bool = False, expert_factory: PolicyFactory | None = None,
            manifest_extra: dict | None = None, max_shard_frames: int = 256, progress: bool = True,
            backend: str = "local", encoder: str | None = None, append: bool = False) -> CollectSummary:
    """Drive `plans` and write them into the dataset at `root`; with `resume`, finish a killed run.
    encoder: "process" | "thread" | None (auto: a child process per worker while there is a core to spare)."""

    t0 = time.perf_counter()
    root = str(root)
    manifest_extra = dict(manifest_extra or {})
    manifest_extra["collector"] = {"version": COLLECTOR_VERSION, **cfg.to_dict(), **manifest_extra.get("collector", {})}
    manifest_extra.setdefault("fps", 10.0 / cfg.store_every)
    skipped = 0
    loc = DatasetLocation(root)
    previous = loc.read_manifest() if loc.exists(MANIFEST_NAME) else None
    if previous is not None:
        diff = config_differences(previous, manifest_extra)
        if diff and not append:
            raise DrivekitError(f"{root} was collected with another config ({'; '.join(diff[:4])}); "
                                "pass --append to add this run to it, or pick another --out")
    if loc.committed_shards() or loc.temp_shards():
        if resume:
            discard_temp_shards(root)
        present = episodes_present(root)
        if not resume:
            clash = [p.episode_id for p in plans if p.episode_id in present]
            if clash:
                raise DrivekitError(f"{root} already holds {len(clash)} of the planned episodes "
                                    f"(e.g. {clash[0]}); use --resume to continue that run or pick another --out")
        before = len(plans)
        plans = [p for p in plans if p.episode_id not in present]
        skipped = before - len(plans)
    summary = drive(plans, cfg, policy_factory, root=root, fmt=fmt, workers=workers, expert_factory=expert_factory,
                    manifest_extra=manifest_extra, max_shard_frames=max_shard_frames, progress=progress,
                    backend=backend, encoder=encoder)
    summary.planned += skipped
    summary.skipped = skipped
    m = finalize_dataset(root)
    _record_run(loc, m, previous, manifest_extra, summary, resume)
    summary.seconds = time.perf_counter() - t0
    return summary


def drive(plans: list[EpisodePlan], cfg: CollectConfig, policy_factory: PolicyFactory, *, root: str | None = None,
          fmt: str = "zarr", workers: int = 1, expert_factory: PolicyFactory | None = None,
          manifest_extra: dict | None = None, max_shard_frames: int = 256, progress: bool = True,
          label: str = "collect", backend: str = "local", encoder: str | None = None) -> CollectSummary:
    """Drive `plans` in fresh worker processes (one env family each, forked from worker_context's server); write
    into `root`, or nowhere if None.

    backend "local": a process pool on this machine; "ray": the same worker function as Ray tasks on the
    cluster of RAY_ADDRESS (or a local Ray), for many machines writing to a shared fsspec URL."""
    t0 = time.perf_counter()
    summary = CollectSummary(str(root), len(plans), 0, 0, 0, 0, 0.0)
    tasks = split_by_family(plans, workers) if plans else []
    if backend == "ray":
        return _drive_ray(tasks, summary, t0, cfg, root, fmt, policy_factory, expert_factory, manifest_extra,
                          max_shard_frames)
    if backend != "local":
        raise DrivekitError(f"unknown backend {backend!r}; use local or ray")
    ctx = worker_context()
    # with a core to spare, each worker encodes its shards in a child process (off the simulator's GIL);
    # with a worker per core, on a thread (a second process per worker would only contend)
    if encoder is None:
        encoder = "process" if min(max(1, workers), len(tasks)) < _cores() else "thread"
    elif encoder not in ("process", "thread"):
        raise DrivekitError(f"unknown encoder {encoder!r}; use process or thread")
    manager = ctx.Manager() if progress else None
    events = manager.Queue() if manager is not None else None
    # closed-loop evaluation (root None) stores no frame: its bar counts episodes and their outcomes
    bar = _Progress(len(plans), enabled=progress, label=label, count_frames=root is not None)
    try:
        with bar, ProcessPoolExecutor(max_workers=max(1, workers), mp_context=ctx, max_tasks_per_child=1,
                                       initializer=exit_with_parent,
                                       initargs=(os.getpid(), 0.5, ctx.get_start_method() == "forkserver")) as pool:
            # worker indices continue after earlier runs' so shard names never collide
            base = _next_worker_index(root) if root is not None else 0
            futs = [pool.submit(_worker_task, base + i, t, cfg, root, fmt, policy_factory, expert_factory,
                                manifest_extra or {}, max_shard_frames, events, encoder)
                    for i, t in enumerate(tasks)]
            pending = set(futs)
            while pending:
                _drain(events, bar)
                for f in [f for f in pending if f.done()]:
                    pending.discard(f)
                    r = f.result()
                    _merge(summary, r)
                    log.info("worker task done: %d episode(s), %d frame(s), %d failed", r["done"], r["frames"],
                             r["failed"])
                    for msg in r["failures"]:
                        log.warning("episode failed: %s", msg)
                if pending:
                    time.sleep(0.05)
            _drain(events, bar)
    finally:
        if manager is not None:
            manager.shutdown()
    summary.seconds = time.perf_counter() - t0
    return summary


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def _merge(summary: CollectSummary, r: dict) -> None:
    summary.done += r["done"]
    summary.failed += r["failed"]
    summary.frames += r["frames"]
    summary.failures += r["failures"]
    summary.episodes += r["episodes"]
    for k, v in r["outcomes"].items():
        summary.outcomes[k] = summary.outcomes.get(k, 0) + v


def _drive_ray(tasks, summary, t0, cfg, root, fmt, policy_factory, expert_factory, manifest_extra, max_shard_frames):
    try:
        import ray
    except ImportError:
        raise DrivekitError("--backend ray needs Ray: pip install 'drivekit[ray]'") from None
    ray.init(address=os.environ.get("RAY_ADDRESS"), ignore_reinit_error=True, log_to_driver=False)
    # max_calls=1: a fresh worker process per task, as the local pool does (one env family per process)
    remote = ray.remote(num_cpus=1, max_calls=1)(_worker_task)
    base = _next_worker_index(root) if root is not None else 0
    refs = [remote.remote(base + i, t, cfg, root, fmt, policy_factory, expert_factory, manifest_extra or {},
                          max_shard_frames, None, "thread", True) for i, t in enumerate(tasks)]
    from rich.progress import track

    from rich.console import Console

    for ref in track(refs, description="collect (ray)", console=Console(stderr=True)):
        _merge(summary, ray.get(ref))
    summary.seconds = time.perf_counter() - t0
    return summary


def _next_worker_index(root: str) -> int:
    workers = [p[0] for n in DatasetLocation(root).committed_shards() if (p := parse_shard_id(n))]
    return max(workers) + 1 if workers else 0


def _drain(events, bar) -> None:
    if events is None:
        return
    while True:
        try:
            kind, val = events.get_nowait()
        except (queue_mod.Empty, EOFError, OSError):
            return
        bar.update(kind, val)


class _Progress:
    """rich progress bar: episodes done, frames/s, failures."""

    def __init__(self, total: int, enabled: bool = True, label: str = "collect", count_frames: bool = True):
        self.enabled = enabled
        self.label = label
        self.total = total
        self.count_frames = count_frames
        self.frames = 0
        self.failed = 0
        self.outcomes: dict[str, int] = {}
        self.t0 = time.perf_counter()

    def __enter__(self):
        if self.enabled:
            from rich.console import Console
            from rich.progress import Progress, BarColumn, TextColumn, TimeElapsedColumn, MofNCompleteColumn

            self.p = Progress(TextColumn(self.label), BarColumn(), MofNCompleteColumn(), TextColumn("episodes"),
                              TextColumn("{task.fields[info]}"), TimeElapsedColumn(), transient=False,
                              console=Console(stderr=True))
            self.p.__enter__()
            self.task = self.p.add_task("collect", total=self.total, info="")
        return self

    def update(self, kind, val):
        if not self.enabled:
            return
        if kind == "frame":
            self.frames += val
        elif kind == "episode":
            self.outcomes[val] = self.outcomes.get(val, 0) + 1
            self.p.advance(self.task)
        elif kind == "failed":
            self.failed += 1
            self.p.advance(self.task)
        if self.count_frames:
            fps = self.frames / max(1e-6, time.perf_counter() - self.t0)
            info = f"{self.frames} frames  {fps:.1f} frames/s  {self.failed} failed"
        else:
            info = "  ".join(f"{k} {v}" for k, v in sorted(self.outcomes.items()))
            info += f"{'  ' if info else ''}{self.failed} failed"
        self.p.update(self.task, info=info)

    def __exit__(self, *a):
        if self.enabled:
            self.p.__exit__(*a)
