"""Replaying a recording: an estimator over its samples, chunk by chunk, and what follows.

:func:`replay_recording` is what ``ldvtool replay`` does once the files are open:

1. the timing (:func:`ldvtool.core.timing.checked_timing`) and, unless given, each beam's
   noise (:func:`ldvtool.core.kalman.estimate_beam_noise`) from the first chunk;
2. the estimator (:func:`ldvtool.core.estimators.build_estimator`, ``interp`` releasing its
   rows in blocks, the throughput path) over every chunk, with the silent stretches of each
   beam tracked alongside (:class:`~ldvtool.core.silence.SilenceTracker`); one worker thread
   solves a chunk while the caller's reader reads the next one and the twists of the one
   before are written (the compiled loops run without the GIL);
3. with a reference, its clock offset (:func:`ldvtool.core.reference.align_reference`) and,
   optionally, the twists seen through the reference's own filter at its times; the
   integrated pose; the metrics of Table 1 against the truth or the reference.

It returns a :class:`ReplayResult`, which the command prints and serialises. Library code: no
file is opened and nothing is printed here; the recording is read by the caller's reader, the
twists go to the writer that ``open_output`` returns, the pose and the figure to callables, and
progress to a callback.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterator, Mapping
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from ldvtool._arrays import FloatArray
from ldvtool.core.agreement import Agreement, check_agreement
from ldvtool.core.estimators import EstimatorSpec, StreamingEstimator, build_estimator
from ldvtool.core.metrics import Metrics, compare, fill_missing, truth_at
from ldvtool.core.model import Rig
from ldvtool.core.reference import TimeOffset, align_reference, at_origin
from ldvtool.core.samples import BeamSamples, TwistSeries
from ldvtool.core.se3 import integrate_twists, pose_components
from ldvtool.core.silence import SilentStretch
from ldvtool.core.timing import beam_period_s, checked_timing, default_max_gap_s

if TYPE_CHECKING:
    from ldvtool.core.calibration_error import ErrorModel, ReplayCalibration
    from ldvtool.core.frame_align import TrackerReference

PathLike = str | os.PathLike[str]


class ReplayError(ValueError):
    """The recording's twists cannot be integrated, or do not overlap the truth in time."""


class Recording(Protocol):
    """What :func:`replay_recording` reads (:class:`ldvtool.io.recording.RecordingReader`)."""

    @property
    def metadata(self) -> Mapping[str, Any]: ...

    def chunks(self) -> Iterator[BeamSamples]: ...


class TwistWriter(Protocol):
    """Where the twists go (:class:`ldvtool.io.results.TwistTableWriter`).

    A writer may also have ``add_metadata(extra: Mapping[str, Any])``: metadata known only once
    every twist is written (the reference's alignment, :meth:`ReplayResult.reference_metadata`),
    given before the writer's block ends.
    """

    def write(self, series: TwistSeries) -> None: ...


@dataclass
class ReplayFigure:
    """What the replay figure draws (Fig. 8), from the first solved row on.

    Attributes
    ----------
    t_s:
        (K,) times, s.
    twist:
        (K, 6) the twists drawn (rad/s, mm/s): the estimator's, or those through the
        reference's filter (:attr:`through_filter`).
    pose:
        (K, 6) their integrated pose: rotation vector (rad), translation (mm).
    truth_twist, truth_pose:
        The same of the truth or reference at those times (None without one).
    through_filter:
        True when the twists are seen through the reference's filter (``--like-reference``).
    label:
        ``truth`` or ``reference``.
    """

    t_s: FloatArray
    twist: FloatArray
    pose: FloatArray
    truth_twist: FloatArray | None
    truth_pose: FloatArray | None
    through_filter: bool
    label: str


