"""Recordings of beam samples: CSV and HDF5 readers and writers, chosen by file extension.

A recording has one row per beam sample, in non-decreasing time order, with the columns

=================  =======  ==========================================================
``t_s``            float    sample time, s
``beam``           int      beam id, as in the calibration file
``velocity_mm_s``  float    measured velocity along the beam's direction, mm/s
``valid``          0 / 1    optional; signal quality from the source (default 1)
=================  =======  ==========================================================

CSV layout (``.csv``)::

    # format: "ldvtool-recording"
    # version: 1
    # mode: "time-division"
    # slot_rate_hz: 1500.0
    # beam_ids: [1, 2, 3, 4, 5, 6]
    t_s,beam,velocity_mm_s,valid
    0.0002,1,-45.215294,1
    ...

Metadata lines start with ``#`` and read ``# key: value`` with the value in JSON (lines that
do not parse as JSON keep the value as text, other ``#`` lines are comments); they may appear
anywhere, conventionally before the header. The header line names the columns, in any order;
unknown extra columns are ignored. (What recordings share with the other tables, the CSV
metadata lines, HDF5 attributes and column layouts, lives in :mod:`ldvtool.io.tables`.)

HDF5 layout (``.h5`` / ``.hdf5``): one-dimensional datasets at the root, all of the same
length: ``t_s`` (float64), ``beam`` (integer), ``velocity_mm_s`` (float64) and optionally
``valid`` (uint8 or bool). Metadata are attributes of the root group: numbers and strings as
themselves, lists and mappings as JSON text. Datasets may be chunked and resizable (for
appending writers); readers read them in slices.

Well-known metadata keys: ``format`` (``ldvtool-recording``), ``version`` (1), ``mode``
(``time-division`` | ``simultaneous``), ``slot_rate_hz`` or ``sample_rate_hz``, ``settle_s``,
``beam_ids`` (the beams the source sampled, scan order), ``provenance`` (tool, version, UTC
time, command line). All are optional for reading.

Readers check the header and columns, that times never decrease, that beam ids are known to
the calibration (when ids are given), that values are finite and ``valid`` is 0 or 1, and raise
one :class:`~ldvtool.errors.RecordingError` naming the file, the row (data rows count from 1;
CSV also gives the line) and the problem.
"""

from __future__ import annotations

import io
import itertools
import math
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ldvtool.core.samples import BeamSamples
from ldvtool.errors import InputFileError, RecordingError
from ldvtool.io.tables import (
    RECORDING_COLUMNS,
    RECORDING_LAYOUT,
    RECORDING_REQUIRED,
    AtomicTableWriter,
    append_h5,
    backwards_in_time,
    create_h5_columns,
    csv_head,
    file_kind,
    h5_columns,
    h5_read,
    h5_read_attrs,
    h5_rows,
    open_csv,
    open_h5,
    parse_metadata_line,
    read_csv_header,
    require_columns,
    split_data_lines,
)

FORMAT_NAME = "ldvtool-recording"
FORMAT_VERSION = 1
#: Rows per chunk when reading.
DEFAULT_CHUNK_ROWS = 1 << 18
#: Rows per HDF5 chunk of the recording datasets.
H5_CHUNK_ROWS = 1 << 16


