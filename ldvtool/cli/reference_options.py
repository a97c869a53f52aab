"""Options of trackers' references: one ``Annotated`` alias per option.

``replay`` and ``refine`` read a reference of any format (``--reference-format``,
``--reference-topic``, ``--reference-columns``); ``simulate recording`` writes a tracker's
poses (``--tracker-poses``, ``--tracker``). The readers are :mod:`ldvtool.io.poses`.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import typer

from ldvtool.cli.options import file_option

if TYPE_CHECKING:
    from ldvtool.cli.common import Output

#: ``--reference-format``'s values (:data:`ldvtool.io.poses.REFERENCE_FORMATS`).
ReferenceFormat = Literal["auto", "twist", "tum", "pose-csv", "motive", "columns", "rosbag"]

ReferenceFormatOption = Annotated[
    ReferenceFormat,
    typer.Option(
        "--reference-format",
        help="--reference: its format; auto tells it from the file (a twist table, ldvtool's "
        "pose CSV, a TUM trajectory, a Motive CSV export, a ROS 2 bag); columns: a CSV whose "
        "columns --reference-columns names.",
    ),
]
ReferenceTopicOption = Annotated[
    str | None,
    typer.Option(
        "--reference-topic",
        metavar="TOPIC",
        help="--reference: the bag's topic of the poses (PoseStamped, TransformStamped, "
        "Odometry; /tf:CHILD for one child frame of /tf), or the Motive rigid body's name.",
    ),
]
ReferenceColumnsOption = Annotated[
    str | None,
    typer.Option(
        "--reference-columns",
        metavar="SPEC",
        help="--reference: a CSV's pose columns, as t=COL,xyz=COL:COL:COL,unit=m|cm|mm and "
        "qxyzw=..., qwxyz=... (4 columns) or rotvec=... (rad); optional time_unit=s|ms|us|ns.",
    ),
]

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
ReferenceFrameOption = Annotated[
    Path | None,
    file_option(
        "--reference-frame",
        "A pose reference's known T_R_W (YAML/JSON: rotation_matrix, quaternion_xyzw or "
        "rotation_vector_rad, and translation_mm; or a saved --json): then only its clock "
        "offset is estimated. Without it T_R_W is estimated with the offset.",
    ),
]
ReferenceShiftOption = Annotated[
    float | None,
    typer.Option(
        "--reference-shift",
        metavar="S",
        help="--reference: seconds added to its times before the alignment, for a clock on "
        "another epoch (TUM stamps in Unix time: the error of a reference that does not "
        "overlap the recording gives the value).",
    ),
]


def reference_how(
    reference: Path | None,
    reference_format: str,
    topic: str | None,
    columns: str | None,
    frame: Path | None = None,
    shift_s: float | None = None,
) -> dict[str, Any]:
    """The reading options of ``--reference`` for :func:`read_reference_option` (``frame``:
    ``--reference-frame``, ``shift_s``: ``--reference-shift``); :class:`OptionError` for one
    given without ``--reference``, or a bad ``--reference-columns``."""
    from ldvtool.errors import OptionError
    from ldvtool.io.poses import ColumnSpec

    given = {
        "--reference-format": reference_format != "auto",
        "--reference-topic": topic is not None,
        "--reference-columns": columns is not None,
        "--reference-frame": frame is not None,
        "--reference-shift": shift_s is not None,
    }
    if reference is None and any(given.values()):
        raise OptionError(f"{next(k for k, v in given.items() if v)} needs --reference")
    return {
        "format": reference_format,
        "topic": topic,
        "columns": None if columns is None else ColumnSpec.parse(columns),
        "frame": frame,
        "shift_s": shift_s,
    }


def alignment_message(exc: Exception) -> str:
    """The text of a reference's :class:`~ldvtool.core.reference.AlignmentError`, with the
    ``--reference-shift`` that starts both together when the two do not overlap in time."""
    shift_s = getattr(exc, "shift_s", None)
    if shift_s is None:
        return str(exc)
    return (
        f"{exc}; give --reference-shift {shift_s:.3f} to add that to its times so that both "
        "start together (the alignment finds the rest, within --max-offset)"
    )


def read_reference_option(
    out: Output,
    path: Path,
    how: dict[str, Any],
    recording_metadata: dict[str, Any],
    frame: Path | None = None,
) -> tuple[Any, dict[str, Any], dict[str, Any]]:
    """``--reference`` read (:func:`ldvtool.io.poses.read_reference`) with the options of
    :func:`reference_how`: a bag's stamps counted from the recording's ``start_utc``; a line
    on a pose reference (its rate, drops and gaps) printed; a twist table without a valid row
    refused; the known ``T_R_W`` of ``--reference-frame`` (``frame``, or the one in ``how``)
    put in (:func:`ldvtool.io.reference_frame.with_reference_frame`); the times shifted by
    ``--reference-shift``.

    Returns the reference (a twist table or a tracker's reference), its metadata (the
    fit's ``window_s`` and ``polyorder`` for poses) and, for poses, ``{"reference_poses":
    ...}``: their source, format, frames, rate, drops, losses and gaps for ``--json``
    (:meth:`ldvtool.core.trajectory.ReferenceTwists.to_dict`); empty for a twist table."""
    from ldvtool.cli.common import require_estimates
    from ldvtool.core.reference import shifted_reference
    from ldvtool.io.poses import read_reference
    from ldvtool.io.reference_frame import with_reference_frame
    from ldvtool.io.rosbag import start_stamp_ns

    epoch_ns = None
    if recording_metadata.get("start_utc") is not None:
        try:
            epoch_ns = start_stamp_ns(recording_metadata)[0]
        except ValueError:  # the recording's reader has warned of it
            epoch_ns = None
    options = dict(how)
    frame = options.pop("frame", None) or frame
    shift_s = options.pop("shift_s", None) or 0.0
    loaded = read_reference(path, **options, epoch_ns=epoch_ns)
    value = shifted_reference(with_reference_frame(loaded.value, frame), shift_s)
    if loaded.twists is None:
        require_estimates(value, path)
        return value, loaded.metadata, {}
    out.print(loaded.describe())
    return value, loaded.metadata, {"reference_poses": loaded.twists.to_dict()}
