"""Reference motion from tracked poses, and comparing two twist streams in time.

Twist from poses
----------------
A camera tracks the board: ``T_k`` (4, 4), board to camera (calibration) frame, mm, at frame
times ``t_k``. The board's spatial twist in the camera frame, at the frame origin, is
``(dT/dt) T^-1 = X_0^``; at the computation origin c it is ``v_c = v_0 + w x c`` (the design
contract's twist). For each frame k, the poses of the frames within ``window_s`` around it are
expressed relative to it, ``xi_j = log(T_j T_k^-1)`` (a 6-vector, zero at j = k), and a
polynomial of degree ``polyorder`` in ``t_j - t_k`` is fitted to each component by least squares
(Savitzky-Golay on the pose log, valid for any spacing of the frames); its slope at ``t_k`` is
``X_0(t_k)`` exactly for poses that are a polynomial motion of that degree, and the fit averages
the tracking noise over the window. A frame whose window holds fewer than ``polyorder + 2``
tracked frames, does not reach three quarters of the way to both of its ends (the ends of the
sequence), or has a gap longer than ``max_gap_s``, gets no twist (NaN). A frame where the body
was not tracked, inside a gap no longer than ``max_gap_s``, gets one too: its pose is first
taken from the fit around the nearest tracked frame, and the poses of its window are then
expressed relative to that pose.

Time offset
-----------
Two streams of the same motion (LDV twists and camera twists) are compared on their angular
velocity ``w(t)``, which does not depend on the origin, or, given the rig, on the beam values
``A X`` both imply (far less affected by a calibration error; both by
:func:`estimate_time_offset`): both are resampled on a common grid and cross-correlated (the
components together, normalised over the overlap at each lag); the lag of the peak (refined by
a parabola through its three highest points) is the offset, and the spread of the lags found on
separate segments of the overlap gives its uncertainty. :func:`align_reference` puts a
reference twist table on the recording's clock this way (``replay --reference`` and ``refine``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ldvtool._arrays import FloatArray
from ldvtool.core.model import shift_twist
from ldvtool.core.samples import TwistSeries
from ldvtool.core.se3 import se3_exp, so3_left_jacobian, so3_log

if TYPE_CHECKING:
    from ldvtool.core.frame_align import FrameAlignment, TrackerReference


#: Default fitting window (s) and degree of :func:`twist_from_poses`: a cubic over 0.2 s passes
#: the velocity within 1 % up to 2.4 Hz (-3 dB at 6 Hz), as a quadratic over 0.04 s does (1 %
#: at 2.5 Hz), with a few times less noise, since the noise of the slope falls as the window's
#: length to the power 1.5.
DEFAULT_WINDOW_S = 0.2
DEFAULT_POLYORDER = 3
#: Relative tolerance on the window's half-width: samples this close to its edge are inside.
WINDOW_EDGE_TOL = 1e-9
#: Largest clock offset searched by default (s), or a fifth of the streams' overlap if shorter.
DEFAULT_MAX_OFFSET_S = 1.0


def se3_log(G: ArrayLike) -> FloatArray:
    """Twist coordinates ``(r, u)`` with ``exp((r, u)^) = G``: (4, 4) -> (6,), (M, 4, 4) -> (M, 6).

    ``r`` is the rotation vector (rad) and ``u = J(r)^-1 p`` (mm), the inverse of
    :func:`ldvtool.core.se3.se3_exp` with ``dt = 1``.
    """
    G_ = np.asarray(G, dtype=np.float64)
    r = so3_log(G_[..., :3, :3])
    J = so3_left_jacobian(r)
    u = np.linalg.solve(J, G_[..., :3, 3][..., None])[..., 0]
    return np.concatenate([r, u], axis=-1)


def twist_from_poses(
    t_s: ArrayLike,
    poses: ArrayLike,
    origin_mm: ArrayLike = (0.0, 0.0, 0.0),
    window_s: float = DEFAULT_WINDOW_S,
    polyorder: int = DEFAULT_POLYORDER,
    max_gap_s: float | None = None,
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Spatial twist of a tracked body at every frame (see the module docstring).

    Parameters
    ----------
    t_s:
        (K,) frame times, s, increasing.
    poses:
        (K, 4, 4) body-to-calibration-frame poses, mm; rows with NaN are frames where the body
        was not tracked.
    origin_mm:
        (3,) computation origin c the twists are expressed at, mm.
    window_s:
        Width of the fitting window, s (centred on each frame).
    polyorder:
        Degree of the local polynomial (>= 1).
    max_gap_s:
        Longest stretch without a tracked frame inside a window that is bridged; default a
        quarter of the window.

    Returns
    -------
    twist:
        (K, 6) rad/s and mm/s at ``origin_mm``; NaN where not estimated.
    ok:
        (K,) where a twist was estimated.
    """
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    T = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    if len(t) != len(T):
        raise ValueError(f"{len(t)} times for {len(T)} poses")
    if polyorder < 1:
        raise ValueError("polyorder must be at least 1")
    if not (window_s > 0 and math.isfinite(window_s)):
        raise ValueError("window_s must be a positive number")
    gap = window_s / 4 if max_gap_s is None else float(max_gap_s)
    tracked = np.all(np.isfinite(T.reshape(len(T), -1)), axis=1)
    idx = np.flatnonzero(tracked)
    out = np.full((len(t), 6), np.nan)
    ok = np.zeros(len(t), dtype=bool)
    if idx.size == 0:
        return out, ok
    tt = t[idx]
    TT = T if len(idx) == len(T) else T[idx]  # a copy only when frames are missing
    half = window_s / 2
    # frames at exactly half a window (a window of a whole number of frame periods) belong to
    # it, whatever the rounding of their times
    edge = half * (1 + WINDOW_EDGE_TOL)
    lo = np.searchsorted(tt, t - edge, side="left")
    hi = np.searchsorted(tt, t + edge, side="right")
    from ldvtool.core._pose_kernels import quaternions_of, window_slopes

    position = np.full(len(t), -1, dtype=np.int64)
    position[idx] = np.arange(len(idx))
    R = np.ascontiguousarray(TT[:, :3, :3])
    q = np.empty((len(R), 4))
    quaternions_of(R, q)
    window_slopes(
        t,
        position,
        np.ascontiguousarray(tt),
        q,
        R,
        np.ascontiguousarray(TT[:, :3, 3]),
        lo.astype(np.int64),
        hi.astype(np.int64),
        0.75 * half,
        gap,
        half,
        int(polyorder),
        out,
        ok,
    )
    out[ok] = shift_twist(out[ok], np.zeros(3), origin_mm)
    return out, ok


