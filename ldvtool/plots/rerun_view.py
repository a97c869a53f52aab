"""The live 3-D view: a measurement, a replay or a calibration logged to Rerun (``[viz]``).

``rerun-sdk`` is the optional extra ``viz`` (``pip install "ldvtool[viz]"``); it is imported
only here, inside the functions that log, so that nothing else pays for it.
:func:`rerun_target` checks the options (``--rerun``, ``--rerun-addr``, ``--rerun-save``) before
any work; :class:`RerunLog` logs a stream of samples and twists and :func:`log_calibration` a
calibration run, each to a viewer it spawns or connects to, and/or to an ``.rrd`` file written
atomically (a failed run leaves no half file).

What is logged (units mm, s, deg/s, mm/s; the calibration frame, which is the calibration
camera's: x right, y down, z forward):

- ``world/rig/beams`` (static): each beam as a line from its point along its direction to past
  the computation origin; ``world/rig/points``, ``world/rig/viewpoints``, ``world/rig/origin``
  (c) and ``world/camera`` (the camera's centre, and its pinhole when the calibration has
  intrinsics).
- ``world/body``: the body's pose integrated from the twists (:data:`DRAW_STEP_S` means, by
  :class:`ldvtool.core.se3.PoseIntegrator`), drawn every :data:`POSE_DRAW_S`, as a transform
  whose origin is c at the first estimate; ``world/path``: its recent path.
- ``twist/w_x_deg_s`` ... ``twist/v_z_mm_s``: each DOF against time, three lines per row (the
  estimate, minus and plus 1 sigma: the estimator's covariance where it gives one, else the
  sigma predicted from the rig and the beam noise).
- ``beams/velocity_mm_s`` (one line per beam) and ``beams/valid_fraction``: the samples'
  mean valid velocity and the fraction of them valid over each :data:`DRAW_STEP_S`.
- ``counters/...``: samples, invalid samples, not estimated, and in a live run the input and
  output rates (1/s), the processing delay (p50, p99, ms) and the estimator's latency (ms).

Decimation is of what is drawn only: the estimator sees every sample. The time line is ``time``
(the samples' clock, s). What is drawn is sent every :data:`FLUSH_S` of wall-clock time (as
many sends a second at any data rate), queued and done a piece at a time
(:attr:`RerunLog.budget_s` per block at most), so that a live loop's block delay does not jump
when the drawing falls due.
"""

from __future__ import annotations

import contextlib
import functools
import math
import socket
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ldvtool._arrays import FloatArray
from ldvtool.core.model import Rig
from ldvtool.core.samples import BeamSamples, TwistSeries
from ldvtool.core.se3 import PoseIntegrator, rotation_to_quaternion
from ldvtool.errors import LdvError, OptionError

#: What to install when ``rerun`` is missing.
VIZ_EXTRA = 'pip install "ldvtool[viz]"'
#: The application id of every recording ldvtool logs.
APPLICATION_ID = "ldvtool"
#: Width of the bins over which samples and twists are averaged for drawing, s (data time):
#: 200 points a second per line.
DRAW_STEP_S = 5e-3
#: Drawn points are sent to Rerun every this much wall-clock time, s.
FLUSH_S = 0.2
#: The counters are logged every this much wall-clock time, s (and at the end).
COUNTERS_S = 1.0
#: At most this many samples, and as many estimates, a second are averaged for drawing (every
#: k-th of a faster stream); the counters count them all.
DRAWN_PER_S = 20_000
#: Rows (samples, estimates) averaged into bins at a time.
BIN_ROWS = 4096
#: The body's pose is drawn at most once per this much data time, s.
POSE_DRAW_S = 0.01
#: Points kept in ``world/path``.
PATH_POINTS = 500
#: The port ``--rerun`` spawns the viewer on, and the default one of ``--rerun-addr``.
VIEWER_PORT = 9876
#: How long the end of a run waits for the viewer to take the last data, s.
VIEWER_TIMEOUT_S = 5.0
#: The six DOF's entity names under ``twist/`` (w in deg/s, v in mm/s).
TWIST_ENTITIES = (
    "w_x_deg_s", "w_y_deg_s", "w_z_deg_s", "v_x_mm_s", "v_y_mm_s", "v_z_mm_s",
)  # fmt: skip
#: Colours of x, y, z.
AXIS_COLOURS = ((230, 60, 60), (60, 170, 60), (60, 110, 230))


def import_rerun() -> Any:
    """The ``rerun`` package; :class:`LdvError` naming the extra when it is not installed."""
    try:
        import rerun
    except ImportError:
        raise LdvError(f"the 3-D view needs the optional package rerun-sdk: {VIZ_EXTRA}") from None
    return rerun


@dataclass(frozen=True)
class RerunTarget:
    """Where the logged data go.

    Attributes
    ----------
    spawn:
        Spawn a viewer (``--rerun`` without ``--rerun-addr``).
    addr:
        ``HOST:PORT`` of a running viewer to connect to (``--rerun-addr``).
    save:
        The ``.rrd`` file to write (``--rerun-save``).
    """

    spawn: bool = False
    addr: str | None = None
    save: Path | None = None


