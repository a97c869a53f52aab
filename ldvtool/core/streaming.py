"""Streaming twist estimators: the paper's pipeline, incremental and in bounded memory.

An estimator takes blocks of beam samples as they arrive and returns the estimates that became
final with each block (:class:`StreamingEstimator`)::

    est = make_estimator("interp", rig, mode="time-division", rate_hz=1500.0)
    for block in blocks:                 # BeamSamples, in time order
        twists = est.update(block)       # TwistSeries: 0 or more new estimates
    twists = est.finish()                # the estimates still waiting for samples

Every estimator states its algorithmic latency (:attr:`StreamingEstimator.latency_s`): how long
after its time an estimate can be made, because of the samples it waits for. The estimators
are listed by name in :data:`ldvtool.core.estimators.ESTIMATORS` (``--estimator NAME`` of
``measure`` and ``replay``), which :func:`ldvtool.core.estimators.make_estimator` builds.

The ``interp`` estimator is the paper's pipeline (Sec. 3.5, Fig. 6), computed exactly as the
batch pipeline of :mod:`ldvtool.core.pipeline` (``replay``) computes it, so that on the same
samples both give the same twists; see :class:`InterpolationEstimator`. With ``batch=True`` it
releases its estimates in blocks computed by that batch pipeline, for throughput (``replay``).
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ldvtool._arrays import BoolArray, FloatArray, IntArray
from ldvtool.core.model import Rig
from ldvtool.core.samples import BeamSamples, TwistSeries
from ldvtool.core.solver import solve_rows


@dataclass
class EstimatorStats:
    """Counters of an estimator.

    Attributes
    ----------
    estimates:
        Rows output so far.
    not_estimated:
        Of those, rows flagged ``ok = False`` (too few valid beams).
    samples:
        Beam samples taken in.
    """

    estimates: int = 0
    not_estimated: int = 0
    samples: int = 0


class StreamingEstimator(abc.ABC):
    """A causal twist estimator fed block by block.

    Subclasses implement :meth:`update` and :meth:`finish`; both return a
    :class:`~ldvtool.core.samples.TwistSeries` (possibly empty) of the estimates made final, in
    time order, at :attr:`origin_mm`. The input must be in time order with the rig's beam ids
    (``ldvtool.acquisition.base.BlockChecker`` checks it; an id the rig does not have raises
    :class:`~ldvtool.errors.UnknownBeamError`); memory stays bounded however long the stream.

    Parameters
    ----------
    rig:
        Beams (rows of A) and the computation origin c.
    mode:
        ``time-division`` or ``simultaneous``.
    rate_hz:
        The source's rate: slots (beam samples) per second in time-division mode, sample
        instants per second in simultaneous mode (the calibration's ``slot_rate_hz`` or
        ``sample_rate_hz``); used to state the latency (``None``: unknown).
    """

    #: The name of the estimator (``--estimator``).
    name: str = ""

    def __init__(self, rig: Rig, mode: str = "time-division", rate_hz: float | None = None):
        if mode not in ("time-division", "simultaneous"):
            raise ValueError(f"mode must be time-division or simultaneous, got {mode!r}")
        self.rig = rig
        self.mode = mode
        self.rate_hz = rate_hz
        self.origin_mm = np.array(rig.origin_mm, dtype=np.float64)
        self.stats = EstimatorStats()

    @property
    def latency_slots(self) -> int:
        """Algorithmic latency in sample periods of the source (``1 / rate_hz``)."""
        return 0

    @property
    def latency_s(self) -> float:
        """Algorithmic latency, s: how long after its time stamp an estimate can be made."""
        if self.latency_slots == 0:
            return 0.0
        if self.rate_hz:
            return self.latency_slots / self.rate_hz
        return math.nan

    @abc.abstractmethod
    def update(self, block: BeamSamples) -> TwistSeries:
        """Take a block (M rows) and return the estimates that became final (K rows)."""

    @abc.abstractmethod
    def finish(self) -> TwistSeries:
        """The end of the stream: return the estimates still pending (K rows)."""

    def metadata(self) -> dict[str, Any]:
        """What a twist file should say about the estimator."""
        return {
            "estimator": self.name,
            "latency_slots": self.latency_slots,
            "latency_s": self.latency_s,
        }

    def _series(
        self, t: FloatArray, X: FloatArray, ok: BoolArray, n_used: IntArray | None = None
    ) -> TwistSeries:
        self.stats.estimates += len(t)
        self.stats.not_estimated += int(np.count_nonzero(~ok))
        return TwistSeries(t, X, self.origin_mm, ok, n_used=n_used)


#: The interpolation estimator trims its memory after at least this many released rows.
TRIM_MIN_ROWS = 64


class InterpolationEstimator(StreamingEstimator):
    """The paper's interpolation pipeline (Sec. 3.5, Fig. 6), incremental, minimum latency.

    The estimates are those of the batch pipeline's exact definition
    (:mod:`ldvtool.core.pipeline`): one twist per distinct sample time ``t_k``; each beam's
    value at ``t_k`` is its valid sample at ``t_k``, or the linear interpolation between its
    last valid sample at or before and its first valid sample after ``t_k`` when those are at
    most ``max_gap_s`` apart, or missing; then Eq. 6 with the beams present (``ok = False``
    when they do not determine the twist). The very functions of the batch pipeline
    (:func:`~ldvtool.core.pipeline.beam_values_at`, :func:`~ldvtool.core.solver.solve_rows`,
    or :func:`~ldvtool.core.robust.solve_rows_robust` with ``robust_sigma_mm_s``) compute
    them, on the samples held here, so the numbers are bit for bit the same.

    What differs is *when* an estimate is released: as soon as no later sample can change it,
    i.e. when, for every beam, the sample after ``t_k`` has arrived, or the beam has no valid
    sample before ``t_k`` within ``max_gap_s`` of the newest sample seen, or more than
    ``max_gap_s`` has passed since its last valid sample (it will be missing). In time-division
    that is N - 1 slots after ``t_k`` (five slots for six beams); in simultaneous acquisition,
    as soon as every beam of the instant has arrived.

    Memory holds the pending samples, per beam the valid sample before them, and the rows
    released since the last trim (trimming runs once as many rows were released as are kept,
    and at least :data:`TRIM_MIN_ROWS`): bounded by about twice ``max_gap_s`` of data plus one
    block, however long the stream.

    With ``batch=True`` the estimates are released in blocks instead, once they are
    ``max_gap_s`` older than the newest sample, each block computed by the batch pipeline's
    single compiled pass (:class:`~ldvtool.core.pipeline.InterpolationPipeline`): the same
    twists bit for bit, several times faster, each a little later (the stated latency is the
    algorithm's, the same either way). That is how ``replay`` runs it; ``measure`` releases
    every estimate as soon as it is final.

    Parameters
    ----------
    rig, mode, rate_hz:
        See :class:`StreamingEstimator`.
    max_gap_s:
        Longest span between two valid samples of a beam that is interpolated across, s.
        Default: :func:`ldvtool.core.timing.default_max_gap_s` (2.5 beam periods), which
        needs ``rate_hz``.
    robust_sigma_mm_s:
        See :class:`~ldvtool.core.pipeline.InterpolationPipeline` (``None``: least squares).
    batch:
        Release the estimates in blocks (see above).
    covariance:
        Attach each estimate's (6, 6) covariance, that of the least squares with every beam
        (:func:`ldvtool.core.solver.covariance` with ``sigma_mm_s``), NaN for the rows solved
        with fewer beams.
    sigma_mm_s:
        Beam noise 1-sigma for ``covariance``, scalar or (N,) in the rig's beam order, mm/s.
    """

    name = "interp"

    def __init__(
        self,
        rig: Rig,
        mode: str = "time-division",
        rate_hz: float | None = None,
        max_gap_s: float | None = None,
        robust_sigma_mm_s: ArrayLike | None = None,
        batch: bool = False,
        covariance: bool = False,
        sigma_mm_s: ArrayLike = 1.0,
    ) -> None:
        from ldvtool.core.pipeline import InterpolationPipeline
        from ldvtool.core.timing import default_max_gap_s

        super().__init__(rig, mode, rate_hz)
        n = rig.n_beams
        if max_gap_s is None:
            if not rate_hz:
                raise ValueError("max_gap_s or rate_hz is needed")
            max_gap_s = default_max_gap_s(n, mode, rate_hz)
        # the batch pipeline's checks and solver, so that both compute the same numbers
        pipe = InterpolationPipeline(rig, max_gap_s, robust_sigma_mm_s=robust_sigma_mm_s)
        self.max_gap_s = pipe.max_gap_s
        self.solver = pipe.solver
        self.robust_sigma_mm_s = pipe.robust_sigma_mm_s
        self._pipe = pipe if batch else None
        self._cov: FloatArray | None = None
        if covariance:
            from ldvtool.core.solver import covariance as full_covariance

            sigma = np.broadcast_to(np.asarray(sigma_mm_s, dtype=np.float64), (n,))
            self._cov = full_covariance(rig.matrix(), sigma)
        self.n = n
        # the samples still needed; rows from index ``_next`` on are not yet estimated
        self._t = np.zeros(0)
        self._col = np.zeros(0, dtype=np.int64)
        self._v = np.zeros(0)
        self._valid = np.zeros(0, dtype=bool)
        self._next = 0
        # latest valid sample time of each beam (-inf: none yet), and when to trim next
        self._last_valid_t = np.full(n, -math.inf)
        self._trim_at = TRIM_MIN_ROWS

    @property
    def latency_slots(self) -> int:
        return self.n - 1 if self.mode == "time-division" else 0

    def metadata(self) -> dict[str, Any]:
        md = super().metadata()
        md["max_gap_s"] = self.max_gap_s
        if self.robust_sigma_mm_s is not None:
            md["robust_beam_noise_mm_s"] = self.robust_sigma_mm_s.tolist()
        return md

    @property
    def buffered_samples(self) -> int:
        """Samples held in memory now."""
        return len(self._t)

    def update(self, block: BeamSamples) -> TwistSeries:
        if self._pipe is not None:
            self.stats.samples += len(block)
            return self._counted(self._pipe.push(block))
        if len(block):
            self.stats.samples += len(block)
            cols = self.rig.rows_of(block.beam)
            self._t = np.concatenate([self._t, block.t_s])
            self._col = np.concatenate([self._col, cols])
            self._v = np.concatenate([self._v, block.velocity_mm_s])
            self._valid = np.concatenate([self._valid, block.valid])
            good = block.valid
            np.maximum.at(self._last_valid_t, cols[good], block.t_s[good])
        return self._with_covariance(self._release(final=False))

    def finish(self) -> TwistSeries:
        if self._pipe is not None:
            return self._counted(self._pipe.finish())
        return self._with_covariance(self._release(final=True))

    def _counted(self, series: TwistSeries) -> TwistSeries:
        """A block of the batch pipeline, counted in :attr:`stats`."""
        self.stats.estimates += len(series)
        self.stats.not_estimated += int(np.count_nonzero(~series.ok))
        return self._with_covariance(series)

    def _with_covariance(self, series: TwistSeries) -> TwistSeries:
        if self._cov is None or len(series) == 0:
            return series
        cov = np.full((len(series), 6, 6), np.nan)
        full = series.ok
        if series.n_used is not None:
            full = full & (series.n_used == self.n)
        cov[full] = self._cov
        series.covariance = cov
        return series

    def _ready_count(self, t_rows: FloatArray, t_latest: float) -> int:
        """How many pending rows no later sample can change.

        Later samples have times >= ``t_latest``. For beam j with latest valid sample
        ``L_j``, a row ``t_k <= L_j`` has its value fixed (the sample at or after it is in);
        a row ``t_k > L_j`` waits for the next valid sample of j, unless j has been silent for
        more than ``max_gap_s`` (then it is missing for good). So rows up to the smallest
        ``L_j`` of the beams not silent are final, except that rows at ``t_latest`` also need
        every beam's sample of that instant (simultaneous acquisition).
        """
        L = self._last_valid_t
        waiting = (t_latest - L) <= self.max_gap_s
        t_ready = float(L[waiting].min()) if np.any(waiting) else math.inf
        n = int(np.searchsorted(t_rows, t_ready, side="right"))
        if n and t_rows[n - 1] == t_latest:
            at_latest = t_rows == t_latest
            if len(np.unique(self._col[self._next :][at_latest])) < self.n:
                n = int(np.searchsorted(t_rows, t_latest, side="left"))
        return n

    def _release(self, final: bool) -> TwistSeries:
        from ldvtool.core.pipeline import beam_values_at

        t_all = self._t
        start = self._next
        if len(t_all) == start:
            return self._series(np.zeros(0), np.zeros((0, 6)), np.zeros(0, dtype=bool))
        t_rows = t_all[start:]
        t_latest = float(t_all[-1])
        n_ready = len(t_rows) if final else self._ready_count(t_rows, t_latest)
        if n_ready == 0:
            return self._series(np.zeros(0), np.zeros((0, 6)), np.zeros(0, dtype=bool))
        seg = t_rows[:n_ready]
        distinct = np.empty(n_ready, dtype=bool)
        distinct[0] = True
        distinct[1:] = seg[1:] != seg[:-1]
        t_out = seg[distinct]
        values, available = beam_values_at(
            t_out, t_all, self._col, self._v, self._valid, self.n, self.max_gap_s
        )
        if self.robust_sigma_mm_s is None:
            X, ok, n_used = solve_rows(values, available, self.solver)
        else:
            from ldvtool.core.robust import solve_rows_robust

            X, ok, n_used = solve_rows_robust(
                values, available, self.solver, self.robust_sigma_mm_s
            )
        self._next = start + n_ready
        if self._next >= self._trim_at:
            self._trim(t_latest)
        return self._series(t_out, X, ok, n_used)

    def _trim(self, t_latest: float) -> None:
        """Drop the samples no pending or future estimate can use."""
        keep_from = self._next
        t_ref = float(self._t[self._next]) if self._next < len(self._t) else math.inf
        for j in range(self.n):
            sel = np.flatnonzero((self._col[: self._next] == j) & self._valid[: self._next])
            if len(sel) == 0:
                continue
            # the beam's latest valid sample before the first pending row is the earlier end
            # of an interpolation only if the later end is (or may still be) within max_gap_s
            p = int(sel[-1])
            if float(self._t[p]) >= t_ref:
                continue
            later = np.flatnonzero((self._col[self._next :] == j) & self._valid[self._next :])
            t_after = float(self._t[self._next + later[0]]) if len(later) else t_latest
            if t_after - float(self._t[p]) <= self.max_gap_s:
                keep_from = min(keep_from, p)
        if keep_from:
            self._t = self._t[keep_from:]
            self._col = self._col[keep_from:]
            self._v = self._v[keep_from:]
            self._valid = self._valid[keep_from:]
            self._next -= keep_from
        # trim again once as many rows as are kept now have been released (amortised)
        self._trim_at = max(self._next + TRIM_MIN_ROWS, 2 * self._next)
