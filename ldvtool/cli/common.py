"""What every command shares: output streams, JSON, option types and their checks.

The options that several commands take are declared here once. Those whose help is the same
everywhere are aliases (``calibration: CalibrationOption``); the others are option factories
that take the command's own help text, used as the metadata of an ``Annotated`` parameter
(``seed: Annotated[int, seed_option("Seed of the patterns.")] = 0``). Value checks that typer's
``min=`` cannot express (strictly positive, finite, a unit in the message) are callbacks that
raise :class:`BadValue`; the entry point (:class:`ldvtool.cli.main.LdvGroup`) turns them, and
every :class:`~ldvtool.errors.LdvError`, into one ``error: ...`` line and exit status 1. The
callbacks keep ``--help`` as it is (``min=`` would add a range to the type column).
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer

from ldvtool.errors import LdvError

F = TypeVar("F", bound=Callable[..., Any])


class BadValue(typer.BadParameter):
    """An option value refused by one of the checks below; its message follows the option's
    name in the error line (``must be a positive number of s, got 0.0``)."""


Check = Callable[[Any], Any]


def checked(ok: Callable[[Any], bool], must: str) -> Check:
    """An option callback that refuses a value (not None) for which ``ok`` is false, with
    ``--name must be <must>, got <value>``."""

    def check(value: Any) -> Any:
        if value is not None and not ok(value):
            raise BadValue(f"must be {must}, got {value}")
        return value

    return check


def _of(unit: str) -> str:
    return f" of {unit}" if unit else ""


def positive(unit: str = "") -> Check:
    """``must be a positive number [of unit]``: finite and > 0."""
    return checked(lambda x: math.isfinite(x) and x > 0, f"a positive number{_of(unit)}")


def non_negative(unit: str = "") -> Check:
    """``must be a non-negative number [of unit]``: finite and >= 0."""
    return checked(lambda x: math.isfinite(x) and x >= 0, f"a non-negative number{_of(unit)}")


def finite(unit: str = "") -> Check:
    """``must be a finite number [of unit]``."""
    return checked(math.isfinite, f"a finite number{_of(unit)}")


def at_least(n: int, why: str = "") -> Check:
    """``must be at least n[ why]`` for whole numbers."""
    return checked(lambda k: k >= n, f"at least {n}{why}")


def one_of(choices: tuple[str, ...]) -> Check:
    """``must be one of a, b, got 'x'``: a value among ``choices`` (the help keeps its type
    column, where a ``click.Choice`` would list them)."""

    def check(value: Any) -> Any:
        if value is not None and value not in choices:
            raise BadValue(f"must be one of {', '.join(choices)}, got {value!r}")
        return value

    return check


CalibrationOption = Annotated[
    Path,
    typer.Option(
        "--calibration",
        "-c",
        help="Calibration file (rig.yaml): beams and computation origin, mm.",
        show_default=False,
        dir_okay=False,
    ),
]
JsonOption = Annotated[
    bool,
    typer.Option(
        "--json",
        help="Print one JSON object with the result on stdout (human output goes to stderr).",
    ),
]
QuietOption = Annotated[
    bool,
    typer.Option("--quiet", "-q", help="No progress bars or tables; warnings and errors only."),
]
BoardOption = Annotated[str, typer.Option("--board", help="Chessboard inner corners COLSxROWS.")]
SquareOption = Annotated[float, typer.Option("--square", help="Square side, mm.")]
FpsOption = Annotated[
    float,
    typer.Option("--fps", help="Frame rate, frames per second.", callback=positive()),
]


def calibration_option(help: str) -> Any:
    """``-c/--calibration`` where it may be left out (``Path | None``)."""
    return typer.Option("--calibration", "-c", help=help, dir_okay=False)


def output_option(help: str, *, folder: bool = False, **kwargs: Any) -> Any:
    """``-o/--output``: a file, or with ``folder`` a folder."""
    if folder:
        return typer.Option("--output", "-o", help=help, file_okay=False, **kwargs)
    return typer.Option("--output", "-o", help=help, dir_okay=False, **kwargs)


def file_option(name: str, help: str, **kwargs: Any) -> Any:
    """An option naming a file (not a folder): ``--truth``, ``--plot``, ``--intrinsics`` ..."""
    return typer.Option(name, help=help, dir_okay=False, **kwargs)


def seed_option(help: str) -> Any:
    """``--seed``, a whole number >= 0."""
    return typer.Option("--seed", help=help, min=0)


def duration_option(help: str, unit: str = "s") -> Any:
    """``-d/--duration``, a positive number of seconds."""
    return typer.Option("--duration", "-d", help=help, callback=positive(unit))


def pattern_option(help: str) -> Any:
    """``-p/--pattern``, a motion of :func:`ldvtool.core.motion.make_motion`."""
    return typer.Option("--pattern", "-p", help=help)


def noise_option(help: str, check: Check | None = None) -> Any:
    """``--noise`` (by default a positive number of mm/s)."""
    return typer.Option("--noise", help=help, callback=check or positive("mm/s"))


def workers_option(help: str, **kwargs: Any) -> Any:
    """``--workers``, processes (at least 1; None: the library's default)."""
    return typer.Option("--workers", help=help, callback=at_least(1), **kwargs)


# the design studies' options
DistanceOption = Annotated[
    float, typer.Option("--distance", help="Target distance D, mm.", callback=positive("mm"))
]
SigmaNoiseOption = Annotated[
    float, noise_option("1-sigma noise of each beam, mm/s, for the sigmas.")
]
StudyPlotOption = Annotated[
    Path | None, file_option("--plot", "Write the study's figure (.png or .pdf).")
]


def radius_option(help: str) -> Any:
    """``--radius`` of a design study's target pattern, a positive number of mm."""
    return typer.Option("--radius", help=help, callback=positive("mm"))


def fail(message: str) -> typer.Exit:
    """Print ``error: message`` on stderr and return the exit to raise (status 1)."""
    print(f"error: {message}", file=sys.stderr, flush=True)
    return typer.Exit(1)


def handle_errors(func: F) -> F:
    """Turn :class:`LdvError` (and running out of memory) raised by a command into one
    ``error:`` line and exit 1.

    To go: the root group (:class:`ldvtool.cli.main.LdvGroup`) does this for every command;
    remove it from the commands that still use it, then remove it."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except LdvError as exc:
            raise fail(str(exc)) from None
        except MemoryError as exc:
            # numpy says how much it could not allocate
            detail = f": {exc}" if str(exc) else ""
            raise fail(
                f"not enough memory{detail}; ask for less (a shorter --duration, fewer samples, "
                "frames or images)"
            ) from None

    return wrapper  # type: ignore[return-value]


def json_safe(value: Any) -> Any:
    """Replace NaN and infinities by None, numpy values by plain ones, recursively."""
    try:
        import numpy as np
    except ImportError:  # pragma: no cover
        np = None  # type: ignore[assignment]
    if np is not None and isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if np is not None and isinstance(value, np.generic):
        return json_safe(value.item())
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value


#: The twist's components, in the order of ``X = (wx, wy, wz, vx, vy, vz)``.
DOF_NAMES = ("wx", "wy", "wz", "vx", "vy", "vz")


def sigma_json(sigma: Any) -> dict[str, float]:
    """Per-DOF 1-sigma (6,) in rad/s and mm/s -> ``{"wx_deg_s": ..., "vz_mm_s": ...}``."""
    return {
        (f"{n}_deg_s" if k < 3 else f"{n}_mm_s"): (
            math.degrees(float(sigma[k])) if k < 3 else float(sigma[k])
        )
        for k, n in enumerate(DOF_NAMES)
    }


def sigma_table(title: str, first: str | None = None) -> Any:
    """A rich table for per-DOF 1-sigma rows: an optional ``first`` column, then wx, wy, wz
    (deg/s) and vx, vy, vz (mm/s)."""
    from rich.table import Table

    table = Table(title=title, title_justify="left")
    if first is not None:
        table.add_column(first, justify="right")
    for name in DOF_NAMES:
        table.add_column(f"{name} ({'deg/s' if name[0] == 'w' else 'mm/s'})", justify="right")
    return table


def sigma_cells(sigma: Any, digits: int = 3) -> list[str]:
    """Per-DOF 1-sigma (6,) in rad/s and mm/s as table cells in deg/s and mm/s (all ``-``
    when one is not finite)."""
    if not all(math.isfinite(float(s)) for s in sigma):
        return ["-"] * 6
    return [f"{math.degrees(float(s)):.{digits}g}" for s in sigma[:3]] + [
        f"{float(s):.{digits}g}" for s in sigma[3:]
    ]


#: Width of tables written to a file or a pipe (rich's default there is 80 columns).
PIPE_WIDTH = 160


def _console(stderr: bool) -> Any:
    """A rich console whose text lines are never broken (soft wrap: a terminal wraps them, a
    file or a pipe gets them whole) and whose tables, off a terminal, may be
    :data:`PIPE_WIDTH` wide unless ``COLUMNS`` says otherwise."""
    import os

    from rich.console import Console

    console = Console(stderr=stderr, highlight=False, soft_wrap=True)
    if not console.is_terminal and "COLUMNS" not in os.environ:
        console.width = PIPE_WIDTH
    return console


class Output:
    """Where a command's human output and its JSON go.

    With ``--json`` the JSON object is the only thing on stdout and tables go to stderr;
    ``--quiet`` drops tables and progress, keeping warnings and errors.
    """

    def __init__(self, json_mode: bool = False, quiet: bool = False) -> None:
        self.json_mode = json_mode
        self.quiet = quiet
        self.console = _console(stderr=json_mode)
        self.err = _console(stderr=True)

    def print(self, *objects: Any, **kwargs: Any) -> None:
        if not self.quiet:
            self.console.print(*objects, **kwargs)

    def warn(self, message: str) -> None:
        self.err.print(f"[yellow]warning:[/yellow] {message}", highlight=False)

    def emit_json(self, obj: dict[str, Any]) -> None:
        if self.json_mode:
            sys.stdout.write(json.dumps(json_safe(obj), indent=2, allow_nan=False) + "\n")
            sys.stdout.flush()

    @property
    def progress_enabled(self) -> bool:
        return not self.quiet and sys.stderr.isatty()


def fmt_vec(values: Any, digits: int = 2) -> str:
    """``[x, y, z]`` with ``digits`` decimals (no ``-0.00``)."""
    half = 0.5 * 10.0**-digits
    shown = [0.0 if abs(float(x)) < half else float(x) for x in values]
    return "[" + ", ".join(f"{v:.{digits}f}" for v in shown) + "]"


def parse_triple(
    text: str, option: str, example: str = "1000,1000,3000"
) -> tuple[float, float, float]:
    """``"x,y,z"`` -> three finite floats, or :class:`OptionError` naming the option (with
    ``example``, a value that fits it)."""
    from ldvtool.errors import OptionError

    parts = [p for p in text.replace(" ", ",").split(",") if p]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise OptionError(
            f"{option} expects three numbers in mm like {example}, got {text!r}"
        ) from None
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise OptionError(
            f"{option} expects three finite numbers in mm like {example}, got {text!r}"
        )
    return values[0], values[1], values[2]


def parse_values(
    text: str,
    option: str,
    *,
    integer: bool = False,
    examples: tuple[str, str] = ("6,9,12", "100:1200:100"),
) -> list[float]:
    """``"a,b,c"`` or ``"start:stop:step"`` (stop included) -> numbers, or OptionError naming
    ``option`` (with ``examples``, a list and a range that fit it)."""
    from ldvtool.errors import OptionError

    text = text.strip()
    usage = f"numbers like {examples[0]} or start:stop:step like {examples[1]}"
    try:
        if ":" in text:
            parts = [float(p) for p in text.split(":")]
            if len(parts) != 3:
                raise ValueError
        else:
            parts = []
            values = [float(p) for p in text.replace(" ", ",").split(",") if p]
    except ValueError:
        raise OptionError(f"{option} expects {usage}, got {text!r}") from None
    if parts:
        start, stop, step = parts
        if not all(math.isfinite(v) for v in parts):
            raise OptionError(f"{option} expects finite numbers, got {text!r}")
        if step <= 0:
            raise OptionError(f"{option} {text!r}: the step must be > 0, got {step:g}")
        if stop < start:
            raise OptionError(
                f"{option} {text!r}: the stop ({stop:g}) is below the start ({start:g})"
            )
        n = math.floor((stop - start) / step + 1e-9) + 1
        if n > 10_000:
            raise OptionError(f"{option} {text!r} gives {n} values; at most 10000")
        values = [start + k * step for k in range(n)]
    if not values or not all(math.isfinite(v) for v in values):
        raise OptionError(f"{option} expects finite {usage}, got {text!r}")
    if integer:
        if any(v != int(v) for v in values):
            raise OptionError(f"{option} expects whole numbers, got {text!r}")
        values = [float(int(v)) for v in values]
    return values


def parse_image_size(text: str) -> tuple[int, int]:
    """``"WIDTHxHEIGHT"`` in pixels (each at least 64); :class:`OptionError` otherwise."""
    import re

    from ldvtool.errors import OptionError

    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text or "")
    if not m or int(m.group(1)) < 64 or int(m.group(2)) < 64:
        raise OptionError(f"--size must be WIDTHxHEIGHT in pixels (at least 64x64), got {text!r}")
    return int(m.group(1)), int(m.group(2))


@contextlib.contextmanager
def progress_bars(out: Output) -> Iterator[Any]:
    """Rich progress bars on stderr (description, bar, done/total, time left), or None when
    progress is not shown (``--quiet``, or stderr is not a terminal)."""
    if not out.progress_enabled:
        yield None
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
def progress_callback(
    out: Output, label: str
) -> Iterator[Callable[[int, int | None], None] | None]:
    """One bar of :func:`progress_bars` for work done in steps: yields ``progress(done,
    total)`` (total None when not known), or None when progress is not shown."""
    with progress_bars(out) as bars:
        if bars is None:
            yield None
            return
        task = bars.add_task(label, total=None)

        def progress(done: int, total: int | None) -> None:
            bars.update(task, completed=done, total=total)

        yield progress


def reference_smoothing(meta: dict[str, Any], path: Path) -> tuple[float, int]:
    """A reference twist table's fitting window (s; 0 when it states none) and degree (2 when
    it states none), from its metadata (``window_s``, ``polyorder``, as ``ldvtool track``
    writes them); :class:`InputFileError` for values that are not positive numbers."""
    from ldvtool.errors import InputFileError

    def number(key: str) -> float | None:
        value = meta.get(key)
        if value is None:
            return None
        try:
            x = float(value)
        except (TypeError, ValueError):
            raise InputFileError(
                path, f"{key} in the metadata is not a number: {value!r}"
            ) from None
        if not (math.isfinite(x) and x > 0):
            raise InputFileError(path, f"{key} in the metadata must be positive, got {value!r}")
        return x

    return float(number("window_s") or 0.0), int(number("polyorder") or 2)


def require_estimates(series: Any, path: Path) -> None:
    """Raise :class:`InputFileError` for a twist table without a valid row."""
    from ldvtool.errors import InputFileError

    if not series.ok.any():
        raise InputFileError(path, f"has no valid row (ok = 0 in all {len(series)} rows)")
