"""A killed study, evaluation or collection takes its pool workers with it (exit_with_parent), with a real SIGKILL."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from helpers import ROOT

PARENT = textwrap.dedent('''
    import multiprocessing as mp, os, sys, time
    from concurrent.futures import ProcessPoolExecutor
    from pathlib import Path
    from datatools.collect import exit_with_parent

    def work(path):
        Path(path + ".tmp").write_text(str(os.getpid()))
        os.replace(path + ".tmp", path)
        time.sleep(120)

    if __name__ == "__mp_main__" and sys.argv[2].startswith("slow-start"):
        # the worker, still starting (its imports take seconds on a loaded machine): its pid, then a pause
        Path(sys.argv[1] + ".starting").write_text(str(os.getpid()))
        time.sleep(4)

    if __name__ == "__main__":
        mode = sys.argv[2]
        init = None if mode in ("plain", "server-plain") else exit_with_parent
        # what drivekit's pools pass: the parent's own pid ("slow-start-no-pid": the watch without it)
        args = (os.getpid(),) if mode in ("watch", "slow-start") else ()
        ctx = mp.get_context("spawn")
        if mode.startswith("server"):  # the simulator pools: workers forked by the fork server
            from datatools.collect.run import worker_context
            ctx = worker_context()
            args = (os.getpid(), 0.5, True) if init else ()
        with ProcessPoolExecutor(1, mp_context=ctx, initializer=init, initargs=args) as pool:
            pool.submit(work, sys.argv[1])
            time.sleep(120)
''')


def _running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"  # a zombie has exited: it only waits to be reaped


def _worker_after_parent_killed(tmp_path: Path, mode: str) -> tuple[int, bool]:
    """Start PARENT in `mode`, kill it (SIGKILL) once its worker is running its task (a "slow-start" mode:
    while the worker is still starting), and say whether the worker still runs 10 s later."""
    script, pidfile = tmp_path / "parent.py", tmp_path / f"worker-{mode}.pid"
    script.write_text(PARENT)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    parent = subprocess.Popen([sys.executable, str(script), str(pidfile), mode], cwd=ROOT, env=env)
    if mode.startswith("slow-start"):
        pidfile = pidfile.with_name(pidfile.name + ".starting")
    try:
        deadline = time.time() + 120
        while not pidfile.exists():
            assert time.time() < deadline and parent.poll() is None, "the worker never started"
            time.sleep(0.1)
        worker = int(pidfile.read_text())
    finally:
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait()
    deadline = time.time() + 10
    while _running(worker) and time.time() < deadline:
        time.sleep(0.1)
    return worker, _running(worker)


@pytest.mark.parametrize("watched, control", [("watch", "plain"), ("slow-start", "slow-start-no-pid")],
                         ids=["running", "killed-while-it-starts"])
def test_a_killed_study_takes_its_training_workers_with_it(tmp_path, watched, control):
    # "killed-while-it-starts": the parent killed before the worker's initializer ran; the pid the pool passed
    # tells the worker
    worker, alive = _worker_after_parent_killed(tmp_path, watched)
    assert not alive, f"worker {worker} still runs 10 s after its study was killed ({watched})"
    # the control lives on: without the watch (what the study did before), or with a watch that reads its parent
    # only once it runs (already the new parent: it waits for work for ever), so the test can tell them apart
    worker, alive = _worker_after_parent_killed(tmp_path, control)
    try:
        assert alive, f"the {control} worker died with its parent: this test would not see the defect"
    finally:
        if alive:
            os.kill(worker, signal.SIGKILL)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the fork server is used on Linux only")
def test_a_killed_collection_takes_the_workers_its_fork_server_made_with_it(tmp_path):
    # a simulator pool's worker is the fork server's child, not the collector's: it watches the server, which
    # leaves when the collector is killed; without the watch (the control) it lives on
    worker, alive = _worker_after_parent_killed(tmp_path, "server-watch")
    assert not alive, f"worker {worker} still runs 10 s after its collector was killed"
    worker, alive = _worker_after_parent_killed(tmp_path, "server-plain")
    try:
        assert alive, "the unwatched worker died with its collector: this test would not see the defect"
    finally:
        if alive:
            os.kill(worker, signal.SIGKILL)


def _descendants(pid: int) -> dict[int, int]:
    """{pid: depth} of every process below `pid` (its children at depth 1)."""
    parent_of = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (FileNotFoundError, ProcessLookupError):
            continue
        parent_of[int(stat.parent.name)] = int(fields[1])
    out, frontier, depth = {}, [pid], 0
    while frontier:
        depth += 1
        frontier = [p for p, pp in parent_of.items() if pp in frontier]
        out.update((p, depth) for p in frontier)
    return out


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except (FileNotFoundError, ProcessLookupError):
        return b""


def test_a_killed_evaluation_takes_its_simulator_workers_with_it(tmp_path):
    # a real `drivekit eval` of the expert: its episodes run in a pool worker forked from the pool's fork server
    # (datatools.collect.run.worker_context), which must not outlive it, nor must the server
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cli = subprocess.Popen([sys.executable, "-m", "cli.main", "eval", "--agent", "expert", "--episodes", "9",
                            "--max-steps", "450", "--workers", "1", "--quiet", "--out", str(tmp_path / "eval")],
                           cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline, workers = time.time() + 120, []
        while not workers:
            assert time.time() < deadline and cli.poll() is None, "the evaluation never started a worker"
            below = _descendants(cli.pid)
            # a simulator worker: a child of the fork server (or, where there is none, a spawned process)
            workers = [p for p, d in below.items() if d == 2 or b"spawn_main" in _cmdline(p)]
            time.sleep(0.2)
        time.sleep(3)  # into its episodes
        assert _running(workers[0])
        below = list(_descendants(cli.pid))  # the workers, the fork server, the resource tracker
        assert any(b"forkserver" in _cmdline(p) for p in below)
    finally:
        os.kill(cli.pid, signal.SIGKILL)
        cli.wait()
    deadline = time.time() + 10
    while any(_running(w) for w in below) and time.time() < deadline:
        time.sleep(0.1)
    alive = [w for w in below if _running(w)]
    for w in alive:
        os.kill(w, signal.SIGKILL)
    assert not alive, f"process(es) {alive} of the evaluation still ran 10 s after it was killed"
