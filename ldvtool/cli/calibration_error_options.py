"""Options of the calibration error model (``inspect --motion-scale``, ``--like``), one
``Annotated`` alias each, and the check of ``--motion-scale``'s value."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any

import typer

from ldvtool.cli.options import BadValue

#: ``--motion-scale``'s default: RMS of each angular (rad/s) and each linear (mm/s) component.
DEFAULT_MOTION_SCALE = (0.5, 50.0)


def parse_motion_scale(value: Any) -> tuple[float, float] | None:
    """``"W,V"`` -> (W rad/s, V mm/s), both finite and positive; :class:`BadValue` otherwise."""
    if value is None:
        return None
    if isinstance(value, tuple):
        return value
    parts = [p for p in str(value).replace(" ", ",").split(",") if p]
    try:
        w, v = (float(p) for p in parts)
    except ValueError:
        raise BadValue(
            f"must be two positive numbers W,V (rad/s, mm/s) like 0.5,50, got {value!r}"
        ) from None
    if not all(math.isfinite(x) and x > 0 for x in (w, v)):
        raise BadValue(f"must be two positive numbers W,V (rad/s, mm/s) like 0.5,50, got {value!r}")
    return w, v


MotionScaleOption = Annotated[
    str | None,
    typer.Option(
        "--motion-scale",
        metavar="W,V",
        help="The motion the calibration error is given for: a twist whose three angular "
        "components each have RMS W (rad/s) and whose three linear components (at the "
        "computation origin) each have RMS V (mm/s), all independent. Default: "
        f"{DEFAULT_MOTION_SCALE[0]:g},{DEFAULT_MOTION_SCALE[1]:g}.",
        callback=parse_motion_scale,
    ),
]

LikeOption = Annotated[
    Path | None,
    typer.Option(
        "--like",
        metavar="REC",
        help="Give the calibration error for the motion of this recording instead (its "
        "twists, replayed with the default estimator).",
        exists=True,
        dir_okay=False,
    ),
]
