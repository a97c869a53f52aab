"""The source interface and the checks every block of samples goes through.

A source delivers beam samples the way hardware does: in blocks, in time order, with times in
seconds from the start of acquisition. It is a context manager (the device is opened on
``__enter__`` and released on ``__exit__``, whatever happened) and an iterator of blocks::

    with source:
        for block in source.blocks():      # BeamSamples, each non-empty
            ...

A line source (stdin, udp) that stops delivering ends after its timeout, setting
:attr:`Source.ended_quiet_s`; a device error (a DAQ read timeout included) raises
:class:`~ldvtool.errors.SourceError`. A source that ends by itself (end of input on stdin, the
end of a finite simulation) simply stops iterating. So does a source whose :attr:`Source.stop_event`
is set (Ctrl-C, SIGTERM): sources never wait for data longer than :data:`STOP_POLL_S` without
looking at it, so a silent source stops at once instead of waiting for its timeout.
"""

from __future__ import annotations

import abc
import math
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from types import TracebackType

import numpy as np

from ldvtool.core.samples import BeamSamples
from ldvtool.errors import SourceError

#: A source waiting for data looks at its stop event at least this often, s.
STOP_POLL_S = 0.05


@dataclass
class SourceStats:
    """Counters a source keeps while it runs (shown in the live view and the summary).

    Attributes
    ----------
    samples:
        Beam samples delivered.
    invalid:
        Of those, samples marked invalid by the source (``valid = 0``).
    malformed:
        Input lines that could not be parsed and were skipped (line-protocol sources).
    overruns:
        Times the device buffer overflowed or data was lost (hardware sources).
    """

    samples: int = 0
    invalid: int = 0
    malformed: int = 0
    overruns: int = 0
    notes: list[str] = field(default_factory=list)


class Source(abc.ABC):
    """A stream of beam samples.

    Attributes
    ----------
    name:
        Short description for messages and metadata (``sim``, ``stdin``, ``udp:127.0.0.1:9000``).
    mode:
        ``time-division`` (one beam per sample time) or ``simultaneous`` (all beams per instant).
    nominal_rate_hz:
        Expected beam samples per second (all beams together), or ``None`` when unknown.
    rate_hz:
        Slots (beam samples) per second in time-division mode, sample instants per second in
        simultaneous mode (the calibration's ``slot_rate_hz`` or ``sample_rate_hz``); ``None``
        when unknown. Used to state the estimator's latency.
    stop_event:
        When set (by a signal handler, via
        :func:`~ldvtool.acquisition.run.run_measurement`'s ``stop``), :meth:`blocks` delivers
        what it has and ends within :data:`STOP_POLL_S`, even while no data arrives.
    """

    name: str = "source"
    mode: str = "time-division"
    nominal_rate_hz: float | None = None
    rate_hz: float | None = None

    def __init__(self) -> None:
        self.stats = SourceStats()
        #: Set when the source stopped because it reached its own ``duration_s``.
        self.ended_by_duration = False
        #: Set (to the timeout, s) when the source ended because no data came for that long.
        self.ended_quiet_s: float | None = None
        self.stop_event = threading.Event()

    @property
    def beam_ids(self) -> list[int] | None:
        """The beam ids this source delivers, or ``None`` if only the data will tell."""
        return None

    @property
    def stop_requested(self) -> bool:
        """Whether :attr:`stop_event` is set: :meth:`blocks` should end now."""
        return self.stop_event.is_set()

    def open(self) -> None:  # noqa: B027 - optional hook
        """Acquire the device or socket (called by ``__enter__``)."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release everything; safe to call twice (called by ``__exit__``)."""

    @abc.abstractmethod
    def blocks(self) -> Iterator[BeamSamples]:
        """Yield non-empty blocks of samples in time order until the source ends or
        :attr:`stop_event` is set.

        Raises :class:`~ldvtool.errors.SourceError` on a timeout or a device error.
        """

    def __enter__(self) -> Source:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _count(self, block: BeamSamples) -> BeamSamples:
        """Update the sample counters for ``block`` and return it."""
        self.stats.samples += len(block)
        self.stats.invalid += int(np.count_nonzero(~block.valid))
        return block


