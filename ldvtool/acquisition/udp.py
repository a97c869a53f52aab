"""The ``udp`` source: protocol lines (:mod:`ldvtool.acquisition.lines`) in UDP datagrams."""

from __future__ import annotations

import socket
import time
from collections.abc import Iterator

from ldvtool.acquisition.base import STOP_POLL_S, Source
from ldvtool.acquisition.lines import LineParser
from ldvtool.core.samples import BeamSamples
from ldvtool.errors import SourceError


def parse_host_port(text: str, what: str = "address") -> tuple[str, int]:
    """``HOST:PORT`` -> ``(host, port)``; raises ``ValueError`` with a readable message."""
    host, sep, port_text = text.rpartition(":")
    if not sep or not host:
        raise ValueError(f"{what} must be HOST:PORT, got {text!r}")
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"{what} must be HOST:PORT with a numeric port, got {text!r}") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"{what}: port {port} is out of range 0-65535")
    return host.strip("[]"), port


class UdpSource(Source):
    """Receives protocol lines on a UDP port; each datagram holds one or more whole lines.

    Parameters
    ----------
    host, port:
        Where to listen (port 0 picks a free port; see :attr:`address` after ``open``).
    timeout_s:
        End the source (normally, setting :attr:`ended_quiet_s`) when no datagram arrives for
        this long (``math.inf``: wait forever); :attr:`stop_event` ends it at once.
    block_s:
        Deliver what has arrived at least this often (s).
    """

    def __init__(
        self,
        host: str,
        port: int,
        timeout_s: float = 5.0,
        block_s: float = 0.02,
        mode: str = "time-division",
    ) -> None:
        super().__init__()
        self.host, self.port = host, int(port)
        self.timeout_s = float(timeout_s)
        self.block_s = float(block_s)
        self.mode = mode
        self.name = f"udp:{host}:{port}"
        self.parser = LineParser()
        self._sock: socket.socket | None = None

    @property
    def address(self) -> tuple[str, int]:
        """The bound ``(host, port)``."""
        if self._sock is None:
            return (self.host, self.port)
        addr = self._sock.getsockname()
        return (str(addr[0]), int(addr[1]))

    def open(self) -> None:
        try:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
            sock.bind((self.host, self.port))
        except OSError as exc:
            raise SourceError(f"{self.name}: cannot listen: {exc.strerror or exc}") from exc
        self._sock = sock
        self.name = "udp:{}:{}".format(*self.address)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def blocks(self) -> Iterator[BeamSamples]:
        if self._sock is None:
            raise SourceError(f"{self.name}: the source is not open")
        sock = self._sock
        last_data = time.monotonic()
        while True:
            deadline = time.monotonic() + self.block_s
            datagrams: list[bytes] = []
            while not self.stop_requested:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                sock.settimeout(min(remaining, STOP_POLL_S))
                try:
                    data = sock.recv(65536)
                except TimeoutError:
                    continue
                datagrams.append(data if data.endswith(b"\n") else data + b"\n")
                last_data = time.monotonic()
            if datagrams:
                block = self.parser.feed(b"".join(datagrams))
                self.stats.malformed = self.parser.malformed
                if len(block):
                    yield self._count(block)
            if self.stop_requested:
                return
            if time.monotonic() - last_data > self.timeout_s:
                self.ended_quiet_s = self.timeout_s  # a quiet sender ends the run normally
                return
