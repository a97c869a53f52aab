"""Many ROS 2 messages of one fixed layout written at once: what makes a live bag cheap.

``rosbags`` serialises and stores one message per Python call (about 10 us for a twist with
its covariance), which a 200 kHz measurement cannot afford for its twists, poses and
transforms. The messages ldvtool writes at the estimate rate have a fixed layout once their
frame ids are fixed, so here

- :class:`FixedMessage` lays out their CDR encoding (the ROS 2 wire format: a 4-byte
  encapsulation header, then little-endian fields, each aligned to its size up to 8 bytes,
  strings as a 4-byte length, the bytes and a NUL) as a numpy structured dtype, so that a block
  of K messages is one array filled column by column; the tests compare it byte for byte with
  ``rosbags``' own serialisation;
- :func:`bulk_writer` stores such a block in the bag's storage with a few calls: in MCAP, the
  K message records kept as one array beside the open chunk, and the chunk (its data LZ4
  compressed, its message index computed from the arrays) written by a thread of its own
  (:class:`BackgroundFile`; ``_BulkMcap`` extends ``rosbags``' MCAP writer); in SQLite 3 one
  ``executemany``. When the installed ``rosbags`` does not have the internals relied on, every
  message goes through ``rosbags.rosbag2.Writer.write`` instead (slower, same bag).
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import NDArray

#: MCAP's Message record: opcode, record length, channel id, sequence, log time, publish time.
_MCAP_MESSAGE_HEAD = 1 + 8 + 2 + 4 + 8 + 8
_MCAP_FIELDS = (
    "mcap_op",
    "mcap_length",
    "mcap_channel",
    "mcap_sequence",
    "mcap_log",
    "mcap_publish",
)
_MCAP_FORMATS = ("u1", "<u8", "<u2", "<u4", "<u8", "<u8")
_MCAP_OFFSETS = (0, 1, 9, 11, 15, 23)
#: The MCAP writer closes a chunk once it holds this many bytes (as ``rosbags`` does).
MCAP_CHUNK_BYTES = 1 << 20
#: How the MCAP chunks are compressed (LZ4 frames; ``lz4`` comes with ``rosbags``): the twists'
#: covariances repeat, and a chunk shrinks about sevenfold at several hundred MB/s.
CHUNK_COMPRESSION = "lz4"
#: Buffers that may wait for :class:`BackgroundFile`'s thread (about 1 MiB each).
BACKGROUND_QUEUE = 64
#: CDR little-endian encapsulation header.
CDR_HEADER = b"\x00\x01\x00\x00"


class FixedMessage:
    """The CDR layout of a message type whose strings and sequence lengths are fixed.

    Parameters
    ----------
    spec:
        The message's fields in order: ``(name, numpy dtype, count)`` for numbers (``count`` >
        1: a fixed array, or consecutive fields of one type such as a Vector3), ``("string",
        text)`` for a fixed string, ``("count", n)`` for a sequence length.

    Attributes
    ----------
    size:
        Bytes of one serialised message (with its encapsulation header).
    dtype:
        Structured dtype of one message, with a field per numeric entry of ``spec``.
    """

    def __init__(self, spec: Sequence[tuple[Any, ...]]) -> None:
        names: list[str] = []
        formats: list[Any] = []
        offsets: list[int] = []
        constants: list[tuple[int, bytes]] = []
        pos = 0  # alignment counts from the end of the encapsulation header

        def align(n: int) -> None:
            nonlocal pos
            pos += (-pos) % n

        for item in spec:
            if item[0] == "string":
                text = str(item[1]).encode("utf-8") + b"\0"
                align(4)
                constants.append((4 + pos, struct.pack("<I", len(text)) + text))
                pos += 4 + len(text)
            elif item[0] == "count":
                align(4)
                constants.append((4 + pos, struct.pack("<I", int(item[1]))))
                pos += 4
            else:
                name, fmt, count = item
                dt = np.dtype(fmt).newbyteorder("<")
                align(min(dt.itemsize, 8))
                names.append(name)
                formats.append(dt if count == 1 else (dt, (count,)))
                offsets.append(4 + pos)
                pos += dt.itemsize * count
        self.size = 4 + pos
        # each message is preceded by room for MCAP's message record head, so that a block
        # goes to an MCAP file as it is (see _BulkMcap)
        head = _MCAP_MESSAGE_HEAD
        self.dtype = np.dtype(
            {
                "names": [*_MCAP_FIELDS, *names],
                "formats": [*_MCAP_FORMATS, *formats],
                "offsets": [*_MCAP_OFFSETS, *(head + o for o in offsets)],
                "itemsize": head + self.size,
            }
        )
        template = bytearray(head + self.size)
        template[0] = 0x05
        template[1:9] = struct.pack("<Q", head - 9 + self.size)
        template[head : head + 4] = CDR_HEADER
        for offset, data in constants:
            template[head + offset : head + offset + len(data)] = data
        self._template = np.frombuffer(bytes(template), dtype=f"V{head + self.size}")

    def empty(self, n: int) -> NDArray[Any]:
        """``n`` messages with the fixed parts filled, the numbers zero: a (n,) array of
        :attr:`dtype`, to fill field by field."""
        raw = np.empty(n, dtype=self._template.dtype)
        raw[:] = self._template[0]
        return raw.view(self.dtype)


def payloads(messages: NDArray[Any]) -> NDArray[np.uint8]:
    """(K, size) the serialised messages of a :class:`FixedMessage` array (its CDR bytes)."""
    raw = messages.view(np.uint8).reshape(len(messages), messages.dtype.itemsize)
    return raw[:, _MCAP_MESSAGE_HEAD:]


def stamp_fields(stamps_ns: NDArray[np.int64]) -> tuple[NDArray[np.int32], NDArray[np.uint32]]:
    """``builtin_interfaces/Time`` (sec, nanosec) of time stamps in ns since the Unix epoch."""
    sec, nsec = np.divmod(np.asarray(stamps_ns, dtype=np.int64), 1_000_000_000)
    return sec.astype(np.int32), nsec.astype(np.uint32)


class _PerMessage:
    """Stores message blocks one message at a time through ``rosbags``' writer."""

    def __init__(self, writer: Any) -> None:
        self.writer = writer

    def write_many(self, connection: Any, stamps_ns: NDArray[np.int64], data: NDArray[Any]) -> None:
        for stamp, row in zip(stamps_ns.tolist(), payloads(data), strict=True):
            self.writer.write(connection, int(stamp), row.tobytes())


