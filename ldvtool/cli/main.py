"""The ``ldvtool`` Typer app and its entry point."""

from __future__ import annotations

import sys

import typer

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

app = typer.Typer(
    name="ldvtool",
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


def main() -> None:
    """Console-script entry point."""
    try:
        app()
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":  # pragma: no cover
    main()
