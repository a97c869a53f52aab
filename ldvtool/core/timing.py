"""Acquisition timing: the mode and rate of a recording, the beam period, the default gap.

A recording is sampled in one of two modes: ``time-division`` (one beam per slot, ``rate_hz``
slots per second) or ``simultaneous`` (every beam at each instant, ``rate_hz`` instants per
second). :func:`acquisition_timing` tells which, and at what rate, from the first of:

1. the recording's own metadata (``mode`` with ``slot_rate_hz`` or ``sample_rate_hz``);
2. the calibration's ``acquisition`` section (the same keys);
3. the samples themselves: the median time between two samples of one beam, and whether rows
   share their times (simultaneous) or not (time-division).

A mode the recording states wins: when it states no rate, the calibration's rate is taken only
if the calibration states the same mode, else the rate comes from the samples (in that mode).

Pure functions: the metadata are passed in as dictionaries, the samples as arrays.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np

from ldvtool.core.samples import BeamSamples

#: Default ``max_gap_s`` in beam periods: one lost sample is bridged, two are not.
DEFAULT_GAP_PERIODS = 2.5
#: A stated rate agrees with the samples when the beam periods differ by less than this fraction.
RATE_TOLERANCE = 0.05


class TimingError(ValueError):
    """The samples do not tell their timing (no beam has two samples at different times)."""


class AcquisitionTiming(NamedTuple):
    """How a recording was sampled.

    Attributes
    ----------
    mode:
        ``time-division`` or ``simultaneous``.
    rate_hz:
        Time-division: beam slots per second; simultaneous: sample instants per second, Hz.
    """

    mode: str
    rate_hz: float


def beam_period_s(n_beams: int, mode: str, rate_hz: float) -> float:
    """Time between two samples of one beam, s: ``N / slot_rate`` or ``1 / sample_rate``."""
    return n_beams / rate_hz if mode == "time-division" else 1.0 / rate_hz


def default_max_gap_s(n_beams: int, mode: str, rate_hz: float) -> float:
    """``DEFAULT_GAP_PERIODS`` beam periods (see :func:`beam_period_s`), s."""
    return DEFAULT_GAP_PERIODS * beam_period_s(n_beams, mode, rate_hz)


def estimate_beam_period_s(samples: BeamSamples) -> float:
    """Median time between consecutive samples of the same beam, s (NaN if none)."""
    periods = []
    for b in np.unique(samples.beam):
        t = samples.t_s[samples.beam == b]
        if len(t) > 1:
            periods.append(np.diff(t))
    if not periods:
        return float("nan")
    d = np.concatenate(periods)
    d = d[d > 0]
    return float(np.median(d)) if len(d) else float("nan")


#: The metadata key of each mode's rate.
_RATE_KEYS = {"time-division": "slot_rate_hz", "simultaneous": "sample_rate_hz"}


def stated_timing(*sources: Mapping[str, Any]) -> AcquisitionTiming | None:
    """The mode and rate ``sources`` state (a recording's metadata, a calibration's
    ``acquisition`` section), or None when none states both.

    The first source stating a mode decides it; its rate is the first one stated by a source
    of that mode (a source stating another mode is passed over).
    """
    mode = None
    for src in sources:
        m = src.get("mode")
        if m not in _RATE_KEYS or (mode is not None and m != mode):
            continue
        mode = m
        if _positive(src.get(_RATE_KEYS[m])):
            return AcquisitionTiming(m, float(src[_RATE_KEYS[m]]))
    return None


def timing_from_samples(
    samples: BeamSamples, n_beams: int, mode: str | None = None
) -> AcquisitionTiming:
    """The mode and rate the samples themselves show (see the module docstring); with
    ``mode``, the rate in that mode that gives the samples' beam period.

    Raises :class:`TimingError` when no beam has two samples at different times.
    """
    period = estimate_beam_period_s(samples)
    if not math.isfinite(period):
        raise TimingError("cannot tell the beam sampling period")
    if mode not in _RATE_KEYS:
        unique = len(np.unique(samples.t_s)) == len(samples)
        mode = "time-division" if unique else "simultaneous"
    return AcquisitionTiming(mode, n_beams / period if mode == "time-division" else 1.0 / period)


class TimingMismatch(NamedTuple):
    """A stated timing that the samples contradict (:func:`timing_mismatch`).

    Attributes
    ----------
    stated:
        The mode and rate stated (by a recording's metadata or a calibration).
    measured:
        The stated mode at the rate that gives the samples' own beam period.
    period_s:
        The samples' beam period (:func:`estimate_beam_period_s`), s.
    stated_by:
        Who stated it: ``the recording`` or ``the calibration`` (:func:`checked_timing`).
    """

    stated: AcquisitionTiming
    measured: AcquisitionTiming
    period_s: float
    stated_by: str = "the recording"

    @property
    def message(self) -> str:
        """``the recording states 750 Hz (time-division) but the samples of each beam are 4 ms
        apart: using 1500 Hz``."""
        return (
            f"{self.stated_by} states {self.stated.rate_hz:g} Hz ({self.stated.mode}) but the "
            f"samples of each beam are {self.period_s * 1e3:.6g} ms apart: "
            f"using {self.measured.rate_hz:.6g} Hz"
        )


def timing_mismatch(
    stated: AcquisitionTiming,
    samples: BeamSamples,
    n_beams: int,
    *,
    tolerance: float = RATE_TOLERANCE,
) -> TimingMismatch | None:
    """Compare a stated timing with the samples' own: the mismatch when their beam periods
    (:func:`beam_period_s`, :func:`estimate_beam_period_s`) differ by more than ``tolerance``
    (a fraction of the measured period), else None (also when the samples cannot tell).

    750 Hz stated for a time-division recording sampled at 1500 Hz gives a mismatch whose
    ``measured`` timing is time-division at 1500 Hz.
    """
    period = estimate_beam_period_s(samples)
    if not math.isfinite(period):
        return None
    expected = beam_period_s(n_beams, stated.mode, stated.rate_hz)
    if abs(expected - period) <= tolerance * period:
        return None
    rate = n_beams / period if stated.mode == "time-division" else 1.0 / period
    return TimingMismatch(stated, AcquisitionTiming(stated.mode, rate), period)


def checked_timing(
    metadata: Mapping[str, Any],
    acquisition: Mapping[str, Any],
    samples: BeamSamples,
    n_beams: int,
) -> tuple[AcquisitionTiming, TimingMismatch | None]:
    """The timing to use for a recording, and the stated timing the samples contradict.

    :func:`acquisition_timing`, checked with :func:`timing_mismatch`: when the rate stated by
    the recording's metadata or the calibration disagrees with the samples' own beam period,
    the samples' timing is returned with the mismatch (for the caller to warn of), so that
    the same samples give the same twists whatever a file says of them.
    """
    timing = acquisition_timing(metadata, acquisition, samples, n_beams)
    mismatch = timing_mismatch(timing, samples, n_beams)
    if mismatch is None:
        return timing, None
    by = "the recording" if stated_timing(metadata) is not None else "the calibration"
    return mismatch.measured, mismatch._replace(stated_by=by)


def acquisition_timing(
    metadata: Mapping[str, Any],
    acquisition: Mapping[str, Any],
    samples: BeamSamples,
    n_beams: int,
) -> AcquisitionTiming:
    """The recording's mode and rate: as its metadata state them, else as the calibration's
    ``acquisition`` section does (:func:`stated_timing`: a mode the recording states wins),
    else from the samples (:func:`timing_from_samples`, in the mode the recording states if
    it states one; it raises :class:`TimingError` when they cannot tell)."""
    stated = stated_timing(metadata, acquisition)
    if stated is not None:
        return stated
    return timing_from_samples(samples, n_beams, metadata.get("mode"))


def _positive(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0