# -- validation ------------------------------------------------------------------------------
class _Checker:
    """Checks consecutive chunks: finite values, known ids, valid flags, time order."""

    def __init__(self, path: Path, known_ids: Sequence[int] | None) -> None:
        self.path = path
        self.known = None if known_ids is None else np.unique(np.asarray(known_ids, np.int64))
        self.last_t = -np.inf
        self.rows = 0
        k = self.known
        self._consecutive = k is not None and len(k) > 0 and bool(np.all(np.diff(k) == 1))

    def where(self, k: int, lines: NDArray[np.int64] | None) -> str:
        row = self.rows + k + 1
        if lines is None:
            return f"row {row}"
        return f"row {row} (line {int(lines[k])})"

    def fail(self, k: int, lines: NDArray[np.int64] | None, message: str) -> RecordingError:
        return RecordingError(self.path, f"{self.where(k, lines)}: {message}")

    def check(
        self,
        t: NDArray[np.float64],
        beam_f: NDArray[Any],
        v: NDArray[np.float64],
        valid_f: NDArray[Any] | None,
        lines: NDArray[np.int64] | None = None,
    ) -> BeamSamples:
        """Validate one chunk (``valid_f`` None: all valid); raise :class:`RecordingError`
        naming the first bad row. Integer or boolean columns that hold only acceptable values
        skip the checks of each value."""
        if not _exact_columns(t, beam_f, v, valid_f):
            beam_f = np.asarray(beam_f, dtype=np.float64)
            valid_f = None if valid_f is None else np.asarray(valid_f, dtype=np.float64)
            self._raise_first(lines, _value_problem(t, beam_f, v, valid_f))
        beam = beam_f.astype(np.int64)
        valid = np.ones(len(t), dtype=bool) if valid_f is None else valid_f.astype(bool)
        if len(t):
            self._raise_first(lines, self._order_problem(t))
            self.last_t = float(t[-1])
        self._raise_first(lines, self._id_problem(beam))
        self.rows += len(t)
        return BeamSamples(t, beam, v, valid)

    def _raise_first(
        self, lines: NDArray[np.int64] | None, problem: tuple[int, str] | None
    ) -> None:
        if problem is not None:
            raise self.fail(problem[0], lines, problem[1])

    def _order_problem(self, t: NDArray[np.float64]) -> tuple[int, str] | None:
        back = np.empty(len(t), dtype=bool)
        back[0] = t[0] < self.last_t
        np.less(t[1:], t[:-1], out=back[1:])
        if not back.any():
            return None
        prev = np.concatenate([[self.last_t], t[:-1]])
        k = int(np.argmax(back))
        going_back = backwards_in_time(float(t[k]), float(prev[k]))
        return k, f"{going_back}; rows must be in time order"

    def _id_problem(self, beam: NDArray[np.int64]) -> tuple[int, str] | None:
        known = self.known
        if known is None or not len(beam):
            return None
        if self._consecutive and int(beam.min()) >= known[0] and int(beam.max()) <= known[-1]:
            return None
        pos = np.minimum(np.searchsorted(known, beam), len(known) - 1)
        unknown = known[pos] != beam
        if not np.any(unknown):
            return None
        k = int(np.argmax(unknown))
        return k, (
            f"beam {beam[k]} is not in the calibration "
            f"(its beams are {', '.join(map(str, known.tolist()))})"
        )


def _exact_columns(
    t: NDArray[np.float64], beam: NDArray[Any], v: NDArray[np.float64], valid: NDArray[Any] | None
) -> bool:
    """Whether the chunk needs no check of each value: integer ids, 0/1 flags, finite numbers."""
    if beam.dtype.kind not in "iu":
        return False
    if valid is not None:
        kind = valid.dtype.kind
        if kind not in "iub" or (kind != "b" and np.any(valid > 1)):
            return False
        if kind == "i" and np.any(valid < 0):
            return False
    return bool(np.isfinite(t).all() and np.isfinite(v).all())


def _value_problem(
    t: NDArray[np.float64],
    beam_f: NDArray[np.float64],
    v: NDArray[np.float64],
    valid_f: NDArray[np.float64] | None,
) -> tuple[int, str] | None:
    """The first row with a value that is not finite, a fractional id or a flag not 0 or 1."""
    for name, col in (("t_s", t), ("beam", beam_f), ("velocity_mm_s", v)):
        bad = ~np.isfinite(col)
        if np.any(bad):
            k = int(np.argmax(bad))
            return k, f"{name} is {col[k]}, not a finite number"
    frac = beam_f != np.round(beam_f)
    if np.any(frac):
        k = int(np.argmax(frac))
        return k, f"beam id {beam_f[k]:g} is not an integer"
    if valid_f is not None:
        badv = ~np.isin(valid_f, (0.0, 1.0))
        if np.any(badv):
            k = int(np.argmax(badv))
            return k, f"valid is {valid_f[k]:g}; expected 0 or 1"
    return None


#: Metadata keys ldvtool reads: their values are checked, and a misspelling of one is an error.
METADATA_READ = (
    "format",
    "version",
    "mode",
    "slot_rate_hz",
    "sample_rate_hz",
    "beam_ids",
    "start_utc",
)
#: Metadata keys ldvtool writes (``simulate``, ``measure``) and does not read back.
METADATA_WRITTEN = tuple(
    (
        "settle_s units source calibration origin_mm seed pattern duration_s jitter_s "
        "noise_mm_s dropout_rate_hz dropout_mean_samples dropout_detected spike_mm_s "
        "beam_error_deg beam_error_mm calibration_error provenance"
    ).split()
)
MODES = ("time-division", "simultaneous")