@dataclass
class ReplayResult:
    """The outcome of :func:`replay_recording`.

    Attributes
    ----------
    samples, twists, solved:
        Samples read, twists written, and of those the ones solved (``ok``).
    mode, rate_hz:
        The acquisition timing used (:func:`ldvtool.core.timing.acquisition_timing`).
    n_beams:
        Beams of the rig.
    max_gap_s:
        Longest gap interpolated across, s.
    latency_slots, latency_s:
        The estimator's algorithmic latency (``latency_s`` infinite for the smoother).
    estimator:
        What the estimator reports about itself (its settings, outliers rejected, beam noise).
    origin_mm:
        (3,) the computation origin of the twists, mm.
    silent_stretches:
        Stretches longer than ``max_gap_s`` without a valid sample of a beam.
    series:
        All the twists, when they were kept (for the pose, the metrics or the figure).
    label:
        ``truth`` or ``reference``: what the metrics compare with.
    metrics:
        Table 1's figures against the truth or the reference (None without one).
    offset:
        The reference's clock offset (None without a reference).
    reference_filter:
        The reference's window (s) and degree the twists were seen through, if they were.
    compared_rows:
        With ``reference_filter``: the reference times the twists were compared at.
    warnings:
        What the command should tell: a stated rate the samples contradict (their own
        timing is used, :func:`ldvtool.core.timing.timing_mismatch`).
    agreement:
        Whether the truth or reference belongs to the recording (None without one;
        :func:`ldvtool.core.agreement.check_agreement`).
    calibration:
        With a calibration error model: the noise's and the calibration's 1-sigma, the pose
        drift the calibration predicts and, with a truth or reference, the coverage of the
        predicted total (:class:`~ldvtool.core.calibration_error.ReplayCalibration`).
    """

    samples: int
    twists: int
    solved: int
    mode: str
    rate_hz: float
    n_beams: int
    max_gap_s: float
    latency_slots: int
    latency_s: float
    estimator: dict[str, Any]
    origin_mm: FloatArray
    silent_stretches: list[SilentStretch] = field(default_factory=list)
    series: TwistSeries | None = None
    label: str = "truth"
    metrics: Metrics | None = None
    offset: TimeOffset | None = None
    reference_filter: tuple[float, int] | None = None
    compared_rows: int = 0
    warnings: list[str] = field(default_factory=list)
    agreement: Agreement | None = None
    calibration: ReplayCalibration | None = None

    @property
    def flagged(self) -> int:
        """Twists written but not solved (``ok = 0``)."""
        return self.twists - self.solved

    def to_dict(
        self,
        recording: PathLike,
        output: PathLike | None,
        pose_out: PathLike | None,
        plot: PathLike | None,
    ) -> dict[str, Any]:
        """The ``--json`` object of ``ldvtool replay``, with the names of its files."""
        d: dict[str, Any] = {
            "recording": str(recording),
            "output": None if output is None else str(output),
            "samples": self.samples,
            "twists": self.twists,
            "solved": self.solved,
            "flagged": self.flagged,
            "mode": self.mode,
            "rate_hz": self.rate_hz,
            "beam_period_s": beam_period_s(self.n_beams, self.mode, self.rate_hz),
            "max_gap_s": self.max_gap_s,
            "latency_slots": self.latency_slots,
            "latency_s": self.latency_s,
            "estimator": self.estimator,
            "origin_mm": self.origin_mm.tolist(),
            "silent_stretches": [
                {"beam": s.beam, "from_s": s.t_from_s, "to_s": s.t_to_s}
                for s in self.silent_stretches
            ],
            "pose_out": None if pose_out is None else str(pose_out),
            "plot": None if plot is None else str(plot),
        }
        if self.metrics is not None:
            d["metrics"] = self.metrics.to_dict()
        if self.agreement is not None:
            d["agreement"] = self.agreement.to_dict()
        if self.calibration is not None:
            d["calibration_error"] = self.calibration.to_dict()
        d.update(self.reference_metadata())
        return d

    def reference_metadata(self) -> dict[str, Any]:
        """``{"reference": ...}``: the reference's clock offset (s), its 1-sigma (s), the
        correlation, the filter compared through and the tracker's frame
        (:meth:`~ldvtool.core.frame_align.FrameAlignment.to_dict`, None for a twist table), as
        ``--json`` and the outputs' metadata hold them (a number that is not finite as None);
        empty without a reference."""
        if self.offset is None:
            return {}
        return {"reference": self.offset.to_dict(self.reference_filter)}