class _BulkSqlite(_PerMessage):
    """Stores a block of messages with one ``executemany`` into the bag's SQLite database."""

    def write_many(self, connection: Any, stamps_ns: NDArray[np.int64], data: NDArray[Any]) -> None:
        if len(data) == 0:
            return
        raw = payloads(data)
        rows = [
            (connection.id, s, r.tobytes()) for s, r in zip(stamps_ns.tolist(), raw, strict=True)
        ]
        self.writer.storage.cursor.executemany(
            "INSERT INTO messages (topic_id, timestamp, data) VALUES(?, ?, ?)", rows
        )
        _count(self.writer, connection, stamps_ns)


def _count(writer: Any, connection: Any, stamps_ns: NDArray[np.int64]) -> None:
    """What ``rosbags.rosbag2.Writer.write`` keeps for ``metadata.yaml``: counts and times."""
    writer.counts[connection.id] += len(stamps_ns)
    writer.min_timestamp = min(writer.min_timestamp, int(stamps_ns.min()))
    writer.max_timestamp = max(writer.max_timestamp, int(stamps_ns.max()))


class BackgroundFile:
    """A binary file written by a thread of its own, so that a live measurement does not wait
    for the disk (nor for the compression of what it writes): :meth:`write` queues a buffer
    (kept, not copied: the writers here never change a buffer they wrote) and :meth:`submit`
    a function of the file, both returning at once; :meth:`tell` and :meth:`close` wait for
    what is queued. At most :data:`BACKGROUND_QUEUE` items wait (then the caller waits too).
    An error of the thread is raised by the next call."""

    def __init__(self, fh: Any) -> None:
        import queue
        import threading

        self._fh = fh
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=BACKGROUND_QUEUE)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="bag writer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            try:
                if item is None:
                    return
                if self._error is None:
                    if callable(item):
                        item(self._fh)
                    else:
                        self._fh.write(item)
            except BaseException as exc:  # raised on the writer's thread by _check
                self._error = exc
            finally:
                self._queue.task_done()

    def _check(self) -> None:
        if self._error is not None:
            error, self._error = self._error, None
            raise error

    def write(self, data: Any) -> int:
        self._check()
        self._queue.put(data)
        return memoryview(data).nbytes

    def submit(self, job: Any) -> None:
        """Run ``job(file)`` on the writer's thread, after what was queued before."""
        self._check()
        self._queue.put(job)

    def tell(self) -> int:
        self._queue.join()
        self._check()
        return int(self._fh.tell())

    def close(self) -> None:
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join()
        self._fh.close()
        self._check()