def _metadata_value_problem(key: str, value: Any) -> str | None:
    """What is wrong with the value of a metadata key ldvtool reads (None: nothing)."""
    from ldvtool.io.keys import nearest_key

    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if key in ("slot_rate_hz", "sample_rate_hz"):
        if not (number and math.isfinite(value) and value > 0):
            return f"{key} must be a positive number of Hz, got {value!r}"
    elif key == "mode" and value not in MODES:
        near = nearest_key(value, MODES) if isinstance(value, str) else None
        hint = f" (did you mean `{near}`?)" if near else ""
        return f"mode must be {' or '.join(MODES)}, got {value!r}{hint}"
    elif key == "start_utc":
        from ldvtool.io.provenance import parse_utc_ns

        try:
            parse_utc_ns(value if isinstance(value, str) else repr(value))
        except ValueError as exc:
            return f"start_utc: {exc}"
    elif key == "format" and value != FORMAT_NAME:
        return f"format must be {FORMAT_NAME!r} for a recording, got {value!r}"
    elif key == "version":
        if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
            return f"version must be a positive integer, got {value!r}"
        if value > FORMAT_VERSION:
            return (
                f"version {value} is newer than this ldvtool ({FORMAT_VERSION}) reads; "
                "upgrade ldvtool"
            )
    return None


def check_metadata(path: Path, metadata: dict[str, Any], places: dict[str, str]) -> list[str]:
    """Check a recording's metadata; return the warnings (keys ldvtool does not know, ignored).

    Parameters
    ----------
    path:
        The recording (named in every message).
    metadata:
        Its metadata.
    places:
        Where each key is: ``line 3`` (CSV) or ``attributes`` (HDF5).

    Raises
    ------
    RecordingError
        The first key read with a bad value (``line 3: slot_rate_hz must be a positive number
        of Hz, got '3000 Hz'``), or a misspelling of a key read (``did you mean
        `slot_rate_hz`?``).
    """
    from ldvtool.io.keys import is_typo, key_name, nearest_key

    warnings = []
    for key, value in metadata.items():
        place = places.get(key, "metadata")
        if key in METADATA_READ:
            problem = _metadata_value_problem(key, value)
            if problem is not None:
                raise RecordingError(path, f"{place}: {problem}")
        elif key in METADATA_WRITTEN:
            continue
        elif is_typo(key, METADATA_READ):
            near = nearest_key(key, METADATA_READ)
            raise RecordingError(
                path, f"{place}: unknown metadata key `{key_name(key)}` (did you mean `{near}`?)"
            )
        else:
            near = nearest_key(key, METADATA_WRITTEN)
            hint = f" (did you mean `{near}`?)" if near else ""
            warnings.append(
                f"{path}: {place}: unknown metadata key `{key_name(key)}`{hint}, ignored"
            )
    return warnings


def check_beam_ids(path: Path, metadata: dict[str, Any], known_ids: Sequence[int] | None) -> None:
    """Refuse a recording whose ``beam_ids`` metadata do not match the calibration's beams."""
    ids = metadata.get("beam_ids")
    if known_ids is None or ids is None:
        return
    if not isinstance(ids, list) or not all(isinstance(x, int) for x in ids):
        raise RecordingError(path, f"metadata beam_ids must be a list of integers, got {ids!r}")
    if sorted(ids) != sorted(int(x) for x in known_ids):
        raise RecordingError(
            path,
            f"the recording's beams {ids} do not match the calibration's beams "
            f"{sorted(int(x) for x in known_ids)}: is this the rig it was recorded with?",
        )


# -- readers ---------------------------------------------------------------------------------
#: Recordings in other tools' formats, read through optional extras: ROS 2 bags (a folder, or
#: a bare ``.mcap`` / ``.db3`` file) and UFF 58 files (``.uff``, ``.unv``).
BAG_SUFFIXES = (".mcap", ".db3")
UFF_SUFFIXES = (".uff", ".unv")
IMPORTED_KINDS = ("bag", "uff")