def rerun_target(
    rerun: bool,
    addr: str | None,
    save: Path | None,
    *,
    force: bool = False,
    inputs: Mapping[str, Any] | None = None,
) -> RerunTarget | None:
    """Check ``--rerun``, ``--rerun-addr`` and ``--rerun-save`` before any work.

    ``--rerun-addr`` implies ``--rerun``. ``--rerun-save`` must end in ``.rrd`` and is refused
    when it exists unless ``force`` (and never replaces one of ``inputs``,
    :func:`ldvtool.io.atomic.check_outputs`). ``rerun-sdk`` must be importable.

    Returns
    -------
    The target, or None when none of the three is given.
    """
    from ldvtool.io.atomic import check_outputs

    if not rerun and addr is None and save is None:
        return None
    if addr is not None:
        viewer_url(addr)
    if save is not None:
        if save.suffix.lower() != ".rrd":
            raise OptionError(f"--rerun-save must end in .rrd, got {save}")
        check_outputs({"--rerun-save": save}, force=force, inputs=inputs)
    import_rerun()
    return RerunTarget(spawn=rerun and addr is None, addr=addr, save=save)


def viewer_url(addr: str) -> str:
    """The gRPC URL of the viewer at ``HOST:PORT`` (or a ``rerun+http://`` URL as it is)."""
    if addr.startswith(("rerun://", "rerun+http://", "rerun+https://")):
        return addr
    host, sep, port = addr.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise OptionError(
            f"--rerun-addr must be HOST:PORT (for example 127.0.0.1:9876), got {addr}"
        )
    return f"rerun+http://{host}:{port}/proxy"


def _listening(url: str, timeout_s: float = 1.0) -> str | None:
    """None when something accepts connections at ``url``'s host and port, else why not."""
    hostport = url.split("://", 1)[1].split("/", 1)[0]
    host, _, port = hostport.rpartition(":")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            return None
    except OSError as exc:
        return exc.strerror or str(exc)


@contextlib.contextmanager
def recording_stream(
    target: RerunTarget, name: str, on_warning: Callable[[str], None] = lambda message: None
) -> Iterator[Any]:
    """A ``rerun.RecordingStream`` logging to ``target``; the ``.rrd`` file is complete on disk
    when the block ends without an error, and removed when it ends with one.

    A viewer that cannot be reached (nobody listening at ``--rerun-addr``, a viewer that cannot
    be spawned) is one call of ``on_warning``; logging goes on to the file, if any.
    """
    from ldvtool.io.atomic import atomic_path

    rr = import_rerun()
    with contextlib.ExitStack() as stack:
        sinks: list[Any] = []
        if target.save is not None:
            tmp = stack.enter_context(atomic_path(target.save))
            sinks.append(rr.FileSink(str(tmp)))
        if target.addr is not None:
            url = viewer_url(target.addr)
            why = _listening(url)
            if why is None:
                sinks.append(rr.GrpcSink(url))
            else:
                on_warning(
                    f"--rerun-addr {target.addr}: no viewer listens there ({why}); going on "
                    "without the 3-D view"
                )
        elif target.spawn:
            url = f"rerun+http://127.0.0.1:{VIEWER_PORT}/proxy"
            try:
                rr.spawn(port=VIEWER_PORT, connect=False, memory_limit="25%")
                why = _listening(url)
            except Exception as exc:  # no viewer binary: the run goes on
                why = str(exc)
            if why is None:
                sinks.append(rr.GrpcSink(url))
            else:  # a viewer that started and ended at once (no display) listens nowhere
                on_warning(f"--rerun: the viewer could not be started ({why}); going on without it")
        rec = rr.RecordingStream(APPLICATION_ID)
        if sinks:
            rec.set_sinks(*sinks)
        rec.send_recording_name(name)
        try:
            yield rec
            try:
                rec.flush(timeout_sec=VIEWER_TIMEOUT_S)
            except RuntimeError as exc:  # the viewer went away: the file is flushed below
                on_warning(f"the 3-D viewer did not take the last data ({exc})")
        finally:
            # the file is closed before atomic_path renames or removes it
            rec.disconnect()


def _beam_ends_mm(rig: Rig) -> FloatArray:
    """(B, 2, 3) each beam's line from its point to 15 % past its closest approach to c, mm."""
    P, D = rig.points_mm, rig.directions
    s = np.einsum("ij,ij->i", np.asarray(rig.origin_mm)[None, :] - P, D)
    s = np.where(s > 0, 1.15 * s, 1000.0)
    return np.stack([P, P + s[:, None] * D], axis=1)


