"""Shared CLI plumbing: every command turns a known failure into one line on stderr and a non-zero exit;
stdout never truncates when it is not a terminal; --json output; logging set up from -v / -q."""
from __future__ import annotations

import csv
import dataclasses
import errno
import functools
import io
import json
import logging
import sys
from typing import Annotated, Optional

import typer
from rich.console import Console, ConsoleDimensions
from schemas.config_loader import ConfigError
from schemas.errors import DrivekitError, NotFoundError, StorageFullError, one_line

# wide enough that no table column is ever cut when stdout is a pipe or a file
PIPE_WIDTH = 100_000


class StdoutConsole(Console):
    """A rich console on stdout that, when stdout is not a terminal, ignores COLUMNS and never truncates."""

    @property
    def size(self) -> ConsoleDimensions:
        if not self.is_terminal:
            return ConsoleDimensions(PIPE_WIDTH, 25)
        return super().size

    @size.setter
    def size(self, new_size) -> None:  # rich's own setter, kept
        Console.size.fset(self, new_size)


console = StdoutConsole()
err_console = Console(stderr=True)


class _State:
    """Root options (-v / -q) that every command reads."""

    verbosity = 0  # -1 quiet, 0 default, 1 info, 2 debug


state = _State()


def show_progress(quiet_flag: bool = False) -> bool:
    """Whether a command draws progress bars: not with its own --quiet, not with the app's -q."""
    return not quiet_flag and state.verbosity >= 0


def setup_logging(verbosity: int) -> None:
    """Library code logs through `logging`; the CLI shows it on stderr: warnings by default, -v info, -vv debug,
    -q errors only."""
    from rich.logging import RichHandler

    state.verbosity = verbosity
    level = {-1: logging.ERROR, 0: logging.WARNING, 1: logging.INFO}.get(verbosity, logging.DEBUG)
    logging.captureWarnings(True)  # the library's warnings.warn(...) go through the same handler
    for name in ("schemas", "datatools", "distill", "cli", "py.warnings"):
        log = logging.getLogger(name)
        log.setLevel(level)
        for h in list(log.handlers):
            if getattr(h, "_drivekit", False):
                log.removeHandler(h)
        h = RichHandler(console=err_console, show_time=verbosity >= 2, show_path=verbosity >= 2,
                        markup=False, rich_tracebacks=False)
        h._drivekit = True
        log.addHandler(h)


def echo_json(obj) -> None:
    """One JSON document on stdout (the schemas are in docs/cli.md)."""
    typer.echo(json.dumps(obj, indent=2, default=_json_default))


def print_report(rep, json_out: bool, lines=()) -> None:
    """A command's closing report: the dataclass as one JSON document (--json), else `lines` (one each) and its
    summary()."""
    if json_out:
        echo_json(dataclasses.asdict(rep))
        return
    for line in lines:
        console.print(line, highlight=False, soft_wrap=True)
    console.print(rep.summary(), highlight=False, soft_wrap=True)


def _json_default(o):
    import dataclasses
    from pathlib import PurePath

    if dataclasses.is_dataclass(o):
        return dataclasses.asdict(o)
    if isinstance(o, PurePath):
        return str(o)
    if hasattr(o, "isoformat"):  # datetimes in parquet tables
        return o.isoformat()
    if hasattr(o, "item"):  # numpy scalars
        return o.item()
    if hasattr(o, "tolist"):
        return o.tolist()
    if isinstance(o, (set, tuple)):
        return list(o)
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