def recording_kind(path: str | os.PathLike[str]) -> str:
    """``csv``, ``h5``, ``bag`` (a folder or a ``.mcap`` / ``.db3`` file) or ``uff``;
    :class:`InputFileError` naming the types otherwise."""
    p = Path(path)
    suffix = p.suffix.lower()
    if p.is_dir() or suffix in BAG_SUFFIXES:
        return "bag"
    if suffix in UFF_SUFFIXES:
        return "uff"
    if suffix in (".csv", ".h5", ".hdf5"):
        return file_kind(p)
    raise InputFileError(
        p, f"unknown recording type {suffix!r}: use .csv, .h5, a ROS 2 bag folder or .uff"
    )


@dataclass(frozen=True)
class ImportOptions:
    """How recordings in other tools' formats are read.

    Attributes
    ----------
    bag_topic:
        The bag topic of the beam samples (None: ``/ldvtool/beam_samples``).
    uff_beams:
        The beam id of each UFF 58 record, in file order (None: each record's response node).
    """

    bag_topic: str | None = None
    uff_beams: tuple[int, ...] | None = None


def _open_imported(kind: str, path: Path, options: ImportOptions) -> Any:
    """The reader of a bag (:class:`ldvtool.io.rosbag.BagSamples`) or a UFF file
    (:class:`ldvtool.io.uff.UffSamples`): ``metadata``, ``metadata_place``, ``n_rows``,
    ``where`` and ``columns(chunk_rows)`` yielding ``(t_s, beam, velocity_mm_s, valid)``."""
    if kind == "bag":
        from ldvtool.io.rosbag import BagSamples

        return BagSamples(path, options.bag_topic)
    from ldvtool.io.uff import UffSamples

    return UffSamples(path, options.uff_beams)


