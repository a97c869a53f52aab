"""The ``ldvtool`` Typer app and its entry point."""

from __future__ import annotations

import re
import sys
from typing import Any

import typer
from typer.core import TyperGroup

from ldvtool import __version__
from ldvtool.cli import (
    calibrate_cmd,
    design_cmd,
    inspect_cmd,
    measure_cmd,
    optimize_cmd,
    refine_cmd,
    replay_cmd,
    simulate_calibration_cmd,
    simulate_cmd,
    track_cmd,
)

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
    file``, ``--seed: input should be a valid integer, got 'x'``."""
    name = _param_name(exc)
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


class LdvGroup(TyperGroup):
    """The root group: a bad option value (out of range, a folder where a file is expected,
    not a number) is the project's one ``error: ...`` line and exit status 1, like every other
    bad input. Usage errors proper (an unknown option, a missing one, no such command) keep
    typer's usage message and exit status 2; ``--help`` is untouched."""

    def invoke(self, ctx: Any) -> Any:
        from typer import BadParameter

        from ldvtool.cli.common import fail

        try:
            return super().invoke(ctx)
        except BadParameter as exc:
            if any(c.__name__ == "MissingParameter" for c in type(exc).__mro__):
                raise  # a missing option is a usage error
            raise fail(bad_value_message(exc)) from None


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


app.command("inspect")(inspect_cmd.inspect)
app.command("measure")(measure_cmd.measure)
app.command("optimize-origin")(optimize_cmd.optimize_origin)
app.add_typer(design_cmd.design_app, name="design")
app.command("replay")(replay_cmd.replay)
app.add_typer(simulate_cmd.simulate_app, name="simulate")
simulate_cmd.simulate_app.command("calibration")(simulate_calibration_cmd.calibration)
app.command("calibrate")(calibrate_cmd.calibrate)
app.command("track")(track_cmd.track)
app.command("refine")(refine_cmd.refine)
simulate_cmd.simulate_app.command("frames")(track_cmd.frames)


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