def log_rig(rec: Any, rig: Rig, camera: Mapping[str, Any] | None = None) -> None:
    """Log the rig (static): beams, their points, viewpoints, c, the camera (see the module)."""
    import rerun as rr

    from ldvtool.core.conditions import analyse_rig

    labels = [f"beam {i}" for i in rig.ids]
    rec.log("world", rr.ViewCoordinates.RDF, static=True)
    rec.log(
        "world/rig/beams", rr.LineStrips3D(list(_beam_ends_mm(rig)), labels=labels), static=True
    )
    rec.log("world/rig/points", rr.Points3D(rig.points_mm, labels=labels, radii=3.0), static=True)
    rec.log(
        "world/rig/origin",
        rr.Points3D([rig.origin_mm], labels=["c"], colors=[(255, 200, 0)], radii=8.0),
        static=True,
    )
    try:
        vps = analyse_rig(rig).viewpoints
    except (ValueError, LdvError):  # a degenerate rig: no viewpoints to draw
        vps = ()
    if vps:
        rec.log(
            "world/rig/viewpoints",
            rr.Points3D(
                [vp.point_mm for vp in vps],
                labels=[f"viewpoint of {', '.join(map(str, vp.beam_ids))}" for vp in vps],
                colors=[(0, 0, 0)],
                radii=6.0,
            ),
            static=True,
        )
    log_camera(rec, camera)


def log_camera(rec: Any, camera: Mapping[str, Any] | None) -> None:
    """The calibration camera at the frame's origin, with its pinhole when ``camera`` (the
    calibration's ``camera`` section, or one of the same keys) has ``matrix`` and
    ``image_size``."""
    import rerun as rr

    rec.log(
        "world/camera/centre",
        rr.Points3D([[0.0, 0.0, 0.0]], labels=["camera"], colors=[(90, 90, 90)], radii=8.0),
        static=True,
    )
    if camera and "matrix" in camera and "image_size" in camera:
        rec.log(
            "world/camera/image",
            rr.Pinhole(
                image_from_camera=np.asarray(camera["matrix"], dtype=np.float64),
                resolution=list(camera["image_size"]),
                image_plane_distance=100.0,
            ),
            static=True,
        )


def _bin_means(
    b: NDArray[np.int64], values: list[FloatArray], used: NDArray[np.bool_]
) -> tuple[NDArray[np.int64], list[FloatArray], FloatArray]:
    """Means over the bins ``b`` (N,, non-decreasing, as the times are) of each of ``values``
    ((N,) or (N, K)) over the rows ``used`` (N,): the bins present (M,), the means ((M,) or
    (M, K), NaN in a bin without a used row) and the rows used per bin (M,). The rows of a bin
    are contiguous, so each sum is one ``np.add.reduceat`` (no sort, no pass per column);
    ``values`` are zeroed in place where not used, so that a NaN there does not reach a sum."""
    if np.any(b[1:] < b[:-1]):  # not in time order: sort it first
        order = np.argsort(b, kind="stable")
        b, used, values = b[order], used[order], [v[order] for v in values]
    starts = np.flatnonzero(np.r_[True, b[1:] != b[:-1]])
    n = np.add.reduceat(used.astype(np.float64), starts)
    means = []
    unused = None if used.all() else ~used
    for v in values:
        if unused is not None:
            v[unused] = 0.0
        with np.errstate(invalid="ignore", divide="ignore"):
            m = np.add.reduceat(v, starts, axis=0) / (n[:, None] if v.ndim == 2 else n)
        m[n == 0] = np.nan
        means.append(m)
    return b[starts], means, n


class _Pending:
    """Rows waiting to be drawn; :meth:`take` returns those of the bins that are complete."""

    def __init__(self) -> None:
        self.parts: list[tuple[NDArray[Any], ...]] = []
        self.t_last = -math.inf
        self.rows = 0

    def add(self, *columns: NDArray[Any]) -> None:
        if len(columns[0]):
            self.parts.append(columns)
            self.t_last = float(columns[0][-1])
            self.rows += len(columns[0])

    def take(self, step_s: float, final: bool) -> tuple[NDArray[Any], ...] | None:
        if not self.parts:
            return None
        cols = tuple(np.concatenate(c) for c in zip(*self.parts, strict=True))
        self.parts, self.rows = [], 0
        if final:
            return cols
        # the last bin may still grow: keep its rows for the next flush
        cut = int(np.searchsorted(cols[0], math.floor(cols[0][-1] / step_s) * step_s))
        if cut < len(cols[0]):
            self.parts.append(tuple(c[cut:] for c in cols))
            self.rows = len(cols[0]) - cut
        return tuple(c[:cut] for c in cols) if cut else None


