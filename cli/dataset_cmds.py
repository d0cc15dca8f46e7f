"""CLI commands: dataset (info, episodes, validate, repair, convert, migrate, index, show, video, synth)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from cli.common import (ShardProgress, console, echo_csv, echo_json, err_console, fail, handle_errors, print_report,
                        show_progress)
from schemas import FrameSchemaConfig, default_cameras
from schemas.errors import CorruptShardError

JSON_HELP = "print one JSON document instead of tables (schema: docs/cli.md)"


def register(app: typer.Typer) -> None:
    @app.command()
    @handle_errors
    def info(root: str = typer.Argument(..., help="dataset root (folder or fsspec URL)"),
             json_out: bool = typer.Option(False, "--json", help="print the summary as JSON")) -> None:
        """Counts, fields (dtype, shape, codec, bytes per frame) and episode outcomes."""
        # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
        from dataclasses import asdict

        from datatools.inspect import dataset_info
        d = dataset_info(root)
        if json_out:
            echo_json(asdict(d))
            return
        for t in d.tables():
            console.print(t)

    @app.command()
    @handle_errors
    def episodes(root: str = typer.Argument(..., help="dataset root"),
                 where: Optional[str] = typer.Option(None, "--where", help="filter, e.g. \"outcome == 'collision' "
                                                                           "and route_completion > 0.5\""),
                 limit: int = typer.Option(50, min=0, help="rows of the table to print (0: all; --json and csv print all)"),
                 json_out: bool = typer.Option(False, "--json", help=JSON_HELP),
                 fmt: str = typer.Option("table", "--format", help="table, csv or json")) -> None:
        """List episodes (episodes.parquet), optionally filtered."""
        # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
        from rich.table import Table

        from datatools.store import filter_table, open_dataset
        if fmt not in ("table", "csv", "json"):
            raise typer.BadParameter(f"{fmt!r} is not one of table, csv, json", param_hint="--format")
        t = filter_table(open_dataset(root).episodes, where)
        if json_out or fmt == "json":
            echo_json({"count": t.num_rows, "episodes": t.to_pylist()})
            return
        if fmt == "csv":
            echo_csv(t.column_names, t.to_pylist())
            return
        table = Table(title=f"{t.num_rows} episode(s)")
        cols = ["episode_id", "scenario", "seed", "outcome", "route_completion", "num_frames", "shard"]
        for c in cols:
            table.add_column(c, justify="right" if c in ("seed", "route_completion", "num_frames") else "left",
                             overflow="fold")
        rows = t.select(cols).to_pylist()
        for r in rows[:limit or None]:
            table.add_row(*(f"{r[c]:.3f}" if isinstance(r[c], float) else str(r[c]) for c in cols))
        console.print(table)
        if limit and len(rows) > limit:
            console.print(f"... {len(rows) - limit} more (use --limit 0)")

    @app.command()
    @handle_errors
    def validate(root: str = typer.Argument(..., help="dataset root"),
                 values: bool = typer.Option(True, "--values/--no-values",
                                             help="scan float fields for NaN/inf"),
                 json_out: bool = typer.Option(False, "--json", help=JSON_HELP),
                 quiet: bool = typer.Option(False, "--quiet", help="no progress bar")) -> None:
        """Check schema, versions, every chunk's checksum, counts and the index; exit 1 listing each problem."""
        # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
        from datatools.store import validate_dataset
        with ShardProgress(show_progress(quiet)) as bar:
            rep = validate_dataset(root, check_values=values, on_shard=bar)
        if json_out:
            echo_json(rep.to_json())
            if not rep.ok:
                raise typer.Exit(1)
            return
        for w in rep.warnings:
            err_console.print(f"[yellow]warning:[/] {w}", highlight=False, soft_wrap=True)
        for p in rep.problems:
            err_console.print(f"[bold red]problem:[/] {p}", highlight=False, soft_wrap=True)
        console.print(rep.summary(), highlight=False, soft_wrap=True)
        if not rep.ok:
            raise typer.Exit(1)

    @app.command()
    @handle_errors
    def repair(root: str = typer.Argument(..., help="local dataset root"),
               json_out: bool = typer.Option(False, "--json", help=JSON_HELP),
               quiet: bool = typer.Option(False, "--quiet", help="no progress bar")) -> None:
        """Salvage complete episodes from interrupted and damaged shards, quarantine the rest, rebuild the index."""
        # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
        from datatools.store import repair_dataset
        with ShardProgress(show_progress(quiet)) as bar:
            rep = repair_dataset(root, on_shard=bar)
        print_report(rep, json_out, [f"- {a}" for a in rep.actions])

    @app.command()
    @handle_errors
    def convert(src: str = typer.Argument(..., help="source dataset root"),
                dst: str = typer.Argument(..., help="new dataset root"),
                to: str = typer.Option(..., "--to", help="zarr or mcap"),
                check: bool = typer.Option(False, "--check", help="compare every frame after converting"),
                resume: bool = typer.Option(False, "--resume",
                                            help="continue an interrupted convert into the same DST"),
                json_out: bool = typer.Option(False, "--json", help=JSON_HELP),
                quiet: bool = typer.Option(False, "--quiet", help="no progress bar")) -> None:
        """Convert a dataset between Zarr and MCAP shard by shard, without loss."""
        # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
        from datatools.store import convert_dataset
        with ShardProgress(show_progress(quiet)) as bar:
            rep = convert_dataset(src, dst, to, check=check, on_shard=bar, resume=resume)
        print_report(rep, json_out)

    @app.command()
    @handle_errors
    def migrate(root: str = typer.Argument(..., help="dataset root in format v1"),
                out: Optional[str] = typer.Option(None, "--out", help="write the v2 dataset here (default: in place)"),
                check: bool = typer.Option(True, "--check/--no-check", help="compare every frame after migrating"),
                json_out: bool = typer.Option(False, "--json", help=JSON_HELP)) -> None:
        """Rewrite a format-v1 dataset as format v2 (Zarr core types, labelled tables, statistics), losslessly."""
        # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
        from datatools.store.migrate import migrate_dataset
        rep = migrate_dataset(root, out, check=check)
        print_report(rep, json_out)

    @app.command()
    @handle_errors
    def index(root: str = typer.Argument(..., help="dataset root"),
              rebuild: bool = typer.Option(False, "--rebuild",
                                           help="rebuild index.parquet and episodes.parquet"),
              json_out: bool = typer.Option(False, "--json", help=JSON_HELP),
              quiet: bool = typer.Option(False, "--quiet", help="no progress bar")) -> None:
        """Show, or rebuild from the shards, the episode and frame tables and the per-field statistics."""
        # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
        from datatools.store import finalize_dataset, open_dataset
        if rebuild:
            import warnings

            left_out: list = []
            with ShardProgress(show_progress(quiet)) as bar, warnings.catch_warnings():
                warnings.simplefilter("ignore")  # what was left out is said below, once
                m = finalize_dataset(root, on_shard=bar, left_out=left_out, stats=True)
            c = m.counts
            if json_out:
                echo_json({"root": root, "rebuilt": True, **c, "left_out": left_out})
            else:
                console.print(f"rebuilt {root}: {c['episodes']} episodes, {c['frames']} frames, {c['shards']} "
                              "shards", highlight=False, soft_wrap=True)
            if left_out:
                fail(f"left out {len(left_out)} shard(s) it cannot read, with their episodes: "
                     f"{'; '.join(left_out)}; `drivekit repair {root}` salvages their complete episodes",
                     CorruptShardError.exit_code)
            return
        ds = open_dataset(root)
        if json_out:
            echo_json({"root": root, "rebuilt": False, "episodes": ds.episodes.num_rows, "frames": len(ds),
                       "shards": len(ds.shard_names), "trimmed_frames": len(ds.trimmed_rows())})
            return
        console.print(f"{root}: {ds.episodes.num_rows} episodes, {len(ds)} frames, {len(ds.shard_names)} shards "
                      f"(trimmed: {len(ds.trimmed_rows())} frames)", highlight=False, soft_wrap=True)

    @app.command()
    @handle_errors
    def show(root: str = typer.Argument(..., help="dataset root"),
             frame: int = typer.Option(0, "--frame", "-f", help="global frame row (negative counts from the end: "
                                                                "-1 is the last frame)"),
             out: Path = typer.Option(Path("frame.png"), "--out", "-o", dir_okay=False, help="PNG to write")) -> None:
        """Render one frame (cameras, every BEV channel, teacher maps) to a PNG."""
        # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
        from datatools.inspect import render_frame_grid, save_png
        from datatools.store import open_dataset
        ds = open_dataset(root)
        if not -len(ds) <= frame < len(ds):
            fail(f"frame {frame} out of range: the dataset has {len(ds)} frames", 2)
        save_png(render_frame_grid(ds.read_frame(frame), ds.schema), out)
        console.print(f"wrote {out}", highlight=False, soft_wrap=True)

    @app.command()
    @handle_errors
    def video(root: str = typer.Argument(..., help="dataset root"),
              episode: str = typer.Option(..., "--episode", "-e", help="episode id"),
              out: Path = typer.Option(Path("episode.mp4"), "--out", "-o", dir_okay=False, help="mp4 to write"),
              fps: Optional[float] = typer.Option(None, min=0.1, help="frames per second (default: the dataset's)"),
              quiet: bool = typer.Option(False, "--quiet", help="no progress bar")) -> None:
        """Export one episode as an mp4 of frame grids."""
        # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
        from datatools.inspect import export_episode_video
        with ShardProgress(show_progress(quiet), unit="frames") as bar:
            n = export_episode_video(root, episode, out, fps=fps, on_frame=lambda d, t: bar("video", d, t))
        console.print(f"wrote {out} ({n} frames)", highlight=False, soft_wrap=True)

    @app.command()
    @handle_errors
    def synth(root: str = typer.Argument(..., help="dataset root to create or extend"),
              episodes: int = typer.Option(4, "--episodes", "-n", min=1),
              frames: int = typer.Option(32, "--frames", "-f", min=1, help="frames per episode"),
              format: str = typer.Option("zarr", "--format", help="zarr or mcap"),
              seed: int = typer.Option(0, help="seed (episode ids include it: use another to append)"),
              cameras: int = typer.Option(4, min=0, max=4, help="how many of the default cameras"),
              lidar_points: int = typer.Option(8192, min=1, help="LiDAR point budget per frame"),
              max_shard_frames: int = typer.Option(2048, min=1)) -> None:
        """Write a synthetic dataset (schemas.synthetic frames; outcomes cycle success/collision/timeout/stuck)."""
        # deferred: a command imports its stack when it runs, so `drivekit --help` and the other commands stay fast
        from datatools.store.synth import write_synthetic_dataset
        cfg = FrameSchemaConfig(cameras=default_cameras()[:cameras], lidar_max_points=lidar_points)
        write_synthetic_dataset(root, episodes, frames, format=format, seed=seed, config=cfg,
                                max_shard_frames=max_shard_frames)
        console.print(f"wrote {episodes} episodes x {frames} frames ({format}) to {root}",
                      highlight=False, soft_wrap=True)