def _bulk_mcap_class() -> type[Any]:
    """``rosbags``' MCAP storage writer, extended to store blocks of messages (see the module
    docstring).

    A block's message records are kept as numpy arrays beside the open chunk (which holds the
    schemas, channels and the messages written one at a time) and go to the file with the
    chunk, without being copied into it: the chunk record is the open chunk's bytes followed
    by the blocks, and its message index is computed from the blocks' times."""
    from io import BytesIO

    from lz4.frame import compress as lz4_compress
    from rosbags.rosbag2 import storage_mcap as sm

    class _BulkMcap(sm.McapWriter):  # type: ignore[misc, name-defined]
        _blocks: list[tuple[int, NDArray[np.int64], NDArray[Any]]]
        _block_bytes = 0

        def __init__(self, path: Any, compression: Any) -> None:
            super().__init__(path, compression)
            self.bio = BackgroundFile(self.bio)  # type: ignore[assignment]

        def write_many(self, cid: int, stamps_ns: NDArray[np.int64], records: NDArray[Any]) -> None:
            n = len(records)
            records["mcap_channel"] = cid
            records["mcap_log"] = stamps_ns
            records["mcap_publish"] = stamps_ns
            if not hasattr(self, "_blocks"):
                self._blocks = []
            self._blocks.append((cid, np.asarray(stamps_ns, dtype=np.int64), records))
            self._block_bytes += records.nbytes
            lo, hi = int(stamps_ns.min()), int(stamps_ns.max())
            self.message_start_time = min(lo, self.message_start_time)
            self.message_end_time = max(hi, self.message_end_time)
            self.channel_stats[cid] += n
            chunk = self.chunk
            chunk.message_start_time = min(lo, chunk.message_start_time)
            chunk.message_end_time = max(hi, chunk.message_end_time)
            if self._block_bytes + chunk.bio.tell() > MCAP_CHUNK_BYTES:
                self.close_chunk()

        def close_chunk(self) -> None:
            # rosbags' close_chunk, with the blocks appended to the chunk's data, the chunk
            # compressed with LZ4, and both done on the file's thread
            chunk = self.chunk
            blocks = getattr(self, "_blocks", [])
            self._blocks, self._block_bytes = [], 0
            own = bytes(chunk.bio.getbuffer())
            size = len(own) + sum(r.nbytes for _, _, r in blocks)
            # the message index: offsets in the chunk's uncompressed data
            index: dict[int, list[NDArray[Any]]] = {}
            for cid, entries in chunk.msgs.items():
                if entries:
                    index.setdefault(cid, []).append(np.asarray(entries, "<u8").reshape(-1, 2))
            offset = len(own)
            for cid, stamps, records in blocks:
                table = np.empty((len(records), 2), dtype="<u8")
                table[:, 0] = stamps
                step = np.uint64(records.dtype.itemsize)
                table[:, 1] = np.uint64(offset) + np.arange(len(records), dtype=np.uint64) * step
                index.setdefault(cid, []).append(table)
                offset += records.nbytes
            times = (chunk.message_start_time, chunk.message_end_time)
            parts = [own, *(r for _, _, r in blocks)]
            self.bio.submit(  # type: ignore[attr-defined]
                lambda fh: self._store_chunk(fh, parts, size, times, index)
            )
            self.chunk = sm.PendingChunk(2**63 - 1, 0, BytesIO(), sm.defaultdict(list))

        def _store_chunk(
            self,
            fh: Any,
            parts: list[Any],
            size: int,
            times: tuple[int, int],
            index: dict[int, list[NDArray[Any]]],
        ) -> None:
            """Write a chunk record, its message indexes, and keep its chunk index."""
            # with LZ4's content checksum: a damaged chunk is an error when read, not changed data
            # (readers such as rosbags do not check the MCAP chunk's CRC)
            data = lz4_compress(b"".join(parts), content_checksum=True)
            rec = BytesIO()
            sm.write_uint64(rec, times[0])
            sm.write_uint64(rec, times[1])
            sm.write_uint64(rec, size)
            sm.write_uint32(rec, 0)
            sm.write_string(rec, CHUNK_COMPRESSION)
            sm.write_uint64(rec, len(data))
            rec.write(data)
            chunk_start = fh.tell()
            sm.write_record(fh, 0x06, rec)
            chunk_end = fh.tell()
            offsets: list[tuple[int, int]] = []
            for cid, tables in index.items():
                offsets.append((cid, fh.tell()))
                table = np.concatenate(tables)
                rec = BytesIO()
                sm.write_uint16(rec, cid)
                sm.write_uint32(rec, table.nbytes)
                rec.write(table.tobytes())
                sm.write_record(fh, 0x07, rec)
            rec = BytesIO()
            sm.write_uint64(rec, times[0])
            sm.write_uint64(rec, times[1])
            sm.write_uint64(rec, chunk_start)
            sm.write_uint64(rec, chunk_end - chunk_start)
            sm.write_uint32(rec, len(offsets) * 10)
            for cid, at in offsets:
                sm.write_uint16(rec, cid)
                sm.write_uint64(rec, at)
            sm.write_uint64(rec, fh.tell() - chunk_end)
            sm.write_string(rec, CHUNK_COMPRESSION)
            sm.write_uint64(rec, len(data))
            sm.write_uint64(rec, size)
            self.chunks.append(rec)

        def close(self, version: int, metadata: str) -> None:
            if getattr(self, "_blocks", None):
                self.close_chunk()
            super().close(version, metadata)

    return _BulkMcap


