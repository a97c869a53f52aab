"""Result files: twist tables (estimates and ground truth) and integrated poses.

Twist table (``.csv``)::

    # format: "ldvtool-twist"
    # origin_mm: [8.3, 3.9, 1540.4]
    # latency_slots: 5
    t_s,wx_rad_s,wy_rad_s,wz_rad_s,vx_mm_s,vy_mm_s,vz_mm_s,ok,beams_used
    0.0042,0.0123,...,1,6

The first seven columns are required (the design contract's twist columns, expressed at the
calibration's ``origin``); ``ok`` (0/1; rows with ``ok = 0`` have empty twist fields, read back
as NaN) and ``beams_used`` are extra columns the replay writes. Ground truth written by
``ldvtool simulate recording`` uses the same layout without the extras. ``.h5`` holds the same
columns as 1-D root datasets, metadata as root attributes (as for recordings).

Pose (``.tum``): ``t tx ty tz qx qy qz qw`` separated by spaces, translation in **metres**,
quaternion of the rotation (x, y, z, w), ``#`` comment lines first. Pose (``.csv``):
``t_s,x_mm,y_mm,z_mm,qx,qy,qz,qw`` in mm. Rows where no pose exists are left out.
"""

from __future__ import annotations

import io
import math
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ldvtool.core.samples import TwistSeries
from ldvtool.core.se3 import rotation_to_quaternion
from ldvtool.errors import InputFileError, RecordingError
from ldvtool.io import tables
from ldvtool.io.atomic import atomic_path, cannot_write

TWIST_FORMAT = "ldvtool-twist"
#: Rows per HDF5 chunk of the twist datasets (512 kB of float64).
H5_CHUNK_ROWS = 1 << 16
#: Bytes written between two starts of the disk writes (see :class:`_Writeback`).
WRITEBACK_BYTES = 64 << 20
#: Rows formatted at a time in CSV.
CSV_BLOCK_ROWS = 1 << 16
#: Bytes a CSV twist table keeps in its header for metadata given at the end
#: (:meth:`TwistTableWriter.add_metadata`; a reference's alignment takes about 900).
LATE_METADATA_BYTES = 2048


