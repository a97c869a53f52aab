"""What ``ldvtool measure`` writes into its files' metadata and prints at the end of a run."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ldvtool.cli.common import Output

if TYPE_CHECKING:
    from ldvtool.acquisition.run import MeasureSummary


class RunStart:
    """The UTC time of ``t_s`` = 0 of a run, for its files' ``start_utc``: taken once, when the
    first file opens (just before the source's first block), for a source with its own clock
    (``sim``, ``nidaqmx``: its times count from its start); None for one whose times come from
    elsewhere (``stdin``, ``udp``)."""

    def __init__(self, own_clock: bool) -> None:
        self.own_clock = own_clock
        self._utc: str | None = None

    def utc(self) -> str | None:
        from ldvtool.io.provenance import format_utc_ns

        if self.own_clock and self._utc is None:
            import time

            self._utc = format_utc_ns(time.time_ns())
        return self._utc


def file_metadata(
    kind: str, cal: Any, source: Any, estimator: Any, start: RunStart | None = None
) -> dict[str, Any]:
    """The metadata of the recording (``kind`` ``ldvtool-recording``) or of the twist file
    (with ``start``'s ``start_utc``)."""
    from ldvtool._json import json_safe
    from ldvtool.io.provenance import provenance_entry

    md: dict[str, Any] = {
        "format": kind,
        "version": 1,
        "units": "s, mm/s" if kind == "ldvtool-recording" else "s, rad/s, mm/s",
        "source": source.name,
        "mode": source.mode,
        "beam_ids": list(cal.rig.ids),
        "calibration": str(cal.path) if cal.path else None,
        "origin_mm": [float(x) for x in cal.rig.origin_mm],
    }
    if source.rate_hz:
        key = "slot_rate_hz" if source.mode == "time-division" else "sample_rate_hz"
        md[key] = float(source.rate_hz)
    if kind != "ldvtool-recording":
        md.update(estimator.metadata())
    if start is not None and (utc := start.utc()) is not None:
        md["start_utc"] = utc
    md["provenance"] = provenance_entry()
    return dict(json_safe(md))


def print_end(
    out: Output,
    summary: MeasureSummary,
    record: Path | None,
    output: Path | None,
    sinks: Sequence[Any] = (),
) -> None:
    """Why the run stopped and what it wrote (the files, a line per further output of
    ``sinks`` whose ``summary()`` names one: a bag, a saved 3-D view; or the ``--json``
    summary); then, when no valid sample arrived or no twist was estimated, the error that
    ends the command with status 1 (the files are kept)."""
    from ldvtool.errors import SourceError

    if not out.json_mode:
        out.print(summary.summary_line())
        for label, path in (("samples", record), ("twists", output)):
            if path is not None and label in summary.rows_written:
                out.print(f"{label}: {path} ({summary.rows_written[label]} rows)")
        for line in (sink.summary() for sink in sinks):
            if line is not None:
                out.print(line)
    out.emit_json(summary.as_dict())
    if (nothing := summary.nothing_valid() or summary.no_twist()) is not None:
        raise SourceError(nothing)
