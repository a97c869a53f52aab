"""Acquisition timing: the mode and rate of a recording, the beam period, the default gap.

A recording is sampled in one of two modes: ``time-division`` (one beam per slot, ``rate_hz``
slots per second) or ``simultaneous`` (every beam at each instant, ``rate_hz`` instants per
second). :func:`acquisition_timing` tells which, and at what rate, from the first of:

1. the recording's own metadata (``mode`` with ``slot_rate_hz`` or ``sample_rate_hz``);
2. the calibration's ``acquisition`` section (the same keys);
3. the samples themselves: the median time between two samples of one beam, and whether rows
   share their times (simultaneous) or not (time-division).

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


def stated_timing(*sources: Mapping[str, Any]) -> AcquisitionTiming | None:
    """The mode and rate the first of ``sources`` states (a recording's metadata, a
    calibration's ``acquisition`` section), or None when none states both."""
    for src in sources:
        mode = src.get("mode")
        if mode == "time-division" and _positive(src.get("slot_rate_hz")):
            return AcquisitionTiming(mode, float(src["slot_rate_hz"]))
        if mode == "simultaneous" and _positive(src.get("sample_rate_hz")):
            return AcquisitionTiming(mode, float(src["sample_rate_hz"]))
    return None


def timing_from_samples(samples: BeamSamples, n_beams: int) -> AcquisitionTiming:
    """The mode and rate the samples themselves show (see the module docstring).

    Raises :class:`TimingError` when no beam has two samples at different times.
    """
    period = estimate_beam_period_s(samples)
    if not math.isfinite(period):
        raise TimingError("cannot tell the beam sampling period")
    mode = "time-division" if len(np.unique(samples.t_s)) == len(samples) else "simultaneous"
    return AcquisitionTiming(mode, n_beams / period if mode == "time-division" else 1.0 / period)


def acquisition_timing(
    metadata: Mapping[str, Any],
    acquisition: Mapping[str, Any],
    samples: BeamSamples,
    n_beams: int,
) -> AcquisitionTiming:
    """The recording's mode and rate: as its metadata state them, else as the calibration's
    ``acquisition`` section does, else from the samples (:func:`timing_from_samples`, which
    raises :class:`TimingError` when they cannot tell)."""
    stated = stated_timing(metadata, acquisition)
    return stated if stated is not None else timing_from_samples(samples, n_beams)


def _positive(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0
