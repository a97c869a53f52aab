"""The ``ldvtool`` Typer app and its entry point.

Command modules are imported only when their command runs (or its ``--help`` is asked for): the
groups below know each command by name, module and short help, so that ``ldvtool --help`` and
``ldvtool --version`` cost little more than importing Typer. The root group is also the one
place where the errors a user can cause become one ``error: ...`` line and exit status 1.
"""

from __future__ import annotations

import re
import sys
from dataclasses import dataclass
from typing import Any, ClassVar

import typer
from typer.core import TyperCommand, TyperGroup

from ldvtool import __version__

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
    file``, ``--seed: input should be a valid integer, got 'x'``; a value refused by one of
    the checks of :mod:`ldvtool.cli.common` (a :class:`~ldvtool.cli.common.BadValue`) reads
    ``--duration must be a positive number of s, got 0.0``."""
    from ldvtool.cli.common import BadValue

    name = _param_name(exc)
    if isinstance(exc, BadValue):
        return f"{name} {exc.message}"
    cause = exc.__cause__
    errors = cause.errors() if hasattr(cause, "errors") else []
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


@dataclass(frozen=True)
class LazyCommand:
    """A command known by the function that runs it, imported only when it is needed."""

    module: str
    function: str
    #: The first paragraph of the function's docstring, shown in its group's ``--help``.
    short_help: str


class LazyGroup(TyperGroup):
    """A group whose commands (:attr:`lazy`) are imported when one of them is resolved to
    run or to show its own help. Its ``--help`` lists them from their short helps, importing
    nothing; sub-groups added with ``add_typer`` follow them, as typer orders a group."""

    lazy: ClassVar[dict[str, LazyCommand]] = {}

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self._listing = False
        self._loaded: set[str] = set()
        # stand-ins until a command is loaded: typer's listing and its "Did you mean" use them
        stubs = {
            name: TyperCommand(name=name, help=spec.short_help) for name, spec in self.lazy.items()
        }
        self.commands = {**stubs, **self.commands}

    def get_command(self, ctx: Any, cmd_name: str) -> Any:
        spec = self.lazy.get(cmd_name)
        if spec is None or self._listing or cmd_name in self._loaded:
            return self.commands.get(cmd_name)
        import importlib

        from typer.main import get_command_from_info
        from typer.models import CommandInfo

        function = getattr(importlib.import_module(spec.module), spec.function)
        command = get_command_from_info(
            CommandInfo(name=cmd_name, callback=function),
            pretty_exceptions_short=True,
            rich_markup_mode=self.rich_markup_mode,
        )
        self.commands[cmd_name] = command
        self._loaded.add(cmd_name)
        return command

    def format_help(self, ctx: Any, formatter: Any) -> None:
        self._listing = True
        try:
            super().format_help(ctx, formatter)
        finally:
            self._listing = False


def _command(name: str, function: str, short_help: str) -> LazyCommand:
    return LazyCommand(f"ldvtool.cli.{name}", function, short_help)


class LdvGroup(LazyGroup):
    """The root group and the command line's one error boundary.

    Errors a user can cause (:class:`~ldvtool.errors.LdvError`, running out of memory, a bad
    option value: out of range, a folder where a file is expected, not a number) are the
    project's one ``error: ...`` line on stderr and exit status 1. Usage errors proper (an
    unknown option, a missing one, no such command) keep typer's usage message and exit
    status 2; ``--help`` is untouched; anything else is a bug and keeps its traceback."""

    lazy: ClassVar[dict[str, LazyCommand]] = {
        "inspect": _command(
            "inspect_cmd",
            "inspect",
            "Check whether the rig can sense 6 DOF, its conditioning (kappa) and the noise to "
            "expect.",
        ),
        "measure": _command(
            "measure_cmd",
            "measure",
            "Measure live: acquire beam samples, solve the twist as they stream, show, record.",
        ),
        "optimize-origin": _command(
            "optimize_cmd",
            "optimize_origin",
            "Find the computation origin c that minimises kappa(A(c)), or the variance.",
        ),
        "replay": _command(
            "replay_cmd",
            "replay",
            "Solve a recording offline, by default with the paper's pipeline (Sec. 3.5, Fig. 6).",
        ),
        "calibrate": _command(
            "calibrate_cmd",
            "calibrate",
            "Calibrate the camera and every beam's line (o_i, l_i) from chessboard images "
            "(Sec. 3.3).",
        ),
        "track": _command(
            "track_cmd",
            "track",
            "Track the chessboard in every frame and differentiate its pose into the reference "
            "twist.",
        ),
        "refine": _command(
            "refine_cmd",
            "refine",
            "Refine every beam's line (4 parameters each) so that the recording matches the "
            "reference.",
        ),
    }

    def invoke(self, ctx: Any) -> Any:
        from typer import BadParameter

        from ldvtool.cli.common import fail
        from ldvtool.errors import LdvError

        try:
            return super().invoke(ctx)
        except BadParameter as exc:
            if any(c.__name__ == "MissingParameter" for c in type(exc).__mro__):
                raise  # a missing option is a usage error
            raise fail(bad_value_message(exc)) from None
        except LdvError as exc:
            raise fail(str(exc)) from None
        except MemoryError as exc:
            # numpy says how much it could not allocate
            detail = f": {exc}" if str(exc) else ""
            raise fail(
                f"not enough memory{detail}; ask for less (a shorter --duration, fewer samples, "
                "frames or images)"
            ) from None


class DesignGroup(LazyGroup):
    """``ldvtool design``: rig planning studies (paper Sec. 2.2.2, Fig. 2)."""

    lazy: ClassVar[dict[str, LazyCommand]] = {
        "separation": _command(
            "design_separation_cmd",
            "separation",
            "kappa against viewpoint separation d, for the paper's Fig. 2(a) layout.",
        ),
        "patterns": _command(
            "design_patterns_cmd",
            "patterns",
            "The distribution of kappa over random scan patterns (paper Sec. 2.2.2).",
        ),
    }


class SimulateGroup(LazyGroup):
    """``ldvtool simulate``: synthetic data with ground truth."""

    lazy: ClassVar[dict[str, LazyCommand]] = {
        "recording": _command(
            "simulate_cmd",
            "recording",
            "Write a synthetic recording of a rig watching a moving body, and the true twist.",
        ),
        "calibration": _command(
            "simulate_calibration_cmd",
            "calibration",
            "Render a calibration dataset (DATASET/beam_ID/, intrinsics/, truth/) from known "
            "beams.",
        ),
        "frames": _command(
            "simulate_frames_cmd",
            "frames",
            "Render the calibration camera's view of a chessboard moving with a simulated motion.",
        ),
    }


app = typer.Typer(
    name="ldvtool",
    cls=LdvGroup,
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="markdown",
    help=(
        "Non-contact 6-DOF motion sensing with multi-view laser Doppler velocimeters.\n\n"
        "Units everywhere: mm, s, mm/s, rad/s (degrees only in human output). "
        "Frame: the calibration camera's (x right, y down, z forward)."
    ),
)


def _version(value: bool) -> None:
    if value:
        print(f"ldvtool {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Show the version and exit."
    ),
) -> None:
    """ldvtool: calibrate, inspect, measure and replay multi-view LDV rigs."""


app.add_typer(
    typer.Typer(
        cls=DesignGroup,
        no_args_is_help=True,
        help="Plan a rig: kappa and the predicted per-DOF noise against the layout (paper Fig. 2).",
    ),
    name="design",
)
app.add_typer(
    typer.Typer(
        cls=SimulateGroup,
        no_args_is_help=True,
        help=(
            "Synthetic data with ground truth, from the same physics as the solver: recordings "
            "(time-division or simultaneous), calibration image sets, and chessboard frames for "
            "ldvtool track."
        ),
    ),
    name="simulate",
)


class Terminated(BaseException):
    """SIGTERM, raised in the main thread so that every ``with`` block unwinds (temporary
    files of atomic writes are removed) as for Ctrl-C."""


def _terminate(signum: int, frame: Any) -> None:
    raise Terminated


def main() -> None:
    """Console-script entry point."""
    import signal

    # measure installs its own handlers (a clean stop) for the length of a run
    signal.signal(signal.SIGTERM, _terminate)
    try:
        app()
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        sys.exit(130)
    except Terminated:
        print("error: terminated (SIGTERM)", file=sys.stderr)
        sys.exit(128 + signal.SIGTERM)


if __name__ == "__main__":  # pragma: no cover
    main()
