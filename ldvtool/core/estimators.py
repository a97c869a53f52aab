"""The twist estimators by name, behind the streaming-estimator interface.

- ``interp``: :class:`~ldvtool.core.streaming.InterpolationEstimator`, the paper's pipeline
  (Sec. 3.5, Fig. 6), optionally behind the speckle-spike test (:class:`DespikedEstimator`).
- ``kalman``: :class:`KalmanEstimator`, the causal twist filter of :mod:`ldvtool.core.kalman`:
  one estimate per sample (per instant for simultaneous acquisition) with no added latency,
  and its covariance.
- ``smoother``: :class:`SmootherEstimator`, the filter plus the backward (RTS) pass, for
  offline use (``replay``): its estimates come out a block plus ``lookahead_s`` late.

:data:`ESTIMATORS` lists them; :func:`make_estimator` builds one by name, and
:func:`build_estimator` builds one from the command line's settings (:class:`EstimatorSpec`),
the one dispatch of ``measure`` and ``replay``. A new estimator implements
:class:`~ldvtool.core.streaming.StreamingEstimator` and is added to :data:`ESTIMATORS`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ldvtool._arrays import FloatArray, IntArray
from ldvtool.core.kalman import FilterResult, FixedIntervalSmoother, KalmanSettings, TwistKalman
from ldvtool.core.model import Rig
from ldvtool.core.samples import BeamSamples, TwistSeries
from ldvtool.core.streaming import InterpolationEstimator, StreamingEstimator


def _empty_series(origin_mm: FloatArray) -> TwistSeries:
    return TwistSeries(np.zeros(0), np.zeros((0, 6)), origin_mm, np.zeros(0, dtype=bool))


def _join(parts: list[TwistSeries], origin_mm: FloatArray, with_cov: bool) -> TwistSeries:
    parts = [p for p in parts if len(p)]
    if not parts:
        return _empty_series(origin_mm)
    cov = None
    if with_cov and all(p.covariance is not None for p in parts):
        cov = np.concatenate([p.covariance for p in parts])  # type: ignore[misc]
    return TwistSeries(
        np.concatenate([p.t_s for p in parts]),
        np.concatenate([p.twist for p in parts]),
        origin_mm,
        np.concatenate([p.ok for p in parts]),
        cov,
    )


class _KalmanBase(StreamingEstimator):
    """Common parts: instants, the 'all beams seen' flag, counters."""

    def __init__(
        self,
        rig: Rig,
        mode: str = "time-division",
        rate_hz: float | None = None,
        sigma_mm_s: ArrayLike = 1.0,
        settings: KalmanSettings | None = None,
        covariance: bool = True,
    ) -> None:
        super().__init__(rig, mode, rate_hz)
        self.settings = settings or KalmanSettings()
        n = rig.n_beams
        self.sigma_mm_s = np.broadcast_to(np.asarray(sigma_mm_s, dtype=np.float64), (n,)).copy()
        self.covariance = covariance
        self._seen = np.zeros(n, dtype=bool)  # beams that have updated the filter
        self.n_rejected = 0
        self.n_invalid = 0
        self._held: TwistSeries | None = None  # simultaneous: an instant not yet complete
        self._held_rows = 0

    def metadata(self) -> dict[str, Any]:
        md = super().metadata()
        md.update(
            {
                "model": self.settings.model,
                "process_psd": self.settings.psd().tolist(),
                "gate_sigma": self.settings.gate,
                "huber_sigma": self.settings.huber,
                "beam_noise_mm_s": self.sigma_mm_s.tolist(),
                "rejected": self.n_rejected,
                "invalid": self.n_invalid,
            }
        )
        return md

    def _to_series(self, res: FilterResult, rows: IntArray) -> TwistSeries:
        """Estimates as a series, ``ok`` once every beam has updated the filter at least once.

        In simultaneous acquisition only the last row of each sample time is output, and an
        instant whose samples are not all in yet is held back until the next block shows
        whether more of its samples follow.
        """
        m = len(res.t_s)
        ok = np.ones(m, dtype=bool)
        if m and not self._seen.all():
            used = np.flatnonzero(res.used)
            first_use = np.full(self.rig.n_beams, -1, dtype=np.int64)
            for b in np.flatnonzero(~self._seen):
                hit = used[rows[used] == b]
                first_use[b] = hit[0] if hit.size else m
            ok[: int(first_use.max())] = False
            self._seen |= first_use < m
        cov = res.covariance if self.covariance else None
        X = res.twist
        if not ok.all():  # before every beam has been seen the twist is not determined
            X = X.copy()
            X[~ok] = np.nan
            if cov is not None:
                cov = cov.copy()
                cov[~ok] = np.nan
        series = TwistSeries(res.t_s, X, self.origin_mm, ok, cov)
        if self.mode != "simultaneous":
            self.stats.estimates += m
            return series
        keep = np.zeros(m, dtype=bool)
        if m:
            keep[:-1] = res.t_s[1:] != res.t_s[:-1]
            keep[-1] = True
        out = [_select(series, keep)]
        held, self._held = self._held, None
        if held is not None and (m == 0 or res.t_s[0] != held.t_s[0]):
            out.insert(0, held)  # no more samples of the held instant came: it is complete
        if m:
            n_last = int(np.count_nonzero(res.t_s == res.t_s[-1]))
            if held is not None and held.t_s[0] == res.t_s[-1]:
                n_last += self._held_rows
            if n_last < self.rig.n_beams:
                last = np.zeros(m, dtype=bool)
                last[-1] = True
                self._held, self._held_rows = _select(series, last), n_last
                out[-1] = _select(out[-1], np.arange(len(out[-1])) < len(out[-1]) - 1)
        joined = _join(out, self.origin_mm, self.covariance)
        self.stats.estimates += len(joined)
        return joined

    def _flush(self) -> TwistSeries:
        held, self._held = self._held, None
        if held is None:
            return _empty_series(self.origin_mm)
        self.stats.estimates += 1
        return held


def _select(series: TwistSeries, mask: NDArray[np.bool_]) -> TwistSeries:
    cov = series.covariance[mask] if series.covariance is not None else None
    return TwistSeries(series.t_s[mask], series.twist[mask], series.origin_mm, series.ok[mask], cov)


class KalmanEstimator(_KalmanBase):
    """Causal Kalman filter over the twist (no added latency; see :mod:`ldvtool.core.kalman`).

    Time-division: one estimate right after each sample. Simultaneous: one per instant, once
    all of its samples are in.

    Parameters
    ----------
    rig, mode, rate_hz:
        See :class:`~ldvtool.core.streaming.StreamingEstimator`.
    sigma_mm_s:
        Beam noise 1-sigma, scalar or (N,), mm/s.
    settings:
        Process model, process noise, gates (:class:`~ldvtool.core.kalman.KalmanSettings`).
    covariance:
        Attach each estimate's (6, 6) covariance to the output series.
    """

    name = "kalman"

    def __init__(self, rig: Rig, **kwargs: Any) -> None:
        super().__init__(rig, **kwargs)
        self.filter = TwistKalman(rig.matrix(), self.sigma_mm_s, self.settings)

    def update(self, block: BeamSamples) -> TwistSeries:
        self.stats.samples += len(block)
        rows = self.rig.rows_of(block.beam)
        res = self.filter.update(rows, block.t_s, block.velocity_mm_s, block.valid, self.covariance)
        self.n_rejected = self.filter.n_rejected
        self.n_invalid = self.filter.n_invalid
        return self._to_series(res, rows)

    def finish(self) -> TwistSeries:
        return self._flush()


class SmootherEstimator(_KalmanBase):
    """Forward filter plus backward (Rauch-Tung-Striebel) pass, for offline use.

    Same parameters as :class:`KalmanEstimator`. Estimates are released a block plus
    ``settings.lookahead_s`` after their time, so this is for ``replay``, not for live use.
    """

    name = "smoother"

    def __init__(self, rig: Rig, **kwargs: Any) -> None:
        super().__init__(rig, **kwargs)
        self.smoother = FixedIntervalSmoother(
            rig.matrix(), self.sigma_mm_s, self.settings, self.covariance
        )
        self._rows_pending = np.zeros(0, dtype=np.int64)

    @property
    def latency_s(self) -> float:
        return float("inf")

    def _emit(self, res: FilterResult) -> TwistSeries:
        m = len(res.t_s)
        rows = self._rows_pending[:m]
        self._rows_pending = self._rows_pending[m:]
        self.n_rejected = self.smoother.n_rejected
        self.n_invalid = self.smoother.n_invalid
        return self._to_series(res, rows)

    def update(self, block: BeamSamples) -> TwistSeries:
        self.stats.samples += len(block)
        rows = self.rig.rows_of(block.beam)
        self._rows_pending = np.concatenate([self._rows_pending, rows])
        return self._emit(self.smoother.push(rows, block.t_s, block.velocity_mm_s, block.valid))

    def finish(self) -> TwistSeries:
        last = self._emit(self.smoother.finish())
        return _join([last, self._flush()], self.origin_mm, self.covariance)


#: The estimators by name (``--estimator NAME``).
ESTIMATORS: dict[str, type[StreamingEstimator]] = {
    "interp": InterpolationEstimator,
    "kalman": KalmanEstimator,
    "smoother": SmootherEstimator,
}


def make_estimator(name: str, rig: Rig, **kwargs: Any) -> StreamingEstimator:
    """Build the estimator ``name`` of :data:`ESTIMATORS` with its keyword arguments
    (``ValueError`` for an unknown name)."""
    try:
        cls = ESTIMATORS[name]
    except KeyError:
        raise ValueError(
            f"unknown estimator {name!r}; expected one of {', '.join(sorted(ESTIMATORS))}"
        ) from None
    return cls(rig, **kwargs)


@dataclass(frozen=True)
class EstimatorSpec:
    """An estimator and its settings, as ``--estimator`` and its options give them.

    Attributes
    ----------
    name:
        A key of :data:`ESTIMATORS`.
    beam_noise_mm_s:
        1-sigma noise of each beam the estimator assumes, mm/s (None: the caller measures or
        assumes one, and passes it to :func:`build_estimator`).
    bandwidth_hz:
        kalman/smoother: how fast the motion changes, Hz (sets the process noise).
    model:
        kalman/smoother process model: ``ca`` (constant acceleration) or ``cv``.
    gate:
        Outlier test threshold, sigmas (inf: off): kalman's and smoother's innovation test,
        the speckle-spike test in front of interp.
    covariance:
        Attach each estimate's covariance (the twist table's 1-sigma columns).
    robust:
        interp: solve the rows of more than six beams robustly
        (:func:`~ldvtool.core.robust.solve_rows_robust`, with the beam noise
        :func:`build_estimator` is given), so that a beam that does not fit the others is
        left out; rows of six beams are solved as without. Not for kalman and smoother.
    """

    name: str
    beam_noise_mm_s: float | None
    bandwidth_hz: float
    model: str
    gate: float
    covariance: bool
    robust: bool = False

    def kalman_settings(self) -> KalmanSettings:
        """kalman's and smoother's settings: process model and noise, gate."""
        from ldvtool.core.kalman import process_noise_from_motion

        q = process_noise_from_motion(self.model, bandwidth_hz=self.bandwidth_hz)
        return KalmanSettings(model=self.model, process_psd=tuple(q), gate=self.gate)

    @property
    def method(self) -> str:
        """The method in words (a twist table's ``method``)."""
        if self.name == "interp" and self.robust:
            return (
                "interpolation pipeline (Sec. 3.5, Fig. 6), least squares (Eq. 6); rows of more "
                "than six beams by a Huber fit with studentised elimination"
            )
        if self.name == "interp":
            return "interpolation pipeline (Sec. 3.5, Fig. 6), least squares (Eq. 6)"
        what = (
            "Kalman filter over the twist"
            if self.name == "kalman"
            else "Kalman filter and Rauch-Tung-Striebel smoother"
        )
        return f"{what} ({self.model} model, {self.bandwidth_hz:g} Hz bandwidth)"


def build_estimator(
    spec: EstimatorSpec,
    rig: Rig,
    mode: str,
    rate_hz: float | None,
    sigma_mm_s: ArrayLike,
    max_gap_s: float | None = None,
    *,
    batch: bool = False,
) -> StreamingEstimator:
    """The estimator of ``spec`` for a source (interp gets the spike test in front).

    ``interp`` is the paper's pipeline (every beam's value at each sample time, interpolated
    across gaps up to ``max_gap_s``, then one solve per sample time; robust with
    ``spec.robust``), behind :class:`DespikedEstimator` when ``spec.gate`` is finite.
    ``kalman`` filters the twist sample by sample with ``spec``'s settings, and ``smoother``
    adds a backward pass (replay). ``ValueError`` for ``spec.robust`` with either of them.

    Parameters
    ----------
    spec:
        The estimator and its settings.
    rig, mode, rate_hz:
        See :class:`~ldvtool.core.streaming.StreamingEstimator`.
    sigma_mm_s:
        Beam noise 1-sigma, scalar or (N,) in the rig's beam order, mm/s.
    max_gap_s:
        interp: longest gap interpolated across, s (default 2.5 beam periods).
    batch:
        interp: release the estimates in blocks, for throughput (``replay``; see
        :class:`~ldvtool.core.streaming.InterpolationEstimator`).
    """
    kwargs: dict[str, Any] = {"mode": mode, "rate_hz": rate_hz}
    if spec.name == "interp":
        inner = make_estimator(
            "interp",
            rig,
            **kwargs,
            max_gap_s=max_gap_s,
            batch=batch,
            covariance=spec.covariance,
            sigma_mm_s=sigma_mm_s,
            robust_sigma_mm_s=sigma_mm_s if spec.robust else None,
        )
        if math.isinf(spec.gate):
            return inner
        return DespikedEstimator(inner, sigma_mm_s, spec.gate)
    if spec.robust:
        raise ValueError(f"the robust solve is interp's, not {spec.name}'s")
    kwargs.update(
        sigma_mm_s=sigma_mm_s, settings=spec.kalman_settings(), covariance=spec.covariance
    )
    return make_estimator(spec.name, rig, **kwargs)


class DespikedEstimator(StreamingEstimator):
    """Any estimator behind the per-beam spike test of :mod:`ldvtool.core.despike`.

    Samples the test rejects are passed on marked invalid, so the estimator leaves them out
    (the paper's pipeline interpolates across them as across a detected dropout).

    Parameters
    ----------
    inner:
        The estimator (built for the same rig).
    sigma_mm_s:
        Beam noise 1-sigma, scalar or (N,) in the rig's beam order, mm/s.
    threshold:
        Test threshold, sigmas.
    """

    def __init__(self, inner: StreamingEstimator, sigma_mm_s: ArrayLike, threshold: float) -> None:
        from ldvtool.core.despike import Despiker

        super().__init__(inner.rig, inner.mode, inner.rate_hz)
        self.inner = inner
        self.name = inner.name
        self.stats = inner.stats
        self.despiker = Despiker(inner.rig.ids, sigma_mm_s, threshold)

    @property
    def latency_slots(self) -> int:
        return self.inner.latency_slots

    @property
    def latency_s(self) -> float:
        return self.inner.latency_s

    @property
    def n_rejected(self) -> int:
        return self.despiker.n_rejected

    def metadata(self) -> dict[str, Any]:
        md = self.inner.metadata()
        md.update(
            {
                "spike_test_sigma": self.despiker.threshold,
                "beam_noise_mm_s": self.despiker.sigma.tolist(),
                "rejected": self.despiker.n_rejected,
            }
        )
        return md

    def update(self, block: BeamSamples) -> TwistSeries:
        return self.inner.update(self.despiker.apply(block))

    def finish(self) -> TwistSeries:
        return self.inner.finish()