def replay_recording(
    reader: Recording,
    rig: Rig,
    estimator: EstimatorSpec,
    *,
    open_output: Callable[[dict[str, Any]], AbstractContextManager[TwistWriter]] | None = None,
    acquisition: Mapping[str, Any] | None = None,
    max_gap_s: float | None = None,
    truth: TwistSeries | None = None,
    reference: TwistSeries | TrackerReference | None = None,
    max_offset_s: float | None = None,
    reference_filter: tuple[float, int] | None = None,
    drift_after_s: float = 10.0,
    write_pose: Callable[[FloatArray, FloatArray, dict[str, Any]], None] | None = None,
    draw: Callable[[ReplayFigure], None] | None = None,
    on_progress: Callable[[int], None] | None = None,
    calibration: ErrorModel | None = None,
) -> ReplayResult:
    """Solve a recording with the chosen estimator (see the module docstring).

    Parameters
    ----------
    reader:
        The recording: its ``metadata`` and its ``chunks()`` of samples, in time order.
    rig:
        The calibration's beams and computation origin.
    estimator:
        The estimator's settings (``beam_noise_mm_s`` None: measured from the first chunk).
    open_output:
        Called with the twist table's metadata (timing, gap, latency, method, estimator, beam
        noise), returns the writer as a context manager; everything below happens inside it,
        so that a writer that discards its file on an error leaves nothing behind. None: the
        twists are not written (only counted, and kept for what follows). With a reference,
        a writer's ``add_metadata`` (if it has one) is given the alignment before it closes.
    acquisition:
        The calibration's ``acquisition`` section (timing when the recording states none).
    max_gap_s:
        Longest gap interpolated across, s (default: 2.5 beam periods).
    truth, reference:
        Twists to compare with (at most one): ground truth on the recording's clock, or a
        reference whose clock offset is estimated first; at any origin; or a tracker's
        (:class:`~ldvtool.core.frame_align.TrackerReference`), whose frame ``T_R_W`` is
        estimated with the offset unless it is given.
    max_offset_s:
        Largest clock offset searched for the reference, s.
    reference_filter:
        The reference's fitting window (s) and degree: compare the twists seen through that
        filter at the reference's times (``--like-reference``).
    drift_after_s:
        Time after the start at which the pose drift is taken, s.
    write_pose:
        Called with the times (K,) and poses (K, 4, 4) integrated from the first solved row,
        and the metadata the pose file adds (:meth:`ReplayResult.reference_metadata`: empty
        without a reference).
    draw:
        Called with the :class:`ReplayFigure`.
    on_progress:
        Called after each chunk with the samples read so far.
    calibration:
        The calibration's error model (:func:`ldvtool.core.calibration_error.error_model`):
        the result then says what it means for these twists (:attr:`ReplayResult.calibration`;
        the writer gets the model for its per-row columns from the caller).

    Raises
    ------
    ldvtool.core.timing.TimingError
        The recording and the calibration state no timing, and the samples cannot tell it
        (a stated timing the samples contradict gives way to theirs, with a warning in
        :attr:`ReplayResult.warnings`).
    ldvtool.core.reference.AlignmentError
        The reference does not overlap the recording, or its offset cannot be estimated.
    ReplayError
        No row could be solved (with an output that needs twists), or the truth does not
        overlap the recording.
    """
    from concurrent.futures import Future, ThreadPoolExecutor

    from ldvtool.core.pipeline import concatenate_series
    from ldvtool.core.silence import SilenceTracker

    if truth is not None and reference is not None:
        raise ValueError("give truth or reference, not both")
    target = truth if truth is not None else reference
    if target is not None:
        if isinstance(target, TwistSeries):  # a tracker's is put in the rig's frame later
            target = at_origin(target, rig.origin_mm)
    chunks = reader.chunks()
    first = next(chunks)
    (mode, rate), mismatch = checked_timing(reader.metadata, acquisition or {}, first, rig.n_beams)
    warnings = [] if mismatch is None else [mismatch.message]
    gap = max_gap_s if max_gap_s is not None else default_max_gap_s(rig.n_beams, mode, rate)
    sigma = beam_noise(estimator.beam_noise_mm_s, first, rig)
    est = build_estimator(estimator, rig, mode, rate, sigma, gap, batch=True)
    latency_s = est.latency_s
    finite = math.isfinite(latency_s)
    header = {
        "mode": mode,
        "rate_hz": rate,
        "max_gap_s": gap,
        "latency_slots": est.latency_slots if finite else None,
        "latency_s": latency_s if finite else None,
        "method": estimator.method,
        "estimator": estimator.name,
        "beam_noise_mm_s": sigma.tolist(),
    }
    tracker = SilenceTracker(rig.ids, gap)
    keep = target is not None or write_pose is not None or draw is not None
    kept: list[TwistSeries] = []
    rows_out = ok_rows = 0
    cal_tracker = None
    if calibration is not None:
        from ldvtool.core.calibration_error import ReplayTracker

        cal_tracker = ReplayTracker(calibration, drift_after_s, sigma)

    def consume(writer: TwistWriter, block: TwistSeries) -> None:
        nonlocal rows_out, ok_rows
        if len(block) == 0:
            return
        writer.write(block)
        if cal_tracker is not None:
            cal_tracker.update(block.t_s, block.twist, block.ok, block.covariance)
        rows_out += len(block)
        ok_rows += int(block.ok.sum())
        if keep:
            kept.append(block)

    opened = open_output(header) if open_output is not None else nullcontext(_Discard())
    with opened as writer, ThreadPoolExecutor(1) as worker:
        done = 0
        pending: Future[TwistSeries] | None = None
        for chunk in _chain(first, chunks):
            job = worker.submit(est.update, chunk)
            tracker.update(chunk)
            if pending is not None:
                consume(writer, pending.result())
            pending = job
            done += len(chunk)
            if on_progress is not None:
                on_progress(done)
        if pending is not None:
            consume(writer, pending.result())
        consume(writer, est.finish())
        result = ReplayResult(
            samples=est.stats.samples,
            twists=rows_out,
            solved=ok_rows,
            mode=mode,
            rate_hz=rate,
            n_beams=rig.n_beams,
            max_gap_s=gap,
            latency_slots=est.latency_slots,
            latency_s=latency_s,
            estimator=_report(est, estimator, sigma),
            origin_mm=np.asarray(rig.origin_mm, dtype=np.float64),
            silent_stretches=tracker.finish(),
            label="reference" if reference is not None else "truth",
            warnings=warnings,
            calibration=None if cal_tracker is None else cal_tracker.finish(),
        )
        if keep:
            result.series = concatenate_series(kept, rig.origin_mm)
            # the noise the samples show, whatever the estimator was told, for the agreement
            measured = beam_noise(None, first, rig)
            _analyse(
                result, rig, target, reference is not None, max_offset_s, reference_filter,
                drift_after_s, write_pose, draw, measured, calibration,
            )  # fmt: skip
            add_metadata = getattr(writer, "add_metadata", None)
            if add_metadata is not None and result.offset is not None:
                add_metadata(result.reference_metadata())
    return result


