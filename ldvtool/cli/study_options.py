"""The options the ``design`` studies share (beam noise, figure, --force, --json, --quiet),
declared once: :func:`study_options` adds them and hands the command a :class:`Study`; and the
layout options several studies take (``--distance``, ``--radius``, ``--viewpoints``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import typer

from ldvtool.cli.common import Output
from ldvtool.cli.option_group import F, option_group
from ldvtool.cli.options import SigmaNoiseOption, file_option, positive
from ldvtool.cli.output_options import OUTPUT_PARAMETERS, output

#: ``--distance`` of the target plane, mm.
DistanceOption = Annotated[
    float, typer.Option("--distance", help="Target distance D, mm.", callback=positive("mm"))
]

#: ``--plot``: the study's figure.
StudyPlotOption = Annotated[
    Path | None, file_option("--plot", "Write the study's figure (.png or .pdf).")
]


def radius_option(help: str) -> Any:
    """``--radius`` of a design study's target pattern, a positive number of mm."""
    return typer.Option("--radius", help=help, callback=positive("mm"))


def viewpoints_option(help: str, minimum: int) -> Any:
    """``--viewpoints`` of a design study: how many viewpoints, at least ``minimum``."""
    return typer.Option("--viewpoints", help=help, min=minimum)


@dataclass(frozen=True)
class Study:
    """What a study command prints to and the options it shares with the other studies."""

    out: Output
    #: 1-sigma noise of each beam the predicted sigmas are for, mm/s.
    noise_mm_s: float
    #: The figure to write (already checked: its format, and not there unless --force).
    plot: Path | None


def _study(noise: float, plot: Path | None, force: bool, json_out: bool, quiet: bool) -> Study:
    if plot is not None:
        from ldvtool.io.atomic import check_outputs
        from ldvtool.plots.figures import figure_path

        figure_path(plot)
        check_outputs([plot], force=force)
    return Study(output(force, json_out, quiet), noise, plot)


def study_options(command: F) -> F:
    """Give a study command ``--noise``, ``--plot``, ``--force``, ``--json`` and ``--quiet``
    where it declares its parameter ``shared`` (a :class:`Study`)."""
    return option_group(
        "shared",
        (("noise", SigmaNoiseOption, 1.0), ("plot", StudyPlotOption, None), *OUTPUT_PARAMETERS),
        _study,
    )(command)
