"""UFF 58 (Universal File Format, function at nodal DOF) time series through ``pyuff``.

The format modal-analysis tools and Polytec's software exchange. ``pyuff`` is the optional
extra ``uff`` (``pip install "ldvtool[uff]"``), imported only inside the functions here
(:func:`require_pyuff`).

What ldvtool writes (ASCII UFF 58, one record per signal, function type 1 = time response,
abscissa = time in s, even spacing):

- the twist (``replay -o twist.uff``): six records at node 1 (the computation origin c, axes
  of the calibration camera), response directions 1, 2, 3 (+X, +Y, +Z translation: vx, vy,
  vz in m/s, ordinate data type 11 = velocity, length exponent 1) and 4, 5, 6 (+X, +Y, +Z
  rotation: wx, wy, wz in rad/s, length exponent 0), from the first estimated row to the
  last; rows not estimated between them hold 0, as UFF has no mark for a missing value
  (their count is on the third id line);
- the beam velocities (``replay --beams-uff beams.uff``): one record per beam, node = beam
  id, direction 3 (+Z: along the beam, positive away from the rig), m/s; every sample is
  written with its value (UFF has no validity flag).

The header's start and increment are written with 6 significant digits (the format's
E13.5); the exact values, and the recording's ``start_utc``, are also on the record's fifth
and fourth id lines (``t0_s=... dt_s=...``, ``start_utc=...``), which ldvtool reads back.

Reading (:class:`UffSamples`, behind :class:`ldvtool.io.recording.RecordingReader`): the UFF
58 time-response records of a simultaneous multi-LDV measurement, one per beam, all on the
same time axis, become a recording (mode ``simultaneous``); each record's beam id is its
response node, or the ``--uff-beams`` list in record order. Velocity units are read from the
ordinate's unit label (``m/s``, ``mm/s``, ``um/s``; blank: the UFF default, m/s). Records of
types 151 (header), 164 (units), 15, 2411 (nodes), 82 (trace lines), 18, 2420 (coordinate
systems) are skipped; any other type is an error naming the record.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ldvtool.errors import InputFileError, LdvError, RecordingError

#: UFF direction codes of the twist's DOFs, in ldvtool's order (wx, wy, wz, vx, vy, vz).
TWIST_DIRECTIONS = (4, 5, 6, 1, 2, 3)
#: The node of the twist records: the computation origin c.
TWIST_NODE = 1
#: The direction code of a beam's record: along the beam (+Z of its own axis).
BEAM_DIRECTION = 3
#: UFF specific data types: time (abscissa) and velocity (ordinate).
TIME_DATA_TYPE = 17
VELOCITY_DATA_TYPE = 11
#: Data set types skipped when reading (geometry, units, header), not errors.
SKIPPED_TYPES = (15, 18, 82, 151, 164, 2411, 2420)
#: Velocity unit labels read, and their factor to mm/s.
UNITS_MM_S = {"m/s": 1000.0, "mm/s": 1.0, "um/s": 1e-3, "µm/s": 1e-3, "": 1000.0}
#: Relative spread of the time steps up to which a record is written with even spacing.
EVEN_TOLERANCE = 1e-6


def require_pyuff() -> Any:
    """The ``pyuff`` package; :class:`LdvError` naming the extra when it is not installed."""
    try:
        import pyuff
    except ImportError:
        raise LdvError(
            'UFF files need the optional package pyuff: pip install "ldvtool[uff]"'
        ) from None
    return pyuff


def twist_kind(path: str | os.PathLike[str]) -> str:
    """What a twist output is by its suffix: ``csv``, ``h5`` or ``uff`` (``pyuff`` then
    installed); :class:`InputFileError` naming the types otherwise."""
    from ldvtool.io.tables import file_kind

    if Path(path).suffix.lower() == ".uff":
        require_pyuff()
        return "uff"
    try:
        return file_kind(path)
    except InputFileError:
        suffix = Path(path).suffix.lower()
        raise InputFileError(
            path, f"unknown file type {suffix!r}: use .csv, .h5, .hdf5 or .uff"
        ) from None


def _even_axis(path: Path, t_s: NDArray[np.float64]) -> tuple[float, float]:
    """The start and increment of even times (K,), s; :class:`LdvError` when they are not even
    (UFF 58's uneven abscissa keeps 6 significant digits of each time, too few for samples)."""
    if len(t_s) < 2:
        return float(t_s[0]) if len(t_s) else 0.0, 0.0
    dt = (float(t_s[-1]) - float(t_s[0])) / (len(t_s) - 1)
    steps = np.diff(t_s)
    if not (dt > 0 and np.all(np.abs(steps - dt) <= EVEN_TOLERANCE * dt + 1e-12)):
        k = int(np.argmax(np.abs(steps - dt))) + 1
        raise LdvError(
            f"{path}: UFF 58 needs evenly spaced times; row {k + 1} is {steps[k - 1]:.6g} s "
            f"after the one before, the mean step {dt:.6g} s"
        )
    return float(t_s[0]), dt


_UNUSED_FIELDS: dict[str, Any] = {
    **{
        f"{axis}_{unit}_unit_exp": 0
        for axis in ("abscissa", "ordinate")
        for unit in ("force", "temp")
    },
    **{
        f"{axis}_{unit}_unit_exp": 0
        for axis in ("orddenom", "z_axis")
        for unit in ("len", "force", "temp")
    },
    "orddenom_spec_data_type": 0,
    "orddenom_axis_units_lab": "NONE",
    "z_axis_spec_data_type": 0,
    "z_axis_axis_units_lab": "NONE",
    "z_axis_value": 0.0,
}


def _record(
    *,
    node: int,
    direction: int,
    t0_s: float,
    dt_s: float,
    values: NDArray[np.float64],
    name: str,
    unit: str,
    length_exp: int,
    description: str,
    start_utc: str | None,
    note: str = "NONE",
) -> dict[str, Any]:
    """One UFF 58 time-response record (pyuff's dictionary)."""
    pyuff = require_pyuff()
    return dict(
        pyuff.prepare_58(
            binary=0,
            id1=f"ldvtool {name}"[:80],
            id2=description[:80],
            id3=note[:80],
            id4=(f"start_utc={start_utc}" if start_utc else "NONE")[:80],
            id5=f"t0_s={t0_s!r} dt_s={dt_s!r}"[:80],
            func_type=1,
            rsp_node=int(node),
            rsp_dir=int(direction),
            ref_node=0,
            ref_dir=0,
            abscissa_spacing=1,
            abscissa_min=t0_s,
            abscissa_inc=dt_s,
            abscissa_spec_data_type=TIME_DATA_TYPE,
            abscissa_len_unit_exp=0,
            abscissa_axis_units_lab="s",
            ordinate_spec_data_type=VELOCITY_DATA_TYPE,
            ordinate_len_unit_exp=length_exp,
            ordinate_axis_units_lab=unit,
            # no force or temperature in the units; no ordinate denominator and no z axis (a
            # time response, not a ratio)
            **_UNUSED_FIELDS,
            data=np.ascontiguousarray(values, dtype=np.float64),
            # pyuff takes the header's start and increment from the abscissa
            x=t0_s + dt_s * np.arange(len(values)),
        )
    )


def write_uff(path: str | os.PathLike[str], records: Sequence[dict[str, Any]]) -> None:
    """Write UFF records atomically (:func:`ldvtool.io.atomic.atomic_path`)."""
    from ldvtool.io.atomic import atomic_path, cannot_write

    pyuff = require_pyuff()
    try:
        with atomic_path(path) as tmp:
            pyuff.UFF(str(tmp)).write_sets(list(records), mode="overwrite")
    except OSError as exc:
        raise cannot_write(path, exc) from exc


def twist_records(
    path: Path,
    series: Any,
    *,
    origin_mm: Any,
    start_utc: str | None = None,
) -> list[dict[str, Any]]:
    """The six records of a :class:`~ldvtool.core.samples.TwistSeries` from its first to its
    last estimated row (see the module docstring); rows not estimated between them hold 0 (UFF
    has no mark for a missing value), their count on the third id line."""
    from ldvtool.core.model import DOF_COLUMNS

    have = np.flatnonzero(series.ok)
    if len(have) == 0:
        raise LdvError(f"{path}: no estimated twist to write")
    keep = slice(int(have[0]), int(have[-1]) + 1)
    t0, dt = _even_axis(path, series.t_s[keep])
    ok = series.ok[keep]
    twist = np.where(ok[:, None], series.twist[keep], 0.0)
    note = f"rows not estimated, written as 0: {int(np.count_nonzero(~ok))}"
    c = np.asarray(origin_mm, dtype=np.float64).reshape(3)
    where = f"at c = ({c[0]:.6g}, {c[1]:.6g}, {c[2]:.6g}) mm, camera axes"
    records = []
    for k, (name, direction) in enumerate(zip(DOF_COLUMNS, TWIST_DIRECTIONS, strict=True)):
        rotation = k < 3
        records.append(
            _record(
                node=TWIST_NODE,
                direction=direction,
                t0_s=t0,
                dt_s=dt,
                values=twist[:, k] if rotation else twist[:, k] / 1000.0,
                name=name.replace("_mm_s", "_m_s"),
                unit="rad/s" if rotation else "m/s",
                length_exp=0 if rotation else 1,
                description=f"twist {where}",
                start_utc=start_utc,
                note=note,
            )
        )
    return records


class UffTwistWriter:
    """The twist table writer of ``replay -o twist.uff``: rows kept as they come, the six
    records written (atomically) when the ``with`` block ends without an exception."""

    def __init__(
        self, path: str | os.PathLike[str], origin_mm: Any, metadata: Mapping[str, Any]
    ) -> None:
        require_pyuff()
        self.path = Path(path)
        self.origin_mm = np.asarray(origin_mm, dtype=np.float64).reshape(3)
        self.start_utc = metadata.get("start_utc")
        self._parts: list[Any] = []

    def __enter__(self) -> UffTwistWriter:
        return self

    def write(self, series: Any) -> None:
        if len(series):
            self._parts.append(series)

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is not None:
            return
        from ldvtool.core.pipeline import concatenate_series

        series = concatenate_series(self._parts, self.origin_mm)
        if len(series) == 0:
            raise LdvError(f"{self.path}: no twist to write")
        start = None if self.start_utc is None else str(self.start_utc)
        write_uff(
            self.path, twist_records(self.path, series, origin_mm=self.origin_mm, start_utc=start)
        )


def beam_records(
    path: Path, samples: Any, beam_ids: Sequence[int], start_utc: str | None = None
) -> list[dict[str, Any]]:
    """One record per beam of :class:`~ldvtool.core.samples.BeamSamples` (see the module
    docstring), in ``beam_ids`` order; beams without samples are left out."""
    records = []
    for beam in beam_ids:
        mine = samples.beam == beam
        if not np.any(mine):
            continue
        t = samples.t_s[mine]
        try:
            t0, dt = _even_axis(path, t)
        except LdvError as exc:
            raise LdvError(f"{exc} (beam {beam})") from None
        records.append(
            _record(
                node=int(beam),
                direction=BEAM_DIRECTION,
                t0_s=t0,
                dt_s=dt,
                values=samples.velocity_mm_s[mine] / 1000.0,
                name=f"beam {beam} velocity",
                unit="m/s",
                length_exp=1,
                description="velocity along the beam, + away from the rig",
                start_utc=start_utc,
            )
        )
    return records


class UffBeamsWriter:
    """``replay --beams-uff``: the recording's samples kept as they are read (a reader wrapper
    with ``metadata`` and ``chunks()``), one record per beam written by :meth:`close`."""

    def __init__(self, path: str | os.PathLike[str], reader: Any, beam_ids: Sequence[int]) -> None:
        require_pyuff()
        self.path = Path(path)
        self.inner = reader
        self.beam_ids = [int(b) for b in beam_ids]
        self._parts: list[Any] = []

    @property
    def metadata(self) -> Mapping[str, Any]:
        return self.inner.metadata  # type: ignore[no-any-return]

    def chunks(self) -> Iterator[Any]:
        for chunk in self.inner.chunks():
            self._parts.append(chunk)
            yield chunk

    def opener(self, open_output: Any) -> Any:
        """``open_output`` of :func:`ldvtool.core.replay.replay_recording` (None: no twist
        table) that writes this file when the replay's block succeeds, before the other
        outputs are put in place, so that an error here (uneven times) leaves none of them."""
        import contextlib

        @contextlib.contextmanager
        def open_with_beams(meta: dict[str, Any]) -> Iterator[Any]:
            with open_output(meta) if open_output else contextlib.nullcontext(_NoTable()) as w:
                yield w
                self.close()

        return open_with_beams

    def close(self) -> None:
        """Write the file (after the replay succeeded)."""
        from ldvtool.core.samples import BeamSamples

        samples = BeamSamples.concatenate(self._parts)
        start = self.inner.metadata.get("start_utc")
        records = beam_records(
            self.path, samples, self.beam_ids, None if start is None else str(start)
        )
        write_uff(self.path, records)


class _NoTable:
    """The twist writer of a replay that writes no twist table."""

    def write(self, series: Any) -> None:
        pass


# -- reading ---------------------------------------------------------------------------------
_EXACT_AXIS = re.compile(r"t0_s=(\S+)\s+dt_s=(\S+)")
_START = re.compile(r"start_utc=(\S+)")


def read_uff_sets(path: Path) -> list[dict[str, Any]]:
    """Every data set of a UFF file (pyuff's dictionaries); :class:`InputFileError` when the
    file cannot be read as UFF."""
    pyuff = require_pyuff()
    if not path.is_file():
        raise InputFileError(path, "no such file")
    try:
        sets = pyuff.UFF(str(path)).read_sets()
    except Exception as exc:  # pyuff raises bare Exceptions on damaged files
        text = " ".join(str(exc).split()) or type(exc).__name__
        raise InputFileError(path, f"not a readable UFF file ({text})") from None
    if isinstance(sets, dict):
        sets = [sets]
    if not sets:
        raise InputFileError(path, "not a UFF file: no data set found")
    # pyuff drops a data set whose closing "    -1" line is missing (a file cut short); its
    # delimiters are "    -1" at the end of a line (blanks after it allowed)
    lines = path.read_bytes().splitlines()
    marks = sum(1 for line in lines if line.rstrip(b" ").endswith(b"    -1"))
    if marks % 2:
        raise InputFileError(
            path,
            f"data set {len(sets) + 1}: not closed by a '    -1' line (the file is cut short?)",
        )
    return list(sets)


def _record_axis(rec: dict[str, Any]) -> tuple[float, float]:
    """The record's exact start and increment (its id5 line when ldvtool wrote it)."""
    found = _EXACT_AXIS.search(str(rec.get("id5", "")))
    if found is not None:
        try:
            return float(found.group(1)), float(found.group(2))
        except ValueError:
            pass
    return float(rec.get("abscissa_min", 0.0)), float(rec.get("abscissa_inc", 0.0))


class UffSamples:
    """The UFF 58 records of a simultaneous multi-LDV measurement read as a recording (see
    the module docstring).

    Parameters
    ----------
    path:
        The UFF file.
    beam_ids:
        The beam id of each time-response record, in file order (None: its response node).
    """

    metadata_place = "id lines"

    def __init__(self, path: str | os.PathLike[str], beam_ids: Sequence[int] | None = None) -> None:
        self.path = Path(path)
        self.where = "in the UFF records"
        sets = read_uff_sets(self.path)
        records = []
        for k, rec in enumerate(sets, start=1):
            kind = rec.get("type")
            if kind in SKIPPED_TYPES:
                continue
            if kind != 58:
                raise RecordingError(
                    self.path,
                    f"data set {k}: type {kind} is not read by ldvtool (expected 58: time "
                    "series, one per beam)",
                )
            records.append((k, rec))
        if not records:
            raise RecordingError(self.path, "no UFF 58 record (function at nodal DOF)")
        if beam_ids is not None and len(beam_ids) != len(records):
            raise RecordingError(
                self.path,
                f"--uff-beams gives {len(beam_ids)} beam ids for {len(records)} UFF 58 records",
            )
        self._t, self._beams, self._v = self._columns(records, beam_ids)
        self.n_rows = int(self._v.size)
        self.metadata: dict[str, Any] = {"mode": "simultaneous", "beam_ids": self._beams}
        if len(self._t) > 1:
            self.metadata["sample_rate_hz"] = float((len(self._t) - 1) / (self._t[-1] - self._t[0]))
        start = _START.search(str(records[0][1].get("id4", "")))
        if start is not None:
            self.metadata["start_utc"] = start.group(1)

    def _columns(
        self, records: list[tuple[int, dict[str, Any]]], beam_ids: Sequence[int] | None
    ) -> tuple[NDArray[np.float64], list[int], NDArray[np.float64]]:
        """The common time axis (K,), s, the beam ids (N,) and the velocities (N, K), mm/s."""
        axis: tuple[float, float, int] | None = None
        beams: list[int] = []
        values = []
        for j, (k, rec) in enumerate(records):
            where = f"data set {k}"
            if rec.get("func_type") != 1:
                raise RecordingError(
                    self.path,
                    f"{where}: function type {rec.get('func_type')} is not a time response (1)",
                )
            data = np.asarray(rec.get("data"))
            if np.iscomplexobj(data):
                raise RecordingError(self.path, f"{where}: complex data; expected real velocities")
            if rec.get("abscissa_spacing") != 1:
                raise RecordingError(
                    self.path, f"{where}: uneven abscissa; expected even time steps"
                )
            unit = str(rec.get("ordinate_axis_units_lab", "")).strip()
            unit = "" if unit.upper() == "NONE" else unit
            if unit not in UNITS_MM_S:
                raise RecordingError(
                    self.path,
                    f"{where}: velocity unit {unit!r} is not one of m/s, mm/s, um/s",
                )
            t0, dt = _record_axis(rec)
            here = (t0, dt, len(data))
            if axis is None:
                axis = here
            elif not (
                here[2] == axis[2]
                and math.isclose(t0, axis[0], abs_tol=1e-9)
                and math.isclose(dt, axis[1], rel_tol=1e-9)
            ):
                raise RecordingError(
                    self.path,
                    f"{where}: its time axis ({len(data)} points from {t0:g} s every {dt:g} s) "
                    f"is not the first record's ({axis[2]} points from {axis[0]:g} s every "
                    f"{axis[1]:g} s): a simultaneous measurement needs one",
                )
            beam = int(beam_ids[j]) if beam_ids is not None else int(rec.get("rsp_node", 0))
            if beam in beams:
                raise RecordingError(
                    self.path, f"{where}: beam {beam} has two records (give --uff-beams)"
                )
            beams.append(beam)
            values.append(data.astype(np.float64) * UNITS_MM_S[unit])
        assert axis is not None
        t0, dt, n = axis
        return t0 + dt * np.arange(n, dtype=np.float64), beams, np.vstack(values)

    def columns(
        self, chunk_rows: int
    ) -> Iterator[tuple[NDArray[np.float64], NDArray[Any], NDArray[np.float64], None]]:
        """``(t_s, beam, velocity_mm_s, valid)`` rows, one per beam per instant (the beams in
        record order), up to about ``chunk_rows`` at a time; all valid."""
        n_beams = len(self._beams)
        step = max(1, chunk_rows // n_beams)
        beam_arr = np.asarray(self._beams, dtype=np.int64)
        for lo in range(0, len(self._t), step):
            hi = min(len(self._t), lo + step)
            t = np.repeat(self._t[lo:hi], n_beams)
            v = self._v[:, lo:hi].T.reshape(-1)
            yield t, np.tile(beam_arr, hi - lo), v, None
