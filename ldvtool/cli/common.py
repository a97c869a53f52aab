"""What every command shares: the error line, output streams, JSON, the
calibration/--json/--quiet options (the other shared options are in :mod:`ldvtool.cli.options`).
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Annotated, Any

import typer

from ldvtool._json import json_safe
from ldvtool.errors import LdvError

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
    typer.Option(
        "--quiet", "-q", help="No progress (bars or lines) or tables; warnings and errors only."
    ),
]


def fail(message: str) -> typer.Exit:
    """Print ``error: message`` on stderr and return the exit to raise (status 1)."""
    print(f"error: {message}", file=sys.stderr, flush=True)
    return typer.Exit(1)


def user_error_line(exc: LdvError | MemoryError) -> str:
    """The one line (after ``error: ``) for an error a user can cause: the message of an
    :class:`LdvError`, or what to do when the memory runs out."""
    if isinstance(exc, MemoryError):
        # numpy says how much it could not allocate
        detail = f": {exc}" if str(exc) else ""
        return (
            f"not enough memory{detail}; ask for less (a shorter --duration, fewer samples, "
            "frames or images)"
        )
    return str(exc)


def print_warnings(lines: Iterable[str]) -> None:
    """Print each line as ``warning: ...`` on stderr (what a loader found and kept)."""
    for line in lines:
        print(f"warning: {line}", file=sys.stderr, flush=True)


def load_calibration_file(path: str | Path, *, min_beams: int = 6) -> Any:
    """:func:`ldvtool.io.calibration.load_calibration`, printing its warnings (sections and
    keys kept but not read) as ``warning:`` lines: what every command reading ``-c`` does."""
    from ldvtool.io.calibration import load_calibration

    cal = load_calibration(path, min_beams=min_beams)
    print_warnings(cal.warnings)
    return cal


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
    ``--quiet`` drops tables and progress, keeping warnings and errors; ``force``: ``--force``
    was given (output files that exist may be replaced).
    """

    def __init__(
        self, json_mode: bool = False, quiet: bool = False, *, force: bool = False
    ) -> None:
        self.json_mode = json_mode
        self.quiet = quiet
        self.force = force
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


def fmt_vec(values: Any, digits: int = 2) -> str:
    """``[x, y, z]`` with ``digits`` decimals (no ``-0.00``)."""
    half = 0.5 * 10.0**-digits
    shown = [0.0 if abs(float(x)) < half else float(x) for x in values]
    return "[" + ", ".join(f"{v:.{digits}f}" for v in shown) + "]"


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
