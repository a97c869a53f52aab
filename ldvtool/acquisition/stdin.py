"""The ``stdin`` source: protocol lines (:mod:`ldvtool.acquisition.lines`) on standard input."""

from __future__ import annotations

import io
import os
import selectors
import sys
import time
from collections.abc import Iterator
from typing import BinaryIO

from ldvtool.acquisition.base import STOP_POLL_S, Source
from ldvtool.acquisition.lines import LineParser
from ldvtool.core.samples import BeamSamples


class StreamSource(Source):
    """Beam samples as protocol lines read from a pipe or file descriptor.

    Parameters
    ----------
    stream:
        A binary stream with a file descriptor (default: ``sys.stdin.buffer``).
    timeout_s:
        End the source (normally, setting :attr:`ended_quiet_s`) when no byte arrives for this
        long (``math.inf``: wait forever); the end of the input ends it too, and so does
        :attr:`stop_event` (at once, even while the input is silent).
    block_s:
        Deliver what has arrived at least this often (s).
    mode:
        ``time-division`` or ``simultaneous``: how the sender samples the beams.
    """

    def __init__(
        self,
        stream: BinaryIO | None = None,
        timeout_s: float = 5.0,
        block_s: float = 0.02,
        mode: str = "time-division",
        name: str = "stdin",
    ) -> None:
        super().__init__()
        self._stream = stream
        self.timeout_s = float(timeout_s)
        self.block_s = float(block_s)
        self.mode = mode
        self.name = name
        self.parser = LineParser()
        self._selector: selectors.BaseSelector | None = None
        self._fd = -1

    def open(self) -> None:
        stream = self._stream if self._stream is not None else sys.stdin.buffer
        self._stream = stream
        try:
            self._fd = stream.fileno()
        except (OSError, ValueError, AttributeError, io.UnsupportedOperation):
            # an in-memory stream: always readable, read without polling
            self._fd = -1
            return
        self._selector = selectors.DefaultSelector()
        try:
            self._selector.register(self._fd, selectors.EVENT_READ)
        except (PermissionError, ValueError, OSError):
            # regular files cannot be polled; they are always readable
            self._selector.close()
            self._selector = None

    def close(self) -> None:
        if self._selector is not None:
            self._selector.close()
            self._selector = None

    def _read(self) -> bytes:
        if self._fd >= 0:
            return os.read(self._fd, 1 << 16)
        assert self._stream is not None
        return bytes(self._stream.read(1 << 16) or b"")

    def _wait_readable(self, timeout_s: float) -> bool:
        if self._selector is None:
            return True
        return bool(self._selector.select(max(timeout_s, 0.0)))

    def blocks(self) -> Iterator[BeamSamples]:
        last_data = time.monotonic()
        while True:
            deadline = time.monotonic() + self.block_s
            chunks: list[bytes] = []
            eof = False
            while not self.stop_requested:
                remaining = deadline - time.monotonic()
                if not self._wait_readable(min(remaining, STOP_POLL_S)):
                    if chunks or time.monotonic() >= deadline:
                        break
                    continue
                data = self._read()
                if not data:
                    eof = True
                    break
                chunks.append(data)
                last_data = time.monotonic()
                if time.monotonic() >= deadline:
                    break
            block = self.parser.feed(b"".join(chunks), final=eof)
            self.stats.malformed = self.parser.malformed
            if len(block):
                yield self._count(block)
            if eof or self.stop_requested:
                return
            if time.monotonic() - last_data > self.timeout_s:
                self.ended_quiet_s = self.timeout_s  # a quiet sender ends the run normally
                return
