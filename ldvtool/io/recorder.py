"""Append-only, crash-safe writers for what ``ldvtool measure`` records while it runs.

Two tables are written while measuring: the raw beam samples (``--record rec.csv|rec.h5``, the
recording format of the design contract, which ``replay`` reads) and the twists
(``-o twist.csv|twist.h5``, the twist table format). Both go through :class:`TableRecorder`,
which gives these guarantees:

- **Append-only.** Rows are only ever added at the end; nothing already on disk is rewritten.
- **At most 100 ms lost on a crash.** Rows are handed to the operating system at most
  ``flush_interval_s`` (default 0.05 s) after they were appended, by the caller's next
  :meth:`~TableRecorder.append` or by a background flusher thread when the caller is waiting
  for data, whichever comes first. After ``kill -9`` (or any crash of the process) the file
  holds every row appended up to 100 ms before, and stays readable by ``replay``. CSV rows are
  written in whole lines with one ``write`` system call per flush, so the file never ends in a
  partial line. HDF5 datasets are extended, written and then the whole file is flushed
  (``H5Fflush``) in one step, after which nothing in the library is dirty until the next
  flush: a crash between flushes leaves the file exactly as of the last flush (checked by
  killing writers with ``kill -9`` in a loop, see ``tests/test_recorder.py``). HDF5 does not
  survive a failed write, so before each flush the free space is checked and a write that
  might not fit is not attempted (reported as a full disk). The file is
  also ``fsync``-ed every ``fsync_interval_s`` (default 1 s), which bounds what a power cut
  can take.
- **Twists never ahead of their samples.** A twist recorder given the sample recorder as its
  ``upstream`` hands that one's pending rows to the OS before each of its own flushes, so after
  a crash every twist in the twist file was computed from samples the recording holds.
- **Clean stop.** :meth:`~TableRecorder.close` (called on Ctrl-C, SIGTERM, the end of the run
  and on every error) writes what is pending and closes the file.
- **Full disk.** A failed write (``ENOSPC``, ``EIO``, ...) stops recording with
  :class:`~ldvtool.errors.RecordingError` naming the file and how many rows it holds. A CSV file
  is cut back to its last complete line, an HDF5 file keeps its datasets at the last complete
  flush, so the file is readable.

HDF5 files can instead be written in SWMR (single-writer multiple-reader) mode
(``H5Sink(..., swmr=True)``), whose on-disk structure HDF5 keeps consistent at every instant and
which other programs can read while it grows; but HDF5 then refuses a plain read-only open of a
file whose writer was killed (``h5py.File(path, "r", swmr=True)`` or ``h5clear -s`` is needed),
so it is not the default.
"""

from __future__ import annotations

import abc
import contextlib
import errno
import os
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ldvtool.core.samples import BeamSamples, TwistSeries
from ldvtool.errors import OptionError, RecordingError
from ldvtool.io.tables import (
    CSV_SUFFIXES,
    H5_ROWS_COMPLETE,
    H5_SUFFIXES,
    LIVE_RECORDING_LAYOUT,
    LIVE_TWIST_LAYOUT,
    LIVE_TWIST_SIGMA_LAYOUT,
    Column,
    create_h5_columns,
    csv_head,
    twist_table_columns,
    write_h5_attrs,
)

#: Rows are handed to the OS at most this long after being appended, s (the guarantee is 0.1 s).
FLUSH_INTERVAL_S = 0.05
#: ``fsync`` at most this often, s.
FSYNC_INTERVAL_S = 1.0
#: HDF5 chunk length, rows.
H5_CHUNK_ROWS = 1 << 14
#: Free space kept beyond the chunks an HDF5 write touches, for HDF5's metadata, bytes.
H5_SPACE_MARGIN_BYTES = 256 * 1024


def _disk_error_text(exc: OSError) -> str:
    if exc.errno == errno.ENOSPC:
        return "the disk is full (ENOSPC)"
    if exc.errno == errno.EDQUOT:
        return "the disk quota is exceeded (EDQUOT)"
    return f"write failed: {exc.strerror or exc}"


class TableSink(abc.ABC):
    """Where rows go: a file format. Subclasses implement the format, not the timing."""

    def __init__(self, path: Path, layout: Sequence[Column], metadata: Mapping[str, Any]) -> None:
        self.path = path
        self.layout = tuple(layout)
        self.metadata = dict(metadata)
        self.rows = 0

    @abc.abstractmethod
    def write_rows(self, columns: Sequence[NDArray[Any]]) -> None:
        """Append rows (one array per column, equal lengths) to the file; may raise OSError."""

    @abc.abstractmethod
    def sync(self) -> None:
        """Push written rows to stable storage (``fsync``)."""

    @abc.abstractmethod
    def close(self) -> None:
        """Close the file; safe to call twice."""

    def recover(self) -> None:  # noqa: B027 - optional hook
        """After a failed write: bring the file back to its last complete state."""