def echo_csv(columns: list[str], rows: list[dict]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    sys.stdout.write(buf.getvalue())


def fail(message: str, code: int = 1) -> None:
    from rich.markup import escape

    err_console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


def handle_errors(fn):
    """Decorator for typer commands: DrivekitError / OSError -> one clear line, exit code != 0
    (the codes are schemas.errors.EXIT_CODES)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except typer.Exit:
            raise
        except DrivekitError as e:
            fail(one_line(e), e.exit_code)
        except FileNotFoundError as e:
            fail(f"no such file or directory: {e.filename or e}", NotFoundError.exit_code)
        except OSError as e:
            if e.errno == errno.ENOSPC:
                fail(f"disk full while writing{(' ' + str(e.filename)) if e.filename else ''}; that write is "
                     "incomplete: free some space and run the command again", StorageFullError.exit_code)
            fail(f"{e.strerror or e}{(': ' + str(e.filename)) if e.filename else ''}", 1)
        except KeyboardInterrupt:
            fail("interrupted", 130)

    return wrapper


class ShardProgress:
    """A progress bar on stderr for the library's `on_shard(stage, done, total)` callbacks (validate, repair,
    convert, index --rebuild); drawn only when stderr is a terminal and progress is not switched off."""

    def __init__(self, enabled: bool = True, unit: str = "shards"):
        self.enabled = enabled and err_console.is_terminal
        self.unit = unit
        self.bar = None
        self.tasks: dict[str, int] = {}

    def __enter__(self):
        if self.enabled:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self.bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                TextColumn(self.unit), TimeElapsedColumn(), console=err_console, transient=True)
            self.bar.start()
        return self

    def __call__(self, stage: str, done: int, total: int) -> None:
        if self.bar is None:
            return
        if stage not in self.tasks:
            self.tasks[stage] = self.bar.add_task(stage, total=total)
        self.bar.update(self.tasks[stage], completed=done, total=total)

    def __exit__(self, *exc):
        if self.bar is not None:
            self.bar.stop()


def print_choice(res: dict, run: str, key: str, agent: str) -> None:
    """A checkpoint choice (distill/choose.py) a line per candidate, then the chosen one and how to drive it."""
    for r in res[f"{key}s"]:
        ds = r["driving_score"]
        mark = "  <- chosen" if r[key] == res["chosen"][key] else ""
        console.print(f"{key} {r[key]:>6}: DS {100 * ds['mean']:5.1f} [{100 * ds['ci95'][0]:.1f}, "
                      f"{100 * ds['ci95'][1]:.1f}] over {r['episodes']} episodes{mark}", highlight=False)
    s = res["settings"]
    console.print(f"chose {key} {res['chosen'][key]} of {run} on {s['benchmark']}/{s['split']}: {run}/chosen.pt "
                  f"(drive it as {agent}:{run}/chosen.pt); {run}/choice.json, {run}/choice.png",
                  highlight=False, soft_wrap=True)


def training_seeds(runs: list[str]) -> dict[int, str]:
    """`drivekit distill choose-training`'s runs as {seed: run}: RUN is seed = its position, SEED=RUN names it."""
    out: dict[int, str] = {}
    for i, r in enumerate(runs):
        seed, sep, path = r.partition("=")
        if sep and seed.isdigit():
            k, run = int(seed), path
        else:
            k, run = i, r
        if k in out:
            raise ConfigError(f"seed {k} is given twice ({out[k]} and {run})")
        out[k] = run
    return out


def print_training_choice(res: dict, out: str) -> None:
    """A training choice (distill/choose.py): a line per seed, then the chosen run."""
    for r in res["seeds"]:
        ds = r["driving_score"]
        mark = "  <- chosen" if r["seed"] == res["chosen"]["seed"] else ""
        console.print(f"seed {r['seed']:>3}: DS {100 * ds['mean']:5.1f} [{100 * ds['ci95'][0]:.1f}, "
                      f"{100 * ds['ci95'][1]:.1f}] over {r['episodes']} episodes, {r['run']}{mark}",
                      highlight=False, soft_wrap=True)
    s = res["settings"]
    console.print(f"chose seed {res['chosen']['seed']} on {s['benchmark']}/{s['split']}: {res['chosen']['run']} "
                  f"(drive it as distill:{res['chosen']['run']}); {out}/choice.json, {out}/choice.png",
                  highlight=False, soft_wrap=True)


# the options of every choice made by driving (drivekit teacher choose, distill choose, distill choose-training):
# `benchmark: ChoiceBenchmark = "default"` and so on, so the three commands say the same things the same way
ChoiceBenchmark = Annotated[str, typer.Option(help="benchmark name (configs/benchmarks/NAME.yaml)")]
ChoiceSplit = Annotated[str, typer.Option(help="benchmark split to choose on (never the one you report: eval)")]
ChoiceMaxSteps = Annotated[Optional[int], typer.Option("--max-steps", min=1, help="cap on policy steps per episode")]
ChoiceRule = Annotated[bool, typer.Option("--rule/--no-rule", help="apply the safety rule while choosing")]
ChoiceWorkers = Annotated[int, typer.Option(min=1, help="simulator processes")]
ChoiceQuiet = Annotated[bool, typer.Option(help="no progress bar")]
