"""CLI commands: collect (drive a policy + the safety rule, log everything into shards)."""
from __future__ import annotations

import functools
from typing import Optional

import typer

from cli.common import console, echo_json, handle_errors, fail, show_progress
from schemas import ALL_TAPS, FrameSchemaConfig, get_layout
from schemas.errors import NotFoundError


def policy_factory(spec: str):
    """'expert' or a teacher checkpoint path -> (picklable factory, teacher sha256 or None, provenance dict).

    This is where cli/ wires distill into the collector: datatools itself never imports distill."""
    if spec == "expert":
        # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
        from datatools.sim.expert import RuleBasedExpert

        return functools.partial(RuleBasedExpert), None, {}
    # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
    from distill.teacher.checkpoint import load_teacher, teacher_path
    from distill.teacher.policy import TeacherPolicy

    path = teacher_path(spec)
    if not path.is_file():

        fail(f"--policy: {spec} is neither 'expert' nor a teacher checkpoint (file or run folder)",
             NotFoundError.exit_code)

    # refuses a wrong layout with a clear message before any worker starts
    ckpt = load_teacher(path, expected_layout=get_layout(FrameSchemaConfig().bev_layout))
    sha = ckpt.sha256
    return functools.partial(TeacherPolicy, str(path)), sha, {"path": str(path), "sha256": sha,
                                                              "provenance": ckpt.provenance}


def register(app: typer.Typer) -> None:
    @app.command()
    @handle_errors
    def collect(
        out: str = typer.Option(..., "--out", help="dataset root (folder or fsspec URL)"),
        benchmark: str = typer.Option("default", help="benchmark name (configs/benchmarks/NAME.yaml)"),
        split: str = typer.Option("train", help="benchmark split"),
        policy: str = typer.Option("expert", help="'expert' or a teacher checkpoint (PATH.pt or a teacher run folder)"),
        fmt: str = typer.Option("zarr", "--format", help="zarr or mcap"),
        episodes: Optional[int] = typer.Option(None, min=1, help="episodes to drive (default: the split's pairs once)"),
        workers: int = typer.Option(1, min=1, help="simulator processes"),
        resume: bool = typer.Option(False, help="continue a killed run: skip stored episodes, drop temp shards"),
        append: bool = typer.Option(False, help="add episodes to a root collected with another config"),
        store_every: int = typer.Option(5, min=1, help="store every K-th policy step (5 = 2 Hz at 10 Hz)"),
        max_steps: Optional[int] = typer.Option(None, min=1, help="cap on policy steps per episode"),
        noise: float = typer.Option(0.0, min=0.0, help="std of Gaussian noise on the applied action"),
        noise_fraction: float = typer.Option(0.0, min=0.0, max=1.0, help="share of episodes driven with --noise"),
        noise_correlation: float = typer.Option(0.0, min=0.0, help="seconds: correlated (Ornstein-Uhlenbeck) noise "
                                                "with this time constant; 0 draws it afresh every step"),
        dagger: bool = typer.Option(False, help="label every stored state with the expert's action"),
        rule: bool = typer.Option(True, "--rule/--no-rule", help="apply the safety rule"),
        sensors: bool = typer.Option(True, "--sensors/--no-sensors", help="cameras, LiDAR, IMU (off: BEV only)"),
        features: Optional[bool] = typer.Option(None, "--features/--no-features",
                                                help="store teacher taps (default: on for a teacher, off for the expert)"),
        lidar_points: int = typer.Option(8192, min=1, help="LiDAR point budget per frame"),
        camera_codec: str = typer.Option("jpeg", help="jpeg (lossy) or png (lossless)"),
        shard_frames: int = typer.Option(256, min=1, help="frames per shard (whole episodes only)"),
        quiet: bool = typer.Option(False, help="no progress bar"),
        backend: str = typer.Option("local", help="local (process pool) or ray (Ray tasks; RAY_ADDRESS picks the cluster)"),
        json_out: bool = typer.Option(False, "--json", help="print the summary as one JSON document (docs/cli.md)"),
    ) -> None:
        """Drive a benchmark split with a policy + the safety rule and write Zarr or MCAP shards."""
        # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
        from rich.table import Table

        from datatools.collect import CollectConfig, collect as run_collect, plan_episodes
        from datatools.sim.benchmarks import load_benchmark

        if fmt not in ("zarr", "mcap"):
            fail(f"--format must be zarr or mcap, not {fmt!r}", 2)
        bench = load_benchmark(benchmark)
        pairs = bench.split(split)
        factory, sha, teacher_info = policy_factory(policy)
        want_features = (sha is not None) if features is None else features
        if want_features and sha is None:
            fail("--features needs a teacher checkpoint as --policy (the expert has no feature taps)", 2)
        schema_cfg = FrameSchemaConfig(taps=ALL_TAPS if want_features else (), lidar_max_points=lidar_points,
                                       camera_codec=camera_codec)
        if not sensors:
            schema_cfg = schema_cfg.with_(cameras=(), lidar_max_points=1)
        cfg = CollectConfig(store_every=store_every, max_steps=max_steps, noise_std=noise,
                            noise_episode_fraction=noise_fraction, noise_correlation_s=noise_correlation,
                            label_with_expert=dagger, use_rule=rule,
                            sensors=sensors, schema=schema_cfg)
        expert_factory = None
        if dagger:
            # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
            from datatools.sim.expert import RuleBasedExpert
            expert_factory = functools.partial(RuleBasedExpert)
        plans = plan_episodes(pairs, episodes, prefix=f"{benchmark}-{split}-")
        summary = run_collect(out, plans, cfg, factory, fmt=fmt, workers=workers, resume=resume,
                              expert_factory=expert_factory, max_shard_frames=shard_frames, progress=show_progress(quiet),
                              backend=backend, append=append,
                              manifest_extra={"teacher_sha256": sha, "teacher": teacher_info,
                                              "sim": {"benchmark": benchmark, "split": split},
                                              "collector": {"policy": policy if sha is None else "teacher"}})
        if json_out:
            from dataclasses import asdict

            echo_json({**asdict(summary), "frames_per_s": summary.frames_per_s})
            if summary.failed:
                raise typer.Exit(1)
            return
        t = Table(title=f"collected into {out}")
        for c in ("planned", "skipped (resume)", "done", "failed", "frames", "frames/s", "seconds"):
            t.add_column(c, justify="right")
        t.add_row(str(summary.planned), str(summary.skipped), str(summary.done), str(summary.failed),
                  str(summary.frames), f"{summary.frames_per_s:.1f}", f"{summary.seconds:.1f}")
        console.print(t)
        if summary.outcomes:
            console.print("outcomes: " + ", ".join(f"{k} {v}" for k, v in sorted(summary.outcomes.items())))
        for f in summary.failures[:10]:
            console.print(f"[yellow]failed:[/] {f}", highlight=False)
        if summary.failed:
            raise typer.Exit(1)
