"""Tables on disk: what recordings, twist tables and the live recorder share.

A table is a ``.csv`` or an ``.h5``/``.hdf5`` file (:func:`file_kind`):

- **CSV**: UTF-8 text, with or without a byte-order mark (a spreadsheet's "CSV UTF-8"), lines
  ending in LF or CRLF: ``# key: value`` metadata lines (the value in JSON; a value that does
  not parse as JSON is kept as text; other ``#`` lines are comments), a header line naming the
  columns, then one line per row; an empty field is NaN. A byte that is not UTF-8 is refused
  with its line and column (:func:`open_csv`).
- **HDF5**: one 1-D dataset of numbers per column at the root, all of the same length
  (:func:`h5_columns`); metadata are attributes of the root group (numbers and strings as
  themselves, lists and mappings as JSON text).

The columns of each table (:data:`RECORDING_COLUMNS`, :func:`twist_columns`,
:data:`POSE_CSV_COLUMNS`) are named here once; :func:`layout` gives their stored form (HDF5
dtype and CSV number format). Two writers exist for each table, with the same columns:

- the batch writers (:class:`AtomicTableWriter` and its subclasses in
  :mod:`ldvtool.io.recording` and :mod:`ldvtool.io.results`): floats with 17 significant digits
  (:data:`EXACT_FLOAT`), 1-sigma columns with 6 (:data:`SIGMA_FLOAT`), 32-bit integers in HDF5;
- the append-only recorder of ``ldvtool measure`` (:mod:`ldvtool.io.recorder`, the ``LIVE_``
  layouts): floats as the shortest text that reads back to the same number
  (:data:`SHORTEST_FLOAT`), 64-bit integers in HDF5.

Both read back exactly, and the readers take either.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Container, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ldvtool.core.model import DOF_COLUMNS
from ldvtool.core.samples import TwistSeries
from ldvtool.errors import InputFileError, RecordingError
from ldvtool.io.atomic import atomic_path, cannot_write
from ldvtool.io.files import not_utf8, one_line

CSV_SUFFIXES = (".csv",)
H5_SUFFIXES = (".h5", ".hdf5")

# -- columns ---------------------------------------------------------------------------------
#: A recording (design contract): sample time s, beam id, velocity mm/s, valid 0/1.
RECORDING_COLUMNS: tuple[str, ...] = ("t_s", "beam", "velocity_mm_s", "valid")
#: The columns a recording must have (``valid`` defaults to 1).
RECORDING_REQUIRED: tuple[str, ...] = RECORDING_COLUMNS[:3]
#: The seven columns every twist table has (design contract): time, then the twist
#: (rad/s, mm/s) at the calibration's origin.
TWIST_REQUIRED: tuple[str, ...] = ("t_s", *DOF_COLUMNS)
#: The flags ``replay`` and ``measure`` add: ``ok`` (0: not estimated, empty twist fields) and
#: ``beams_used`` (-1 when unknown).
TWIST_FLAGS: tuple[str, ...] = ("ok", "beams_used")
#: Optional 1-sigma columns, one per DOF (rad/s, mm/s).
TWIST_SIGMAS: tuple[str, ...] = tuple(f"sigma_{c}" for c in DOF_COLUMNS)
#: With a calibration error model (``replay --covariance``): the 1-sigma of the calibration's
#: part, then of both parts together (:data:`TWIST_SIGMAS` is then the noise's part).
TWIST_CAL_SIGMAS: tuple[str, ...] = tuple(f"sigma_cal_{c}" for c in DOF_COLUMNS)
TWIST_TOTAL_SIGMAS: tuple[str, ...] = tuple(f"sigma_total_{c}" for c in DOF_COLUMNS)
#: A pose table in CSV (mm; ``.tum`` has its own fixed layout).
POSE_CSV_COLUMNS: tuple[str, ...] = ("t_s", "x_mm", "y_mm", "z_mm", "qx", "qy", "qz", "qw")


def twist_columns(
    *, flags: bool, sigmas: bool = False, calibration: bool = False
) -> tuple[str, ...]:
    """The columns of a twist table, in file order: :data:`TWIST_REQUIRED`, then
    :data:`TWIST_FLAGS` (``flags``), then :data:`TWIST_SIGMAS` (``sigmas``), then
    :data:`TWIST_CAL_SIGMAS` and :data:`TWIST_TOTAL_SIGMAS` (``sigmas`` and ``calibration``)."""
    cal = TWIST_CAL_SIGMAS + TWIST_TOTAL_SIGMAS if sigmas and calibration else ()
    return TWIST_REQUIRED + (TWIST_FLAGS if flags else ()) + (TWIST_SIGMAS if sigmas else ()) + cal


# -- number formats and layouts --------------------------------------------------------------
#: 17 significant digits: every float64 reads back to the same number.
EXACT_FLOAT = "%.17g"
#: The shortest text that reads back to the same float64 (at most 17 significant digits).
SHORTEST_FLOAT = "%r"
#: 1-sigma columns of the batch writers: 6 significant digits.
SIGMA_FLOAT = "%.6g"
#: Integers and 0/1 flags.
INTEGER = "%d"


@dataclass(frozen=True)
class Column:
    """One stored column: its name, numpy (HDF5) dtype and CSV format (``%`` style)."""

    name: str
    dtype: str
    fmt: str


def layout(names: Sequence[str], *, live: bool = False) -> tuple[Column, ...]:
    """The stored form of the columns ``names``: 0/1 flags (``valid``, ``ok``) as ``u1``, ids
    and counts (``beam``, ``beams_used``) as integers, the calibration's 1-sigma columns
    (:data:`TWIST_CAL_SIGMAS`, :data:`TWIST_TOTAL_SIGMAS`) as ``f4``, everything else as ``f8``.

    ``live`` selects the recorder's form (:data:`SHORTEST_FLOAT`, 64-bit integers) instead of
    the batch writers' (:data:`EXACT_FLOAT`, :data:`SIGMA_FLOAT` for 1-sigma columns, 32-bit
    integers); see the module docstring.
    """
    columns = []
    for name in names:
        if name in ("valid", "ok"):
            columns.append(Column(name, "u1", INTEGER))
        elif name in ("beam", "beams_used"):
            columns.append(Column(name, "i8" if live else "i4", INTEGER))
        elif live:
            columns.append(Column(name, "f8", SHORTEST_FLOAT))
        else:
            sigma = name.startswith("sigma_")
            # the calibration's parts are 32-bit: 7 digits, more than the 6 the CSV writes
            single = name in TWIST_CAL_SIGMAS or name in TWIST_TOTAL_SIGMAS
            dtype = "f4" if single else "f8"
            columns.append(Column(name, dtype, SIGMA_FLOAT if sigma else EXACT_FLOAT))
    return tuple(columns)


#: A recording as the batch writer stores it.
RECORDING_LAYOUT = layout(RECORDING_COLUMNS)
#: A recording as ``measure --record`` appends it.
LIVE_RECORDING_LAYOUT = layout(RECORDING_COLUMNS, live=True)
#: A twist table with its flags as ``measure -o`` appends it (the columns ``replay`` writes).
LIVE_TWIST_LAYOUT = layout(twist_columns(flags=True), live=True)
#: The same with the 1-sigma of each DOF (``--covariance``).
LIVE_TWIST_SIGMA_LAYOUT = layout(twist_columns(flags=True, sigmas=True), live=True)


def file_kind(path: str | os.PathLike[str]) -> str:
    """``csv`` or ``h5`` from the extension; :class:`InputFileError` otherwise."""
    suffix = Path(path).suffix.lower()
    if suffix in CSV_SUFFIXES:
        return "csv"
    if suffix in H5_SUFFIXES:
        return "h5"
    raise InputFileError(path, f"unknown file type {suffix!r}: use .csv, .h5 or .hdf5")


# -- twist columns of a series ---------------------------------------------------------------
def twist_sigmas(series: TwistSeries) -> NDArray[np.float64]:
    """(K, 6) 1-sigma of each DOF from the series' covariance (NaN without one)."""
    if series.covariance is None:
        return np.full((len(series), 6), np.nan)
    d = np.diagonal(series.covariance, axis1=1, axis2=2)
    with np.errstate(invalid="ignore"):
        return np.sqrt(d)