class _BulkMcapStore:
    def __init__(self, writer: Any) -> None:
        self.writer = writer

    def write_many(self, connection: Any, stamps_ns: NDArray[np.int64], data: NDArray[Any]) -> None:
        if len(data) == 0:
            return
        self.writer.storage.write_many(connection.id, stamps_ns, data)
        _count(self.writer, connection, stamps_ns)


def bulk_writer_class(storage: str) -> type[Any]:
    """A ``rosbags.rosbag2.Writer`` subclass whose MCAP storage takes blocks (``storage``
    ``mcap``), or the plain writer."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    if storage != "mcap":
        return Writer  # type: ignore[no-any-return]
    try:
        bulk = _bulk_mcap_class()
    except (ImportError, AttributeError):  # pragma: no cover - other rosbags internals
        return Writer  # type: ignore[no-any-return]

    class _Writer(Writer):  # type: ignore[misc, valid-type]
        STORAGE_PLUGINS = MappingProxyType({**Writer.STORAGE_PLUGINS, StoragePlugin.MCAP: bulk})

    return _Writer


def bulk_writer(writer: Any) -> Any:
    """What stores blocks of messages into the open ``writer``'s storage (see the module
    docstring): ``write_many(connection, stamps_ns (K,), data (K,) FixedMessage array)``."""
    storage = getattr(writer, "storage", None)
    if hasattr(storage, "write_many"):
        return _BulkMcapStore(writer)
    if hasattr(storage, "cursor") and hasattr(writer, "counts"):
        return _BulkSqlite(writer)
    return _PerMessage(writer)  # pragma: no cover - other rosbags internals