def poses_from_twist_truth(
    poses_c: ArrayLike, origin_mm: ArrayLike, start: ArrayLike
) -> FloatArray:
    """Board-to-camera poses from a motion's poses in the frame with origin c.

    ``poses_c`` (K, 4, 4) are :meth:`ldvtool.core.motion.Motion.pose` values (frame with origin
    c, identity at t = 0); ``start`` (4, 4) is the board's pose in the camera frame at t = 0.
    Returns (K, 4, 4) ``D^-1 G_k D start`` with ``D`` the translation by ``-c``.
    """
    G = np.asarray(poses_c, dtype=np.float64)
    c = np.asarray(origin_mm, dtype=np.float64).reshape(3)
    D = np.eye(4)
    D[:3, 3] = -c
    Dinv = np.eye(4)
    Dinv[:3, 3] = c
    return np.asarray(Dinv @ G @ D @ np.asarray(start, dtype=np.float64))


#: Per-frame pose noise of a camera-like tracker about c, for :func:`tracked_twist`: rotation
#: (rad about x, y, z) and translation (mm), depth (z) the worst, as a monocular camera has it.
CAMERA_POSE_SIGMA = (2e-4, 2e-4, 1e-4, 5e-3, 5e-3, 0.1)


def tracked_twist(
    motion: Any,
    origin_mm: ArrayLike,
    t_s: ArrayLike,
    window_s: float,
    pose_sigma: ArrayLike = CAMERA_POSE_SIGMA,
    polyorder: int = DEFAULT_POLYORDER,
    rng: np.random.Generator | None = None,
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """A simulated camera reference: the motion's exact poses at ``t_s`` with independent
    per-frame noise about ``origin_mm`` (``pose_sigma``: rad x3, mm x3), differentiated by
    :func:`twist_from_poses` (a fit of degree ``polyorder`` over ``window_s``), without
    rendering images: the reference's noise is then correlated over the window, and far larger
    in depth, as a tracked camera's is. For tests and benchmarks.

    Returns the (K, 6) twists at ``origin_mm`` and where they are estimated, as
    :func:`twist_from_poses` does.
    """
    c = np.asarray(origin_mm, dtype=np.float64).reshape(3)
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    rng = rng if rng is not None else np.random.default_rng()
    start = np.eye(4)
    start[:3, 3] = c
    T = poses_from_twist_truth(motion.pose(t), c, start)
    D = np.eye(4)
    D[:3, 3] = -c
    Dinv = np.eye(4)
    Dinv[:3, 3] = c
    noise = se3_exp(rng.normal(0, 1, (len(t), 6)) * np.asarray(pose_sigma, dtype=np.float64))
    return twist_from_poses(t, Dinv @ noise @ D @ T, c, window_s, polyorder)


@dataclass(frozen=True)
class TimeOffset:
    """Estimated clock offset between two twist streams.

    Attributes
    ----------
    offset_s:
        Add this to the reference's times to align it with the estimate's.
    sigma_s:
        1-sigma uncertainty of the offset, s (from the spread over segments).
    correlation:
        Peak normalised cross-correlation (1 for identical shapes).
    segments:
        Number of segments the uncertainty is from.
    frame:
        For a tracker's reference, the alignment of its frame and clock
        (:class:`ldvtool.core.frame_align.FrameAlignment`, whose offset this is); else None.
    """

    offset_s: float
    sigma_s: float
    correlation: float
    segments: int
    frame: FrameAlignment | None = None

    def to_dict(self, filter_: tuple[float, int] | None = None) -> dict[str, Any]:
        """The ``reference`` object of ``--json`` and of the outputs' metadata: ``offset_s``,
        ``offset_sigma_s``, ``correlation``, ``filter`` (``filter_``: the window, s, and the
        degree of the fit the twists were compared through, or None) and ``frame``
        (:meth:`~ldvtool.core.frame_align.FrameAlignment.to_dict`, None for a twist table); a
        number that is not finite as None."""
        from ldvtool._json import json_safe

        reference = {
            "offset_s": self.offset_s,
            "offset_sigma_s": self.sigma_s,
            "correlation": self.correlation,
            "filter": None
            if filter_ is None
            else {"window_s": filter_[0], "polyorder": filter_[1]},
            "frame": None if self.frame is None else self.frame.to_dict(),
        }
        return dict(json_safe(reference))


def _w_on_grid(t: FloatArray, w: FloatArray, grid: FloatArray) -> FloatArray:
    """(G, D) a signal resampled on a grid (linear interpolation over valid rows)."""
    good = np.all(np.isfinite(w), axis=1)
    return np.column_stack([np.interp(grid, t[good], w[good, d]) for d in range(w.shape[1])])


def _xcorr_lag(a: FloatArray, b: FloatArray, max_lag: int) -> tuple[float, float]:
    """Sub-sample lag L in ``[0, max_lag]`` maximising the correlation of the vector signal
    ``a`` (n, 3) with ``b[L : L + n]``, and that correlation (``len(b) >= n + max_lag``).

    The correlation is that of the three components together: the sum of their products over
    the square root of the product of their summed variances, each over the overlap."""
    n = len(a)
    a0 = a - a.mean(axis=0)
    na2 = float(np.sum(a0 * a0))
    if na2 == 0:
        return math.nan, 0.0
    size = 1 << math.ceil(math.log2(len(b) + n))
    lags = np.arange(max_lag + 1)
    num = np.zeros(max_lag + 1)
    var = np.zeros(max_lag + 1)
    for d in range(a.shape[1]):
        cc = np.fft.irfft(np.conj(np.fft.rfft(a0[:, d], size)) * np.fft.rfft(b[:, d], size), size)
        num += cc[lags]  # a0 sums to zero, so b's local mean drops out of the numerator
        c1 = np.concatenate([[0.0], np.cumsum(b[:, d])])
        c2 = np.concatenate([[0.0], np.cumsum(b[:, d] * b[:, d])])
        s1 = c1[lags + n] - c1[lags]
        var += c2[lags + n] - c2[lags] - s1 * s1 / n
    vals = num / np.sqrt(na2 * np.maximum(var, 1e-300))
    k = int(np.argmax(vals))
    frac = 0.0
    if 0 < k < len(vals) - 1:
        y0, y1, y2 = vals[k - 1], vals[k], vals[k + 1]
        den = y0 - 2 * y1 + y2
        if den < 0:
            frac = 0.5 * (y0 - y2) / den
    return float(lags[k] + frac), float(vals[k])


def estimate_time_offset(
    t_est_s: ArrayLike,
    twist_est: ArrayLike,
    t_ref_s: ArrayLike,
    twist_ref: ArrayLike,
    *,
    A: ArrayLike | None = None,
    **search: Any,
) -> TimeOffset:
    """Offset to add to the reference's times so that its twists match the estimate's.

    Without ``A`` the streams are compared on their angular velocity ``w(t)``; with it, on the
    beam values ``A X_est`` and ``A X_ref`` (both (K, N), mm/s): with a miscalibrated rig the
    measured angular velocity holds some of the (much larger) translation, which shifts its
    correlation peak by several ms, while each beam's value is off by only the small change of
    its row of ``A``. Either way the cross-correlation is that of
    :func:`estimate_signal_offset`.

    Parameters
    ----------
    t_est_s, twist_est:
        (K,) times and (K, 6) twists of the stream taken as the time base (the LDV).
    t_ref_s, twist_ref:
        (L,) times and (L, 6) twists of the reference (the camera), at the estimate's origin
        when ``A`` is given.
    A:
        (N, 6) the rig's matrix at the origin of both twists (rad/s, mm/s), or None; for a rig
        of six beams ``A X_est`` is the beam values themselves.
    search:
        ``max_offset_s``, ``dt_s``, ``segments``: the search, as for
        :func:`estimate_signal_offset`.

    Raises
    ------
    ValueError
        When the streams overlap by less than ``4 max_offset_s`` or the compared signal does
        not vary (nothing to correlate).
    """
    xe = np.asarray(twist_est, dtype=np.float64).reshape(-1, 6)
    xr = np.asarray(twist_ref, dtype=np.float64).reshape(-1, 6)
    if A is None:
        ye, yr, name = xe[:, :3], xr[:, :3], "the angular velocity"
    else:
        M = np.asarray(A, dtype=np.float64)
        ye, yr, name = xe @ M.T, xr @ M.T, "the beams' velocity"
    return estimate_signal_offset(t_est_s, ye, t_ref_s, yr, name=name, **search)


class AlignmentError(ValueError):
    """A reference cannot be put on the recording's clock.

    :attr:`overlap` is False when the two do not overlap in time at all (:attr:`shift_s` is
    then the seconds to add to the reference's times to start both together); otherwise their
    overlap is too short for the offsets searched, or shows no motion to correlate.
    """

    def __init__(self, message: str, overlap: bool = True, shift_s: float | None = None) -> None:
        super().__init__(message)
        self.overlap = overlap
        self.shift_s = shift_s


#: A gap between a reference's times and the recording's beyond which the reference's clock is
#: taken to count from another epoch (a day, s; Unix time is 1.7e9 s now).
OTHER_EPOCH_S = 86400.0


def no_overlap(reference_t_s: ArrayLike, estimate_t_s: ArrayLike) -> AlignmentError:
    """The error for a reference whose times (L,) s do not overlap the recording's twists'
    (K,) s: both spans on their own clocks, how far apart they are (the reference's clock on
    another epoch when that exceeds :data:`OTHER_EPOCH_S`), and as
    :attr:`AlignmentError.shift_s` the shift that would start the reference with the
    recording."""
    r0, r1 = float(np.min(reference_t_s)), float(np.max(reference_t_s))
    e0, e1 = float(np.min(estimate_t_s)), float(np.max(estimate_t_s))
    gap = r0 - e1 if r0 > e1 else e0 - r1
    shift = e0 - r0
    epoch = (
        "; its clock counts from another epoch (Unix time?)" if abs(shift) > OTHER_EPOCH_S else ""
    )
    return AlignmentError(
        f"does not overlap the recording in time: its times run from {r0:.3f} s to {r1:.3f} s, "
        f"the recording's from {e0:.3f} s to {e1:.3f} s, {gap:.3f} s apart{epoch}",
        overlap=False,
        shift_s=shift,
    )


def shifted_reference(
    reference: TwistSeries | TrackerReference, shift_s: float
) -> TwistSeries | TrackerReference:
    """``reference`` (a twist table's or a tracker's) with ``shift_s`` s added to its times
    (``--reference-shift``: a tracker's clock on another epoch); itself for 0."""
    if shift_s == 0:
        return reference
    if isinstance(reference, TwistSeries):
        return replace(reference, t_s=reference.t_s + float(shift_s))
    return replace(reference, series=replace(reference.series, t_s=reference.series.t_s + shift_s))


def at_origin(series: TwistSeries, origin_mm: ArrayLike) -> TwistSeries:
    """The twists of ``series`` expressed at ``origin_mm`` (mm), by
    :func:`~ldvtool.core.model.shift_twist`; ``series`` itself when it is already there."""
    if np.allclose(series.origin_mm, origin_mm):
        return series
    return TwistSeries(
        series.t_s,
        shift_twist(series.twist, series.origin_mm, origin_mm),
        np.asarray(origin_mm, dtype=np.float64),
        series.ok,
    )


def align_reference(
    A: ArrayLike,
    estimate: TwistSeries,
    reference: TwistSeries | TrackerReference,
    max_offset_s: float | None = None,
) -> tuple[TwistSeries, TimeOffset]:
    """The reference on the recording's clock, and the offset found.

    For a twist table in the rig's frame, the offset is that of :func:`estimate_time_offset`
    given ``A``: the cross-correlation of the beam values ``A X`` that the recording's twists
    and the reference's imply, which a calibration error hardly shifts. A tracker's reference
    (:class:`~ldvtool.core.frame_align.TrackerReference`, twists in its own frame W) is
    aligned by :func:`ldvtool.core.frame_align.align_tracker`: ``T_R_W`` (unless given) and
    the offset together, the twists returned in the rig's frame at the estimate's origin, the
    alignment in :attr:`TimeOffset.frame`.

    Parameters
    ----------
    A:
        (N, 6) the rig's matrix at the estimate's origin.
    estimate:
        The twists solved from the recording (K rows; rows not ok are left out).
    reference:
        The reference twists (L rows), at any origin; or a tracker's.
    max_offset_s:
        Largest offset searched, s (see :func:`estimate_signal_offset`).

    Returns
    -------
    shifted, offset:
        ``reference`` with :attr:`TimeOffset.offset_s` added to its times (twists, origin and
        ``ok`` as they are), and the offset.

    Raises
    ------
    AlignmentError
        When the two do not overlap in time, or the offset cannot be estimated (for a
        tracker, also when the motion cannot fix its frame: a
        :class:`~ldvtool.core.frame_align.FrameError`).
    """
    if not isinstance(reference, TwistSeries):
        from ldvtool.core.frame_align import align_tracker

        return align_tracker(estimate, reference, max_offset_s)
    if reference.t_s[-1] < estimate.t_s[0] or reference.t_s[0] > estimate.t_s[-1]:
        raise no_overlap(reference.t_s, estimate.t_s)
    ref_twist = shift_twist(reference.twist, reference.origin_mm, estimate.origin_mm)
    try:
        off = estimate_time_offset(
            estimate.t_s, estimate.twist, reference.t_s, ref_twist, A=A, max_offset_s=max_offset_s
        )
    except ValueError as exc:
        raise AlignmentError(str(exc)) from None
    shifted = TwistSeries(
        reference.t_s + off.offset_s, reference.twist, reference.origin_mm, reference.ok
    )
    return shifted, off


def estimate_signal_offset(
    t_est_s: ArrayLike,
    y_est: ArrayLike,
    t_ref_s: ArrayLike,
    y_ref: ArrayLike,
    max_offset_s: float | None = None,
    dt_s: float = 1e-3,
    segments: int = 8,
    name: str = "the signal",
) -> TimeOffset:
    """Offset to add to the reference's times so that its signal ``y_ref`` matches ``y_est``.

    The cross-correlation of any two streams of the same D quantities: ``y_est`` (K, D) at
    ``t_est_s`` (K,) and ``y_ref`` (L, D) at ``t_ref_s`` (L,), for example the beam values
    measured and those predicted from a reference twist (:func:`estimate_time_offset`).

    Parameters
    ----------
    max_offset_s:
        Largest offset searched, s; None: :data:`DEFAULT_MAX_OFFSET_S`, or a fifth of the
        streams' overlap when that is less.
    dt_s:
        Resampling step, s.
    segments:
        Segments of the overlap whose separate lags give the uncertainty.
    name:
        The signal's name in the error raised when it does not change.
    """
    te = np.asarray(t_est_s, dtype=np.float64).reshape(-1)
    tr = np.asarray(t_ref_s, dtype=np.float64).reshape(-1)
    we = np.asarray(y_est, dtype=np.float64).reshape(len(te), -1)
    wr = np.asarray(y_ref, dtype=np.float64).reshape(len(tr), -1)
    if we.shape[1] != wr.shape[1]:
        raise ValueError(
            f"{we.shape[1]} quantities in the estimate, {wr.shape[1]} in the reference"
        )
    if max_offset_s is None:
        overlap = min(te[-1], tr[-1]) - max(te[0], tr[0])
        max_offset_s = min(DEFAULT_MAX_OFFSET_S, max(overlap, 0.0) / 5)
    start = max(te[0], tr[0]) + max_offset_s
    stop = min(te[-1], tr[-1]) - max_offset_s
    if not (max_offset_s > 0 and stop - start > 2 * max_offset_s):
        raise ValueError(
            f"the streams overlap from {max(te[0], tr[0]):.3f} s to {min(te[-1], tr[-1]):.3f} s: "
            f"too short to search offsets of up to {max_offset_s} s"
        )
    grid = np.arange(start, stop, dt_s)
    max_lag = round(max_offset_s / dt_s)
    # the estimate on the grid; the reference on the grid widened by the search range
    a = _w_on_grid(te, we, grid)
    wide = np.arange(start - max_lag * dt_s, stop + (max_lag + 1) * dt_s, dt_s)[
        : len(grid) + 2 * max_lag
    ]
    b = _w_on_grid(tr, wr, wide)
    if np.std(a, axis=0).max() < 1e-12 or np.std(b, axis=0).max() < 1e-12:
        raise ValueError(f"{name} does not change: no time offset can be estimated")

    def lag_of(a_part: FloatArray, b_part: FloatArray) -> tuple[float, float]:
        # a[i] is at grid time g_i; b[j] at g_0 + (j - max_lag) dt: lag in samples of the
        # reference relative to the estimate
        L, peak = _xcorr_lag(a_part, b_part, 2 * max_lag)
        return L - max_lag, peak

    lag, peak = lag_of(a, b)
    seg_len = len(grid) // max(segments, 1)
    lags = []
    if segments > 1 and seg_len >= 100:
        for s in range(segments):
            i0, i1 = s * seg_len, (s + 1) * seg_len
            L, pk = lag_of(a[i0:i1], b[i0 : i1 + 2 * max_lag])
            if np.isfinite(L) and pk > 0.5:
                lags.append(L)
    sigma = (
        float(np.std(lags, ddof=1) / math.sqrt(len(lags))) * dt_s if len(lags) >= 3 else math.nan
    )
    # reference sample at time g + lag*dt matches the estimate at g: shift reference by -lag*dt
    return TimeOffset(-lag * dt_s, sigma, peak, len(lags))


def resample(t_s: ArrayLike, twist: ArrayLike, t_new_s: ArrayLike) -> FloatArray:
    """Linear interpolation of a twist stream (K, 6) at new times; NaN outside or across NaN."""
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    X = np.asarray(twist, dtype=np.float64).reshape(-1, 6)
    tn = np.asarray(t_new_s, dtype=np.float64).reshape(-1)
    out = np.full((len(tn), 6), np.nan)
    good = np.all(np.isfinite(X), axis=1)
    if good.sum() < 2:
        return out
    tg, Xg = t[good], X[good]
    inside = (tn >= tg[0]) & (tn <= tg[-1])
    for d in range(6):
        out[inside, d] = np.interp(tn[inside], tg, Xg[:, d])
    # do not bridge across stretches where the source had no value
    j = np.clip(np.searchsorted(t, tn[inside]), 1, len(t) - 1)
    broken = ~(good[j] & good[j - 1])
    rows = np.flatnonzero(inside)[broken]
    out[rows] = np.nan
    return out


def derivative_fit_kernel(window_s: float, polyorder: int) -> tuple[FloatArray, float]:
    """The velocity kernel equivalent to :func:`twist_from_poses`' slope estimate.

    The slope at the centre of a least-squares polynomial fit of degree ``polyorder`` to a
    position ``x(t)`` over ``[-h, h]`` (``h = window_s / 2``, continuous time) is
    ``int w(tau) x(tau) dtau`` with ``w(tau) = e_1^T M^-1 (1, tau, ..., tau^p)``,
    ``M = int (1, tau, ...)^T (1, tau, ...) dtau``. Since ``w`` is odd and ``x`` is the integral
    of the velocity ``v``, the same number is ``int K(s) v(s) ds`` with
    ``K(s) = int_|s|^h w(tau) dtau``: an even kernel that vanishes at ``+-h`` and integrates to
    one. Smoothing another stream's velocities with ``K`` gives them the reference's bandwidth.

    Returns
    -------
    coef, h:
        (p + 2,) coefficients ``k_m`` of ``K(s) = sum_m k_m |s|^m`` (s in s), and ``h``, s.
    """
    if polyorder < 1:
        raise ValueError("polyorder must be at least 1")
    if not (window_s > 0 and math.isfinite(window_s)):
        raise ValueError("window_s must be a positive number")
    h = window_s / 2
    p = polyorder
    moments = [0.0 if k % 2 else 2 * h ** (k + 1) / (k + 1) for k in range(2 * p + 1)]
    M = np.array([[moments[a + b] for b in range(p + 1)] for a in range(p + 1)])
    c = np.linalg.solve(M, np.eye(p + 1)[1])
    # K(s) = sum_a c_a (h^(a+1) - |s|^(a+1)) / (a + 1)
    coef = np.zeros(p + 2)
    for a in range(p + 1):
        coef[0] += c[a] * h ** (a + 1) / (a + 1)
        coef[a + 1] -= c[a] / (a + 1)
    return coef, h


def derivative_fit_weights(s: ArrayLike, window_s: float, polyorder: int) -> FloatArray:
    """``K(s)`` of :func:`derivative_fit_kernel` at offsets ``s`` (s); 0 outside the window."""
    coef, h = derivative_fit_kernel(window_s, polyorder)
    a = np.abs(np.asarray(s, dtype=np.float64))
    k = np.polynomial.polynomial.polyval(a, coef)
    return np.asarray(np.where(a <= h * (1 + WINDOW_EDGE_TOL), k, 0.0))


__all__ = [
    "DEFAULT_MAX_OFFSET_S",
    "DEFAULT_POLYORDER",
    "DEFAULT_WINDOW_S",
    "WINDOW_EDGE_TOL",
    "TimeOffset",
    "derivative_fit_kernel",
    "derivative_fit_weights",
    "estimate_signal_offset",
    "estimate_time_offset",
    "poses_from_twist_truth",
    "resample",
    "se3_log",
    "twist_from_poses",
]