def twist_table_columns(
    series: TwistSeries,
    *,
    flags: bool,
    sigmas: bool = False,
    calibration: Any = None,
) -> list[NDArray[Any]]:
    """The columns of :func:`twist_columns` for ``series``, one (K,) array each: the twist is
    NaN where ``ok`` is False, ``beams_used`` (the series' ``n_used``) -1
    when unknown; with ``sigmas`` and ``calibration`` (the calibration's error model,
    :class:`~ldvtool.core.calibration_error.ErrorModel`), the calibration's 1-sigma of each
    row's twist and the total's after the noise's."""
    twist = series.twist
    if not np.all(series.ok):
        twist = np.where(series.ok[:, None], twist, np.nan)
    # the columns of the twist, contiguous (no copy when the twist is column-major)
    columns: list[NDArray[Any]] = [series.t_s, *np.ascontiguousarray(twist.T)]
    if flags:
        used = series.n_used
        columns.append(series.ok.astype(np.uint8))
        columns.append(np.full(len(series), -1, np.int64) if used is None else np.asarray(used))
    if sigmas:
        noise = twist_sigmas(series)
        columns += list(noise.T)
        if calibration is not None:
            from ldvtool.core.calibration_error import calibration_sigma_columns

            cal, total = calibration_sigma_columns(calibration, series.twist, series.ok, noise)
            columns += [*cal, *total]
    return columns