class RecordingReader:
    """A recording opened for chunked reading.

    Parameters
    ----------
    path:
        ``.csv`` or ``.h5``/``.hdf5`` file, a ROS 2 bag or a UFF 58 file
        (:func:`recording_kind`).
    known_ids:
        The calibration's beam ids; rows naming other beams are refused (None: no check).
    chunk_rows:
        Rows per chunk from :meth:`chunks`.
    imported:
        How bags and UFF files are read (:class:`ImportOptions`).

    Attributes
    ----------
    metadata:
        The file's metadata (read on opening).
    n_rows:
        The number of rows when known without reading the data (HDF5), else None.
    warnings:
        Metadata keys ldvtool does not know (ignored), one line each with the file and the
        place (:func:`check_metadata`).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        known_ids: Sequence[int] | None = None,
        chunk_rows: int = DEFAULT_CHUNK_ROWS,
        imported: ImportOptions | None = None,
    ) -> None:
        self.path = Path(path)
        self.kind = recording_kind(self.path)
        self.known_ids = None if known_ids is None else [int(x) for x in known_ids]
        self.chunk_rows = max(1, int(chunk_rows))
        self.metadata: dict[str, Any] = {}
        self.n_rows: int | None = None
        self._imported: Any = None
        if self.kind in IMPORTED_KINDS:
            self._imported = _open_imported(self.kind, self.path, imported or ImportOptions())
            self.metadata = dict(self._imported.metadata)
            self.n_rows = self._imported.n_rows
        elif not self.path.is_file():
            raise InputFileError(self.path, "no such file")
        elif self.kind == "csv":
            self._open_csv()
        else:
            self._open_h5()
        self.warnings = check_metadata(self.path, self.metadata, self._metadata_places())
        check_beam_ids(self.path, self.metadata, self.known_ids)

    def _metadata_places(self) -> dict[str, str]:
        """Where each metadata key is: its line (the last before the header, as
        :func:`~ldvtool.io.tables.read_csv_header` keeps the last) or ``attributes`` (HDF5)."""
        if self._imported is not None:
            return dict.fromkeys(self.metadata, self._imported.metadata_place)
        if self.kind != "csv":
            return dict.fromkeys(self.metadata, "attributes")
        places = {}
        with open_csv(self.path) as fh:
            for k, line in enumerate(itertools.islice(fh, self._csv_header_line), start=1):
                text = line.strip()
                item = parse_metadata_line(text) if text[:1] == "#" else None
                if item is not None:
                    places[item[0]] = f"line {k}"
        return places

    # CSV
    def _open_csv(self) -> None:
        with open_csv(self.path) as fh:
            header, line_no = read_csv_header(self.path, fh, self.metadata)
        if header is None:
            raise RecordingError(
                self.path,
                "empty file: expected a header line 't_s,beam,velocity_mm_s[,valid]' and rows",
            )
        names = [c.strip() for c in header.split(",")]
        problem = f"line {line_no}: header {header!r} lacks column(s)"
        hint = " (expected t_s,beam,velocity_mm_s[,valid])"
        require_columns(self.path, RECORDING_REQUIRED, names, problem, hint)
        self._csv_header_line = line_no
        self._csv_names = names
        self._csv_cols = [names.index(c) for c in RECORDING_COLUMNS if c in names]
        self._csv_has_valid = "valid" in names

    def _csv_chunks(self) -> Iterator[BeamSamples]:
        checker = _Checker(self.path, self.known_ids)
        ncols = len(self._csv_names)
        with open_csv(self.path) as fh:
            line_no = self._csv_header_line
            for _ in range(line_no):
                fh.readline()
            while True:
                raw = list(itertools.islice(fh, self.chunk_rows))
                if not raw:
                    break
                data, lines = split_data_lines(
                    self.path, raw, line_no + 1, self.metadata, overwrite=False
                )
                line_no += len(raw)
                if not data:
                    continue
                line_arr = np.asarray(lines, dtype=np.int64)
                text = "\n".join(data)
                try:
                    arr = np.loadtxt(
                        io.StringIO(text),
                        delimiter=",",
                        dtype=np.float64,
                        usecols=self._csv_cols,
                        ndmin=2,
                        comments=None,
                    )
                    if arr.shape[0] != len(data):
                        raise ValueError("row count")
                    # usecols ignores extra fields. When every column is read, a short row
                    # fails above, so the chunk's total of separators tells a long one.
                    if text.count(",") != (ncols - 1) * len(data) or (
                        len(self._csv_cols) < ncols and any(s.count(",") != ncols - 1 for s in data)
                    ):
                        raise ValueError("columns")
                except ValueError:
                    raise self._csv_problem(data, line_arr, checker) from None
                t = arr[:, 0]
                beam = arr[:, 1]
                v = arr[:, 2]
                valid = arr[:, 3] if self._csv_has_valid else None
                yield checker.check(t, beam, v, valid, line_arr)
        if checker.rows == 0:
            raise RecordingError(self.path, "no samples after the header")

    def _csv_problem(
        self, data: list[str], lines: NDArray[np.int64], checker: _Checker
    ) -> RecordingError:
        """Find the first bad line of a chunk that failed to parse and describe it."""
        ncols = len(self._csv_names)
        for k, s in enumerate(data):
            fields = s.split(",")
            if len(fields) != ncols:
                return checker.fail(
                    k, lines, f"expected {ncols} comma-separated values, got {len(fields)}"
                )
            for c in self._csv_cols:
                text = fields[c].strip()
                try:
                    float(text)
                except ValueError:
                    return checker.fail(k, lines, f"{self._csv_names[c]}: {text!r} is not a number")
        return checker.fail(0, lines, "cannot parse the rows")

    # HDF5
    def _h5_datasets(self, f: Any) -> dict[str, Any]:
        """The recording's datasets in the open file ``f``, checked (:func:`h5_columns`)."""
        hint = " (expected t_s, beam, velocity_mm_s[, valid])"
        return h5_columns(self.path, f, RECORDING_REQUIRED, ("valid",), hint)

    def _open_h5(self) -> None:
        with open_h5(self.path) as f:
            self.metadata = h5_read_attrs(self.path, f.attrs)
            datasets = self._h5_datasets(f)
            self.n_rows = h5_rows(self.path, datasets)
            if self.n_rows == 0:
                raise RecordingError(self.path, "empty recording: no samples")
            self._h5_has_valid = "valid" in datasets

    def _h5_chunks(self) -> Iterator[BeamSamples]:
        checker = _Checker(self.path, self.known_ids)
        assert self.n_rows is not None
        with open_h5(self.path) as f:
            datasets = self._h5_datasets(f)
            for lo in range(0, self.n_rows, self.chunk_rows):
                hi = min(self.n_rows, lo + self.chunk_rows)
                cols = {name: h5_read(self.path, name, ds, lo, hi) for name, ds in datasets.items()}
                t = cols["t_s"].astype(np.float64, copy=False)
                v = cols["velocity_mm_s"].astype(np.float64, copy=False)
                yield checker.check(t, cols["beam"], v, cols.get("valid"))

    def _imported_chunks(self) -> Iterator[BeamSamples]:
        checker = _Checker(self.path, self.known_ids)
        for t, beam, v, valid in self._imported.columns(self.chunk_rows):
            yield checker.check(t, beam, v, valid)
        if checker.rows == 0:
            raise RecordingError(self.path, f"no samples {self._imported.where}")

    def chunks(self) -> Iterator[BeamSamples]:
        """Consecutive validated chunks of up to ``chunk_rows`` rows."""
        if self._imported is not None:
            yield from self._imported_chunks()
        elif self.kind == "csv":
            yield from self._csv_chunks()
        else:
            yield from self._h5_chunks()

    def read_all(self) -> BeamSamples:
        """The whole recording in memory."""
        return BeamSamples.concatenate(list(self.chunks()))


