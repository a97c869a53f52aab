"""The ``ldvtool`` Typer app and its entry point.

Command modules are imported only when their command runs (or its ``--help`` is asked for): the
groups below know each command by name, module and short help, so that ``ldvtool --help`` and
``ldvtool --version`` cost little more than importing Typer. The root group is also the one
place where the errors a user can cause become one ``error: ...`` line and exit status 1.
"""

from __future__ import annotations

import sys
from typing import Any, ClassVar

import typer

from ldvtool import __version__
from ldvtool.cli.lazy import LazyCommand, LazyGroup, command


class LdvGroup(LazyGroup):
    """The root group and the command line's one error boundary.

    Errors a user can cause (:class:`~ldvtool.errors.LdvError`, running out of memory, a bad
    option value: out of range, a folder where a file is expected, not a number) are the
    project's one ``error: ...`` line on stderr and exit status 1. Usage errors proper (an
    unknown option, a missing one, no such command) keep typer's usage message and exit
    status 2; ``--help`` is untouched; anything else is a bug and keeps its traceback."""

    lazy: ClassVar[dict[str, LazyCommand]] = {
        "inspect": command(
            "inspect_cmd",
            "inspect",
            "Check whether the rig can sense 6 DOF, its conditioning (kappa) and the noise to "
            "expect.",
        ),
        "measure": command(
            "measure_cmd",
            "measure",
            "Measure live: acquire beam samples, solve the twist as they stream, show, record.",
        ),
        "optimize-origin": command(
            "optimize_cmd",
            "optimize_origin",
            "Find the computation origin c that minimises kappa(A(c)), or the variance.",
        ),
        "replay": command(
            "replay_cmd",
            "replay",
            "Solve a recording offline, by default with the paper's pipeline (Sec. 3.5, Fig. 6).",
        ),
        "calibrate": command(
            "calibrate_cmd",
            "calibrate",
            "Calibrate the camera and every beam's line (o_i, l_i) from chessboard images "
            "(Sec. 3.3).",
        ),
        "capture": command(
            "capture_cmd",
            "capture",
            "Capture the calibration images, judged frame by frame, into calibrate's dataset "
            "layout.",
        ),
        "track": command(
            "track_cmd",
            "track",
            "Track the chessboard in every frame and differentiate its pose into the reference "
            "twist.",
        ),
        "refine": command(
            "refine_cmd",
            "refine",
            "Refine every beam's line (4 parameters each) so that the recording matches the "
            "reference.",
        ),
    }

    def invoke(self, ctx: Any) -> Any:
        from typer import BadParameter

        from ldvtool.cli.common import fail, user_error_line
        from ldvtool.cli.options import bad_value_message
        from ldvtool.errors import LdvError

        try:
            return super().invoke(ctx)
        except BadParameter as exc:
            if any(c.__name__ == "MissingParameter" for c in type(exc).__mro__):
                raise  # a missing option is a usage error
            raise fail(bad_value_message(exc)) from None
        except (LdvError, MemoryError) as exc:
            raise fail(user_error_line(exc)) from None
        except KeyboardInterrupt:
            # typer would end a Ctrl-C with status 130 and not a word
            print("error: interrupted", file=sys.stderr, flush=True)
            raise typer.Exit(130) from None


class DesignGroup(LazyGroup):
    """``ldvtool design``: rig planning studies (paper Sec. 2.2.2, Fig. 2)."""

    lazy: ClassVar[dict[str, LazyCommand]] = {
        "separation": command(
            "design_separation_cmd",
            "separation",
            "kappa against viewpoint separation d, for the paper's Fig. 2(a) layout.",
        ),
        "patterns": command(
            "design_patterns_cmd",
            "patterns",
            "The distribution of kappa over random scan patterns (paper Sec. 2.2.2).",
        ),
    }


class SimulateGroup(LazyGroup):
    """``ldvtool simulate``: synthetic data with ground truth."""

    lazy: ClassVar[dict[str, LazyCommand]] = {
        "recording": command(
            "simulate_cmd",
            "recording",
            "Write a synthetic recording of a rig watching a moving body, and the true twist.",
        ),
        "calibration": command(
            "simulate_calibration_cmd",
            "calibration",
            "Render a calibration dataset (DATASET/beam_ID/, intrinsics/, truth/) from known "
            "beams.",
        ),
        "frames": command(
            "simulate_frames_cmd",
            "frames",
            "Render the calibration camera's view of a chessboard moving with a simulated motion.",
        ),
    }


#: ``-h`` as well as ``--help``, for every command (sub-contexts inherit it).
CONTEXT = {"help_option_names": ["-h", "--help"]}

# Help in Click's plain layout (rich_markup_mode None): at 80 columns it keeps every option
# name whole and shows no type for a flag, which typer's rich panels do not.
app = typer.Typer(
    name="ldvtool",
    cls=LdvGroup,
    no_args_is_help=True,
    add_completion=True,
    context_settings=CONTEXT,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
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


def _add_group(name: str, cls: type[LazyGroup], help: str) -> None:
    """A sub-group of ``ldvtool``, with the root's help layout."""
    sub = typer.Typer(cls=cls, no_args_is_help=True, rich_markup_mode=None, help=help)
    app.add_typer(sub, name=name)


_add_group(
    "design",
    DesignGroup,
    "Plan a rig: kappa and the predicted per-DOF noise against the layout (paper Fig. 2).",
)
_add_group(
    "simulate",
    SimulateGroup,
    "Synthetic data with ground truth, from the same physics as the solver: recordings "
    "(time-division or simultaneous), calibration image sets, and chessboard frames for "
    "ldvtool track.",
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