# -- CSV -------------------------------------------------------------------------------------
def _plain(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"cannot store {type(value).__name__} in metadata")


def metadata_lines(metadata: Mapping[str, Any]) -> str:
    """The ``# key: json`` lines of a metadata mapping (with a trailing newline)."""
    return "".join(
        f"# {k}: {json.dumps(v, sort_keys=True, allow_nan=False, default=_plain)}\n"
        for k, v in metadata.items()
    )


def csv_head(metadata: Mapping[str, Any], names: Iterable[str]) -> str:
    """The start of a CSV table: its metadata lines and the header line naming ``names``."""
    return metadata_lines(metadata) + ",".join(names) + "\n"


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


def _store_metadata(line: str, metadata: dict[str, Any], overwrite: bool) -> None:
    """Put a ``# key: value`` line into ``metadata`` (other comment lines are skipped)."""
    item = parse_metadata_line(line)
    if item is None:
        return
    if overwrite:
        metadata[item[0]] = item[1]
    else:
        metadata.setdefault(item[0], item[1])


def open_csv(path: Path) -> Any:
    """``path`` opened as CSV text: UTF-8 with or without a byte-order mark, any line ends.

    Bytes that are not UTF-8 are kept (as the code points U+DC80..U+DCFF) for
    :func:`read_csv_header` and :func:`split_data_lines` to refuse with their place; decoding
    strictly would fail somewhere in a block of text, without telling the line.
    """
    try:
        return open(path, encoding="utf-8-sig", errors="surrogateescape", newline="")
    except OSError as exc:
        raise InputFileError(path, f"cannot read: {exc.strerror or exc}") from exc


#: The code points that stand for bytes that were not UTF-8 (see :func:`open_csv`).
_NOT_UTF8 = re.compile("[\udc80-\udcff]")


def check_text(path: Path, lines: Sequence[str], first_line: int) -> None:
    """Raise :class:`RecordingError` ``line L: not UTF-8 text (byte 0xff at column C)`` for
    the first byte of ``lines`` (read by :func:`open_csv`; the first is line ``first_line``)
    that was not UTF-8."""
    if "".join(lines).isascii():  # all plain ASCII: nothing to look for (the usual case)
        return
    for k, line in enumerate(lines, start=first_line):
        found = _NOT_UTF8.search(line)
        if found is not None:
            column = found.start() + 1
            start = line.encode("utf-8", "surrogateescape")[:2]
            byte = ord(found.group()) - 0xDC00
            raise RecordingError(path, not_utf8(k, column, byte, start))


