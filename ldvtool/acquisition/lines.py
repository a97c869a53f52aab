"""The line protocol of the ``stdin`` and ``udp`` sources.

Any acquisition front end can feed ldvtool by sending text lines, one beam sample each::

    t_s,beam,velocity_mm_s[,valid]

``t_s`` is the sample time in seconds (float, non-decreasing), ``beam`` the integer beam id of
the calibration file, ``velocity_mm_s`` the velocity along the beam (mm/s, float) and the
optional ``valid`` is ``1`` (default) or ``0`` (the front end knows the signal was bad). Fields
are separated by commas; spaces around them are ignored. Empty lines, lines starting with
``#`` and a header line starting with ``t_s`` are ignored, as is a byte-order mark starting the
first line. Any other line that does not parse
(wrong number of fields, text in a number field, NaN or infinite numbers, ``valid`` not 0/1) is
counted as malformed and skipped. A UDP datagram may carry several lines.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from ldvtool.core.samples import BeamSamples


class LineParser:
    """Parses protocol lines into blocks; keeps the count of malformed lines.

    Bytes may arrive in arbitrary pieces (a pipe, a datagram): :meth:`feed` keeps an incomplete
    last line until the rest of it arrives.
    """

    def __init__(self) -> None:
        self.malformed = 0
        self.lines = 0
        self._partial = b""
        self._first = True  # the stream's first line may start with a byte-order mark

    def feed(self, data: bytes, final: bool = False) -> BeamSamples:
        """Parse the complete lines in ``data`` (plus what was kept from before).

        Parameters
        ----------
        data:
            Raw bytes; may end in the middle of a line.
        final:
            True at the end of the input: an incomplete last line is parsed too.
        """
        buf = self._partial + data
        parts = buf.split(b"\n")
        if final:
            self._partial = b""
        else:
            self._partial = parts.pop()
        return self.parse(parts)

    def parse(self, lines: Iterable[bytes | str]) -> BeamSamples:
        """Parse whole lines (without their newline) into samples (M rows, M <= lines)."""
        t: list[float] = []
        beam: list[int] = []
        vel: list[float] = []
        valid: list[bool] = []
        for raw in lines:
            line = raw.decode("utf-8", "replace") if isinstance(raw, bytes) else raw
            if self._first:
                self._first = False
                line = line.removeprefix("\ufeff")
            line = line.strip()
            if not line or line.startswith("#") or line.startswith("t_s"):
                continue
            self.lines += 1
            fields = line.split(",")
            if len(fields) not in (3, 4):
                self.malformed += 1
                continue
            try:
                ti = float(fields[0])
                bi = int(fields[1])
                vi = float(fields[2])
                ok = True
                if len(fields) == 4:
                    flag = fields[3].strip()
                    if flag not in ("0", "1"):
                        raise ValueError(flag)
                    ok = flag == "1"
            except ValueError:
                self.malformed += 1
                continue
            if not (math.isfinite(ti) and math.isfinite(vi)):
                self.malformed += 1
                continue
            t.append(ti)
            beam.append(bi)
            vel.append(vi)
            valid.append(ok)
        return BeamSamples(
            np.array(t, dtype=np.float64),
            np.array(beam, dtype=np.int64),
            np.array(vel, dtype=np.float64),
            np.array(valid, dtype=bool),
        )


def format_lines(block: BeamSamples) -> bytes:
    """The protocol text of ``block`` (for tests and for front ends written in Python)."""
    rows = [
        f"{t!r},{b},{v!r},{int(ok)}\n"
        for t, b, v, ok in zip(
            block.t_s.tolist(),
            block.beam.tolist(),
            block.velocity_mm_s.tolist(),
            block.valid.tolist(),
            strict=True,
        )
    ]
    return "".join(rows).encode()