class _Thinning:
    """Every k-th row of a stream, continuing across its blocks, with k from the stream's rate
    so that at most ``drawn_per_s`` rows a second are averaged for drawing; k is prime to
    ``period`` (the beams), so that the beams of a time-division stream take turns."""

    def __init__(self, drawn_per_s: float, period: int) -> None:
        self.drawn_per_s, self.period = drawn_per_s, period
        self.k, self.phase = 1, 0

    def rows(self, t: FloatArray) -> slice:
        """The rows of a block (times (N,), s) to draw."""
        n = len(t)
        span = float(t[-1] - t[0]) if n > 1 else 0.0
        if span > 0:
            k = max(1, int(n / span / self.drawn_per_s))
            while math.gcd(k, self.period) != 1:
                k += 1
            if k != self.k:
                self.k, self.phase = k, 0
        start = self.phase
        self.phase = (start - n) % self.k
        return slice(start, None, self.k)


class RerunLog:
    """Logs a stream of beam samples and twists (``measure``, ``replay``) to Rerun.

    A context manager (:func:`recording_stream` opens on entry, the ``.rrd`` file is complete
    on a clean exit). ``write_samples`` and ``write_twists`` take every block (a
    :class:`ldvtool.acquisition.run.Sink` of ``measure_live``), ``update`` the live state after
    each block (its counters: :func:`live_display`); ``write`` is ``write_twists``, so that the
    logger can stand in for a replay's twist writer (:func:`replay_with_rerun`).

    Parameters
    ----------
    target:
        Where to log (:func:`rerun_target`).
    rig:
        The calibration's rig (beams, c).
    name:
        The recording's name (``ldvtool measure``, the replayed file).
    camera:
        The calibration's ``camera`` section, for the camera's pinhole.
    beam_noise_mm_s:
        1-sigma noise of the beams, mm/s ((B,) or a scalar): the band of twists that come
        without a covariance is the sigma it predicts; None: no band for those.
    budget_s:
        Wall-clock time spent drawing per block at most (at least one piece of drawing is done
        per block, and all of it when more than a few flushes are waiting); None: all at once.
    on_warning:
        Called with a line for a viewer that cannot be reached.
    draw_step_s, flush_s, drawn_per_s:
        :data:`DRAW_STEP_S`, :data:`FLUSH_S`, :data:`DRAWN_PER_S`.
    """

    def __init__(
        self,
        target: RerunTarget,
        rig: Rig,
        *,
        name: str = "ldvtool",
        camera: Mapping[str, Any] | None = None,
        beam_noise_mm_s: Any = None,
        budget_s: float | None = 5e-4,
        on_warning: Callable[[str], None] = lambda message: None,
        draw_step_s: float = DRAW_STEP_S,
        flush_s: float = FLUSH_S,
        drawn_per_s: float = DRAWN_PER_S,
    ) -> None:
        self.target, self.rig, self.name, self.camera = target, rig, name, camera
        self.budget_s, self.on_warning = budget_s, on_warning
        self.step_s, self.flush_s = draw_step_s, flush_s
        self.predicted: FloatArray | None = None
        self._variance = np.zeros(6)
        #: Whether the band is the estimates' covariance (None until the first twists).
        self._covariance: bool | None = None
        self.predicted_from(beam_noise_mm_s)
        self.samples = self.invalid = self.estimates = self.not_estimated = 0
        #: Whether the twists logged have a 1-sigma band (a covariance or a predicted sigma).
        self.band = False
        self._rows = rig.rows_of
        self._samples, self._twists = _Pending(), _Pending()
        self._thin_samples = _Thinning(drawn_per_s, rig.n_beams)
        self._thin_twists = _Thinning(drawn_per_s, 1)
        self._binned_samples: list[tuple[FloatArray, FloatArray, FloatArray]] = []
        self._binned_twists: list[tuple[FloatArray, FloatArray, FloatArray, FloatArray]] = []
        self._tasks: deque[Callable[[], None]] = deque()
        self._next_flush = self._next_counters = -math.inf
        self._integrator = PoseIntegrator(draw_step_s)
        self._path: deque[FloatArray] = deque(maxlen=PATH_POINTS)
        self._stack: contextlib.ExitStack | None = None
        self._state: Any = None
        self.rec: Any = None

    def predicted_from(self, beam_noise_mm_s: Any) -> None:
        """Set the band of twists without a covariance from the beams' noise, mm/s."""
        from ldvtool.core.solver import predicted_sigma

        if beam_noise_mm_s is not None:
            noise = np.asarray(beam_noise_mm_s, dtype=np.float64)
            self.predicted = predicted_sigma(self.rig.matrix(), noise)
            self._variance = self.predicted**2

    # -- the context -------------------------------------------------------------------------

    def __enter__(self) -> RerunLog:
        import rerun as rr

        with contextlib.ExitStack() as stack:
            self.rec = stack.enter_context(
                recording_stream(self.target, self.name, self.on_warning)
            )
            self.rec.send_blueprint(_live_blueprint())
            log_rig(self.rec, self.rig, self.camera)
            for k, entity in enumerate(TWIST_ENTITIES):
                colour = AXIS_COLOURS[k % 3]
                self.rec.log(
                    f"twist/{entity}",
                    rr.SeriesLines(
                        names=[entity, "-1 sigma", "+1 sigma"],
                        colors=[colour, (150, 150, 150), (150, 150, 150)],
                        widths=[1.5, 0.5, 0.5],
                    ),
                    static=True,
                )
            names = [f"beam {i}" for i in self.rig.ids]
            for entity in ("beams/velocity_mm_s", "beams/valid_fraction"):
                self.rec.log(entity, rr.SeriesLines(names=names), static=True)
            self.rec.log(
                "world/body/axes",
                rr.Arrows3D(vectors=np.eye(3) * 100.0, colors=list(AXIS_COLOURS)),
                static=True,
            )
            self._stack = stack.pop_all()
        return self

    def summary(self) -> str | None:
        """``3-D view: FILE.rrd`` for the end of a run that saved one; None for a viewer only."""
        return None if self.target.save is None else f"3-D view: {self.target.save}"

    def __exit__(self, kind: Any, exc: Any, tb: Any) -> None:
        stack, self._stack = self._stack, None
        if stack is None:
            return
        try:
            if kind is None:
                self._flush(final=True)
                self._run(None)
        finally:
            stack.__exit__(kind, exc, tb)

    # -- the stream --------------------------------------------------------------------------

    def write_samples(self, block: BeamSamples) -> None:
        """Count the block and queue its samples for drawing."""
        n = len(block)
        if n == 0:
            return
        self.samples += n
        self.invalid += n - int(np.count_nonzero(block.valid))
        rows = self._thin_samples.rows(block.t_s)
        self._samples.add(
            block.t_s[rows], block.beam[rows], block.velocity_mm_s[rows], block.valid[rows]
        )
        self._bin(final=False)
        self._tick()

    def write_twists(self, series: TwistSeries) -> None:
        """Count the estimates and queue them for drawing."""
        if len(series) == 0:
            return
        self.estimates += len(series)
        self.not_estimated += int(np.count_nonzero(~series.ok))
        cov = series.covariance
        if self._covariance is None:  # the first twists tell whether a covariance comes
            self._covariance = cov is not None
        if self._covariance:
            var = (
                np.diagonal(cov, axis1=1, axis2=2)
                if cov is not None
                else np.broadcast_to(self._variance, series.twist.shape)
            )
        else:  # the predicted sigma (or none) is drawn: no column to keep
            var = np.empty((len(series), 0))
        self.band = bool(self._covariance) or self.predicted is not None
        rows = self._thin_twists.rows(series.t_s)
        self._twists.add(series.t_s[rows], series.twist[rows], series.ok[rows], var[rows])
        self._bin(final=False)
        self._tick()

    write = write_twists

    def update(self, state: Any) -> None:
        """The live state (:class:`ldvtool.acquisition.run.LiveState`), whose counters are
        logged with the next drawing."""
        self._state = state

    @staticmethod
    def _live_counters(state: Any) -> dict[str, float]:
        return {
            "input_rate_hz": state.input_rate_hz,
            "output_rate_hz": state.output_rate_hz,
            "delay_p50_ms": state.delay_percentile_ms(50),
            "delay_p99_ms": state.delay_percentile_ms(99),
            "latency_ms": state.latency_s * 1e3,
            "overruns": state.overruns,
            "malformed_lines": state.malformed,
        }

    # -- drawing -----------------------------------------------------------------------------

    def _tick(self) -> None:
        # by the wall clock: as many sends a second however fast the data come (a replay, an
        # unpaced source); the bins themselves are of data time
        now = time.perf_counter()
        if now >= self._next_flush:
            self._flush(final=False)
            self._next_flush = now + self.flush_s
        self._run(self.budget_s)

    def _run(self, budget_s: float | None) -> None:
        if budget_s is None or len(self._tasks) > 64:
            while self._tasks:
                self._tasks.popleft()()
            return
        start = time.perf_counter()
        while self._tasks:
            self._tasks.popleft()()
            if time.perf_counter() - start >= budget_s:
                break

    def _bin(self, final: bool, now: bool = False) -> None:
        """Average the bins that are complete (all with ``final``) once :data:`BIN_ROWS` rows
        wait (or ``now``, before drawing), so that the cost is spread over the blocks as they
        come, in pieces large enough for numpy's overhead per call not to count."""
        now = now or final
        if now or self._samples.rows >= BIN_ROWS:
            samples = self._samples.take(self.step_s, final)
            if samples is not None:
                self._binned_samples.append(self._bin_samples(*samples))
        if now or self._twists.rows >= BIN_ROWS:
            twists = self._twists.take(self.step_s, final)
            if twists is not None:
                self._binned_twists.append(self._bin_twists(*twists))

    def _flush(self, final: bool) -> None:
        self._bin(final=final, now=True)
        if self._binned_samples:
            t_bin, velocity, valid = (
                np.concatenate(c) for c in zip(*self._binned_samples, strict=True)
            )
            self._binned_samples = []
            self._tasks.append(
                functools.partial(self._send, "beams/velocity_mm_s", t_bin, velocity)
            )
            self._tasks.append(functools.partial(self._send, "beams/valid_fraction", t_bin, valid))
        if self._binned_twists:
            t_bin, twist, sigma, w = (
                np.concatenate(c) for c in zip(*self._binned_twists, strict=True)
            )
            self._binned_twists = []
            self._queue_twists(t_bin, twist, sigma, w)
        t = max(self._samples.t_last, self._twists.t_last)
        now = time.perf_counter()
        if math.isfinite(t) and (final or now >= self._next_counters):
            self._next_counters = now + COUNTERS_S
            counts: dict[str, float] = {
                "samples": self.samples,
                "invalid_samples": self.invalid,
                "estimates": self.estimates,
                "not_estimated": self.not_estimated,
            }
            if self._state is not None:
                counts |= self._live_counters(self._state)
            self._tasks.append(functools.partial(self._send_counters, t, counts))

    def _send_counters(self, t: float, counts: Mapping[str, float]) -> None:
        import rerun as rr

        self.rec.set_time("time", duration=t)
        for name, value in counts.items():
            if math.isfinite(value):
                self.rec.log(f"counters/{name}", rr.Scalars(float(value)))

    def _send(self, entity: str, t: FloatArray, values: FloatArray) -> None:
        import rerun as rr

        self.rec.send_columns(
            entity,
            indexes=[rr.TimeColumn("time", duration=t)],
            columns=rr.Scalars.columns(scalars=values),
        )

    def _bin_samples(
        self, t: FloatArray, beam: NDArray[Any], v: FloatArray, ok: NDArray[np.bool_]
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The bins' times (M,), s, mean valid velocity per beam (M, B), mm/s, and fraction
        of valid samples per beam (M, B) (NaN: no such sample in the bin), of the samples'
        times (N,), s, beam ids (N,), velocities (N,), mm/s, and validity (N,)."""
        # one cell per bin and beam: counts, valid counts and valid sums by np.bincount
        n = self.rig.n_beams
        b = np.floor(t / self.step_s).astype(np.int64)
        size = (int(b[-1] - b[0]) + 1) * n
        key = (b - b[0]) * n + self._rows(beam)
        total = np.bincount(key, minlength=size).reshape(-1, n).astype(np.float64)
        key_ok = key[ok]
        good = np.bincount(key_ok, minlength=size).reshape(-1, n).astype(np.float64)
        vsum = np.bincount(key_ok, weights=v[ok], minlength=size).reshape(-1, n)
        present = total.sum(axis=1) > 0
        total, good, vsum = total[present], good[present], vsum[present]
        with np.errstate(invalid="ignore", divide="ignore"):
            velocity = np.where(good > 0, vsum / good, np.nan)
            valid = np.where(total > 0, good / total, np.nan)
        return (b[0] + np.flatnonzero(present) + 0.5) * self.step_s, velocity, valid

    def _bin_twists(
        self, t: FloatArray, X: FloatArray, ok: NDArray[np.bool_], var: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """The bins' times (M,), s (the mean time of their estimates), mean twists (M, 6)
        and 1-sigma (M, 6), rad/s and mm/s, and estimates per bin (M,)."""
        b = np.floor(t / self.step_s).astype(np.int64)
        # X, t and var are the concatenated copies of _Pending.take: zeroed in place
        values = [X, t if ok.all() else t.copy()] + ([var] if self._covariance else [])
        bins, means, w = _bin_means(b, values, ok)
        t_bin = np.where(w > 0, means[1], (bins + 0.5) * self.step_s)
        twist = means[0]
        if self._covariance:
            sigma = np.sqrt(means[2])
        else:
            sigma = np.broadcast_to(np.sqrt(self._variance), twist.shape)
        return t_bin, twist, sigma, w

    def _queue_twists(
        self, t_bin: FloatArray, twist: FloatArray, sigma: FloatArray, w: FloatArray
    ) -> None:
        scale = np.array([180.0 / math.pi] * 3 + [1.0] * 3)
        for k, entity in enumerate(TWIST_ENTITIES):
            x, s = twist[:, k] * scale[k], sigma[:, k] * scale[k]
            cols = np.column_stack([x, x - s, x + s]) if self.band else x[:, None]
            self._tasks.append(functools.partial(self._send, f"twist/{entity}", t_bin, cols))
        good = w > 0
        if np.any(good):
            self._queue_pose(t_bin[good], twist[good])

    def _queue_pose(self, t: FloatArray, X: FloatArray) -> None:
        """Integrate the binned twists (:class:`ldvtool.core.se3.PoseIntegrator`, continuing
        from the last bin) and queue the body's transform and path."""
        import rerun as rr

        t, G = self._integrator.add(TwistSeries(t, X, self.rig.origin_mm))
        # drawn every POSE_DRAW_S at most, and at the end of the flush
        cell = np.floor(t / POSE_DRAW_S)
        pick = np.flatnonzero(np.r_[cell[1:] != cell[:-1], True])
        t, G = t[pick], G[pick]
        # the pose is in the frame with origin c: the body frame starts at c and moves by p
        position = np.asarray(self.rig.origin_mm, dtype=np.float64) + G[:, :3, 3]
        self._path.extend(position)
        path = np.array(self._path)

        # as quaternions (x, y, z, w): Rerun encodes them ten times faster than 3 x 3 matrices
        quaternion = rotation_to_quaternion(G[:, :3, :3])

        def send() -> None:
            self.rec.send_columns(
                "world/body",
                indexes=[rr.TimeColumn("time", duration=t)],
                columns=rr.Transform3D.columns(translation=position, quaternion=quaternion),
            )
            self.rec.set_time("time", duration=float(t[-1]))
            self.rec.log("world/path", rr.LineStrips3D([path], colors=[(200, 120, 0)]))

        self._tasks.append(send)


def _live_blueprint() -> Any:
    """The viewer's layout of a run: the 3-D view beside the six DOF, the beams, the counters."""
    import rerun.blueprint as rrb

    dofs = [rrb.TimeSeriesView(origin=f"/twist/{e}", name=e) for e in TWIST_ENTITIES]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="/world", name="rig and body (mm)"),
            rrb.Vertical(
                rrb.Grid(*dofs, grid_columns=3),
                rrb.Horizontal(
                    rrb.TimeSeriesView(origin="/beams/velocity_mm_s", name="beams (mm/s)"),
                    rrb.TimeSeriesView(origin="/beams/valid_fraction", name="valid fraction"),
                ),
                rrb.TimeSeriesView(origin="/counters", name="counters"),
                row_shares=[3, 2, 1],
            ),
            column_shares=[2, 3],
        )
    )