def read_csv_header(
    path: Path, lines: Iterable[str], metadata: dict[str, Any]
) -> tuple[str | None, int]:
    """Read ``lines`` (of :func:`open_csv`) up to the header line, putting the metadata lines
    before it into ``metadata``; return the header's text and its line number (from 1), or
    None and the number of lines read when there is no header. A byte that is not UTF-8 is
    refused (:func:`check_text`)."""
    line_no = 0
    for line in lines:
        line_no += 1
        check_text(path, [line], line_no)
        text = line.strip()
        if text and text[0] != "#":
            return text, line_no
        if text:
            _store_metadata(text, metadata, overwrite=True)
    return None, line_no


def split_data_lines(
    path: Path,
    lines: Sequence[str],
    first_line: int,
    metadata: dict[str, Any],
    *,
    overwrite: bool,
) -> tuple[list[str], list[int]]:
    """The data lines among ``lines`` (of :func:`open_csv`, stripped) and their line numbers
    (the first line is number ``first_line``); blank lines are skipped, metadata lines go into
    ``metadata`` (replacing an earlier value with ``overwrite``, else keeping it). A byte that
    is not UTF-8 is refused (:func:`check_text`)."""
    check_text(path, lines, first_line)
    data: list[str] = []
    numbers: list[int] = []
    for k, line in enumerate(lines, start=first_line):
        text = line.strip()
        if text and text[0] != "#":
            data.append(text)
            numbers.append(k)
        elif text:
            _store_metadata(text, metadata, overwrite)
    return data, numbers


def require_columns(
    path: Path, required: Sequence[str], present: Container[str], problem: str, hint: str = ""
) -> None:
    """Raise :class:`RecordingError` ``{problem} {missing columns}{hint}`` when some of
    ``required`` are not in ``present``."""
    missing = [c for c in required if c not in present]
    if missing:
        raise RecordingError(path, f"{problem} {', '.join(missing)}{hint}")


def backwards_in_time(t_s: float, before_s: float) -> str:
    """``t_s goes backwards (0.1 s after 5.185 s)``: both times with the fewest significant
    digits (6 to 17) that tell them apart."""
    for digits in range(6, 18):
        a, b = f"{t_s:.{digits}g}", f"{before_s:.{digits}g}"
        if a != b:
            break
    return f"t_s goes backwards ({a} s after {b} s)"


# -- HDF5 ------------------------------------------------------------------------------------
def h5_attr_value(value: Any) -> Any:
    """A metadata value as an HDF5 attribute: scalars as is, the rest as JSON text."""
    if isinstance(value, (bool, np.bool_)):
        return int(value)
    if isinstance(value, (int, float, str, np.integer, np.floating)):
        return value
    return json.dumps(value, sort_keys=True, default=_plain)


def write_h5_attrs(f: Any, metadata: Mapping[str, Any]) -> None:
    """Store ``metadata`` as the attributes of the open HDF5 file ``f``."""
    for key, value in metadata.items():
        f.attrs[key] = h5_attr_value(value)


def h5_read_attrs(path: Path, attrs: Any) -> dict[str, Any]:
    """HDF5 attributes back to metadata (JSON text decoded, numpy scalars made plain);
    :class:`RecordingError` when they cannot be read."""
    try:
        items = [(key, attrs[key]) for key in attrs]
    except H5_ERRORS as exc:
        raise RecordingError(path, f"cannot read the attributes ({one_line(exc)})") from None
    out: dict[str, Any] = {}
    for key, value in items:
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


#: What h5py raises on a damaged file (HDF5's own errors come as OSError, RuntimeError,
#: KeyError or ValueError, depending on where the library notices).
H5_ERRORS = (OSError, RuntimeError, KeyError, ValueError, TypeError)


def open_h5(path: Path) -> Any:
    """``h5py.File(path, "r")``; :class:`RecordingError` when it is not a readable HDF5 file."""
    import h5py

    try:
        return h5py.File(path, "r")
    except H5_ERRORS as exc:
        raise RecordingError(path, f"not a readable HDF5 file ({one_line(exc)})") from None


