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
unknown extra columns are ignored.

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
import json
import math
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ldvtool.core.samples import BeamSamples
from ldvtool.errors import InputFileError, RecordingError
from ldvtool.io.atomic import atomic_path

FORMAT_NAME = "ldvtool-recording"
FORMAT_VERSION = 1
COLUMNS = ("t_s", "beam", "velocity_mm_s", "valid")
REQUIRED = ("t_s", "beam", "velocity_mm_s")
CSV_SUFFIXES = (".csv",)
H5_SUFFIXES = (".h5", ".hdf5")
#: Rows per chunk when reading.
DEFAULT_CHUNK_ROWS = 1 << 18


def file_kind(path: str | os.PathLike[str]) -> str:
    """``csv`` or ``h5`` from the extension; :class:`InputFileError` otherwise."""
    suffix = Path(path).suffix.lower()
    if suffix in CSV_SUFFIXES:
        return "csv"
    if suffix in H5_SUFFIXES:
        return "h5"
    raise InputFileError(path, f"unknown file type {suffix!r}: use .csv, .h5 or .hdf5")


# -- metadata --------------------------------------------------------------------------------
def parse_metadata_line(line: str) -> tuple[str, Any] | None:
    """``# key: value`` -> (key, JSON value or text); None for other comment lines."""
    body = line.lstrip("#").strip()
    key, sep, value = body.partition(":")
    key = key.strip()
    if not sep or not key or " " in key:
        return None
    value = value.strip()
    try:
        return key, json.loads(value)
    except ValueError:
        return key, value


def backwards_in_time(t_s: float, before_s: float) -> str:
    """``t_s goes backwards (0.1 s after 5.185 s)``: both times with the fewest significant
    digits (6 to 17) that tell them apart."""
    for digits in range(6, 18):
        a, b = f"{t_s:.{digits}g}", f"{before_s:.{digits}g}"
        if a != b:
            break
    return f"t_s goes backwards ({a} s after {b} s)"


def metadata_lines(metadata: dict[str, Any]) -> str:
    """The ``# key: json`` lines of a metadata mapping (with a trailing newline)."""
    return "".join(
        f"# {k}: {json.dumps(v, sort_keys=True, allow_nan=False, default=_plain)}\n"
        for k, v in metadata.items()
    )


def _plain(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"cannot store {type(value).__name__} in metadata")


def h5_attr_value(value: Any) -> Any:
    """A metadata value as an HDF5 attribute: scalars as is, the rest as JSON text."""
    if isinstance(value, (bool, np.bool_)):
        return int(value)
    if isinstance(value, (int, float, str, np.integer, np.floating)):
        return value
    return json.dumps(value, sort_keys=True, default=_plain)


