"""A tracker's frame and clock put on the rig's: ``T_R_W`` and the clock offset, with sigmas.

A tracker (motion capture, robot, ROS) reports poses ``T_W_M(t)`` of a marker frame M in its
world frame W, on its own clock. Differentiated on SE(3), they give the marker's *spatial*
twist in W, ``xi_W = (w_W, v_W)``: its angular velocity (rad/s) and the velocity (mm/s) of the
body point at W's origin; M cancels out. The rig measures the same motion as the spatial twist
``X = (w, v_c)`` in its own frame R at the computation origin c. With ``T_R_W = (R, p)``
(coordinates in W to coordinates in R, mm) the two are related by the adjoint of ``T_R_W``::

    w   = R w_W
    v_c = R v_W + (p - c) x (R w_W)

at the same instant: the tracker's sample at its time ``s`` belongs to the LDV's time
``s + offset``. :func:`align_frame` estimates ``R``, ``p`` and ``offset`` together, in four steps:

1. **Offset** from the angular speed ``|w|``, which no frame changes: the cross-correlation of
   :func:`ldvtool.core.reference.estimate_signal_offset` of ``|w|`` and ``|w_W|``.
2. **Rotation** from the angular velocities on common times: Wahba's problem,
   ``min_R sum_k |w_k - R w_W,k|^2``, solved by an SVD (Kabsch).
3. **Translation** from the linear parts: ``v_c - R v_W = -[R w_W]x (p - c)``, linear least
   squares in ``p``.
4. **All together** (rotation, translation, offset) by nonlinear least squares (scipy's
   ``least_squares``), the residuals whitened by their 6 x 6 covariance at the previous
   optimum (two passes); the reference is read at ``t - offset`` from a cubic spline through
   its rows, the rig's twists stay where they are. The fit takes :data:`FRAMES_PER_WINDOW`
   of the tracker's frames per fitting window (every fourth at 240 Hz with a 0.2 s window):
   both streams are smoothed over the window, so more frames add rows, not information.

Like with like: the tracker's twists come from a local polynomial fit over a window (a low-pass
filter), so the rig's twists are seen through the same filter at the tracker's frame times
(:func:`ldvtool.core.replay.through_filter`) before they are compared.

Uncertainty. Both streams are smoothed over the window, so their residuals are correlated over
it; the covariance of the seven parameters is the sandwich of :mod:`ldvtool.core.refine`
(``(J^T J)^-1 S (J^T J)^-1`` with ``S`` the long-run covariance of the scores of block-left-out
residuals): the Jacobian scaled by the residual, not by an assumed noise. The rotation's sigmas
are those of a small rotation about R's x, y and z axes (rad); the translation's of ``p`` (mm).

What the motion must do. The rotation is fixed by the angular velocities only when they span at
least two directions: about one axis only, the rotation about it is free (and so is the
translation along it: ``[R w_W]x`` does not see it). Without rotation, neither the offset (from
``|w|``) nor the translation can be found. The normal matrix of the fit tells: its rotation and
translation blocks are ``sum_k (|w_k|^2 I - w_k w_k^T)``, whose smallest eigenvalue is the
angular velocity's spread across its main axis. :class:`FrameError` names the part the motion
leaves free when that spread is not above the residual's noise, or when a part's 1-sigma exceeds
:data:`MAX_ROTATION_SIGMA_RAD` or :data:`MAX_TRANSLATION_SIGMA_MM`. A known ``T_R_W`` (from
``--reference-frame``) leaves only the offset to estimate: the same fit with it alone free.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ldvtool._arrays import FloatArray
from ldvtool.core.model import shift_twist
from ldvtool.core.reference import (
    DEFAULT_POLYORDER,
    DEFAULT_WINDOW_S,
    AlignmentError,
    TimeOffset,
    estimate_signal_offset,
    no_overlap,
)
from ldvtool.core.samples import TwistSeries
from ldvtool.core.se3 import hat, so3_exp

#: A part of ``T_R_W`` whose 1-sigma exceeds these is reported as not fixed by the motion.
MAX_ROTATION_SIGMA_RAD = math.radians(1.0)
MAX_TRANSLATION_SIGMA_MM = 10.0
#: The angular velocity's RMS across its main axis must exceed the residual's RMS this many times.
MIN_SPREAD_OVER_NOISE = 3.0
#: Below this peak correlation of ``|w|`` the two streams are taken not to share a rotation.
MIN_SPEED_CORRELATION = 0.5
#: Fit rows keep this margin (s) from the ends of the reference, so that moving the offset by
#: up to it changes no row.
OFFSET_MARGIN_S = 0.02
#: The fit needs the streams to overlap over this many of the reference's fitting windows.
MIN_WINDOWS = 10
#: Reference frames per fitting window kept for the fit (a faster tracker's are thinned out).
FRAMES_PER_WINDOW = 12
#: Passes of the fit, each whitening the residuals by their covariance at the one before.
PASSES = 2


class FrameError(AlignmentError):
    """The motion cannot fix part of the tracker's frame; :attr:`part` names it
    (``rotation``, ``translation`` or ``rotation and translation``)."""

    def __init__(self, message: str, part: str) -> None:
        super().__init__(message)
        self.part = part


@dataclass(frozen=True)
class TrackerReference:
    """A reference from a tracker: spatial twists of its marker in its world frame W.

    Attributes
    ----------
    series:
        ``t_s`` (K,) on the tracker's clock, s; ``twist`` (K, 6) the marker's spatial twist in
        W: ``w_W`` rad/s and the velocity of the point at W's origin, mm/s (``origin_mm``
        zero, W's axes); ``ok`` where estimated.
    window_s, polyorder:
        The window (s) and degree of the local polynomial fit the poses were differentiated
        with (:func:`ldvtool.core.reference.twist_from_poses`).
    T_R_W:
        (4, 4) the known transform from W to the rig's frame R, mm, or None to estimate it.
    """

    series: TwistSeries
    window_s: float = DEFAULT_WINDOW_S
    polyorder: int = DEFAULT_POLYORDER
    T_R_W: FloatArray | None = None


@dataclass(frozen=True)
class FrameAlignment:
    """``T_R_W`` and the clock offset found by :func:`align_frame`.

    Attributes
    ----------
    T_R_W:
        (4, 4) transform from the tracker's world frame W to the rig's frame R, mm.
    rotation_sigma_rad:
        (3,) 1-sigma of a small rotation of ``T_R_W`` about R's x, y, z axes, rad (zeros when
        the frame was given).
    translation_sigma_mm:
        (3,) 1-sigma of the translation, mm (zeros when given).
    offset_s, offset_sigma_s:
        Seconds to add to the tracker's times to put them on the LDV's clock, and its 1-sigma.
    covariance:
        (7, 7) covariance of (rotation about x, y, z [rad], translation [mm], offset [s]).
    residual_rms:
        (6,) RMS of the twist residuals after alignment (rad/s x3, mm/s x3), at c in R.
    rows:
        Reference rows the fit used.
    correlation:
        Peak correlation of the angular speeds ``|w|`` (the first estimate of the offset).
    given:
        True when ``T_R_W`` was given and only the offset was estimated.
    """

    T_R_W: FloatArray
    rotation_sigma_rad: FloatArray
    translation_sigma_mm: FloatArray
    offset_s: float
    offset_sigma_s: float
    covariance: FloatArray
    residual_rms: FloatArray
    rows: int
    correlation: float
    given: bool = False

    @property
    def rotation_matrix(self) -> FloatArray:
        """(3, 3) rotation of ``T_R_W``."""
        return np.asarray(self.T_R_W[:3, :3])

    @property
    def translation_mm(self) -> FloatArray:
        """(3,) translation of ``T_R_W``, mm (W's origin in R)."""
        return np.asarray(self.T_R_W[:3, 3])

    def summary_lines(self) -> list[str]:
        """What a command prints of the alignment: ``T_R_W`` with its sigmas, the residual."""
        from ldvtool.core.se3 import so3_log

        r = so3_log(self.rotation_matrix)
        angle = float(np.linalg.norm(r))
        axis = r / angle if angle > 0 else np.array([0.0, 0.0, 1.0])
        t = ", ".join(f"{x:.2f}" for x in self.translation_mm)
        if self.given:
            how = "given"
            rot_sig = trans_sig = ""
        else:
            how = "estimated"
            rot_sig = (
                " +/- ("
                + ", ".join(f"{math.degrees(x):.3g}" for x in self.rotation_sigma_rad)
                + ") deg about R's x, y, z"
            )
            trans_sig = " +/- (" + ", ".join(f"{x:.3g}" for x in self.translation_sigma_mm) + ") mm"
        w_rms = math.degrees(float(np.sqrt(np.mean(self.residual_rms[:3] ** 2))))
        v_rms = float(np.sqrt(np.mean(self.residual_rms[3:] ** 2)))
        return [
            f"tracker frame T_R_W ({how}): rotation {math.degrees(angle):.4f} deg about "
            f"{_describe(axis)}{rot_sig}",
            f"  translation ({t}) mm{trans_sig}",
            f"  residual after alignment over {self.rows} frames: {w_rms:.3g} deg/s and "
            f"{v_rms:.3g} mm/s RMS per axis",
        ]

    def to_dict(self) -> dict[str, Any]:
        """The ``reference.frame`` object of ``--json`` and of the outputs' metadata."""
        names = ("wx_rad_s", "wy_rad_s", "wz_rad_s", "vx_mm_s", "vy_mm_s", "vz_mm_s")
        return {
            "rotation_matrix": self.rotation_matrix.tolist(),
            "rotation_sigma_rad": self.rotation_sigma_rad.tolist(),
            "translation_mm": self.translation_mm.tolist(),
            "translation_sigma_mm": self.translation_sigma_mm.tolist(),
            "given": self.given,
            "rows": self.rows,
            "residual_rms": dict(zip(names, self.residual_rms.tolist(), strict=True)),
        }


def transform(T_R_W: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """``(R, p)`` of a (4, 4) transform, checked to be rigid: (3, 3) and (3,) mm."""
    T = np.asarray(T_R_W, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_R_W must be a finite (4, 4) matrix, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError("T_R_W's rotation is not a rotation matrix")
    return R, T[:3, 3]


def twists_in_rig(T_R_W: ArrayLike, twist_W: ArrayLike, origin_mm: ArrayLike) -> FloatArray:
    """Spatial twists in W (K, 6) at W's origin, as twists in R at ``origin_mm`` (3,) mm.

    The adjoint of ``T_R_W`` (4, 4, mm): ``w = R w_W``, ``v_0 = R v_W + p x w``, then moved to
    c by :func:`ldvtool.core.model.shift_twist`. Returns (K, 6) rad/s, mm/s.
    """
    R, p = transform(T_R_W)
    X = np.asarray(twist_W, dtype=np.float64).reshape(-1, 6)
    w = X[:, :3] @ R.T
    v0 = X[:, 3:] @ R.T + np.cross(p, w)
    return shift_twist(np.hstack([w, v0]), np.zeros(3), origin_mm)


def _as_T(R: FloatArray, p: FloatArray) -> FloatArray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def wahba_rotation(w_W: ArrayLike, w_R: ArrayLike, weights: ArrayLike | None = None) -> FloatArray:
    """The rotation R (3, 3) minimising ``sum_k a_k |w_R,k - R w_W,k|^2`` (Kabsch, SVD).

    ``w_W`` and ``w_R`` are (K, 3) (any unit), ``weights`` (K,) non-negative (default ones).
    """
    a = np.asarray(w_W, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(w_R, dtype=np.float64).reshape(-1, 3)
    k = np.ones(len(a)) if weights is None else np.asarray(weights, dtype=np.float64)
    H = (a * k[:, None]).T @ b
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    return np.asarray(Vt.T @ np.diag([1.0, 1.0, d]) @ U.T)


def translation_from_twists(
    R: ArrayLike, twist_W: ArrayLike, twist_R: ArrayLike, origin_mm: ArrayLike
) -> FloatArray:
    """Least-squares ``p`` (3,) mm of ``v_c - R v_W = -[R w_W]x (p - c)`` over the rows of
    ``twist_W`` and ``twist_R`` (K, 6) (at W's origin and at c, ``origin_mm`` (3,))."""
    R_ = np.asarray(R, dtype=np.float64)
    c = np.asarray(origin_mm, dtype=np.float64).reshape(3)
    XW = np.asarray(twist_W, dtype=np.float64).reshape(-1, 6)
    XR = np.asarray(twist_R, dtype=np.float64).reshape(-1, 6)
    M = -hat(XW[:, :3] @ R_.T).reshape(-1, 3)
    b = (XR[:, 3:] - XW[:, 3:] @ R_.T).reshape(-1)
    q, *_ = np.linalg.lstsq(M, b, rcond=None)
    return np.asarray(q + c)


def _speed_offset(
    estimate: TwistSeries, ref: TwistSeries, max_offset_s: float | None
) -> TimeOffset:
    """The first offset, from the angular speeds (see the module docstring, step 1)."""
    e = estimate.ok & np.all(np.isfinite(estimate.twist), axis=1)
    r = ref.ok & np.all(np.isfinite(ref.twist), axis=1)
    speed_e = np.linalg.norm(estimate.twist[e, :3], axis=1)[:, None]
    speed_r = np.linalg.norm(ref.twist[r, :3], axis=1)[:, None]

    def no_rotation(correlation: float) -> FrameError:
        how = "" if math.isnan(correlation) else f" (correlation {correlation:.2f})"
        return FrameError(
            "the angular speeds of the reference and the recording do not vary together"
            f"{how}: with no rotation, or a steady one, the clock offset cannot be found from "
            "|w|, and without rotation the translation of T_R_W cannot be fixed; move the "
            "marker about more axes, or give a known T_R_W (--reference-frame)",
            "offset, rotation and translation",
        )

    try:
        off = estimate_signal_offset(
            estimate.t_s[e], speed_e, ref.t_s[r], speed_r, max_offset_s,
            name="the angular speed |w|",
        )  # fmt: skip
    except ValueError as exc:
        if "does not change" in str(exc):
            raise no_rotation(math.nan) from None
        raise AlignmentError(str(exc)) from None
    if not (off.correlation >= MIN_SPEED_CORRELATION):
        raise no_rotation(off.correlation)
    return off


def _given_frame_offset(
    estimate: TwistSeries, reference: TrackerReference, max_offset_s: float | None
) -> TimeOffset:
    """The first offset with a known ``T_R_W``: the cross-correlation of the linear velocity
    at c, the reference's transformed into R (any motion has it, rotating or not)."""
    ref = reference.series
    e = estimate.ok & np.all(np.isfinite(estimate.twist), axis=1)
    r = ref.ok & np.all(np.isfinite(ref.twist), axis=1)
    in_R = twists_in_rig(np.asarray(reference.T_R_W), ref.twist[r], estimate.origin_mm)
    try:
        return estimate_signal_offset(
            estimate.t_s[e], estimate.twist[e, 3:], ref.t_s[r], in_R[:, 3:], max_offset_s,
            name="the velocity at the computation origin",
        )  # fmt: skip
    except ValueError as exc:
        raise AlignmentError(str(exc)) from None


class _Problem:
    """The fit of step 4: rig twists ``y`` (K, 6) at LDV times ``t`` against the reference's
    spline read at ``t - offset``, transformed by ``(R0 exp, p)``."""

    def __init__(self, t: FloatArray, y: FloatArray, ref: TwistSeries, c: FloatArray) -> None:
        from scipy.interpolate import CubicSpline

        good = ref.ok & np.all(np.isfinite(ref.twist), axis=1)
        self.spline = CubicSpline(ref.t_s[good], ref.twist[good])
        self.slope = self.spline.derivative()
        self.t, self.y, self.c = t, y, c

    def model(self, R: FloatArray, p: FloatArray, tau: float) -> tuple[FloatArray, FloatArray]:
        """Predicted twists (K, 6) at c in R, and the reference's slope (K, 6) in W."""
        s = self.t - tau
        X = self.spline(s)
        w = X[:, :3] @ R.T
        v = X[:, 3:] @ R.T + np.cross(p - self.c, w)
        return np.hstack([w, v]), self.slope(s)

    def jacobian(self, R: FloatArray, p: FloatArray, tau: float) -> FloatArray:
        """(K, 6, 7) derivative of the prediction in (left rotation, p, offset)."""
        s = self.t - tau
        X = self.spline(s)
        w = X[:, :3] @ R.T
        Rv = X[:, 3:] @ R.T
        J = np.zeros((len(s), 6, 7))
        Hw = hat(w)
        J[:, :3, :3] = -Hw
        J[:, 3:, :3] = -hat(Rv) - hat(np.broadcast_to(p - self.c, w.shape)) @ Hw
        J[:, 3:, 3:6] = -Hw
        dX = self.slope(s)
        dw = dX[:, :3] @ R.T
        dv = dX[:, 3:] @ R.T + np.cross(p - self.c, dw)
        J[:, :3, 6] = -dw
        J[:, 3:, 6] = -dv
        return J

    def weighted(
        self, q: FloatArray, free: NDArray[np.int64], x: FloatArray, R0: FloatArray, U: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Whitened residuals (6K,) and Jacobian (6K, F) at the parameters ``x`` with the free
        ones ``free`` (F,) set to ``q``: rotation ``exp(x[:3]) R0``, ``p = x[3:6]``, offset
        change ``x[6]``. The Jacobian's rotation columns are those of a perturbation on the
        left of that rotation (exact at ``x[:3] = 0``, where the fit ends)."""
        xx = x.copy()
        xx[free] = q
        R = so3_exp(xx[:3]) @ R0
        pred, _ = self.model(R, xx[3:6], float(xx[6]))
        J = self.jacobian(R, xx[3:6], float(xx[6]))[:, :, free]
        r = ((pred - self.y) @ U.T).reshape(-1)
        return r, np.einsum("ij,kjp->kip", U, J).reshape(-1, len(free))


def _fit_rows(
    estimate: TwistSeries, reference: TrackerReference, offset_s: float, max_gap_s: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The reference's frames kept for the fit (K,) (tracker clock: those at least
    :data:`OFFSET_MARGIN_S` from the ends of their run of frames without a gap), and the
    rig's twists (K, 6) seen through the reference's filter at those times plus the offset
    (LDV clock); returns the tracker times, the LDV times and the twists."""
    from ldvtool.core.replay import through_filter

    ref = reference.series
    good = ref.ok & np.all(np.isfinite(ref.twist), axis=1)
    t_ok = ref.t_s[good]
    keep = np.zeros(len(t_ok), dtype=bool)
    if len(t_ok) > 1:
        steps = np.diff(t_ok)
        cut = np.flatnonzero(steps > 1.5 * np.median(steps)) + 1
        for run in np.split(np.arange(len(t_ok)), cut):
            a, b = t_ok[run[0]], t_ok[run[-1]]
            keep[run] = (t_ok[run] >= a + OFFSET_MARGIN_S) & (t_ok[run] <= b - OFFSET_MARGIN_S)
    t_ref = t_ok[keep]
    if len(t_ref) > 1:
        # both streams are smoothed over the window: FRAMES_PER_WINDOW frames a window hold
        # all they say (far above the filter's bandwidth); more add rows, not information
        step = float(np.median(np.diff(t_ref)))
        every = max(1, math.floor(reference.window_s / (step * FRAMES_PER_WINDOW) + 1e-6))
        t_ref = t_ref[::every]
    query = TwistSeries(t_ref + offset_s, np.zeros((len(t_ref), 6)), estimate.origin_mm)
    seen = through_filter(estimate, query, reference.window_s, reference.polyorder, max_gap_s)
    # through_filter keeps the query times inside the recording, in order
    inside = (query.t_s >= estimate.t_s[0]) & (query.t_s <= estimate.t_s[-1])
    t_ref = t_ref[inside][seen.ok]
    return t_ref, seen.t_s[seen.ok], seen.twist[seen.ok]


def _whitener(r: FloatArray) -> FloatArray:
    """(6, 6) ``U`` with ``U C U^T = I`` for the covariance C of the residual rows ``r``."""
    C = np.cov(r.T) + 1e-300 * np.eye(6)
    vals, vecs = np.linalg.eigh(C)
    floor = max(vals.max(), 1e-300) * 1e-12
    return np.asarray((vecs / np.sqrt(np.maximum(vals, floor))).T)


def _describe(u: FloatArray) -> str:
    return "(" + ", ".join(f"{x:+.2f}" for x in u) + ")"


def _check_spread(R: FloatArray, XW: FloatArray, resid: FloatArray) -> None:
    """Step 2's condition: the angular velocity spans two directions above the noise."""
    w = XW[:, :3]
    vals, vecs = np.linalg.eigh(w.T @ w / len(w))
    across = math.sqrt(max(vals[1], 0.0))
    noise = float(np.sqrt(np.mean(np.sum(resid[:, :3] ** 2, axis=1))))
    if across <= MIN_SPREAD_OVER_NOISE * noise:
        axis_W = vecs[:, 2]
        raise FrameError(
            f"the angular velocity stays along one axis, {_describe(axis_W)} in the tracker's "
            f"frame ({_describe(R @ axis_W)} in the rig's): its RMS across that axis, "
            f"{math.degrees(across):.3g} deg/s, is not above the noise "
            f"({math.degrees(noise):.3g} deg/s), so the rotation about it and the translation "
            "along it cannot be fixed; rotate the marker about other axes too, or give a known "
            "T_R_W (--reference-frame)",
            "rotation and translation",
        )


def _check_sigmas(R: FloatArray, cov: FloatArray) -> None:
    """The parts whose 1-sigma exceeds the limits, named with their worst direction."""
    parts = []
    for what, block, limit, unit, scale in (
        ("rotation about", cov[:3, :3], MAX_ROTATION_SIGMA_RAD, "deg", math.degrees(1.0)),
        ("translation along", cov[3:6, 3:6], MAX_TRANSLATION_SIGMA_MM, "mm", 1.0),
    ):
        vals, vecs = np.linalg.eigh(block)
        sigma = math.sqrt(max(vals[-1], 0.0))
        if not sigma <= limit:
            u = vecs[:, -1]
            parts.append(
                f"the {what} {_describe(u)} in the rig's frame ({_describe(R.T @ u)} in the "
                f"tracker's) only to {sigma * scale:.3g} {unit} (1-sigma)"
            )
    if parts:
        part = " and ".join(p.split(" ")[1] for p in parts)
        raise FrameError(
            "the motion fixes " + "; ".join(parts) + ": move the marker about and along "
            "more axes, or give a known T_R_W (--reference-frame)",
            part,
        )


def align_frame(
    estimate: TwistSeries,
    reference: TrackerReference,
    max_offset_s: float | None = None,
    max_gap_s: float | None = None,
    check_frame: bool = True,
) -> FrameAlignment:
    """``T_R_W`` and the clock offset of a tracker's twists (see the module docstring).

    Parameters
    ----------
    estimate:
        The rig's twists (K rows, at its origin c, R's axes, LDV clock; rows not ok left out).
    reference:
        The tracker's spatial twists in W on its clock; with ``T_R_W`` set, only the offset is
        estimated.
    max_offset_s:
        Largest clock offset searched by the cross-correlation, s (see
        :func:`ldvtool.core.reference.estimate_signal_offset`).
    max_gap_s:
        Longest gap in the rig's twists bridged by the filter, s; default 2.5 times their
        median step.
    check_frame:
        Refuse a frame the motion does not fix (the angular velocity's spread not above the
        residual, or a part's 1-sigma beyond the limits); False: the start of ``refine``'s joint
        fit, where a miscalibrated rig inflates the residual (the joint fit checks the frame it
        ends with).

    Raises
    ------
    FrameError
        The motion cannot fix a part of the frame (named) or shows no common rotation.
    ldvtool.core.reference.AlignmentError
        The two do not overlap in time (``overlap`` False), or too little for the offset.
    """
    from scipy.optimize import least_squares

    from ldvtool.core.refine_stats import long_run_scores

    ref = reference.series
    if len(ref) == 0 or len(estimate) == 0:
        raise AlignmentError("holds no twist", overlap=False)
    if ref.t_s[-1] < estimate.t_s[0] or ref.t_s[0] > estimate.t_s[-1]:
        raise no_overlap(ref.t_s, estimate.t_s)
    c = np.asarray(estimate.origin_mm, dtype=np.float64)
    if max_gap_s is None:
        steps = np.diff(estimate.t_s)
        max_gap_s = 2.5 * float(np.median(steps)) if len(steps) else 0.0
    given = reference.T_R_W is not None
    if given:
        first = _given_frame_offset(estimate, reference, max_offset_s)
    else:
        first = _speed_offset(estimate, ref, max_offset_s)
    t_ref, _, y = _fit_rows(estimate, reference, first.offset_s, max_gap_s)
    covered = float(t_ref[-1] - t_ref[0]) if len(t_ref) else 0.0
    need = MIN_WINDOWS * reference.window_s
    if covered < need:
        raise AlignmentError(
            f"overlaps the recording's twists over {covered:.3g} s only: at least {need:.3g} s "
            f"({MIN_WINDOWS} of its fitting windows) are needed to align it"
        )
    # the fit's times are the tracker's; tau is the change of the first offset
    prob = _Problem(t_ref, y, ref, c)
    XW = prob.spline(t_ref)
    if given:
        R0, p0 = (a.copy() for a in transform(np.asarray(reference.T_R_W)))
    else:
        R0 = wahba_rotation(XW[:, :3], y[:, :3])
        p0 = translation_from_twists(R0, XW, y, c)
        if check_frame:
            _check_spread(R0, XW, prob.model(R0, p0, 0.0)[0] - y)
    free = np.array([6]) if given else np.arange(7)
    # x: a small rotation applied on the left of R0 (rad), p (mm), tau (s)
    x = np.zeros(7)
    x[3:6] = p0
    U = _whitener(prob.model(R0, p0, 0.0)[0] - y)
    for _ in range(PASSES):
        sol = least_squares(
            lambda q, U=U, R0=R0: prob.weighted(q, free, x, R0, U)[0],
            x[free],
            jac=lambda q, U=U, R0=R0: prob.weighted(q, free, x, R0, U)[1],
            method="lm",
            xtol=1e-12,
            ftol=1e-12,
        )
        x[free] = sol.x
        # re-base the rotation, so that the next pass and the covariance perturb about it
        R0 = so3_exp(x[:3]) @ R0
        x[:3] = 0.0
        U = _whitener(prob.model(R0, x[3:6], float(x[6]))[0] - y)
    R, p, tau = R0, x[3:6].copy(), float(x[6])
    fw, Jw = prob.weighted(x[free], free, x, R, U)
    inv = np.linalg.pinv(Jw.T @ Jw, rcond=1e-14)
    cov = np.zeros((7, 7))
    cov[np.ix_(free, free)] = inv @ long_run_scores(Jw, fw, t_ref, 6) @ inv
    resid = prob.model(R, p, tau)[0] - y
    if not given and check_frame:
        _check_spread(R, XW, resid)
        _check_sigmas(R, cov)
    sig = np.sqrt(np.maximum(np.diag(cov), 0.0))
    return FrameAlignment(
        T_R_W=_as_T(R, p),
        rotation_sigma_rad=sig[:3],
        translation_sigma_mm=sig[3:6],
        offset_s=float(first.offset_s + tau),
        offset_sigma_s=float(sig[6]),
        covariance=cov,
        residual_rms=np.sqrt(np.mean(resid**2, axis=0)),
        rows=len(t_ref),
        correlation=first.correlation,
        given=given,
    )


def align_tracker(
    estimate: TwistSeries,
    reference: TrackerReference,
    max_offset_s: float | None = None,
    max_gap_s: float | None = None,
) -> tuple[TwistSeries, TimeOffset]:
    """A tracker's reference aligned to the rig: its twists in R at the estimate's origin on
    the LDV's clock, and the offset (its :attr:`~ldvtool.core.reference.TimeOffset.frame` the
    :class:`FrameAlignment`); what :func:`ldvtool.core.reference.align_reference` does for a
    :class:`TrackerReference`."""
    fa = align_frame(estimate, reference, max_offset_s, max_gap_s)
    ref = reference.series
    twist = np.full_like(ref.twist, np.nan)
    good = ref.ok & np.all(np.isfinite(ref.twist), axis=1)
    twist[good] = twists_in_rig(fa.T_R_W, ref.twist[good], estimate.origin_mm)
    shifted = TwistSeries(ref.t_s + fa.offset_s, twist, estimate.origin_mm, good)
    return shifted, TimeOffset(fa.offset_s, fa.offset_sigma_s, fa.correlation, 0, frame=fa)


__all__ = [
    "MAX_ROTATION_SIGMA_RAD",
    "MAX_TRANSLATION_SIGMA_MM",
    "FrameAlignment",
    "FrameError",
    "TrackerReference",
    "align_frame",
    "align_tracker",
    "transform",
    "translation_from_twists",
    "twists_in_rig",
    "wahba_rotation",
]
