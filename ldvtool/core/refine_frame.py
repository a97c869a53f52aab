"""Refining the beams against a tracker: the lines, ``T_R_W`` and the clock offset together.

A tracker's reference is the spatial twist ``xi_W`` of the body in its world frame W (at W's
origin, :mod:`ldvtool.core.frame_align`); in the rig's frame R at the computation origin c it is
``M(T_R_W) xi_W``, with ``M`` the adjoint of ``T_R_W`` followed by the move to c
(:func:`ldvtool.core.frame_align.twists_in_rig`). :func:`ldvtool.core.refine.refine_beams` with
``frame_start`` fits ``b_k = A(theta) M(T_R_W) xi_W(t_k + tau)``.

Gauge. The lines and the frame cannot all be free: moving every beam by one rigid motion ``g``
changes each beam value exactly as turning the reference by ``g^-1`` does, so a common rigid
motion of the beams is indistinguishable from a change of ``T_R_W``. The fit holds the beams'
mean pose at the chessboard calibration's: the line parameters ``theta`` (4N,) are kept in the
subspace with no common rigid part, ``G^T W theta = 0``, where ``G`` (4N, 6) maps a small rigid
motion of all beams (a rotation about c, rad, and a translation, mm) to their line parameters
(:func:`rigid_motion_basis`) and ``W`` is the calibration's precision (the prior's inverse
covariance; without a prior, the parameters' scales: 1e-3 rad against 1 mm): the rigid motion
that best explains the lines' changes, weighted as the calibration knows them, is zero. The
refined lines thus stay in the calibration camera's frame, and the frame takes the rest. This is
a hard constraint: the part of a calibration error that is a common rigid motion of the beams is
not seen by any tracker, and is not corrected (it is a change of the frame R itself).

Fixing ``T_R_W`` from a first alignment instead (:func:`ldvtool.core.frame_align.align_frame`
with the calibrated beams) would let it absorb the calibration's error, and the refined beams
inherit it; that alignment is only the fit's start.

Parameters of the frame: a small rotation ``phi`` (rad) on the left of the start's rotation,
about R's axes, and the translation ``p`` of ``T_R_W`` (mm), as in
:class:`ldvtool.core.frame_align.FrameAlignment`, whose sigmas have the same meaning.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from ldvtool._arrays import FloatArray
from ldvtool.core.model import Rig
from ldvtool.core.samples import TwistSeries
from ldvtool.core.se3 import perpendicular_basis, so3_exp

if TYPE_CHECKING:
    from ldvtool.core.frame_align import FrameAlignment, TrackerReference
    from ldvtool.core.reference import TimeOffset
    from ldvtool.core.refine import RefineResult


#: Typical sizes of the frame's parameters for the optimiser: rotation (rad), translation (mm).
FRAME_SCALE = np.array([1e-3, 1e-3, 1e-3, 1.0, 1.0, 1.0])
#: Steps of the central differences of the frame's map by its parameters: rad, mm.
FRAME_STEP = np.array([1e-7, 1e-7, 1e-7, 1e-4, 1e-4, 1e-4])


def rigid_motion_basis(rig: Rig) -> FloatArray:
    """(4N, 6) ``G``: the line parameters ``(a1, a2, s1, s2)`` of every beam (rad, mm) under a
    small rigid motion of all beams, a rotation ``omega`` about the rig's origin c (rad) and a
    translation ``u`` (mm).

    The direction turns by ``omega x l``, so ``a_k = e_k . (omega x l) = (l x e_k) . omega``;
    the point moves by ``omega x (o - c) + u``, so ``s_k = ((o - c) x e_k) . omega + e_k . u``.
    """
    c = rig.origin_mm
    G = np.zeros((4 * rig.n_beams, 6))
    for i, b in enumerate(rig.beams):
        for k, e in enumerate(perpendicular_basis(b.direction)):
            G[4 * i + k, :3] = np.cross(b.direction, e)
            G[4 * i + 2 + k, :3] = np.cross(b.point_mm - c, e)
            G[4 * i + 2 + k, 3:] = e
    return G


def without_rigid_part(rig: Rig, theta: ArrayLike, weight: ArrayLike) -> FloatArray:
    """``theta`` (4N,) less its common rigid part in the metric ``weight`` (4N, 4N): the
    weighted least-squares rigid motion ``g`` of :func:`rigid_motion_basis` taken out,
    ``theta - G g`` (then ``G^T W (theta - G g) = 0``)."""
    G = rigid_motion_basis(rig)
    W = np.asarray(weight, dtype=np.float64)
    th = np.asarray(theta, dtype=np.float64).reshape(-1)
    g = np.linalg.solve(G.T @ W @ G, G.T @ W @ th)
    return np.asarray(th - G @ g, dtype=np.float64)


def constrained_basis(rig: Rig, scale: ArrayLike, weight: ArrayLike) -> FloatArray:
    """(4N, 4N - 6) ``T`` with orthonormal columns in the scaled parameters ``theta / scale``:
    every ``theta = T q`` has no common rigid part (``G^T W theta = 0``), and every such theta
    is one."""
    D = np.asarray(scale, dtype=np.float64).reshape(-1)
    C = D[:, None] * (np.asarray(weight, dtype=np.float64) @ rigid_motion_basis(rig))
    U, _, _ = np.linalg.svd(C, full_matrices=True)
    return np.asarray(D[:, None] * U[:, 6:], dtype=np.float64)


@dataclass
class FrameParameters:
    """``T_R_W`` as parameters ``(phi (3,) rad, dp (3,) mm)`` about a start ``T0`` (4, 4).

    ``T_R_W = [so3_exp(phi) R0, p0 + dp]``; :meth:`matrix` is the (6, 6) map of a spatial
    twist in W at W's origin to the twist in R at ``origin_mm``.
    """

    start: FloatArray
    origin_mm: FloatArray

    def transform(self, x: ArrayLike) -> FloatArray:
        """(4, 4) ``T_R_W`` at the parameters ``x`` (6,)."""
        q = np.asarray(x, dtype=np.float64)
        T = np.eye(4)
        T[:3, :3] = so3_exp(q[:3]) @ self.start[:3, :3]
        T[:3, 3] = self.start[:3, 3] + q[3:]
        return T

    def matrix(self, x: ArrayLike) -> FloatArray:
        """(6, 6) ``M`` with ``X_R(c) = M xi_W``."""
        from ldvtool.core.frame_align import twists_in_rig

        return np.asarray(twists_in_rig(self.transform(x), np.eye(6), self.origin_mm).T)


def tracker_start(
    estimate: TwistSeries,
    reference: TrackerReference,
    max_offset_s: float | None,
    max_gap_s: float,
) -> tuple[TwistSeries, TimeOffset, FloatArray]:
    """Where the fit against a tracker starts: ``T_R_W`` and the clock offset of a first
    alignment with the calibrated beams (:func:`ldvtool.core.frame_align.align_frame`).

    Returns the tracker's twists, still in W at W's origin, on the LDV's clock (its times plus
    the offset), the offset, and the (4, 4) ``T_R_W`` (mm) to start from.

    Raises
    ------
    ldvtool.core.frame_align.FrameError
        The motion cannot fix a part of the frame.
    ldvtool.core.reference.AlignmentError
        The streams do not overlap, or too little.
    """
    from ldvtool.core.frame_align import align_frame
    from ldvtool.core.reference import TimeOffset

    fa = align_frame(estimate, reference, max_offset_s, max_gap_s, check_frame=False)
    ref = reference.series
    good = ref.ok & np.all(np.isfinite(ref.twist), axis=1)
    shifted = TwistSeries(ref.t_s + fa.offset_s, ref.twist, ref.origin_mm, good)
    return shifted, TimeOffset(fa.offset_s, fa.offset_sigma_s, fa.correlation, 0, fa), fa.T_R_W


def fitted_frame(res: RefineResult, first: TimeOffset) -> FrameAlignment:
    """The frame and offset fitted with the lines, as a
    :class:`ldvtool.core.frame_align.FrameAlignment` (the same keys in ``--json`` as
    ``replay``'s): ``T_R_W`` with the (6, 6) covariance of its rotation (rad, on the left,
    about R's axes) and translation (mm), and the offset: the first alignment's less the
    residual ``tau`` fitted with the lines.

    Raises
    ------
    ldvtool.core.frame_align.FrameError
        A part of the frame's 1-sigma exceeds the limits of
        :func:`ldvtool.core.frame_align.align_frame` (the motion cannot fix it).
    """
    from ldvtool.core.frame_align import FrameAlignment, _check_sigmas

    if res.T_R_W is None or res.frame_covariance is None:
        raise ValueError("the refinement fitted no frame")
    C7 = np.zeros((7, 7))
    C7[:6, :6] = res.frame_covariance
    C7[6, 6] = res.time_offset_sigma_s**2
    _check_sigmas(res.T_R_W[:3, :3], C7)
    sig = np.sqrt(np.maximum(np.diag(C7), 0.0))
    return FrameAlignment(
        T_R_W=res.T_R_W,
        rotation_sigma_rad=sig[:3],
        translation_sigma_mm=sig[3:6],
        offset_s=float(first.offset_s - res.time_offset_s),
        offset_sigma_s=float(sig[6]),
        covariance=C7,
        residual_rms=np.asarray(res.rms_fit_after, dtype=np.float64),
        rows=int(res.n_fit),
        correlation=float(first.correlation),
    )