def h5_read_attrs(attrs: Any) -> dict[str, Any]:
    """HDF5 attributes back to metadata (JSON text decoded, numpy scalars made plain)."""
    out: dict[str, Any] = {}
    for key, value in attrs.items():
        if isinstance(value, bytes):
            value = value.decode("utf-8", "replace")
        if isinstance(value, np.generic):
            value = value.item()
        if isinstance(value, np.ndarray):
            value = value.tolist()
        if isinstance(value, str) and value[:1] in "[{":
            try:
                value = json.loads(value)
            except ValueError:
                pass
        out[str(key)] = value
    return out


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
        """Validate one chunk; integer or boolean columns skip the float checks."""
        if beam_f.dtype.kind in "iu" and (valid_f is None or valid_f.dtype.kind in "iub"):
            return self._check_fast(t, beam_f, v, valid_f, lines)
        return self._check_float(t, beam_f, v, valid_f, lines)

    def _check_fast(
        self,
        t: NDArray[np.float64],
        beam: NDArray[Any],
        v: NDArray[np.float64],
        valid_i: NDArray[Any] | None,
        lines: NDArray[np.int64] | None,
    ) -> BeamSamples:
        if valid_i is not None and valid_i.dtype.kind != "b" and np.any(valid_i > 1):
            return self._check_float(t, beam.astype(np.float64), v, valid_i.astype(float), lines)
        if valid_i is not None and valid_i.dtype.kind == "i" and np.any(valid_i < 0):
            return self._check_float(t, beam.astype(np.float64), v, valid_i.astype(float), lines)
        if not (np.isfinite(t).all() and np.isfinite(v).all()):
            return self._check_float(t, beam.astype(np.float64), v, None, lines)
        valid = np.ones(len(t), bool) if valid_i is None else valid_i.astype(bool)
        return self._check_order_ids(t, beam.astype(np.int64), v, valid, lines)

    def _check_float(
        self,
        t: NDArray[np.float64],
        beam_f: NDArray[Any],
        v: NDArray[np.float64],
        valid_f: NDArray[Any] | None,
        lines: NDArray[np.int64] | None,
    ) -> BeamSamples:
        for name, col in (("t_s", t), ("beam", beam_f), ("velocity_mm_s", v)):
            bad = ~np.isfinite(col)
            if np.any(bad):
                k = int(np.argmax(bad))
                raise self.fail(k, lines, f"{name} is {col[k]}, not a finite number")
        frac = beam_f != np.round(beam_f)
        if np.any(frac):
            k = int(np.argmax(frac))
            raise self.fail(k, lines, f"beam id {beam_f[k]:g} is not an integer")
        beam = beam_f.astype(np.int64)
        if valid_f is None:
            valid = np.ones(len(t), dtype=bool)
        else:
            badv = ~np.isin(valid_f, (0.0, 1.0))
            if np.any(badv):
                k = int(np.argmax(badv))
                raise self.fail(k, lines, f"valid is {valid_f[k]:g}; expected 0 or 1")
            valid = valid_f.astype(bool)
        return self._check_order_ids(t, beam, v, valid, lines)

    def _check_order_ids(
        self,
        t: NDArray[np.float64],
        beam: NDArray[np.int64],
        v: NDArray[np.float64],
        valid: NDArray[np.bool_],
        lines: NDArray[np.int64] | None,
    ) -> BeamSamples:
        if len(t):
            back = np.empty(len(t), dtype=bool)
            back[0] = t[0] < self.last_t
            np.less(t[1:], t[:-1], out=back[1:])
            if back.any():
                prev = np.concatenate([[self.last_t], t[:-1]])
                k = int(np.argmax(back))
                raise self.fail(
                    k,
                    lines,
                    f"{backwards_in_time(float(t[k]), float(prev[k]))}; rows must be in time order",
                )
            self.last_t = float(t[-1])
        lo_id, hi_id = (int(beam.min()), int(beam.max())) if len(beam) else (0, 0)
        if (
            self.known is not None
            and len(beam)
            and not (self._consecutive and lo_id >= self.known[0] and hi_id <= self.known[-1])
        ):
            pos = np.minimum(np.searchsorted(self.known, beam), len(self.known) - 1)
            unknown = self.known[pos] != beam
            if np.any(unknown):
                k = int(np.argmax(unknown))
                raise self.fail(
                    k,
                    lines,
                    f"beam {beam[k]} is not in the calibration "
                    f"(its beams are {', '.join(map(str, self.known.tolist()))})",
                )
        self.rows += len(t)
        return BeamSamples(t, beam, v, valid)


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
class RecordingReader:
    """A recording opened for chunked reading.

    Parameters
    ----------
    path:
        ``.csv`` or ``.h5``/``.hdf5`` file.
    known_ids:
        The calibration's beam ids; rows naming other beams are refused (None: no check).
    chunk_rows:
        Rows per chunk from :meth:`chunks`.

    Attributes
    ----------
    metadata:
        The file's metadata (read on opening).
    n_rows:
        The number of rows when known without reading the data (HDF5), else None.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        known_ids: Sequence[int] | None = None,
        chunk_rows: int = DEFAULT_CHUNK_ROWS,
    ) -> None:
        self.path = Path(path)
        self.kind = file_kind(self.path)
        self.known_ids = None if known_ids is None else [int(x) for x in known_ids]
        self.chunk_rows = max(1, int(chunk_rows))
        self.metadata: dict[str, Any] = {}
        self.n_rows: int | None = None
        if not self.path.is_file():
            raise InputFileError(self.path, "no such file")
        if self.kind == "csv":
            self._open_csv()
        else:
            self._open_h5()
        check_beam_ids(self.path, self.metadata, self.known_ids)

    # CSV
    def _open_csv(self) -> None:
        try:
            fh = open(self.path, encoding="utf-8", newline="")
        except OSError as exc:
            raise InputFileError(self.path, f"cannot read: {exc.strerror or exc}") from exc
        with fh:
            line_no = 0
            header = None
            for line in fh:
                line_no += 1
                text = line.strip()
                if not text:
                    continue
                if text.startswith("#"):
                    item = parse_metadata_line(text)
                    if item is not None:
                        self.metadata[item[0]] = item[1]
                    continue
                header = text
                break
        if header is None:
            raise RecordingError(
                self.path,
                "empty file: expected a header line 't_s,beam,velocity_mm_s[,valid]' and rows",
            )
        names = [c.strip() for c in header.split(",")]
        missing = [c for c in REQUIRED if c not in names]
        if missing:
            raise RecordingError(
                self.path,
                f"line {line_no}: header {header!r} lacks column(s) {', '.join(missing)} "
                "(expected t_s,beam,velocity_mm_s[,valid])",
            )
        self._csv_header_line = line_no
        self._csv_names = names
        self._csv_cols = [names.index(c) for c in COLUMNS if c in names]
        self._csv_has_valid = "valid" in names

    def _csv_chunks(self) -> Iterator[BeamSamples]:
        checker = _Checker(self.path, self.known_ids)
        ncols = len(self._csv_names)
        with open(self.path, encoding="utf-8", newline="") as fh:
            line_no = self._csv_header_line
            for _ in range(line_no):
                fh.readline()
            while True:
                raw = list(itertools.islice(fh, self.chunk_rows))
                if not raw:
                    break
                data: list[str] = []
                lines: list[int] = []
                for k, line in enumerate(raw, start=line_no + 1):
                    s = line.strip()
                    if not s:
                        continue
                    if s.startswith("#"):
                        item = parse_metadata_line(s)
                        if item is not None:
                            self.metadata.setdefault(item[0], item[1])
                        continue
                    data.append(s)
                    lines.append(k)
                line_no += len(raw)
                if not data:
                    continue
                line_arr = np.asarray(lines, dtype=np.int64)
                try:
                    arr = np.loadtxt(
                        io.StringIO("\n".join(data)),
                        delimiter=",",
                        dtype=np.float64,
                        usecols=self._csv_cols,
                        ndmin=2,
                        comments=None,
                    )
                    if arr.shape[0] != len(data):
                        raise ValueError("row count")
                    if data[0].count(",") + 1 != ncols:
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
    def _open_h5(self) -> None:
        import h5py

        try:
            f = h5py.File(self.path, "r")
        except OSError as exc:
            raise RecordingError(self.path, f"not a readable HDF5 file ({exc})") from exc
        with f:
            self.metadata = h5_read_attrs(f.attrs)
            missing = [c for c in REQUIRED if c not in f]
            if missing:
                raise RecordingError(
                    self.path,
                    f"missing dataset(s) {', '.join(missing)} "
                    "(expected t_s, beam, velocity_mm_s[, valid])",
                )
            lengths = {}
            for c in COLUMNS:
                if c in f:
                    ds = f[c]
                    if not isinstance(ds, h5py.Dataset) or ds.ndim != 1:
                        raise RecordingError(self.path, f"{c}: expected a 1-D dataset")
                    lengths[c] = ds.shape[0]
            if len(set(lengths.values())) != 1:
                raise RecordingError(
                    self.path,
                    "datasets differ in length: "
                    + ", ".join(f"{k} {n}" for k, n in lengths.items()),
                )
            self.n_rows = int(lengths["t_s"])
            if self.n_rows == 0:
                raise RecordingError(self.path, "empty recording: no samples")
            self._h5_has_valid = "valid" in f

    def _h5_chunks(self) -> Iterator[BeamSamples]:
        import h5py

        checker = _Checker(self.path, self.known_ids)
        assert self.n_rows is not None
        with h5py.File(self.path, "r") as f:
            ds_t, ds_b, ds_v = f["t_s"], f["beam"], f["velocity_mm_s"]
            ds_ok = f["valid"] if self._h5_has_valid else None
            for lo in range(0, self.n_rows, self.chunk_rows):
                hi = min(self.n_rows, lo + self.chunk_rows)
                t = np.asarray(ds_t[lo:hi], dtype=np.float64)
                b = ds_b[lo:hi]
                v = np.asarray(ds_v[lo:hi], dtype=np.float64)
                ok = None if ds_ok is None else ds_ok[lo:hi]
                yield checker.check(t, b, v, ok)

    def chunks(self) -> Iterator[BeamSamples]:
        """Consecutive validated chunks of up to ``chunk_rows`` rows."""
        if self.kind == "csv":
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
class AtomicTableWriter:
    """What the table writers share: a ``.csv`` or ``.h5`` file built at a temporary path and
    moved into place only when the ``with`` block ends without an exception (then the HDF5
    file's metadata go into its attributes); on an exception nothing is left behind, and a
    failed write is an :class:`InputFileError` naming the file.

    Subclasses set ``path``, ``kind`` (``"csv"`` or ``"h5"``) and ``metadata``, and implement
    :meth:`_open` (the handle of the temporary file, ready for rows); :meth:`_finish` runs
    before closing on success, :meth:`_close` closes.
    """

    path: Path
    kind: str
    metadata: dict[str, Any]
    _fh: Any = None
    _ctx: Any = None

    def _open(self, tmp: Path) -> Any:
        raise NotImplementedError

    def _finish(self) -> None:
        """Complete the file before it is closed (only when the block succeeded)."""

    def _close(self) -> None:
        self._fh.close()

    def __enter__(self) -> Any:
        self._fh = None
        self._ctx = atomic_path(self.path)
        tmp = self._ctx.__enter__()
        try:
            self._fh = self._open(tmp)
        except BaseException as err:
            if self._fh is not None:
                self._fh.close()
            self._ctx.__exit__(type(err), err, err.__traceback__)
            raise
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            if exc_type is None:
                self._finish()
                if self.kind == "h5":
                    for k, v in self.metadata.items():
                        self._fh.attrs[k] = h5_attr_value(v)
            if self._fh is not None:
                self._close()
        except BaseException as err:
            self._ctx.__exit__(type(err), err, err.__traceback__)
            raise
        try:
            self._ctx.__exit__(exc_type, exc, tb)
        except OSError as err:
            raise InputFileError(self.path, f"cannot write: {err.strerror or err}") from err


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
            fh.write(metadata_lines(self.metadata))
            fh.write(",".join(COLUMNS) + "\n")
            return fh
        import h5py

        f = h5py.File(tmp, "w")
        columns = (("t_s", "f8"), ("beam", "i4"), ("velocity_mm_s", "f8"), ("valid", "u1"))
        for name, dtype in columns:
            f.create_dataset(name, shape=(0,), maxshape=(None,), dtype=dtype, chunks=(1 << 16,))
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
            np.savetxt(self._fh, table, fmt=["%.17g", "%d", "%.17g", "%d"], delimiter=",")
        else:
            for name, col in (
                ("t_s", samples.t_s),
                ("beam", samples.beam),
                ("velocity_mm_s", samples.velocity_mm_s),
                ("valid", samples.valid.astype(np.uint8)),
            ):
                ds = self._fh[name]
                ds.resize((self.rows + n,))
                ds[self.rows :] = col
        self.rows += n


def write_recording(
    path: str | os.PathLike[str], samples: BeamSamples, metadata: dict[str, Any] | None = None
) -> None:
    """Write a whole recording atomically (format by extension; see the module docstring)."""
    with RecordingWriter(path, metadata) as w:
        w.write(samples)
