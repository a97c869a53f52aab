"""The measurement loop: source -> checks -> recorder -> estimator -> twist file, UDP, display.

:func:`measure_live` is what ``ldvtool measure`` does once the source and the estimator are built:
it opens the publisher, the source and the files in that order, runs :func:`run_measurement`
(the loop itself) until the source ends, the time is up or a signal stops it, and closes
everything; it returns a :class:`MeasureSummary`. Library code: it never prints; the display
is an object the caller passes.
:func:`warm_up` runs a copy of the estimator on synthetic samples first, so that compiling and
importing on first use is not counted as the processing delay of the first blocks (and does
not stall the source).
"""

from __future__ import annotations

import contextlib
import copy
import itertools
import math
import os
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from ldvtool._arrays import FloatArray
from ldvtool.acquisition.base import BlockChecker, Source, check_source_matches_rig
from ldvtool.core.samples import BeamSamples, TwistSeries
from ldvtool.core.se3 import PoseIntegrator
from ldvtool.core.streaming import StreamingEstimator
from ldvtool.core.timing import AcquisitionTiming, timing_mismatch
from ldvtool.errors import SourceError

if TYPE_CHECKING:
    from ldvtool.core.estimators import EstimatorSpec
    from ldvtool.core.model import Rig


#: Points kept per trend line of the live view.
TREND_POINTS = 48
#: Time between two trend points, s (of data).
TREND_STEP_S = 0.1
#: Window of the rate estimates, s (wall clock).
RATE_WINDOW_S = 1.0
#: The summary line's words for each ``stop_reason``.
STOP_REASONS = {
    "duration": "duration reached",
    "end of input": "end of input",
    "stopped": "Ctrl-C or SIGTERM",
    "no data": "no data",
}


class _Rate:
    """Events per second over the last :data:`RATE_WINDOW_S` of wall-clock time."""

    def __init__(self) -> None:
        self._events: deque[tuple[float, int]] = deque()
        self._total = 0

    def add(self, now: float, count: int) -> None:
        self._events.append((now, count))
        self._total += count
        while self._events and now - self._events[0][0] > RATE_WINDOW_S:
            self._total -= self._events.popleft()[1]

    def rate(self, now: float) -> float:
        """Events per second between the oldest event in the window and ``now``.

        The oldest event's own count arrived at (before) the start of that span, so it is left
        out: counting it would overstate a steady rate by one block per window.
        """
        if not self._events:
            return 0.0
        span = now - self._events[0][0]
        if span < 0.2:
            return math.nan
        return (self._total - self._events[0][1]) / span


@dataclass
class LiveState:
    """What the live view shows; updated by the loop after every block.

    Attributes
    ----------
    twist:
        (6,) the latest estimated twist (rad/s, mm/s), NaN before the first.
    sigma:
        (6,) its 1-sigma when the estimator gives a covariance (kalman), else NaN.
    t_s:
        Its time, s (source clock).
    trend:
        (P, 6) recent twists, one every :data:`TREND_STEP_S` s of data, oldest first.
    pose:
        (4, 4) integrated pose since the first estimate (mm), SE(3).
    samples, estimates, invalid, not_estimated, malformed, overruns:
        Counters since the start.
    input_rate_hz, output_rate_hz:
        Beam samples and estimates per second over the last second (wall clock).
    delay_ms:
        Processing delay of recent blocks (block received -> outputs written), ms.
    latency_s:
        Algorithmic latency of the estimator, s.
    kappa:
        Condition number of the rig's A(c).
    """

    kappa: float
    latency_s: float
    source: str
    estimator: str
    twist: FloatArray = field(default_factory=lambda: np.full(6, np.nan))
    sigma: FloatArray = field(default_factory=lambda: np.full(6, np.nan))
    t_s: float = math.nan
    trend: deque[FloatArray] = field(default_factory=lambda: deque(maxlen=TREND_POINTS))
    pose: FloatArray = field(default_factory=lambda: np.eye(4))
    samples: int = 0
    estimates: int = 0
    invalid: int = 0
    not_estimated: int = 0
    malformed: int = 0
    overruns: int = 0
    input_rate_hz: float = 0.0
    output_rate_hz: float = 0.0
    delay_ms: deque[float] = field(default_factory=lambda: deque(maxlen=1000))
    wall_s: float = 0.0
    recording: str | None = None
    twist_file: str | None = None

    def delay_percentile_ms(self, q: float) -> float:
        return float(np.percentile(np.asarray(self.delay_ms), q)) if self.delay_ms else math.nan