def beam_noise(given: float | None, samples: BeamSamples, rig: Rig) -> FloatArray:
    """Each beam's noise (N,), mm/s: ``given`` for all, or measured from ``samples``
    (:func:`ldvtool.core.kalman.estimate_beam_noise`)."""
    from ldvtool.core.kalman import estimate_beam_noise

    if given is not None:
        return np.full(rig.n_beams, float(given))
    rows = rig.rows_of(samples.beam)
    return estimate_beam_noise(rows, samples.velocity_mm_s, rig.n_beams, samples.valid)


def through_filter(
    series: TwistSeries, ref: TwistSeries, window_s: float, order: int, max_gap_s: float
) -> TwistSeries:
    """The twists of ``series`` seen through the reference's filter (a local polynomial fit of
    degree ``order`` over ``window_s`` s) at the reference's times inside the recording;
    ``ok`` where the filter's window is covered."""
    from ldvtool.core.refine import smoothed_beam_values

    t_q = ref.t_s[(ref.t_s >= series.t_s[0]) & (ref.t_s <= series.t_s[-1])]
    k = len(series)
    # each DOF is a stream of its own: the filter is linear, like the solve
    values, available = smoothed_beam_values(
        t_q,
        np.repeat(series.t_s, 6),
        np.tile(np.arange(6), k),
        series.twist.reshape(-1),
        np.repeat(series.ok, 6),
        6,
        window_s,
        order,
        max_gap_s,
    )
    ok = np.asarray(available.all(axis=1), dtype=bool)
    return TwistSeries(t_q, np.where(ok[:, None], values, np.nan), series.origin_mm, ok)


