"""Publishing twists over UDP (``ldvtool measure --udp-out HOST:PORT``), for closed-loop use.

One datagram per twist, a UTF-8 JSON object on one line::

    {"seq": 41, "t_s": 0.0273333, "ok": true,
     "wx_rad_s": 0.0123, "wy_rad_s": -0.0045, "wz_rad_s": 0.0001,
     "vx_mm_s": 12.5, "vy_mm_s": -3.25, "vz_mm_s": 0.75}

``seq`` counts twists from 0 (a gap in it means a lost datagram), ``t_s`` is the estimate's
time (s, the source's clock), the six components are the twist at the calibration's
computation origin (rad/s, mm/s) and ``ok`` is false (with ``null`` components) where the
sample could not be estimated. Sending never blocks the measurement: a datagram the network
cannot take is dropped and counted.
"""

from __future__ import annotations

import json
import socket

import numpy as np

from ldvtool.core.model import DOF_COLUMNS
from ldvtool.core.samples import TwistSeries
from ldvtool.errors import OptionError


def parse_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` -> ``(host, port)``; raises :class:`OptionError`."""
    host, sep, port_text = text.rpartition(":")
    if not sep or not host or not port_text.isdigit() or not 0 < int(port_text) < 65536:
        raise OptionError(f"--udp-out must be HOST:PORT (port 1-65535), got {text!r}")
    return host.strip("[]"), int(port_text)


def twist_packet(seq: int, t_s: float, twist: np.ndarray, ok: bool) -> bytes:
    """The JSON datagram of one twist (see the module docstring)."""
    obj: dict[str, object] = {"seq": int(seq), "t_s": float(t_s), "ok": bool(ok)}
    for name, value in zip(DOF_COLUMNS, twist.tolist(), strict=True):
        obj[name] = value if ok else None
    return json.dumps(obj, separators=(",", ":")).encode()


class TwistPublisher:
    """Sends each twist as one JSON datagram to ``(host, port)``.

    Attributes
    ----------
    sent, dropped:
        Datagrams sent, and those the socket refused (buffer full, no route).
    """

    def __init__(self, host: str, port: int) -> None:
        self.address = (host, int(port))
        try:
            infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
            family = infos[0][0]
            self._sock = socket.socket(family, socket.SOCK_DGRAM)
            self._sock.setblocking(False)
            self._sock.connect(infos[0][4])
        except OSError as exc:
            raise OptionError(f"--udp-out {host}:{port}: {exc.strerror or exc}") from exc
        self.seq = 0
        self.sent = 0
        self.dropped = 0

    def publish(self, series: TwistSeries) -> None:
        """Send every row of ``series`` (K datagrams)."""
        for t, X, ok in zip(series.t_s.tolist(), series.twist, series.ok.tolist(), strict=True):
            packet = twist_packet(self.seq, t, X, ok)
            self.seq += 1
            try:
                self._sock.send(packet)
                self.sent += 1
            except OSError:
                # no reader yet (ECONNREFUSED), or the buffer is full: never stall the loop
                self.dropped += 1

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> TwistPublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