class CsvSink(TableSink):
    """CSV: ``#`` metadata lines, a header line, then one line per row.

    Rows are formatted in memory and written with ``os.write`` on an unbuffered descriptor, so
    the file always ends with a complete line (no library buffer flushes half a line).

    Parameters
    ----------
    write:
        The function that writes bytes to the descriptor (``os.write``); replaceable in tests to
        simulate a full disk.
    """

    def __init__(
        self,
        path: Path,
        layout: Sequence[Column],
        metadata: Mapping[str, Any],
        write: Callable[[int, Any], int] = os.write,
    ) -> None:
        super().__init__(path, layout, metadata)
        self._write = write
        self._row_fmt = ",".join(c.fmt for c in self.layout) + "\n"
        try:
            self._fd: int | None = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        except OSError as exc:
            raise RecordingError(path, f"cannot create: {exc.strerror or exc}") from exc
        self._good_size = 0
        self._write_all(csv_head(self.metadata, (c.name for c in self.layout)).encode())

    def _write_all(self, data: bytes) -> None:
        assert self._fd is not None
        view = memoryview(data)
        while view:
            n = self._write(self._fd, view)
            view = view[n:]
        self._good_size += len(data)

    def write_rows(self, columns: Sequence[NDArray[Any]]) -> None:
        n = len(columns[0])
        if n == 0:
            return
        lists = [c.tolist() for c in columns]
        text = "".join(map(self._row_fmt.__mod__, zip(*lists, strict=True)))
        if "nan" in text:
            # NaN is written as an empty field (only twist values can be NaN)
            text = text.replace("nan", "")
        self._write_all(text.encode())
        self.rows += n

    def sync(self) -> None:
        if self._fd is not None:
            os.fsync(self._fd)

    def recover(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, self._good_size)

    def close(self) -> None:
        if self._fd is not None:
            fd, self._fd = self._fd, None
            try:
                with contextlib.suppress(OSError):
                    os.fsync(fd)
            finally:
                os.close(fd)


class H5Sink(TableSink):
    """HDF5: one chunked, resizable 1-D dataset per column, metadata as root attributes.

    Each flush extends the datasets, writes the rows and flushes the file, so between flushes
    the file on disk is complete and consistent (see the module docstring). Metadata are
    written at creation.

    Parameters
    ----------
    swmr:
        Write in SWMR mode (``libver="latest"``), for readers that follow the file while it
        grows; such a file must be opened with ``swmr=True`` after a crash.
    """

    def __init__(
        self,
        path: Path,
        layout: Sequence[Column],
        metadata: Mapping[str, Any],
        swmr: bool = False,
    ) -> None:
        super().__init__(path, layout, metadata)
        import h5py

        self.swmr = swmr
        try:
            self._file: Any = h5py.File(path, "w", **({"libver": "latest"} if swmr else {}))
        except OSError as exc:
            raise RecordingError(path, f"cannot create: {exc}") from exc
        try:
            write_h5_attrs(self._file, self.metadata)
            self._datasets = create_h5_columns(self._file, self.layout, H5_CHUNK_ROWS)
            if swmr:
                self._file.swmr_mode = True
            else:
                # SWMR's ordered flushes need no count; others state what is complete
                self._datasets[0].attrs[H5_ROWS_COMPLETE] = np.int64(0)
                self._file.flush()
        except Exception:
            self._file.close()
            raise

    def write_rows(self, columns: Sequence[NDArray[Any]]) -> None:
        n = len(columns[0])
        if n == 0:
            return
        lo, hi = self.rows, self.rows + n
        self._check_space(lo, hi)
        import h5py

        try:
            # the low-level calls cost half of ``ds.resize`` + ``ds[lo:hi] = col``
            memory_space = h5py.h5s.create_simple((n,))
            for ds, col, spec in zip(self._datasets, columns, self.layout, strict=True):
                ds.id.set_extent((hi,))
                file_space = ds.id.get_space()
                file_space.select_hyperslab((lo,), (n,))
                ds.id.write(memory_space, file_space, np.ascontiguousarray(col, dtype=spec.dtype))
            if self.swmr:
                for ds in self._datasets:
                    ds.flush()
            else:
                # the rows first, then the count: a kill inside either flush leaves a count
                # that the rows on disk honour
                self._file.flush()
                self._datasets[0].attrs[H5_ROWS_COMPLETE] = np.int64(hi)
                self._file.flush()
        except Exception as exc:
            self._truncate(lo)
            if isinstance(exc, OSError):
                raise
            raise OSError(getattr(exc, "errno", None) or errno.EIO, str(exc)) from exc
        self.rows = hi

    def _check_space(self, lo: int, hi: int) -> None:
        """Refuse (ENOSPC) a write the disk may not hold, before HDF5 starts it.

        HDF5 does not survive a failed write: the file would point at space it could not
        fill. So every chunk the rows touch (written whole) plus a margin for metadata must
        fit in the free space, or the write is not attempted and the file stays as of the
        last flush.
        """
        first, last = lo // H5_CHUNK_ROWS, (hi - 1) // H5_CHUNK_ROWS
        chunk_bytes = sum(H5_CHUNK_ROWS * np.dtype(c.dtype).itemsize for c in self.layout)
        needed = (last - first + 1) * chunk_bytes + H5_SPACE_MARGIN_BYTES
        try:
            st = os.statvfs(self.path.parent if str(self.path.parent) else ".")
        except OSError:
            return
        if st.f_bavail * st.f_frsize < needed:
            raise OSError(errno.ENOSPC, "No space left on device")

    def _truncate(self, rows: int) -> None:
        with contextlib.suppress(Exception):
            for ds in self._datasets:
                ds.resize((rows,))
            if not self.swmr:
                self._datasets[0].attrs[H5_ROWS_COMPLETE] = np.int64(rows)
            self._file.flush()

    def sync(self) -> None:
        self._file.flush()

    def recover(self) -> None:
        self._truncate(self.rows)

    def close(self) -> None:
        if self._file is not None:
            f, self._file = self._file, None
            with contextlib.suppress(Exception):
                f.flush()
            try:
                f.close()
            except Exception as exc:  # HDF5 reports a failed metadata write at close
                raise OSError(errno.EIO, f"closing the HDF5 file failed: {exc}") from exc