def _report(est: StreamingEstimator, spec: EstimatorSpec, sigma: FloatArray) -> dict[str, Any]:
    """What the estimator reports, with the beam noise it assumed. For interp, the spike test
    is named even when it is off, and the gap is left to the result's own ``max_gap_s``."""
    md = est.metadata()
    if spec.name == "interp":
        md.pop("max_gap_s", None)
        md.pop("beam_noise_mm_s", None)
        rejected = md.pop("rejected", 0)
        md["spike_test_sigma"] = spec.gate
        md["rejected"] = rejected
    md["beam_noise_mm_s"] = sigma.tolist()
    return md


class _Discard:
    """The writer when no twist table is asked for."""

    def write(self, series: TwistSeries) -> None:
        pass


def _chain(first: BeamSamples, rest: Iterator[BeamSamples]) -> Iterator[BeamSamples]:
    yield first
    yield from rest


def _integrated(series: TwistSeries) -> tuple[int, FloatArray, FloatArray]:
    """From the first solved row on: its index, the times (K,) and the integrated poses."""
    have = np.flatnonzero(series.ok)
    if len(have) == 0:
        raise ReplayError("no row could be solved: no twist to integrate or compare")
    lo = int(have[0])
    t_p = series.t_s[lo:]
    return lo, t_p, integrate_twists(t_p, fill_missing(t_p, series.twist[lo:]))


def _analyse(
    result: ReplayResult,
    rig: Rig,
    target: TwistSeries | TrackerReference | None,
    is_reference: bool,
    max_offset_s: float | None,
    reference_filter: tuple[float, int] | None,
    drift_after_s: float,
    write_pose: Callable[[FloatArray, FloatArray, dict[str, Any]], None] | None,
    draw: Callable[[ReplayFigure], None] | None,
    noise_mm_s: FloatArray,
    calibration: ErrorModel | None = None,
) -> None:
    """The reference's offset, the truth's agreement with the recording (beam noise
    ``noise_mm_s`` (N,), mm/s), the pose, the metrics and the figure from the kept twists.

    With ``reference_filter`` the twists through the reference's filter stand for the twists
    in the metrics and the figure; the pose is always integrated from the twists themselves.
    With ``calibration``, the coverage of the predicted total by the errors of the compared
    rows (the noise's part: the estimator's covariance where it gave one, else the least
    squares' with every beam for the noise it assumed).
    """
    series = result.series
    assert series is not None
    compared = None
    if is_reference and target is not None:
        target, result.offset = align_reference(rig.matrix(), series, target, max_offset_s)
        if reference_filter is not None:
            compared = through_filter(series, target, *reference_filter, result.max_gap_s)
            result.reference_filter = reference_filter
            result.compared_rows = len(compared)
    assert target is None or isinstance(target, TwistSeries)  # a tracker's is aligned now
    if target is not None:
        result.agreement = check_agreement(rig.matrix(), list(rig.ids), series, target, noise_mm_s)
    # the pose starts at the first solved row
    lo, t_p, poses = _integrated(series)
    integrated = (t_p, poses)
    shown = series
    if compared is not None:
        shown = compared
        lo, t_p, poses = _integrated(shown)
    truth_tw = truth_pose = None
    if target is not None:
        result.metrics = compare(shown, target, drift_after_s)
        if result.metrics.n_rows == 0:
            raise ReplayError(f"the {result.label} file does not overlap the recording in time")
        if calibration is not None and result.calibration is not None:
            from ldvtool.core.calibration_error import coverage, predicted_variance

            sigma = np.asarray(result.estimator["beam_noise_mm_s"], dtype=np.float64)
            var = predicted_variance(calibration, shown.twist, shown.covariance, sigma)
            err = np.where(shown.ok[:, None], shown.twist, np.nan) - truth_at(target, shown.t_s)
            result.calibration.coverage = coverage(err, var)
            result.calibration.coverage_rows = int(
                np.sum(np.all(np.isfinite(err), axis=1) & np.all(np.isfinite(var), axis=1))
            )
        truth_tw = truth_at(target, t_p)
        if np.all(np.isfinite(truth_tw[0])):
            truth_pose = pose_components(integrate_twists(t_p, fill_missing(t_p, truth_tw)))
    # the files last, so that an error above (a truth outside the recording) leaves none
    if write_pose is not None:
        write_pose(*integrated, result.reference_metadata())
    if draw is not None:
        draw(
            ReplayFigure(
                t_p,
                shown.twist[lo:],
                pose_components(poses),
                truth_tw,
                truth_pose,
                compared is not None,
                result.label,
            )
        )