@dataclass
class MeasureSummary:
    """The result of a measurement (the ``--json`` object of ``ldvtool measure``)."""

    stop_reason: str
    state: LiveState
    delays_ms: FloatArray
    data_s: float
    pose_final: FloatArray
    pose_integrated: bool = True
    #: Rows written to each file (``samples``, ``twists``) by :func:`measure`.
    rows_written: dict[str, int] = field(default_factory=dict)
    #: Datagrams ``sent`` and ``dropped`` by the UDP publisher, when there was one.
    udp_out: dict[str, int] | None = None
    #: With ``stop_reason`` ``no data``: how long the source had been quiet, s.
    quiet_s: float | None = None
    #: Beams of the rig, and how many of them had valid samples.
    rig_beams: int = 0
    beams_with_samples: int = 0

    def nothing_valid(self) -> str | None:
        """The error for a run in which no valid sample arrived (None when one did, or when
        the run was stopped by Ctrl-C / SIGTERM): ``stdin: nothing valid arrived (...)``."""
        st = self.state
        if st.samples > 0 or self.stop_reason == "stopped":
            return None
        if st.malformed:
            why = f"{st.malformed} line(s), all malformed"
        elif self.stop_reason == "no data":
            why = f"no data for {self.quiet_s:g} s"
        else:
            why = "the input was empty"
        return f"{st.source}: nothing valid arrived ({why}); no twist was estimated"

    def no_twist(self) -> str | None:
        """The error for a run in which samples arrived but no twist was estimated (None when
        one was, when none arrived, or when the run was stopped by Ctrl-C / SIGTERM)."""
        st = self.state
        if st.samples == 0 or st.estimates > st.not_estimated or self.stop_reason == "stopped":
            return None
        if self.beams_with_samples < min(6, self.rig_beams):
            why = f"only {self.beams_with_samples} of the rig's {self.rig_beams} beams had samples"
        else:
            why = (
                f"all {self.rig_beams} beams had samples, but too few of them for one estimate"
                " (is the stated rate right?)"
            )
        return f"{st.source}: no twist was estimated from {st.samples} samples ({why})"

    def summary_line(self) -> str:
        """One line for people: why it stopped, the counts, the time, the latency."""
        st = self.state
        p50 = float(np.percentile(self.delays_ms, 50)) if len(self.delays_ms) else 0.0
        why = STOP_REASONS.get(self.stop_reason, self.stop_reason)
        if self.quiet_s is not None:
            why = f"{why} for {self.quiet_s:g} s"
        return (
            f"stopped ({why}): "
            f"{st.samples} samples -> {st.estimates} twists "
            f"({st.not_estimated} not estimated, {st.invalid} invalid samples, "
            f"{st.malformed} malformed lines) in {st.wall_s:.1f} s; latency "
            f"{st.latency_s * 1e3:.2f} ms + {p50:.2f} ms"
        )

    def as_dict(self) -> dict[str, Any]:
        from ldvtool.core.se3 import pose_components

        st = self.state
        d = self.delays_ms
        rot, trans = np.split(pose_components(self.pose_final)[0], 2)
        pose = (
            {"rotation_deg": np.degrees(rot).tolist(), "translation_mm": trans.tolist()}
            if self.pose_integrated
            else None
        )
        return {
            "stop_reason": self.stop_reason,
            "quiet_s": self.quiet_s,
            "source": st.source,
            "estimator": st.estimator,
            "samples": st.samples,
            "invalid_samples": st.invalid,
            "malformed_lines": st.malformed,
            "overruns": st.overruns,
            "estimates": st.estimates,
            "not_estimated": st.not_estimated,
            "wall_s": st.wall_s,
            "data_s": self.data_s,
            "input_rate_hz": st.samples / st.wall_s if st.wall_s > 0 else None,
            "output_rate_hz": st.estimates / st.wall_s if st.wall_s > 0 else None,
            "latency": {
                "algorithmic_s": st.latency_s,
                "processing_p50_ms": float(np.percentile(d, 50)) if len(d) else None,
                "processing_p99_ms": float(np.percentile(d, 99)) if len(d) else None,
                "processing_max_ms": float(d.max()) if len(d) else None,
            },
            "kappa": st.kappa,
            "last_twist": {
                "t_s": st.t_s,
                "w_deg_s": np.degrees(st.twist[:3]).tolist(),
                "v_mm_s": st.twist[3:].tolist(),
            },
            "pose": pose,
            "recording": st.recording,
            "twist_file": st.twist_file,
        } | ({} if self.udp_out is None else {"udp_out": self.udp_out})


