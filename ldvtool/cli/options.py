"""Option types that several commands share, and the checks of their values.

Options whose help is the same everywhere are aliases (``board: BoardOption``); the others are
option factories that take the command's own help text, used as the metadata of an
``Annotated`` parameter (``seed: Annotated[int, seed_option("Seed of the patterns.")] = 0``).
Value checks that typer's ``min=`` cannot express (strictly positive, finite, a unit in the
message) are option callbacks that raise :class:`BadValue`, which keeps ``--help`` as it is
(``min=`` would add a range to the help). Options with a fixed set of values are ``Literal``
types (:data:`Motion`, :data:`AcquisitionMode`, ...): typer lists the values in the help,
checks them and completes them in a shell. The entry point
(:class:`ldvtool.cli.main.LdvGroup`) turns every bad value into one line,
:func:`bad_value_message`, and exit status 1.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from typing import Annotated, Any, Literal

import typer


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


_BOUNDS = {
    "greater_than_equal": (">=", "ge"),
    "greater_than": (">", "gt"),
    "less_than_equal": ("<=", "le"),
    "less_than": ("<", "lt"),
}


def _param_name(exc: Any) -> str:
    param = getattr(exc, "param", None)
    if param is None:
        return "an option"
    opts = [o for o in getattr(param, "opts", []) if o.startswith("--")] or list(
        getattr(param, "opts", [])
    )
    if getattr(param, "param_type_name", "") == "argument" or not opts:
        return str(getattr(param, "human_readable_name", None) or param.name).upper()
    return str(opts[0])


def bad_value_message(exc: Any) -> str:
    """One line for a bad option or argument value (what typer/click calls a BadParameter):
    ``--samples must be >= 1, got 0``, ``calib_data: is a folder; --calibration expects a
    file``, ``--seed: input should be a valid integer, got 'x'``, ``--mode must be one of
    time-division, simultaneous, got 'foo'``; a value refused by one of the checks above (a
    :class:`BadValue`) reads ``--duration must be a positive number of s, got 0.0``."""
    name = _param_name(exc)
    if isinstance(exc, BadValue):
        return f"{name} {exc.message}"
    cause = exc.__cause__
    errors = cause.errors() if hasattr(cause, "errors") else []
    desc = getattr(getattr(exc, "param", None), "type_descriptor", None)
    if errors and desc is not None and desc.is_choice:
        choices = ", ".join(map(str, desc.choices or ()))
        return f"{name} must be one of {choices}, got {errors[0].get('input')!r}"
    if errors:
        first = errors[0]
        bound = _BOUNDS.get(first.get("type", ""))
        limit = (first.get("ctx") or {}).get(bound[1]) if bound else None
        if bound and limit is not None:
            return f"{name} must be {bound[0]} {limit}, got {first.get('input')}"
        msg = str(first.get("msg", exc.message)).rstrip(".")
        return f"{name}: {msg[:1].lower()}{msg[1:]}, got {first.get('input')!r}"
    message = str(exc.message).strip().rstrip(".")
    m = re.fullmatch(r"(?:file|dir|directory|path) '(.*)' is a directory", message, re.IGNORECASE)
    if m:
        return f"{m.group(1)}: is a folder; {name} expects a file"
    m = re.fullmatch(r"(?:file|dir|directory|path) '(.*)' is a file", message, re.IGNORECASE)
    if m:
        return f"{m.group(1)}: is a file; {name} expects a folder"
    return f"{name}: {message[:1].lower()}{message[1:]}"


BoardOption = Annotated[
    str, typer.Option("--board", help="Chessboard inner corners.", metavar="COLSxROWS")
]

SquareOption = Annotated[float, typer.Option("--square", help="Square side, mm.")]

FpsOption = Annotated[
    float,
    typer.Option("--fps", help="Frame rate, frames per second.", callback=positive()),
]


def calibration_option(help: str) -> Any:
    """``-c/--calibration`` where it may be left out (``Path | None``)."""
    return typer.Option("--calibration", "-c", help=help, dir_okay=False)


def example_rig_option(what: str) -> Any:
    """``-c/--calibration`` whose default is the bundled example rig; ``what`` begins the help
    ("Calibration file (rig.yaml)")."""
    return calibration_option(f"{what}; default: the bundled example rig.")


def output_option(help: str, *, folder: bool = False, **kwargs: Any) -> Any:
    """``-o/--output``: a file, or with ``folder`` a folder."""
    if folder:
        return typer.Option("--output", "-o", help=help, file_okay=False, **kwargs)
    return typer.Option("--output", "-o", help=help, dir_okay=False, **kwargs)


#: ``--force``: replace output files that exist (:func:`ldvtool.io.atomic.check_outputs`).
ForceOption = Annotated[
    bool,
    typer.Option(
        "--force", help="Replace output files that exist (never one of the command's inputs)."
    ),
]


def file_option(name: str, help: str, **kwargs: Any) -> Any:
    """An option naming a file (not a folder): ``--truth``, ``--plot``, ``--intrinsics`` ..."""
    return typer.Option(name, help=help, dir_okay=False, **kwargs)


def values_option(name: str, help: str, *short: str) -> Any:
    """An option of numbers for :func:`ldvtool.cli.parsing.parse_values`: a list ``a,b,c`` or
    a range ``start:stop:step``."""
    return typer.Option(name, *short, help=help, metavar="LIST|RANGE")


def size_option(help: str) -> Any:
    """``--size WIDTHxHEIGHT`` of images, px (:func:`ldvtool.cli.parsing.parse_image_size`)."""
    return typer.Option("--size", help=help, metavar="WIDTHxHEIGHT")


def seed_option(help: str) -> Any:
    """``--seed``, a whole number >= 0."""
    return typer.Option("--seed", help=help, min=0)


def duration_option(help: str, unit: str = "s") -> Any:
    """``-d/--duration``, a positive number of seconds."""
    return typer.Option("--duration", "-d", help=help, callback=positive(unit))


#: The motions of :func:`ldvtool.core.motion.make_motion`: its ``MOTION_NAMES``, and the
#: paper's patterns by number.
Motion = Literal[
    "wx", "vx", "wy", "vy", "wz", "vz", "1", "2", "3", "4", "5", "6",
    "rotate-z", "translate-z", "static", "random",
]  # fmt: skip
#: The acquisition modes of :data:`ldvtool.core.simulate.MODES`.
AcquisitionMode = Literal["time-division", "simultaneous"]
#: The objectives and methods of :func:`ldvtool.core.origin.choose_origin`.
Objective = Literal["condition", "variance"]
OriginMethod = Literal["global", "paper"]
#: The target patterns of :data:`ldvtool.core.design.PATTERNS`.
DesignPattern = Literal["interleaved", "grouped", "random"]
#: The line fits ``calibrate`` can store.
LineFit = Literal["robust", "paper"]


def pattern_option(help: str) -> Any:
    """``-p/--pattern``, a :data:`Motion` (the numbers 1-6 are accepted and not listed)."""
    return typer.Option(
        "--pattern",
        "-p",
        help=help,
        metavar="<wx|vx|wy|vy|wz|vz|rotate-z|translate-z|static|random>",
        case_sensitive=False,
    )


def noise_option(help: str, check: Check | None = None) -> Any:
    """``--noise`` (by default a positive number of mm/s)."""
    return typer.Option("--noise", help=help, callback=check or positive("mm/s"))


def workers_option(help: str, **kwargs: Any) -> Any:
    """``--workers``, processes (at least 1; None: the library's default)."""
    return typer.Option("--workers", help=help, callback=at_least(1), **kwargs)


#: ``--noise`` of the design studies and of optimize-origin.
SigmaNoiseOption = Annotated[
    float, noise_option("1-sigma noise of each beam, mm/s, for the sigmas.")
]


def given_options(ctx: typer.Context, names: tuple[str, ...]) -> list[str]:
    """The options among ``names`` (parameter names) given on the command line or by an
    environment variable, not left at their default: their first names, in the command's order."""
    return [
        p.opts[0]
        for p in ctx.command.params
        if p.name in names
        and getattr(ctx.get_parameter_source(p.name), "name", "") in ("COMMANDLINE", "ENVIRONMENT")
    ]
