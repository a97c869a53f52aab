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
sequence), or has a gap longer than ``max_gap_s``, gets no twist (NaN).

Time offset
-----------
Two streams of the same motion (LDV twists and camera twists) are compared on their angular
velocity ``w(t)``, which does not depend on the origin: both are resampled on a common grid and
cross-correlated (the three components together, normalised over the overlap at each lag); the
lag of the peak (refined by a parabola through its three highest points) is the offset, and the
spread of the lags found on separate segments of the overlap gives its uncertainty.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ldvtool.core.model import shift_twist
from ldvtool.core.se3 import invert, so3_left_jacobian, so3_log

FloatArray = NDArray[np.float64]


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
    window_s: float = 0.04,
    polyorder: int = 2,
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
    TT = T[idx]
    Tinv = invert(TT)
    half = window_s / 2
    lo = np.searchsorted(tt, tt - half, side="left")
    hi = np.searchsorted(tt, tt + half, side="right")
    for n, k in enumerate(idx):
        a, b = lo[n], hi[n]
        if b - a < polyorder + 2:
            continue
        tw = tt[a:b]
        # frames reaching most of the way to both ends of the window (a one-sided fit at the
        # ends of the sequence is biased), and no gap in it longer than max_gap_s
        reach = 0.75 * half
        if not (tw[0] <= t[k] - reach and tw[-1] >= t[k] + reach):
            continue
        if np.max(np.diff(tw)) > gap + 1e-12:
            continue
        xi = se3_log(TT[a:b] @ Tinv[n])
        tau = tw - t[k]
        V = np.vander(tau, polyorder + 1, increasing=True)
        coef, *_ = np.linalg.lstsq(V, xi, rcond=None)
        out[k] = coef[1]
        ok[k] = True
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
    """

    offset_s: float
    sigma_s: float
    correlation: float
    segments: int


def _w_on_grid(t: FloatArray, w: FloatArray, grid: FloatArray) -> FloatArray:
    """(G, 3) the angular velocity resampled on a grid (linear interpolation over valid rows)."""
    good = np.all(np.isfinite(w), axis=1)
    return np.column_stack([np.interp(grid, t[good], w[good, d]) for d in range(3)])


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
    max_offset_s: float = 1.0,
    dt_s: float = 1e-3,
    segments: int = 8,
) -> TimeOffset:
    """Offset to add to the reference's times so that its ``|w|`` matches the estimate's.

    Parameters
    ----------
    t_est_s, twist_est:
        (K,) times and (K, 6) twists of the stream taken as the time base (the LDV).
    t_ref_s, twist_ref:
        (L,) times and (L, 6) twists of the reference (the camera).
    max_offset_s:
        Largest offset searched, s.
    dt_s:
        Resampling step, s.
    segments:
        Segments of the overlap whose separate lags give the uncertainty.

    Raises
    ------
    ValueError
        When the streams overlap by less than ``2 max_offset_s`` or the angular speed does not
        vary (nothing to correlate).
    """
    te = np.asarray(t_est_s, dtype=np.float64).reshape(-1)
    tr = np.asarray(t_ref_s, dtype=np.float64).reshape(-1)
    we = np.asarray(twist_est, dtype=np.float64).reshape(-1, 6)[:, :3]
    wr = np.asarray(twist_ref, dtype=np.float64).reshape(-1, 6)[:, :3]
    start = max(te[0], tr[0]) + max_offset_s
    stop = min(te[-1], tr[-1]) - max_offset_s
    if not stop - start > 2 * max_offset_s:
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
        raise ValueError("the angular velocity does not change: no time offset can be estimated")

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


__all__ = [
    "TimeOffset",
    "estimate_time_offset",
    "poses_from_twist_truth",
    "resample",
    "se3_log",
    "twist_from_poses",
]