def make_sink(
    path: str | os.PathLike[str], layout: Sequence[Column], metadata: Mapping[str, Any]
) -> TableSink:
    """A CSV or HDF5 sink chosen by the extension of ``path`` (``.csv``; ``.h5``/``.hdf5``)."""
    p = Path(path)
    ext = p.suffix.lower()
    if not p.parent.is_dir():
        raise RecordingError(p, f"cannot write: folder {p.parent} does not exist")
    if ext in CSV_SUFFIXES:
        return CsvSink(p, layout, metadata)
    if ext in H5_SUFFIXES:
        return H5Sink(p, layout, metadata)
    raise OptionError(f"{p}: unknown file type {ext or '(none)'!r}; use .csv or .h5")


class TableRecorder:
    """Appends rows to a :class:`TableSink` with bounded delay; thread-safe.

    Parameters
    ----------
    sink:
        The file.
    flush_interval_s:
        Appended rows reach the OS at most this long afterwards (s).
    fsync_interval_s:
        ``fsync`` at most this often (s); 0 disables it.
    background:
        Run a flusher thread, so rows also reach the file while the caller waits for data.
    clock:
        Monotonic clock in seconds (replaceable in tests).
    upstream:
        The recorder of the rows these rows are computed from (the samples of the twists): its
        pending rows are written before each flush of this one, so this file is never ahead.
    """

    def __init__(
        self,
        sink: TableSink,
        flush_interval_s: float = FLUSH_INTERVAL_S,
        fsync_interval_s: float = FSYNC_INTERVAL_S,
        background: bool = True,
        clock: Callable[[], float] = time.monotonic,
        upstream: TableRecorder | None = None,
    ) -> None:
        self.sink = sink
        self.upstream = upstream
        self.flush_interval_s = float(flush_interval_s)
        self.fsync_interval_s = float(fsync_interval_s)
        self._clock = clock
        self._lock = threading.Lock()
        self._pending: list[list[NDArray[Any]]] = [[] for _ in sink.layout]
        self._pending_rows = 0
        self._pending_since: float | None = None
        self._last_sync = clock()
        self._error: RecordingError | None = None
        self._closed = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if background:
            self._thread = threading.Thread(target=self._run, name="recorder-flush", daemon=True)
            self._thread.start()

    @property
    def path(self) -> Path:
        return self.sink.path

    @property
    def rows_written(self) -> int:
        """Rows handed to the OS so far."""
        return self.sink.rows

    @property
    def error(self) -> RecordingError | None:
        """The write error that stopped recording, if any."""
        return self._error

    def append(self, columns: Sequence[NDArray[Any]]) -> None:
        """Queue rows (one array per column of the layout); flush if the interval has passed.

        Raises :class:`RecordingError` if an earlier or this flush failed (the disk is full).
        """
        if len(columns) != len(self.sink.layout):
            raise ValueError(f"expected {len(self.sink.layout)} columns, got {len(columns)}")
        with self._lock:
            self._raise_if_failed()
            if self._closed:
                raise RecordingError(self.path, "the recording is closed")
            n = len(columns[0])
            if n:
                for store, col, spec in zip(self._pending, columns, self.sink.layout, strict=True):
                    store.append(np.asarray(col, dtype=spec.dtype))
                self._pending_rows += n
                if self._pending_since is None:
                    self._pending_since = self._clock()
            if self._due():
                self._flush_locked()

    def _due(self) -> bool:
        return (
            self._pending_since is not None
            and self._clock() - self._pending_since >= self.flush_interval_s
        )

    def _raise_if_failed(self) -> None:
        if self._error is not None:
            raise self._error

    def _flush_locked(self) -> None:
        if self._error is not None:
            return
        if self._pending_rows and self.upstream is not None:
            # lock order: always this recorder, then its upstream (which has none of its own)
            with self.upstream._lock:
                self.upstream._flush_locked()
        if self._pending_rows:
            cols = [np.concatenate(parts) for parts in self._pending]
            self._pending = [[] for _ in self.sink.layout]
            self._pending_rows = 0
            self._pending_since = None
            try:
                self.sink.write_rows(cols)
            except OSError as exc:
                self._fail(exc)
                return
        now = self._clock()
        if self.fsync_interval_s > 0 and now - self._last_sync >= self.fsync_interval_s:
            self._last_sync = now
            try:
                self.sink.sync()
            except OSError as exc:
                self._fail(exc)

    def _fail(self, exc: OSError) -> None:
        self.sink.recover()
        self._error = RecordingError(
            self.path,
            f"{_disk_error_text(exc)}; recording stopped, the file holds the first "
            f"{self.sink.rows} rows",
        )

    def flush(self) -> None:
        """Write everything pending now; raises :class:`RecordingError` on a write error."""
        with self._lock:
            self._flush_locked()
            self._raise_if_failed()

    def _run(self) -> None:
        period = self.flush_interval_s / 2.0
        while not self._stop.wait(period):
            with self._lock:
                if self._closed:
                    return
                if self._due() or (
                    self.fsync_interval_s > 0
                    and self._clock() - self._last_sync >= self.fsync_interval_s
                ):
                    self._flush_locked()

    def close(self) -> None:
        """Write what is pending and close the file (safe to call twice; never raises for a
        full disk: check :attr:`error`)."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        with self._lock:
            if self._closed:
                return
            try:
                self._flush_locked()
            finally:
                self._closed = True
                try:
                    self.sink.close()
                except OSError as exc:
                    if self._error is None:
                        self._error = RecordingError(self.path, _disk_error_text(exc))

    def __enter__(self) -> TableRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class SampleRecorder(TableRecorder):
    """Records raw beam samples (``--record``) in the recording format ``replay`` reads."""

    def append_samples(self, block: BeamSamples) -> None:
        """Queue a block of samples (M rows)."""
        self.append([block.t_s, block.beam, block.velocity_mm_s, block.valid.astype(np.uint8)])


class TwistRecorder(TableRecorder):
    """Records twists (``-o``) in the twist table format of ``replay``: rows with
    ``ok = 0`` have empty (CSV) or NaN (HDF5) twist values; ``beams_used`` is -1 if unknown."""

    def append_twists(self, series: TwistSeries) -> None:
        """Queue estimates (K rows)."""
        sigmas = len(self.sink.layout) > len(LIVE_TWIST_LAYOUT)
        self.append(twist_table_columns(series, flags=True, sigmas=sigmas))


def open_sample_recorder(
    path: str | os.PathLike[str], metadata: Mapping[str, Any], **kwargs: Any
) -> SampleRecorder:
    """A recorder of raw samples at ``path`` (``.csv`` or ``.h5``), with file metadata."""
    return SampleRecorder(make_sink(path, LIVE_RECORDING_LAYOUT, metadata), **kwargs)


def open_twist_recorder(
    path: str | os.PathLike[str],
    metadata: Mapping[str, Any],
    sigma_columns: bool = False,
    **kwargs: Any,
) -> TwistRecorder:
    """A recorder of twists at ``path`` (``.csv`` or ``.h5``), with file metadata; with
    ``sigma_columns`` each row also gets its 1-sigma per DOF."""
    layout = LIVE_TWIST_SIGMA_LAYOUT if sigma_columns else LIVE_TWIST_LAYOUT
    return TwistRecorder(make_sink(path, layout, metadata), **kwargs)
