"""The options of ``ldvtool replay`` that no other command has, one alias each, with their
value checks (see :mod:`ldvtool.cli.options`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ldvtool.cli.options import checked, positive

RecordingArgument = Annotated[
    Path,
    typer.Argument(
        help="Recording to solve (.csv or .h5), as written by simulate/measure; or a ROS 2 "
        "bag with the beam-sample topic, or UFF 58 time series of simultaneous LDVs (.uff).",
        metavar="RECORDING",
        show_default=False,
    ),
]
TwistOutputOption = Annotated[
    Path | None,
    typer.Option(
        "--output",
        "-o",
        help="Twist table to write (.csv or .h5): t_s, w (rad/s), "
        "v (mm/s) at the calibration's origin, plus ok and beams_used; or .uff: six UFF 58 "
        'time series, m/s and rad/s (needs pip install "ldvtool[uff]").',
        dir_okay=False,
    ),
]
PoseOutOption = Annotated[
    Path | None,
    typer.Option(
        "--pose-out",
        help="Integrated pose: .tum (metres, TUM format) or .csv (mm).",
        dir_okay=False,
    ),
]
TruthOption = Annotated[
    Path | None,
    typer.Option(
        "--truth",
        help="Ground-truth or reference twist table (.csv/.h5): print "
        "Table 1 figures (bias, std, RMS per DOF and norm; 10-s pose drift).",
        dir_okay=False,
    ),
]
ReferenceOption = Annotated[
    Path | None,
    typer.Option(
        "--reference",
        help="Reference of the same motion: a twist table in the rig's frame (for example "
        "from ldvtool track), its clock offset estimated by cross-correlating the beam values "
        "the two imply; or a tracker's poses (TUM, pose CSV, Motive CSV, ROS 2 bag: see "
        "--reference-format), its frame T_R_W and clock offset estimated from the twists. "
        "Then compared like --truth on common times and drawn in --plot.",
    ),
]
MaxOffsetOption = Annotated[
    float | None,
    typer.Option(
        "--max-offset",
        help="--reference: largest clock offset searched, s (default: 1 s, or a fifth of "
        "the streams' overlap when that is less).",
        show_default=False,
        callback=positive("s"),
    ),
]
LikeReferenceOption = Annotated[
    bool,
    typer.Option(
        "--like-reference",
        help="--reference: compare (and plot) the LDV's twists seen through the reference's "
        "own filter at the reference's times (its window_s and polyorder, as ldvtool track "
        "writes them), so that both have the same bandwidth; without it the estimator's "
        "twists are compared as they are.",
    ),
]
PlotOption = Annotated[
    Path | None,
    typer.Option("--plot", help="Figure like the paper's Fig. 8 (.png or .pdf).", dir_okay=False),
]
DriftAfterOption = Annotated[
    float,
    typer.Option(
        "--drift-after", help="Time after the start for the drift, s.", callback=positive("s")
    ),
]
ChunkRowsOption = Annotated[
    int,
    typer.Option(
        "--chunk-rows",
        help="Samples read and solved per chunk.",
        callback=checked(lambda k: k >= 1, "positive"),
    ),
]