def check_source_matches_rig(source_ids: Sequence[int] | None, rig_ids: Sequence[int]) -> None:
    """Refuse a source whose beams are not the calibration's beams.

    Raises
    ------
    SourceError
        Naming the beams missing on either side.
    """
    if source_ids is None:
        return
    src, cal = set(int(i) for i in source_ids), set(int(i) for i in rig_ids)
    if src == cal:
        return
    parts = []
    if src - cal:
        parts.append(f"beams {sorted(src - cal)} are not in the calibration")
    if cal - src:
        parts.append(f"calibration beams {sorted(cal - src)} are not delivered by the source")
    raise SourceError(
        f"the source's beams {sorted(src)} do not match the calibration's {sorted(cal)}: "
        + "; ".join(parts)
    )


class BlockChecker:
    """Checks that samples arrive in time order, with known beam ids and finite values.

    One checker follows one stream; :meth:`check` raises :class:`SourceError` on the first
    bad sample, naming it (its time, beam and position in the stream).

    Parameters
    ----------
    known_ids:
        The calibration's beam ids.
    """

    def __init__(self, known_ids: Sequence[int]) -> None:
        self.known = np.asarray(sorted(int(i) for i in known_ids), dtype=np.int64)
        self.last_t_s = -math.inf
        self.count = 0

    def check(self, block: BeamSamples) -> None:
        """Validate ``block`` (M rows) against the stream so far; raise ``SourceError``.

        The error's ``good_rows`` attribute says how many leading rows of the block are fine
        (they may still be recorded before the run stops).
        """
        try:
            self._check(block)
        except SourceError as exc:
            k = getattr(exc, "good_rows", 0)
            if k:
                self.last_t_s = float(block.t_s[k - 1])
            self.count += k
            raise
        n = len(block)
        if n:
            self.last_t_s = float(block.t_s[-1])
        self.count += n

    def _bad(self, k: int, message: str) -> SourceError:
        err = SourceError(message)
        err.good_rows = k  # type: ignore[attr-defined]
        return err

    def _check(self, block: BeamSamples) -> None:
        n = len(block)
        if n == 0:
            return
        t = block.t_s
        v = block.velocity_mm_s
        pos = np.searchsorted(self.known, block.beam)
        pos = np.minimum(pos, len(self.known) - 1)
        prev = np.empty(n)
        prev[0] = self.last_t_s
        prev[1:] = t[:-1]
        problems = [
            (~np.isfinite(t), "time is not a finite number"),
            (~np.isfinite(v), "velocity is not a finite number"),
            (t < prev, "out of order"),
            (self.known[pos] != block.beam, "unknown beam"),
        ]
        first = n
        for mask, _ in problems:
            hits = np.flatnonzero(mask)
            if len(hits):
                first = min(first, int(hits[0]))
        if first == n:
            return
        k = first
        where = f"sample {self.count + k + 1}"
        if not np.isfinite(t[k]):
            raise self._bad(k, f"{where}: time is not a finite number")
        if not np.isfinite(v[k]):
            raise self._bad(
                k,
                f"{where} (t = {t[k]:.6f} s, beam {block.beam[k]}): "
                "velocity is not a finite number",
            )
        if t[k] < prev[k]:
            raise self._bad(
                k,
                f"samples out of order: {where} (beam {block.beam[k]}) has t = {t[k]:.6f} s "
                f"after t = {prev[k]:.6f} s",
            )
        raise self._bad(
            k,
            f"{where} (t = {t[k]:.6f} s): unknown beam id {block.beam[k]} "
            f"(the calibration has {self.known.tolist()})",
        )
