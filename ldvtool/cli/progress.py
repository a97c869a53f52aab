"""Progress of long work, the one helper every command uses.

On a terminal, rich's bars on stderr; off one (a pipe, a log), a plain line every
:data:`PROGRESS_INTERVAL_S` seconds (:class:`ProgressLines`), so that a run of minutes in a log
says how far it got; nothing with ``--quiet``.
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

from ldvtool.cli.common import Output

#: Seconds between two progress lines when stderr is not a terminal (a pipe, a log).
PROGRESS_INTERVAL_S = 5.0


class ProgressLines:
    """Progress off a terminal: a plain line on stderr at most every ``interval_s`` seconds
    (``simulate frames: rendering 120/500 frames, 10 s, about 32 s left``), and a last one
    at the end when any was printed; nothing for work shorter than ``interval_s``.

    It takes the calls of rich's ``Progress`` that the commands make (``add_task``,
    ``update``, ``advance``), so that a command drives a bar and the lines alike.
    """

    def __init__(
        self,
        command: str,
        interval_s: float | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.command = command
        self.interval_s = PROGRESS_INTERVAL_S if interval_s is None else interval_s
        self.clock = clock
        self.start = self.last = clock()
        self.printed = False
        self.shown = ""
        self.tasks: list[list[Any]] = []  # [label, unit, done, total]

    def add_task(self, description: str, total: int | None = None, unit: str = "") -> int:
        self.tasks.append([description, unit, 0, total])
        return len(self.tasks) - 1

    def update(self, task: int, completed: int | None = None, total: int | None = None) -> None:
        if completed is not None:
            self.tasks[task][2] = completed
        if total is not None:
            self.tasks[task][3] = total
        self._tick(task)

    def advance(self, task: int, n: int = 1) -> None:
        self.tasks[task][2] += n
        self._tick(task)

    def line(self, task: int) -> str:
        label, unit, done, total = self.tasks[task]
        elapsed = self.clock() - self.start
        count = f"{done}" if total is None else f"{done}/{total}"
        text = f"{self.command}: {label} {count}{f' {unit}' if unit else ''}, {elapsed:.0f} s"
        if total and 0 < done < total:
            text += f", about {elapsed * (total - done) / done:.0f} s left"
        return text

    def _tick(self, task: int) -> None:
        now = self.clock()
        if now - self.last >= self.interval_s:
            self.last = now
            self._print(self.line(task))

    def _print(self, text: str) -> None:
        print(text, file=sys.stderr, flush=True)
        self.printed, self.shown = True, text

    def close(self) -> None:
        """The last state of the last task, when lines were printed and it is not shown."""
        if self.printed and self.tasks:
            text = self.line(len(self.tasks) - 1)
            if text != self.shown:
                self._print(text)


def _command_name() -> str:
    """``calibrate``, ``simulate frames``: the running command's path without the program."""
    from typer._click.globals import get_current_context

    ctx = get_current_context(silent=True)
    return " ".join(ctx.command_path.split()[1:]) if ctx is not None else "ldvtool"


@contextlib.contextmanager
def progress_bars(out: Output) -> Iterator[Any]:
    """Rich progress bars on stderr (description, bar, done/total, time left) on a terminal,
    :class:`ProgressLines` off one, or None with ``--quiet``."""
    if out.quiet:
        yield None
        return
    if not sys.stderr.isatty():
        lines = ProgressLines(_command_name())
        yield lines
        lines.close()
        return
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeRemainingColumn,
    )

    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        console=out.err,
        transient=True,
    ) as bar:
        yield bar


@contextlib.contextmanager
def progress_steps(
    out: Output, total: int, label: str, unit: str = ""
) -> Iterator[Callable[[int], None] | None]:
    """One bar (or line, see :func:`progress_bars`) of ``total`` steps of ``unit``: yields
    ``advance(n)``, or None with ``--quiet``."""
    with progress_bars(out) as bars:
        if bars is None:
            yield None
            return
        task = _add_task(bars, label, total, unit)
        yield lambda n: bars.advance(task, n)


@contextlib.contextmanager
def progress_callback(
    out: Output, label: str, unit: str = ""
) -> Iterator[Callable[[int, int | None], None] | None]:
    """One bar (or line, see :func:`progress_bars`) for work done in steps of ``unit``:
    yields ``progress(done, total)`` (total None when not known), or None with ``--quiet``."""
    with progress_bars(out) as bars:
        if bars is None:
            yield None
            return
        task = _add_task(bars, label, None, unit)

        def progress(done: int, total: int | None) -> None:
            bars.update(task, completed=done, total=total)

        yield progress


def _add_task(bars: Any, label: str, total: int | None, unit: str) -> Any:
    if isinstance(bars, ProgressLines):
        return bars.add_task(label, total=total, unit=unit)
    return bars.add_task(label, total=total)