class TwistTableWriter(tables.AtomicTableWriter):
    """Write a twist table block by block; the file appears (atomically) only on success.

    Parameters
    ----------
    path:
        ``.csv`` or ``.h5`` output.
    origin_mm:
        (3,) computation origin of the twists, mm (stored as metadata ``origin_mm``).
    metadata:
        Extra metadata.
    extras:
        Add the ``ok`` and ``beams_used`` columns (``beams_used`` from the ``n_used`` of the
        series written).
    sigma_columns:
        Add the 1-sigma of each DOF (:data:`~ldvtool.io.tables.TWIST_SIGMAS`, from the
        diagonal of the series' covariance; empty/NaN where an estimate has none).
    calibration:
        With ``sigma_columns``: the calibration error model
        (:class:`~ldvtool.core.calibration_error.ErrorModel`); each row also gets the
        calibration's 1-sigma and the total's (:data:`~ldvtool.io.tables.TWIST_CAL_SIGMAS`,
        :data:`~ldvtool.io.tables.TWIST_TOTAL_SIGMAS`), the sigma columns being the noise's.
    late_metadata:
        Metadata will be given at the end (:meth:`add_metadata`): a CSV keeps
        :data:`LATE_METADATA_BYTES` for them in its header, a comment line of spaces until
        then.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        origin_mm: Any,
        metadata: dict[str, Any] | None = None,
        extras: bool = True,
        sigma_columns: bool = False,
        calibration: Any = None,
        late_metadata: bool = False,
    ) -> None:
        self.path = Path(path)
        self.reserved = LATE_METADATA_BYTES if late_metadata else 0
        self._late: dict[str, Any] = {}
        self._reserved_at = 0
        self.sigma_columns = sigma_columns
        self.calibration = calibration if sigma_columns else None
        self.kind = tables.file_kind(self.path)
        self.metadata = {
            "format": TWIST_FORMAT,
            "origin_mm": np.asarray(origin_mm, dtype=np.float64).tolist(),
            **(metadata or {}),
        }
        self.extras = extras
        self.layout = tables.layout(
            tables.twist_columns(
                flags=extras, sigmas=sigma_columns, calibration=self.calibration is not None
            )
        )
        self.rows = 0
        self._header_done = False
        self._datasets: list[Any] = []

    def __enter__(self) -> TwistTableWriter:
        return super().__enter__()  # type: ignore[no-any-return]

    def _open(self, tmp: Path) -> Any:
        self._tmp = tmp
        if self.kind == "csv":
            fh: Any = open(tmp, "w", encoding="utf-8", newline="\n")
        else:
            import h5py

            fh = h5py.File(tmp, "w")
            self._datasets = tables.create_h5_columns(fh, self.layout, H5_CHUNK_ROWS)
        try:
            self._writeback = _Writeback(tmp)
        except BaseException:
            fh.close()
            raise
        return fh

    def write(self, series: TwistSeries) -> None:
        """Append rows (those with ``ok`` False get empty, or NaN, twist values)."""
        n = len(series)
        if self.kind == "csv" and not self._header_done:
            head = tables.metadata_lines(self.metadata)
            self._reserved_at = len(head.encode("utf-8"))
            if self.reserved:
                head += "#" + " " * (self.reserved - 2) + "\n"
            self._fh.write(head + tables.csv_head({}, (c.name for c in self.layout)))
            self._header_done = True
        if n == 0:
            return
        columns = tables.twist_table_columns(
            series, flags=self.extras, sigmas=self.sigma_columns, calibration=self.calibration
        )
        if self.kind == "csv":
            fmt = [c.fmt for c in self.layout]
            for lo in range(0, n, CSV_BLOCK_ROWS):
                hi = min(n, lo + CSV_BLOCK_ROWS)
                self._fh.write(_csv_rows([col[lo:hi] for col in columns], fmt))
            self._writeback.wrote(n * 160, self._fh.flush)
        else:
            stored = zip(columns, self.layout, strict=True)
            columns = [np.asarray(col, c.dtype) for col, c in stored]
            tables.append_h5(self._datasets, columns, self.rows)
            self._writeback.wrote(sum(col.nbytes for col in columns))
        self.rows += n

    def add_metadata(self, extra: Mapping[str, Any]) -> None:
        """Metadata known only at the end (a reference's alignment), written when the file is
        completed: HDF5 attributes; in CSV, ``# key: value`` lines in the space the header kept
        (``late_metadata``), else (or when they do not fit) after the last row, where the
        readers take them as well. Nothing is rewritten but those bytes."""
        self.metadata.update(extra)
        if self._header_done:
            self._late.update(extra)

    def _finish(self) -> None:
        if self.kind == "csv" and not self._header_done:
            self.write(TwistSeries(np.zeros(0), np.zeros((0, 6))))
        if self.kind == "csv" and self._late:
            text = tables.metadata_lines(self._late).encode("utf-8")
            if len(text) > self.reserved:
                self._fh.write(text.decode("utf-8"))
                return
            # the lines over the comment line of spaces, padded to its length
            self._fh.flush()
            with open(self._tmp, "r+b") as fh:
                fh.seek(self._reserved_at)
                fh.write(text[:-1] + b" " * (self.reserved - len(text)) + b"\n")

    def _close(self) -> None:
        try:
            self._fh.close()
        finally:
            self._writeback.close()


class _Writeback:
    """Starts the disk writes of a file being written every :data:`WRITEBACK_BYTES`, so that
    the ``fsync`` of the atomic replace at the end finds little left to write (it then takes
    a fraction of the time on long outputs). Uses ``posix_fadvise`` where it exists (Linux):
    it starts the writes without waiting for them; the data stay as written."""

    def __init__(self, path: Path) -> None:
        self._fd: int | None = None
        self._pending = 0
        if hasattr(os, "posix_fadvise"):
            try:
                self._fd = os.open(path, os.O_RDONLY)
            except OSError:
                self._fd = None

    def wrote(self, nbytes: int, flush: Callable[[], Any] | None = None) -> None:
        """``nbytes`` more were written (``flush`` hands buffered data to the system first)."""
        self._pending += nbytes
        if self._fd is None or self._pending < WRITEBACK_BYTES:
            return
        self._pending = 0
        try:
            if flush is not None:
                flush()
            os.posix_fadvise(self._fd, 0, 0, os.POSIX_FADV_DONTNEED)
        except OSError:
            pass

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def write_twist_table(
    path: str | os.PathLike[str],
    series: TwistSeries,
    metadata: dict[str, Any] | None = None,
    extras: bool = True,
) -> None:
    """Write a whole twist table atomically (``.csv`` or ``.h5``); see :class:`TwistTableWriter`.

    NaN rows are written with ``ok = 0`` and empty twist fields (CSV).
    """
    with TwistTableWriter(path, series.origin_mm, metadata, extras) as w:
        w.write(series)


def _csv_rows(columns: list[NDArray[Any]], fmt: list[str]) -> str:
    """CSV text of rows given as columns, with one ``%`` format per column; NaN fields are
    left empty."""
    buf = io.StringIO()
    table = np.column_stack([np.asarray(col, np.float64) for col in columns])
    if np.all(np.isfinite(table)):
        np.savetxt(buf, table, fmt=fmt, delimiter=",")
        return buf.getvalue()
    lines = []
    for row in table:
        lines.append(
            ",".join("" if not math.isfinite(x) else (f % x) for f, x in zip(fmt, row, strict=True))
        )
    return "\n".join(lines) + "\n"


def read_twist_table(path: str | os.PathLike[str]) -> tuple[TwistSeries, dict[str, Any]]:
    """Read a twist table (estimates or ground truth): (series, metadata).

    The seven required columns must be present; empty fields read as NaN (``ok`` False).
    Raises :class:`RecordingError` naming the file, row and problem.
    """
    path = Path(path)
    kind = tables.file_kind(path)
    if not path.is_file():
        raise InputFileError(path, "no such file")
    if kind == "h5":
        return _read_twist_h5(path)
    md: dict[str, Any] = {}
    with tables.open_csv(path) as fh:
        header_text, header_line = tables.read_csv_header(path, fh, md)
        rest = fh.readlines()
    rows, line_nos = tables.split_data_lines(path, rest, header_line + 1, md, overwrite=True)
    header = None if header_text is None else [c.strip() for c in header_text.split(",")]
    if header is None:
        raise RecordingError(
            path, "empty file: expected a header line " + ",".join(tables.TWIST_REQUIRED)
        )
    tables.require_columns(
        path, tables.TWIST_REQUIRED, header, f"line {header_line}: header lacks column(s)"
    )
    if not rows:
        raise RecordingError(path, "no rows after the header")
    cols = [header.index(c) for c in tables.TWIST_REQUIRED]
    if "ok" in header:
        cols.append(header.index("ok"))
    data = np.empty((len(rows), len(cols)))
    for r, (s, ln) in enumerate(zip(rows, line_nos, strict=True)):
        fields = s.split(",")
        if len(fields) != len(header):
            raise RecordingError(
                path,
                f"row {r + 1} (line {ln}): expected {len(header)} values, got {len(fields)}",
            )
        for j, c in enumerate(cols):
            text = fields[c].strip()
            if text == "" and j > 0:
                data[r, j] = np.nan
                continue
            try:
                data[r, j] = float(text)
            except ValueError:
                raise RecordingError(
                    path, f"row {r + 1} (line {ln}): {header[c]}: {text!r} is not a number"
                ) from None
    return _series_from(path, data, md, line_nos), md


def _read_twist_h5(path: Path) -> tuple[TwistSeries, dict[str, Any]]:
    with tables.open_h5(path) as f:
        datasets = tables.h5_columns(path, f, tables.TWIST_REQUIRED, ("ok",))
        n = tables.h5_rows(path, datasets)
        data = np.column_stack(
            [tables.h5_read(path, c, ds, 0, n).astype(np.float64) for c, ds in datasets.items()]
        )
        md = tables.h5_read_attrs(path, f.attrs)
    if len(data) == 0:
        raise RecordingError(path, "no rows")
    return _series_from(path, data, md, None), md


def _series_from(
    path: Path, data: NDArray[np.float64], md: dict[str, Any], lines: list[int] | None
) -> TwistSeries:
    t = data[:, 0]

    def where(k: int) -> str:
        return f"row {k + 1}" + ("" if lines is None else f" (line {lines[k]})")

    if not np.all(np.isfinite(t)):
        k = int(np.argmax(~np.isfinite(t)))
        raise RecordingError(path, f"{where(k)}: t_s is not a finite number")
    back = np.flatnonzero(np.diff(t) < 0)
    if len(back):
        k = int(back[0]) + 1
        raise RecordingError(
            path, f"{where(k)}: {tables.backwards_in_time(float(t[k]), float(t[k - 1]))}"
        )
    origin = md.get("origin_mm", [0.0, 0.0, 0.0])
    try:
        origin_arr = np.asarray(origin, dtype=np.float64).reshape(3)
    except (TypeError, ValueError):
        raise RecordingError(
            path, f"metadata origin_mm must be 3 numbers, got {origin!r}"
        ) from None
    tw = data[:, 1:7]
    ok = np.all(np.isfinite(tw), axis=1)
    if data.shape[1] > 7:
        # an ok column: rows it marks 0 are not estimates, whatever values they hold
        flag = data[:, 7]
        bad = ~np.isin(flag, (0.0, 1.0))
        if bad.any():
            k = int(np.argmax(bad))
            got = "an empty field" if np.isnan(flag[k]) else f"{flag[k]:g}"
            raise RecordingError(path, f"{where(k)}: ok must be 0 or 1, got {got}")
        missing = (flag == 1.0) & ~ok
        if missing.any():
            k = int(np.argmax(missing))
            j = int(np.argmax(~np.isfinite(tw[k])))
            raise RecordingError(
                path, f"{where(k)}: ok is 1 but {tables.TWIST_REQUIRED[j + 1]} is not a number"
            )
        ok &= flag == 1.0
        tw = np.where(ok[:, None], tw, np.nan)
    return TwistSeries(t, tw, origin_arr, ok)


def write_pose(
    path: str | os.PathLike[str],
    t_s: NDArray[np.float64],
    poses: NDArray[np.float64],
    metadata: dict[str, Any] | None = None,
) -> None:
    """Write poses atomically: ``.tum`` (metres, TUM order) or ``.csv`` (mm); each quaternion
    on the side of the one before (``q`` and ``-q`` are the same rotation).

    Parameters
    ----------
    t_s:
        (K,) times, s.
    poses:
        (K, 4, 4) poses, translation in mm (see :mod:`ldvtool.core.se3`).
    metadata:
        Written as ``# key: value`` comment lines.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".tum", ".csv"):
        raise InputFileError(path, f"unknown pose file type {suffix!r}: use .tum or .csv")
    q = rotation_to_quaternion(poses[:, :3, :3])
    if len(q) > 1:
        # q and -q are the same rotation: keep each quaternion on the side of the one before,
        # so that the columns are continuous (as trajectory tools and plots expect)
        flips = np.einsum("ij,ij->i", q[1:], q[:-1]) < 0
        sign = np.cumprod(np.where(np.concatenate([[False], flips]), -1.0, 1.0))
        q = q * sign[:, None]
    p_mm = poses[:, :3, 3]
    head = tables.metadata_lines(metadata or {})
    try:
        with atomic_path(path) as tmp:
            with open(tmp, "w", encoding="utf-8", newline="\n") as fh:
                if suffix == ".tum":
                    fh.write("# TUM trajectory: t tx ty tz qx qy qz qw (translation in metres)\n")
                    fh.write(head)
                    table = np.column_stack([t_s, p_mm / 1000.0, q])
                    np.savetxt(fh, table, fmt="%.9f", delimiter=" ")
                else:
                    fh.write(head)
                    fh.write(",".join(tables.POSE_CSV_COLUMNS) + "\n")
                    table = np.column_stack([t_s, p_mm, q])
                    np.savetxt(fh, table, fmt="%.9g", delimiter=",")
    except OSError as exc:
        raise cannot_write(path, exc) from exc