#: Scan cycles of synthetic samples :func:`warm_up` feeds the estimator's copy.
WARM_UP_CYCLES = 12


def warm_up(estimator: StreamingEstimator) -> bool:
    """Run a copy of ``estimator`` on synthetic samples, leaving ``estimator`` untouched.

    The first call of an estimator compiles its numba kernels (or loads them from numba's disk
    cache) and imports what it needs, which takes 0.5-3 s; the second and later calls take well
    under a millisecond. Doing that once on a deep copy before the source starts means the
    measured processing delay and the input rate describe the steady state, and a hardware
    source is not left waiting while the first block is processed. The synthetic stream has
    the estimator's mode and rate, the rig's beam ids, one invalid sample, and is fed in two
    blocks plus :meth:`~StreamingEstimator.finish`; the pose integrator of the live view is
    exercised on the result too.

    Returns
    -------
    bool
        True if the copy ran. An estimator that cannot be copied, or that fails on the
        synthetic samples, is not warmed up (False); the real run reports any error it gives
        on the real data.
    """
    try:
        est = copy.deepcopy(estimator)
        rig = est.rig
        ids = np.asarray(rig.ids, dtype=np.int64)
        n = len(ids)
        rate = est.rate_hz if est.rate_hz and math.isfinite(est.rate_hz) else 1e3
        twist = np.array([0.01, -0.02, 0.03, 1.0, -2.0, 3.0])
        v_beam = np.asarray(rig.matrix(), dtype=np.float64) @ twist
        if est.mode == "time-division":
            k = np.arange(WARM_UP_CYCLES * n)
            t, beam, vel = k / rate, ids[k % n], v_beam[k % n]
        else:
            t = np.repeat(np.arange(WARM_UP_CYCLES), n) / rate
            beam, vel = np.tile(ids, WARM_UP_CYCLES), np.tile(v_beam, WARM_UP_CYCLES)
        valid = np.ones(len(t), dtype=bool)
        valid[len(t) // 2] = False
        block = BeamSamples(t.astype(np.float64), beam, vel, valid)
        half = (len(block) // 2 // n) * n + 1
        pose = PoseIntegrator()
        for series in (
            est.update(block.slice(0, half)),
            est.update(block.slice(half, len(block))),
            est.finish(),
        ):
            pose.add(series)
    except Exception:  # best effort: the real run reports the errors of real data
        return False
    return True


class Sink(Protocol):
    """Something else a measurement feeds (a bag, a viewer's log): it is given every block of
    samples that passes the source's checks, as the recording is, and every twist block as it
    is estimated. It must be quick; it is called on the measuring thread."""

    def write_samples(self, block: BeamSamples) -> None: ...

    def write_twists(self, series: TwistSeries) -> None: ...


class Outputs:
    """Where estimates and samples go (all optional): recorders, the UDP publisher and any
    further :class:`Sink`."""

    def __init__(
        self,
        samples: Any = None,
        twists: Any = None,
        publisher: Any = None,
        sinks: Iterable[Sink] = (),
    ) -> None:
        self.samples = samples
        self.twists = twists
        self.publisher = publisher
        self.sinks = list(sinks)

    def write_samples(self, block: BeamSamples) -> None:
        if self.samples is not None:
            self.samples.append_samples(block)
        for sink in self.sinks:
            sink.write_samples(block)

    def write_twists(self, series: TwistSeries) -> None:
        if len(series) == 0:
            return
        if self.twists is not None:
            self.twists.append_twists(series)
        if self.publisher is not None:
            self.publisher.publish(series)
        for sink in self.sinks:
            sink.write_twists(series)


def run_measurement(
    source: Source,
    estimator: StreamingEstimator,
    outputs: Outputs,
    *,
    rig_ids: list[int],
    kappa: float,
    duration_s: float | None = None,
    stop: threading.Event | None = None,
    on_update: Callable[[LiveState], None] | None = None,
    integrate_pose: bool = True,
    clock: Callable[[], float] = time.perf_counter,
    blocks: Iterable[BeamSamples] | None = None,
) -> MeasureSummary:
    """Run the loop until the source ends, ``duration_s`` of wall time, or ``stop`` is set.

    The source must be open. Every block is checked (time order, known beam ids, finite
    values), recorded, and fed to the estimator, whose estimates are written and published.
    Errors (:class:`~ldvtool.errors.SourceError`, :class:`~ldvtool.errors.RecordingError`)
    propagate after nothing more is written; the caller closes the files.

    Parameters
    ----------
    rig_ids:
        The calibration's beam ids (checked against the source's and every sample's).
    kappa:
        kappa(A(c)) of the rig, for the display.
    duration_s:
        Wall-clock limit, s (sources with a data-time limit stop by themselves).
    stop:
        Set by a signal handler (Ctrl-C, SIGTERM) to end the run cleanly; it becomes the
        source's :attr:`~ldvtool.acquisition.base.Source.stop_event`, so the run ends at once
        even while the source is silent.
    on_update:
        Called with the :class:`LiveState` after every block (the display).
    integrate_pose:
        Integrate the twists into a pose (shown live and in the summary).
    blocks:
        The source's blocks when some were read already (:func:`read_until_timing`);
        default: ``source.blocks()``.
    """
    check_source_matches_rig(source.beam_ids, rig_ids)
    if stop is not None:
        source.stop_event = stop
    checker = BlockChecker(rig_ids)
    state = LiveState(
        kappa=kappa, latency_s=estimator.latency_s, source=source.name, estimator=estimator.name
    )
    pose = PoseIntegrator() if integrate_pose else None
    in_rate, out_rate = _Rate(), _Rate()
    delays: list[float] = []
    next_trend_t = -math.inf
    t_first = math.nan
    t_last = math.nan
    start = clock()
    reason = "end of input"
    seen: set[int] = set()

    def emit(series: TwistSeries) -> None:
        nonlocal next_trend_t
        outputs.write_twists(series)
        if len(series) == 0:
            return
        if pose is not None:
            pose.add(series)
        state.estimates += len(series)
        state.not_estimated += int(np.count_nonzero(~series.ok))
        okrows = np.flatnonzero(series.ok)
        if len(okrows):
            state.twist = series.twist[okrows[-1]].copy()
            if series.covariance is not None:
                cov = series.covariance[okrows[-1]]
                state.sigma = np.sqrt(np.maximum(np.diag(cov), 0.0))
            state.t_s = float(series.t_s[okrows[-1]])
            for k in okrows.tolist():
                if series.t_s[k] >= next_trend_t:
                    state.trend.append(series.twist[k].copy())
                    next_trend_t = float(series.t_s[k]) + TREND_STEP_S

    try:
        for block in source.blocks() if blocks is None else blocks:
            received = clock()
            try:
                checker.check(block)
            except SourceError as exc:
                # keep what came before the bad sample, then stop
                good = block.slice(0, getattr(exc, "good_rows", 0))
                if len(good):
                    outputs.write_samples(good)
                    emit(estimator.update(good))
                raise
            outputs.write_samples(block)
            if len(seen) < len(rig_ids):
                seen.update(np.unique(block.beam[block.valid]).tolist())
            series = estimator.update(block)
            emit(series)
            done = clock()
            delays.append((done - received) * 1e3)
            state.delay_ms.append(delays[-1])
            if math.isnan(t_first):
                t_first = float(block.t_s[0])
            t_last = float(block.t_s[-1])
            state.samples += len(block)
            state.invalid = source.stats.invalid
            state.malformed = source.stats.malformed
            state.overruns = source.stats.overruns
            in_rate.add(done, len(block))
            out_rate.add(done, len(series))
            state.input_rate_hz = in_rate.rate(done)
            state.output_rate_hz = out_rate.rate(done)
            state.wall_s = done - start
            if pose is not None:
                state.pose = pose.G
            if on_update is not None:
                on_update(state)
            if stop is not None and stop.is_set():
                reason = "stopped"
                break
            if duration_s is not None and done - start >= duration_s:
                reason = "duration"
                break
        else:
            if stop is not None and stop.is_set():
                reason = "stopped"
            elif source.ended_by_duration:
                reason = "duration"
            elif source.ended_quiet_s is not None:
                reason = "no data"
    except SourceError:
        # the source failed: the estimates the samples so far allow are still written, so the
        # twist file matches the recording
        emit(estimator.finish())
        raise
    emit(estimator.finish())
    state.wall_s = clock() - start
    state.malformed = source.stats.malformed
    if pose is not None:
        state.pose = pose.G
    data_s = t_last - t_first if not math.isnan(t_first) else 0.0
    summary = MeasureSummary(
        reason, state, np.asarray(delays), data_s, state.pose.copy(), pose is not None
    )
    summary.quiet_s = source.ended_quiet_s if reason == "no data" else None
    summary.rig_beams, summary.beams_with_samples = len(rig_ids), len(seen)
    return summary


class Display(Protocol):
    """What shows the run (``ldvtool.cli.live_view.LiveView``)."""

    def update(self, state: LiveState) -> None: ...


@contextlib.contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """Ctrl-C and SIGTERM set ``stop`` (a second Ctrl-C interrupts at once); nothing off the
    main thread, where signals cannot be handled."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous: dict[int, Any] = {}

    def handler(signum: int, frame: Any) -> None:
        if stop.is_set() and signum == signal.SIGINT:
            raise KeyboardInterrupt
        stop.set()

    for sig in (int(signal.SIGINT), int(signal.SIGTERM)):
        previous[sig] = signal.signal(sig, handler)
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def assumed_beam_noise(
    given: float | None, acquisition: Mapping[str, Any], sim_noise_mm_s: float | None
) -> float:
    """The beam noise the estimators assume, mm/s: ``given`` (``--beam-noise``), else the
    calibration's ``acquisition.ldv.noise_mm_s``, else the simulator's noise
    (``sim_noise_mm_s``, for the simulated source), else 1."""
    if given is not None:
        return float(given)
    ldv = acquisition.get("ldv")
    value = ldv.get("noise_mm_s") if isinstance(ldv, dict) else None
    if isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0:
        return float(value)
    if sim_noise_mm_s is not None and sim_noise_mm_s > 0:
        return float(sim_noise_mm_s)
    return 1.0


PathLike = str | os.PathLike[str]

#: A source whose rate nobody states starts its estimator once this many samples per beam
#: (on average) tell the beam period.
TIMING_SAMPLES_PER_BEAM = 32


class LiveEstimatorBuilder:
    """Builds ``measure``'s estimator for a timing: at once when the source states its rate
    (:meth:`initial`), else for the timing the first samples show (called by
    :func:`measure_live` as its ``make_estimator``).

    Live, kalman's 1-sigma is always computed (the live view draws its bands); interp's
    covariance is left to ``replay``. :attr:`last` is the estimator built last (its metadata
    goes into the files).
    """

    def __init__(
        self, spec: EstimatorSpec, rig: Rig, beam_noise_mm_s: float, max_gap_s: float | None
    ) -> None:
        import dataclasses

        self.spec = dataclasses.replace(spec, covariance=spec.name != "interp")
        self.rig, self.beam_noise_mm_s, self.max_gap_s = rig, beam_noise_mm_s, max_gap_s
        self.last: StreamingEstimator | None = None

    def __call__(self, timing: AcquisitionTiming) -> StreamingEstimator:
        return self.build(timing.mode, timing.rate_hz)

    def build(self, mode: str, rate_hz: float | None) -> StreamingEstimator:
        """The estimator for ``mode`` at ``rate_hz`` (None: its default, with ``max_gap_s``)."""
        from ldvtool.core.estimators import build_estimator
        from ldvtool.errors import OptionError

        try:
            self.last = build_estimator(
                self.spec,
                self.rig,
                mode,
                rate_hz,
                self.beam_noise_mm_s,
                self.max_gap_s,
            )
        except (ValueError, TypeError) as exc:
            raise OptionError(f"--estimator: {exc}") from None
        return self.last

    def initial(self, source: Source, own_clock: bool) -> StreamingEstimator | None:
        """The estimator, built and warmed up (:func:`warm_up`) before the source starts, or
        None when the first samples are to tell (or check) the rate: a source without a stated
        rate (unless ``max_gap_s`` is given), or a line source whose stated rate is the
        calibration's (sources with ``own_clock``, the simulator and the DAQ, keep theirs)."""
        build_now = own_clock if source.rate_hz is not None else self.max_gap_s is not None
        if not build_now:
            return None
        estimator = self.build(source.mode, source.rate_hz)
        warm_up(estimator)
        return estimator


def read_until_timing(
    blocks: Iterator[BeamSamples],
    n_beams: int,
    stop: threading.Event | None = None,
    stated: AcquisitionTiming | None = None,
) -> tuple[list[BeamSamples], AcquisitionTiming]:
    """The first blocks of a live source, and the timing they show.

    Blocks are read until they hold :data:`TIMING_SAMPLES_PER_BEAM` samples per beam and
    tell the mode and the beam period (:func:`ldvtool.core.timing.timing_from_samples`, as
    ``replay`` finds them in a file that states none), or until the source ends or ``stop``
    is set; the caller feeds the blocks read to the estimator before the rest. With a
    ``stated`` timing (the calibration's), that is returned when the samples cannot tell:
    the caller compares the two (:func:`ldvtool.core.timing.timing_mismatch`).

    Raises
    ------
    SourceError
        Nothing is stated and the samples received do not tell the beam period.
    """
    from ldvtool.core.timing import TimingError, timing_from_samples

    first: list[BeamSamples] = []
    rows = 0
    timing = None
    for block in blocks:
        first.append(block)
        rows += len(block)
        if rows >= TIMING_SAMPLES_PER_BEAM * n_beams or (stop is not None and stop.is_set()):
            with contextlib.suppress(TimingError):
                timing = timing_from_samples(BeamSamples.concatenate(first), n_beams)
            if timing is not None or (stop is not None and stop.is_set()):
                break
    if timing is None and first:
        with contextlib.suppress(TimingError):
            timing = timing_from_samples(BeamSamples.concatenate(first), n_beams)
    if timing is None and stated is not None:
        return first, stated
    if timing is None:
        what = f"the {rows} samples received do not tell it" if rows else "no sample arrived"
        raise SourceError(
            f"the sample rate is unknown and {what}: set acquisition.slot_rate_hz (or "
            "sample_rate_hz) in the calibration, or give --max-gap"
        )
    return first, timing


def measure_live(
    source: Source,
    estimator: StreamingEstimator | None,
    *,
    make_estimator: Callable[[AcquisitionTiming], StreamingEstimator] | None = None,
    rig_ids: list[int],
    kappa: float,
    record: PathLike | None = None,
    output: PathLike | None = None,
    file_metadata: Callable[[str], Mapping[str, Any]] = lambda kind: {"format": kind},
    sigma_columns: bool = False,
    udp_out: str | None = None,
    display: AbstractContextManager[Display] | None = None,
    duration_s: float | None = None,
    integrate_pose: bool = True,
    on_warning: Callable[[str], None] = lambda message: None,
    sinks: Iterable[AbstractContextManager[Sink]] = (),
) -> MeasureSummary:
    """A whole measurement: open, run :func:`run_measurement`, close.

    The UDP publisher and the source are opened, and the source's beams checked, before any
    file is created, so that a run that cannot even start leaves the files as they were.
    Ctrl-C and SIGTERM stop the run cleanly (:func:`stop_on_signals`); the files are flushed
    and closed, and a write error found while closing is raised.

    Parameters
    ----------
    source:
        The source, not yet open.
    estimator:
        The estimator (warmed up: :func:`warm_up`), or None when the source's rate is not
        known or is to be checked: then the first samples tell it (:func:`read_until_timing`),
        the source's ``mode`` and ``rate_hz`` are set to what they show, and
        ``make_estimator`` builds the estimator for that timing, so that the same samples
        give the same twists live and replayed from a file. A rate the source states (the
        calibration's) is kept unless the samples contradict it
        (:func:`ldvtool.core.timing.timing_mismatch`, as ``replay`` checks it): then
        ``on_warning`` is called with the mismatch's message and the samples' rate is used.
    rig_ids, kappa:
        See :func:`run_measurement`.
    record, output:
        The raw samples' and the twists' files (``.csv`` or ``.h5``).
    file_metadata:
        The metadata of each file, called with its format (``ldvtool-recording``,
        ``ldvtool-twist``) once the source is open (a source may learn its name then).
    sigma_columns:
        Give every twist row its 1-sigma per DOF.
    udp_out:
        ``HOST:PORT`` to publish every twist to as a JSON datagram.
    display:
        Entered once everything is open; its ``update`` is called after every block and once
        more at the end.
    duration_s, integrate_pose:
        See :func:`run_measurement`.
    sinks:
        Further outputs (:class:`Sink`), each entered after the files are open (once the
        source's timing is known) and exited, flushing what it holds, when the run ends.
    """
    from ldvtool.io.recorder import open_sample_recorder, open_twist_recorder

    stop = threading.Event()
    samples_rec = twist_rec = publisher = None
    with contextlib.ExitStack() as stack:
        stack.enter_context(stop_on_signals(stop))
        if udp_out is not None:
            from ldvtool.io.udp_out import TwistPublisher, parse_address

            publisher = stack.enter_context(TwistPublisher(*parse_address(udp_out)))
        stack.enter_context(source)
        check_source_matches_rig(source.beam_ids, rig_ids)
        blocks = None
        if estimator is None:
            if make_estimator is None:
                raise ValueError("give an estimator or make_estimator")
            source.stop_event = stop
            stream = source.blocks()
            stated = None
            if source.rate_hz is not None:
                stated = AcquisitionTiming(source.mode, source.rate_hz)
            first, timing = read_until_timing(stream, len(rig_ids), stop, stated)
            if stated is not None and first:
                timing = stated
                found = timing_mismatch(stated, BeamSamples.concatenate(first), len(rig_ids))
                if found is not None:
                    on_warning(found._replace(stated_by="the calibration").message)
                    timing = found.measured
            source.mode, source.rate_hz = timing
            estimator = make_estimator(timing)
            warm_up(estimator)
            blocks = itertools.chain(first, stream)
        if record is not None:
            samples_rec = stack.enter_context(
                open_sample_recorder(record, file_metadata("ldvtool-recording"))
            )
        if output is not None:
            twist_rec = stack.enter_context(
                open_twist_recorder(
                    output,
                    file_metadata("ldvtool-twist"),
                    sigma_columns=sigma_columns,
                    upstream=samples_rec,
                )
            )
        extra = [stack.enter_context(sink) for sink in sinks]
        view = stack.enter_context(display) if display is not None else None
        summary = run_measurement(
            source,
            estimator,
            Outputs(samples_rec, twist_rec, publisher, extra),
            rig_ids=rig_ids,
            kappa=kappa,
            duration_s=duration_s,
            stop=stop,
            on_update=None if view is None else view.update,
            integrate_pose=integrate_pose,
            blocks=blocks,
        )
        summary.state.recording = None if record is None else str(record)
        summary.state.twist_file = None if output is None else str(output)
        if view is not None:
            view.update(summary.state)
        for rec in (samples_rec, twist_rec):
            if rec is not None:
                rec.flush()
    for name, rec in (("samples", samples_rec), ("twists", twist_rec)):
        if rec is not None:
            if rec.error is not None:
                raise rec.error
            summary.rows_written[name] = rec.rows_written
    if publisher is not None:
        summary.udp_out = {"sent": publisher.sent, "dropped": publisher.dropped}
    return summary