def h5_columns(
    path: Path, f: Any, required: Sequence[str], optional: Sequence[str] = (), hint: str = ""
) -> dict[str, Any]:
    """The column datasets of the open HDF5 file ``f``: every name of ``required`` and those of
    ``optional`` that are present, checked to be 1-D datasets of numbers (integers, floats or
    booleans) of one length; :class:`RecordingError` naming the dataset otherwise (``hint``
    follows the list of missing ones)."""
    import h5py

    try:
        require_columns(path, required, f, "missing dataset(s)", hint)
        found = {name: f[name] for name in (*required, *(c for c in optional if c in f))}
        for name, ds in found.items():
            if not isinstance(ds, h5py.Dataset):
                raise RecordingError(path, f"{name}: expected a dataset, found a group")
            shape = ds.shape
            if shape is None or len(shape) != 1:
                got = "no data" if shape is None else f"shape {shape}"
                raise RecordingError(path, f"{name}: expected a 1-D dataset, found {got}")
            if ds.dtype.kind not in "iufb":
                kind = "strings" if ds.dtype.kind in "SUO" else f"type {ds.dtype}"
                raise RecordingError(path, f"{name}: expected numbers, found {kind}")
    except H5_ERRORS as exc:
        raise RecordingError(path, f"cannot read the datasets ({one_line(exc)})") from None
    return found


#: Attribute of a table's first dataset in which the crash-safe writer (``measure``) states how
#: many rows are complete on disk: a process killed inside a flush may leave the datasets of
#: different lengths, and the rows past this count may not have reached the file.
H5_ROWS_COMPLETE = "rows_complete"


def h5_rows(path: Path, datasets: Mapping[str, Any]) -> int:
    """The number of rows of the checked column datasets (:func:`h5_columns`): their common
    length, or, in a file the crash-safe writer stated it for (:data:`H5_ROWS_COMPLETE`), the
    rows it completed; :class:`RecordingError` for datasets of different lengths otherwise."""
    lengths = {name: int(ds.shape[0]) for name, ds in datasets.items()}
    first = next(iter(datasets.values()))
    try:
        stated = first.attrs.get(H5_ROWS_COMPLETE)
    except H5_ERRORS:
        stated = None
    if stated is not None and np.ndim(stated) == 0 and np.asarray(stated).dtype.kind in "iu":
        return max(0, min(int(stated), *lengths.values()))
    if len(set(lengths.values())) > 1:
        raise RecordingError(
            path,
            "datasets differ in length: " + ", ".join(f"{k} {n}" for k, n in lengths.items()),
        )
    return next(iter(lengths.values()))


def h5_read(path: Path, name: str, ds: Any, lo: int = 0, hi: int | None = None) -> NDArray[Any]:
    """Rows ``lo:hi`` of the dataset ``ds`` (named ``name``); :class:`RecordingError` when the
    file is damaged there."""
    try:
        return np.asarray(ds[lo:hi])
    except H5_ERRORS as exc:
        raise RecordingError(path, f"{name}: cannot read the data ({one_line(exc)})") from None


def create_h5_columns(f: Any, columns: Sequence[Column], chunk_rows: int) -> list[Any]:
    """One empty, resizable, chunked 1-D dataset per column in the open HDF5 file ``f``."""
    return [
        f.create_dataset(c.name, shape=(0,), maxshape=(None,), dtype=c.dtype, chunks=(chunk_rows,))
        for c in columns
    ]


def append_h5(datasets: Iterable[Any], columns: Sequence[NDArray[Any]], rows: int) -> None:
    """Append ``columns`` (equal lengths) to ``datasets``, which hold ``rows`` rows (taken
    from ``datasets`` one at a time)."""
    for ds, col in zip(datasets, columns, strict=True):
        ds.resize((rows + len(col),))
        ds[rows:] = col


# -- batch writers ---------------------------------------------------------------------------
class AtomicTableWriter:
    """What the batch table writers share: a ``.csv`` or ``.h5`` file built at a temporary path
    and moved into place only when the ``with`` block ends without an exception (then the HDF5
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

    def __exit__(self, *exc_info: Any) -> None:
        try:
            if exc_info[0] is None:
                self._finish()
                if self.kind == "h5":
                    write_h5_attrs(self._fh, self.metadata)
            if self._fh is not None:
                self._close()
        except BaseException as err:
            self._ctx.__exit__(type(err), err, err.__traceback__)
            raise
        try:
            self._ctx.__exit__(*exc_info)
        except OSError as err:
            raise cannot_write(self.path, err) from err
