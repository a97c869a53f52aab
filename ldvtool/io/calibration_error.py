"""The calibration error model of a calibration file, and the motion a recording holds.

:func:`load_error_model` builds :func:`ldvtool.core.calibration_error.error_model` from a loaded
:class:`~ldvtool.io.calibration.Calibration`: each beam's ``covariance`` or ``refined`` entry,
and the camera frame's rotation 1-sigma where ``calibrate`` recorded it (its provenance
``details.calibrate.frame_rotation_sigma_deg``, in the current record or the history). A beam
entry that cannot be used is an :class:`~ldvtool.errors.InputFileError` naming the file, the
place and the beam; the beams left at the default are named in the model's warning, prefixed
with the file.

:func:`recording_moment` replays a recording with the default estimator (the paper's pipeline)
and returns the second moment ``E[X X^T]`` of its twists, for ``inspect --like``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from ldvtool.errors import InputFileError, RecordingError

if TYPE_CHECKING:
    from ldvtool.core.calibration_error import ErrorModel
    from ldvtool.io.calibration import Calibration


def frame_rotation_sigma_deg(document: Mapping[str, Any]) -> float | None:
    """The camera frame's rotation 1-sigma (deg) ``calibrate`` recorded in the file's
    provenance (the latest record that has one), or None."""
    prov = document.get("provenance")
    if not isinstance(prov, Mapping):
        return None
    records = [prov, *reversed(list(prov.get("history") or []))]
    for rec in records:
        details = rec.get("details") if isinstance(rec, Mapping) else None
        cal = details.get("calibrate") if isinstance(details, Mapping) else None
        value = cal.get("frame_rotation_sigma_deg") if isinstance(cal, Mapping) else None
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value) if math.isfinite(value) and value > 0 else None
    return None


def load_error_model(cal: Calibration, **options: Any) -> ErrorModel:
    """The error model of a loaded calibration file (``options``: those of
    :func:`~ldvtool.core.calibration_error.error_model` after the frame rotation).

    Raises
    ------
    InputFileError
        A beam's ``covariance`` or ``refined`` entry is unusable: the file, the place and the
        beam (``rig.yaml: beams[2].covariance: beam 3: not symmetric ...``).
    """
    from ldvtool.core.calibration_error import CovarianceError, error_model

    where = cal.path if cal.path is not None else "<calibration>"
    try:
        model = error_model(
            cal.rig, frame_rotation_sigma_deg=frame_rotation_sigma_deg(cal.document), **options
        )
    except CovarianceError as exc:
        raise InputFileError(where, str(exc)) from None
    model.warnings = [f"{where}: {w}" for w in model.warnings]
    return model


def recording_moment(path: str | os.PathLike[str], cal: Calibration) -> Any:
    """(6, 6) ``E[X X^T]`` of the twists of a recording replayed with the default estimator
    (rad/s, mm/s at the rig's origin).

    Raises
    ------
    RecordingError
        The recording cannot be read, its timing cannot be told, or it gives no twist.
    """
    from ldvtool.core.calibration_error import twists_second_moment
    from ldvtool.core.pipeline import solve_samples
    from ldvtool.core.timing import TimingError, checked_timing, default_max_gap_s
    from ldvtool.io.recording import RecordingReader

    rig = cal.rig
    reader = RecordingReader(path, known_ids=rig.ids)
    samples = reader.read_all()
    try:
        (mode, rate), _ = checked_timing(reader.metadata, cal.acquisition, samples, rig.n_beams)
    except TimingError as exc:
        raise RecordingError(path, str(exc)) from None
    series = solve_samples(samples, rig, default_max_gap_s(rig.n_beams, mode, rate))
    try:
        return twists_second_moment(series.twist[series.ok])
    except ValueError:
        raise RecordingError(path, "no twist could be solved from it (--like)") from None