def read_recording(
    path: str | os.PathLike[str], known_ids: Sequence[int] | None = None
) -> tuple[BeamSamples, dict[str, Any]]:
    """Read a whole recording: (samples, metadata). See :class:`RecordingReader`."""
    reader = RecordingReader(path, known_ids)
    samples = reader.read_all()
    return samples, reader.metadata


# -- writers ---------------------------------------------------------------------------------
class RecordingWriter(AtomicTableWriter):
    """Write a recording chunk by chunk; the file appears (atomically) only on success.

    Use as a context manager::

        with RecordingWriter("rec.h5", metadata) as w:
            w.write(samples_block)

    On an exception inside the block nothing is left behind.
    """

    def __init__(self, path: str | os.PathLike[str], metadata: dict[str, Any] | None = None):
        self.path = Path(path)
        self.kind = file_kind(self.path)
        self.metadata = {"format": FORMAT_NAME, "version": FORMAT_VERSION, **(metadata or {})}
        self.rows = 0
        self._last_t = -math.inf

    def __enter__(self) -> RecordingWriter:
        return super().__enter__()  # type: ignore[no-any-return]

    def _open(self, tmp: Path) -> Any:
        if self.kind == "csv":
            fh = open(tmp, "w", encoding="utf-8", newline="\n")
            fh.write(csv_head(self.metadata, RECORDING_COLUMNS))
            return fh
        import h5py

        f = h5py.File(tmp, "w")
        create_h5_columns(f, RECORDING_LAYOUT, H5_CHUNK_ROWS)
        return f

    def write(self, samples: BeamSamples) -> None:
        """Append rows (they must continue in time order)."""
        n = len(samples)
        if n == 0:
            return
        if samples.t_s[0] < self._last_t or np.any(np.diff(samples.t_s) < 0):
            raise ValueError("samples must be written in non-decreasing time order")
        self._last_t = float(samples.t_s[-1])
        if self.kind == "csv":
            table = np.empty(n, dtype=[("t", "f8"), ("b", "i8"), ("v", "f8"), ("ok", "i1")])
            table["t"] = samples.t_s
            table["b"] = samples.beam
            table["v"] = samples.velocity_mm_s
            table["ok"] = samples.valid
            np.savetxt(self._fh, table, fmt=[c.fmt for c in RECORDING_LAYOUT], delimiter=",")
        else:
            valid = samples.valid.astype(np.uint8)
            columns: list[NDArray[Any]] = [samples.t_s, samples.beam, samples.velocity_mm_s, valid]
            # each dataset is opened only while it is written: holding all four open changes
            # where HDF5 puts its metadata in the file (not the data), and recordings are kept
            # byte for byte as they have always been written
            datasets = (self._fh[c.name] for c in RECORDING_LAYOUT)
            append_h5(datasets, columns, self.rows)
        self.rows += n


def write_recording(
    path: str | os.PathLike[str], samples: BeamSamples, metadata: dict[str, Any] | None = None
) -> None:
    """Write a whole recording atomically (format by extension; see the module docstring)."""
    with RecordingWriter(path, metadata) as w:
        w.write(samples)
