"""Options of trackers' references: one ``Annotated`` alias per option.

``replay`` and ``refine`` read a reference of any format (``--reference-format``,
``--reference-topic``, ``--reference-columns``); ``simulate recording`` writes a tracker's
poses (``--tracker-poses``, ``--tracker``). The readers are :mod:`ldvtool.io.poses`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ldvtool.cli.options import file_option

TrackerPosesOption = Annotated[
    Path | None,
    file_option(
        "--tracker-poses",
        "Also write the poses of a marker on the body as a motion-capture tracker reports them "
        "(T_W_M in its own world frame, on its own clock): .tum (m) or .csv (mm).",
    ),
]
TrackerOption = Annotated[
    str,
    typer.Option(
        "--tracker",
        metavar="KEY=VALUE,...",
        help="--tracker-poses: the tracker's settings as KEY=VALUE,... (rate_hz=240, "
        "noise_mm=0.1, noise_deg=0.05, angle_deg=40, axis=1:-2:0.5, distance_mm=2000, "
        "direction=0.6:-0.8:0.3, offset_s=0.012: seconds to add to its clock).",
    ),
]