def _calibration_blueprint() -> Any:
    """The viewer's layout of a calibration: the 3-D view beside the images skipped."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="/", name="beams, spots, rays, boards (camera frame, mm)"),
            rrb.TextDocumentView(origin="/calibration/skipped_images", name="images skipped"),
            column_shares=[4, 1],
        )
    )


def log_calibration(
    target: RerunTarget,
    run: Any,
    base: Rig | None = None,
    *,
    on_warning: Callable[[str], None] = lambda message: None,
) -> None:
    """Log a calibration run: board poses, spots, rays and fitted lines, rejected spots marked.

    Entities (camera frame, mm, static): ``world/camera`` (centre and pinhole),
    ``calibration/beam_<id>/line`` (the fitted line over the depth it was measured at),
    ``.../spots`` (the spots used, labelled with their image), ``.../rejected`` (the spots the
    robust fit rejected, red, labelled with their image and distance from the line), ``.../rays``
    (the camera ray to each spot), ``calibration/boards/beam_<id>/<image>`` (each board's
    outline, labelled with the image and its corners' RMS, px; one step of the sequence time line
    ``image`` per beam image, so that stepping through it shows the boards one by one),
    ``calibration/skipped_images`` (the images skipped and why) and the rig of the beams
    fitted (:func:`log_rig`, also when it cannot sense 6 DOF).

    Parameters
    ----------
    run:
        A :class:`~ldvtool.calibration.pipeline.CalibrationRun`.
    base:
        The rig of the file the beams go to (its origin c is drawn), or None (c at the
        camera's centre, as in a new file).
    """
    import rerun as rr

    try:  # the rig of the beams fitted, drawn even when it cannot sense 6 DOF
        rig = run.rig(base) if run.beams else None
    except (ValueError, LdvError):
        rig = None

    name = f"ldvtool calibrate {run.layout.root}"
    with recording_stream(target, name, on_warning) as rec:
        rec.send_blueprint(_calibration_blueprint())
        rec.log("/", rr.ViewCoordinates.RDF, static=True)
        camera = {"matrix": run.camera.matrix, "image_size": run.camera.image_size}
        if rig is not None:
            log_rig(rec, rig, camera)
        else:
            log_camera(rec, camera)
        for k, (bid, bc) in enumerate(run.beams.items()):
            f, entity = bc.fit, f"calibration/beam_{bid}"
            colour = AXIS_COLOURS[k % 3]
            z1 = float(f.z_range_mm[1]) * 1.1
            ends = np.array([f.point_at_z(0.0), f.point_at_z(z1)])
            line = rr.LineStrips3D([ends], labels=[f"beam {bid}"], colors=[colour])
            rec.log(f"{entity}/line", line, static=True)
            pts = np.asarray(bc.points_mm, dtype=np.float64)
            names = [f"{Path(p).parent.name}/{Path(p).name}" for p in bc.images]
            used = np.asarray(f.inliers, dtype=bool)
            labels = [names[i] for i in np.flatnonzero(used)]
            spots = rr.Points3D(pts[used], colors=[colour], radii=2.0, labels=labels)
            rec.log(f"{entity}/spots", spots, static=True)
            rejected = np.flatnonzero(~used)
            rec.log(
                f"{entity}/rejected",
                rr.Points3D(
                    pts[rejected],
                    colors=[(255, 0, 0)],
                    radii=5.0,
                    labels=[
                        f"rejected: {names[i]} ({f.distances_mm[i]:.2f} mm off)" for i in rejected
                    ],
                ),
                static=True,
            )
            rays = np.stack([np.zeros_like(pts), pts], axis=1)
            rays_strips = rr.LineStrips3D(list(rays), colors=[(*colour, 80)], radii=0.3)
            rec.log(f"{entity}/rays", rays_strips, static=True)
        outline = run.board.outline_mm(1.0)
        for step, r in enumerate(run.beam_images):
            if r.pose is None:
                continue
            q = outline @ r.pose.R_cam_board.T + r.pose.t_cam_board_mm
            label = f"{r.name}: corners {r.pose.rms_px:.2f} px RMS"
            strip = rr.LineStrips3D([np.vstack([q, q[:1]])], labels=[label], radii=0.5)
            stem = rr.escape_entity_path_part(Path(r.path).stem)
            entity = f"calibration/boards/beam_{r.beam}/{stem}"
            rec.set_time("image", sequence=step)
            rec.log(entity, strip)
        skipped = [f"- {name}: {why}" for name, why in run.problems()]
        rec.log(
            "calibration/skipped_images",
            rr.TextDocument("\n".join(skipped) or "none", media_type="text/markdown"),
            static=True,
        )


class _LiveDisplay:
    """The display of a live run with the loggers' counters: ``update`` calls all of them."""

    def __init__(self, view: Any, logs: list[RerunLog]) -> None:
        self.view, self.logs = view, logs

    def update(self, state: Any) -> None:
        if self.view is not None:
            self.view.update(state)
        for log in self.logs:
            log.update(state)


@contextlib.contextmanager
def live_display(display: Any, logs: list[RerunLog]) -> Iterator[_LiveDisplay]:
    """``display`` (a context manager whose value has ``update(state)``, or None) together with
    the live counters of ``logs`` (the same :class:`RerunLog` objects given as sinks)."""
    with display if display is not None else contextlib.nullcontext() as view:
        yield _LiveDisplay(view, logs)


class _ReplayedRecording:
    """A recording whose chunks are also logged (those read before the log opens are kept)."""

    def __init__(self, reader: Any, log: RerunLog) -> None:
        self.reader, self.log, self.early = reader, log, list[BeamSamples]()

    @property
    def metadata(self) -> Any:
        return self.reader.metadata

    def __getattr__(self, name: str) -> Any:
        return getattr(self.reader, name)

    def chunks(self) -> Iterator[BeamSamples]:
        for chunk in self.reader.chunks():
            if self.log.rec is None:
                self.early.append(chunk)
            else:
                self.log.write_samples(chunk)
            yield chunk


class _Tee:
    """A replay's twist writer that also logs (``inner`` None: only logs)."""

    def __init__(self, inner: Any, log: RerunLog) -> None:
        self.inner, self.log = inner, log

    def write(self, series: TwistSeries) -> None:
        if self.inner is not None:
            self.inner.write(series)
        self.log.write_twists(series)

    def add_metadata(self, extra: Mapping[str, Any]) -> None:
        """The metadata given at the end, to the table's writer (the log keeps none)."""
        if self.inner is not None and hasattr(self.inner, "add_metadata"):
            self.inner.add_metadata(extra)


def replay_with_rerun(
    target: RerunTarget | None,
    reader: Any,
    open_output: Callable[[dict[str, Any]], Any] | None,
    rig: Rig,
    *,
    name: str,
    camera: Mapping[str, Any] | None = None,
    on_warning: Callable[[str], None] = lambda message: None,
) -> tuple[Any, Callable[[dict[str, Any]], Any] | None]:
    """The recording and the ``open_output`` of
    :func:`ldvtool.core.replay.replay_recording` with a :class:`RerunLog` of everything
    replayed (both as they are when ``target`` is None).

    The log opens with the twist table (``open_output``), whose metadata give the beam noise
    of the 1-sigma band, and closes with it: a replay that fails leaves no ``.rrd`` file.
    """
    if target is None:
        return reader, open_output
    log = RerunLog(target, rig, name=name, camera=camera, budget_s=None, on_warning=on_warning)
    replayed = _ReplayedRecording(reader, log)

    @contextlib.contextmanager
    def opened(meta: dict[str, Any]) -> Iterator[_Tee]:
        log.predicted_from(meta.get("beam_noise_mm_s"))
        with contextlib.ExitStack() as stack:
            stack.enter_context(log)
            for chunk in replayed.early:
                log.write_samples(chunk)
            replayed.early.clear()
            inner = stack.enter_context(open_output(meta)) if open_output is not None else None
            yield _Tee(inner, log)

    return replayed, opened
