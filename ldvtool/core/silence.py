"""Silent stretches of each beam: spans longer than ``max_gap_s`` without a valid sample.

The pipeline (:mod:`ldvtool.core.pipeline`) never interpolates across such a stretch, so the
beam is missing there; :class:`SilenceTracker` finds them while chunks stream past, so that a
command can report where and for how long a beam was lost.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ldvtool.core.model import BeamRows
from ldvtool.core.samples import BeamSamples
from ldvtool.errors import UnknownBeamError


@dataclass
class SilentStretch:
    """A stretch longer than ``max_gap_s`` without a valid sample of one beam.

    Attributes
    ----------
    beam:
        The beam id.
    t_from_s, t_to_s:
        Last valid sample before and first after the stretch, s (``t_to_s`` is NaN if the beam
        never came back; ``t_from_s`` is the recording start if it was silent from the start).
    """

    beam: int
    t_from_s: float
    t_to_s: float

    @property
    def duration_s(self) -> float:
        return float(self.t_to_s - self.t_from_s)


class SilenceTracker:
    """Finds silent stretches of each beam while chunks stream past (for reporting).

    Samples of beams that are not tracked are ignored.

    Parameters
    ----------
    beam_ids:
        The rig's beam ids.
    max_gap_s:
        Longest normal gap between valid samples of one beam, s.
    """

    def __init__(self, beam_ids: Iterable[int], max_gap_s: float) -> None:
        self.max_gap_s = float(max_gap_s)
        self.last_valid: dict[int, float] = {int(b): np.nan for b in beam_ids}
        self.stretches: list[SilentStretch] = []
        self.t_first = np.nan
        self.t_last = np.nan
        self._ids = np.array(sorted(self.last_valid), dtype=np.int64)
        self._rows = BeamRows(self._ids)

    def update(self, chunk: BeamSamples) -> None:
        if len(chunk) == 0:
            return
        if np.isnan(self.t_first):
            self.t_first = float(chunk.t_s[0])
        self.t_last = float(chunk.t_s[-1])
        index = self._index(chunk.beam)
        if index is not None:
            self._update_compiled(chunk, index)
            return
        sel = chunk.valid
        bv = chunk.beam[sel]
        if len(bv) == 0:
            return
        lo = int(bv.min())
        # small keys sort by radix (linear time) when narrowed to int16
        key = (bv - lo).astype(np.int16) if int(bv.max()) - lo < 1 << 15 else bv
        order = np.argsort(key, kind="stable")
        ts, bs = chunk.t_s[sel][order], bv[order]
        same = bs[1:] == bs[:-1]
        for k in np.flatnonzero(same & ((ts[1:] - ts[:-1]) > self.max_gap_s)):
            self.stretches.append(SilentStretch(int(bs[k]), float(ts[k]), float(ts[k + 1])))
        starts = np.flatnonzero(np.concatenate([[True], ~same]))
        ends = np.concatenate([starts[1:], [len(bs)]]) - 1
        for a, z in zip(starts, ends, strict=True):
            b = int(bs[a])
            if b not in self.last_valid:
                continue
            prev = self.last_valid[b]
            begin = self.t_first if np.isnan(prev) else prev
            if ts[a] - begin > self.max_gap_s:
                self.stretches.append(SilentStretch(b, float(begin), float(ts[a])))
            self.last_valid[b] = float(ts[z])

    def _index(self, beam: NDArray[np.int64]) -> NDArray[np.int64] | None:
        """Position of each id in the sorted ids; None if an id is not tracked."""
        if len(self._ids) == 0:
            return None
        try:
            return self._rows(beam)
        except UnknownBeamError:
            return None

    def _update_compiled(self, chunk: BeamSamples, index: NDArray[np.int64]) -> None:
        """One compiled pass over the chunk (every id tracked); the same stretches."""
        from ldvtool.core import _pipeline_kernels as kernels

        ids = self._ids
        last = np.array([self.last_valid[int(b)] for b in ids], dtype=np.float64)
        n = len(chunk)
        out_b = np.empty(n, dtype=np.int64)
        out_from = np.empty(n)
        out_to = np.empty(n)
        m = kernels.silence_scan(
            np.ascontiguousarray(chunk.t_s, dtype=np.float64),
            index,
            np.ascontiguousarray(chunk.valid, dtype=np.bool_),
            last,
            float(self.t_first),
            self.max_gap_s,
            out_b,
            out_from,
            out_to,
        )
        for k in range(m):
            self.stretches.append(
                SilentStretch(int(ids[out_b[k]]), float(out_from[k]), float(out_to[k]))
            )
        for b, x in zip(ids.tolist(), last.tolist(), strict=True):
            self.last_valid[b] = x

    def finish(self) -> list[SilentStretch]:
        """All stretches, including beams silent until the end; sorted by start time."""
        for b, last in self.last_valid.items():
            start = self.t_first if np.isnan(last) else last
            if not np.isnan(self.t_last) and self.t_last - start > self.max_gap_s:
                self.stretches.append(SilentStretch(b, float(start), float("nan")))
        self.stretches.sort(key=lambda s: (s.t_from_s, s.beam))
        return self.stretches
