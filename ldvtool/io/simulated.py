"""A simulated recording written to disk block by block, with its ground truth.

:class:`~ldvtool.core.simulate.Simulator` generates any range of rows on demand; this module
streams them into a recording file (so that the length of a recording is not limited by
memory) and writes the true twist at every sample time beside it. Both files are atomic: on
an error, or an interruption, neither is left behind.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ldvtool.core.samples import TwistSeries
from ldvtool.core.simulate import Simulator

#: Rows generated and written per block.
BLOCK_ROWS = 1 << 18


@dataclass(frozen=True)
class WrittenSimulation:
    """What :func:`write_simulation` wrote.

    Attributes
    ----------
    rows:
        Beam samples in the recording.
    invalid:
        Samples the source flagged ``valid = 0``.
    """

    rows: int
    invalid: int


def check_mode_options(
    acquisition: Any,
    mode: str | None = None,
    slot_rate_hz: Any = None,
    sample_rate_hz: Any = None,
    settle_s: Any = None,
    **other: Any,
) -> None:
    """Refuse timing options that do not apply to the acquisition mode (``mode``, else the
    calibration's ``acquisition`` section's): they would be ignored. The settings are those of
    :class:`~ldvtool.core.simulate.AcquisitionConfig` (None: not given); ``other`` ones apply
    to both modes."""
    from ldvtool.errors import OptionError

    effective = mode or acquisition.get("mode") or "time-division"
    from_calibration = mode is None and acquisition.get("mode") is not None
    why = " (the calibration's acquisition.mode)" if from_calibration else ""
    if effective == "time-division" and sample_rate_hz is not None:
        raise OptionError(
            f"--sample-rate applies to --mode simultaneous only; this recording is "
            f"time-division{why}: give --slot-rate, or --mode simultaneous"
        )
    if effective == "simultaneous":
        for value, name in ((slot_rate_hz, "--slot-rate"), (settle_s, "--settle")):
            if value is not None:
                raise OptionError(
                    f"{name} applies to --mode time-division only; this recording is "
                    f"simultaneous{why}: give --sample-rate, or --mode time-division"
                )


def check_simulation_outputs(
    output: str | os.PathLike[str],
    truth: str | os.PathLike[str] | None = None,
    *,
    force: bool = False,
    calibration: str | os.PathLike[str] | None = None,
    tracker_poses: str | os.PathLike[str] | None = None,
) -> None:
    """Before any work: the recording ``output`` and the ``truth`` table are .csv or .h5
    names, ``tracker_poses`` a .tum or .csv name, and :func:`ldvtool.io.atomic.check_outputs`
    accepts them (different files, not the ``calibration``, in folders that exist, new unless
    ``force``)."""
    from pathlib import Path

    from ldvtool.errors import InputFileError
    from ldvtool.io.atomic import check_outputs
    from ldvtool.io.tables import file_kind

    file_kind(output)
    if truth is not None:
        file_kind(truth)
    if tracker_poses is not None and Path(tracker_poses).suffix.lower() not in (".tum", ".csv"):
        raise InputFileError(tracker_poses, "--tracker-poses must be a .tum or .csv file")
    outputs = {"--output": output, "--truth": truth, "--tracker-poses": tracker_poses}
    check_outputs(outputs, force=force, inputs={"the calibration": calibration})


def write_simulation(
    sim: Simulator,
    duration_s: float,
    output: str | os.PathLike[str],
    *,
    pattern: str,
    calibration: str | os.PathLike[str],
    truth: str | os.PathLike[str] | None = None,
    beam_error: tuple[float, float] | None = None,
    progress: Callable[[int, int | None], None] | None = None,
    block_rows: int = BLOCK_ROWS,
) -> WrittenSimulation:
    """Write the simulator's rows from t = 0 to ``duration_s`` (s) into the recording
    ``output`` (.csv or .h5), and (``truth``) the true twist at every distinct sample time,
    at the rig's origin, as a twist table.

    The recording's metadata are the simulator's, the motion ``pattern``, the length, the
    ``calibration`` file solved with, the origin, the provenance and (``beam_error``: deg,
    mm) the calibration error simulated; the truth's name the pattern, seed and recording.
    ``progress(done_rows, total_rows)`` is called after each block.
    """
    from ldvtool.io.provenance import provenance_entry
    from ldvtool.io.recording import RecordingWriter
    from ldvtool.io.results import write_twist_table

    prov = provenance_entry()
    metadata: dict[str, Any] = {
        **sim.metadata(),
        "pattern": pattern,
        "duration_s": duration_s,
        "calibration": str(calibration),
        "origin_mm": sim.rig.origin_mm.tolist(),
        "provenance": prov,
    }
    if beam_error is not None:
        metadata["beam_error_deg"], metadata["beam_error_mm"] = beam_error
    truth_metadata = {
        "pattern": pattern,
        "seed": sim.seed,
        "recording": str(output),
        "provenance": prov,
    }

    row_end = sim.row_at(duration_s)
    t_parts: list[Any] = []
    invalid = 0
    with RecordingWriter(output, metadata) as writer:
        for lo in range(0, row_end, block_rows):
            block = sim.generate_rows(lo, min(row_end, lo + block_rows))
            writer.write(block)
            invalid += int((~block.valid).sum())
            if truth is not None:
                t_parts.append(np.unique(block.t_s))
            if progress is not None:
                progress(min(row_end, lo + block_rows), row_end)
        if truth is not None:
            # written inside the recording's block: an error here leaves neither file
            t_true = np.unique(np.concatenate(t_parts)) if t_parts else np.zeros(0)
            series = TwistSeries(t_true, sim.truth(t_true), sim.rig.origin_mm)
            write_twist_table(truth, series, truth_metadata, extras=False)
    return WrittenSimulation(writer.rows, invalid)
