"""The one rich console (stderr) for logs and progress bars; data always goes to files."""

from __future__ import annotations

import contextlib
from typing import Callable, Iterator

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

console = Console(stderr=True, highlight=False)
VERBOSITY = {"level": 0}


def set_verbosity(verbose: int, quiet: bool) -> None:
    VERBOSITY["level"] = -1 if quiet else verbose


def info(msg: str) -> None:
    if VERBOSITY["level"] >= 0:
        console.print(msg)


def debug(msg: str) -> None:
    if VERBOSITY["level"] >= 1:
        console.print(f"[dim]{msg}[/dim]")


@contextlib.contextmanager
def progress(description: str) -> Iterator[Callable[[int, int], None]]:
    """A callback(done, total) that drives a progress bar on stderr (silent with -q)."""
    if VERBOSITY["level"] < 0:
        yield lambda done, total: None
        return
    columns = [TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
               TimeRemainingColumn()]
    state: dict = {}

    def update(done: int, total: int) -> None:
        # started on the first report, so input errors found before any work print no empty bar
        if not state:
            state["bar"] = Progress(*columns, console=console, transient=False)
            state["bar"].start()
            state["task"] = state["bar"].add_task(description, total=total)
        state["bar"].update(state["task"], completed=done, total=total)

    try:
        yield update
    finally:
        if state:
            state["bar"].stop()
