"""Shared CLI plumbing: every command turns a known failure into one line on stderr and a non-zero exit."""
from __future__ import annotations

import errno
import functools
import sys

import typer
from rich.console import Console

console = Console()
err_console = Console(stderr=True)


def fail(message: str, code: int = 1) -> None:
    err_console.print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


def handle_errors(fn):
    """Decorator for typer commands: DrivekitError / OSError -> one clear line, exit code != 0."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from schemas.errors import DrivekitError, one_line

        try:
            return fn(*args, **kwargs)
        except typer.Exit:
            raise
        except DrivekitError as e:
            fail(one_line(e), e.exit_code)
        except FileNotFoundError as e:
            fail(f"no such file or directory: {e.filename or e}", 2)
        except OSError as e:
            if e.errno == errno.ENOSPC:
                fail(f"disk full while writing{(' ' + str(e.filename)) if e.filename else ''}; that write is "
                     "incomplete: free some space and run the command again", 6)
            fail(f"{e.strerror or e}{(': ' + str(e.filename)) if e.filename else ''}", 1)
        except KeyboardInterrupt:
            fail("interrupted", 130)

    return wrapper
