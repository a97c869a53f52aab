"""What the chessboard already knows, in ``ldvtool refine``: the prior on the lines, and whether
the motion adds to it.

Prior. Each beam's line parameters ``theta_i = (a1, a2, s1, s2)`` (rad, mm; those of
:func:`ldvtool.core.calibration_error.perturbed_rig`) have the covariance ``Sigma_i`` (4, 4) of
the error model (:func:`ldvtool.core.calibration_error.error_model`: the chessboard fit's stored
covariance, a previous refinement's, or a stated default with a warning). The refinement is a
MAP fit with the prior ``theta_i ~ N(0, Sigma_i)``, independent across beams (the calibration
itself is the prior's mean), and reports the posterior covariance.

How much the motion added. Per line parameter, the prior's 1-sigma over the posterior's
(:attr:`ldvtool.core.refine.RefineResult.gain`): 1 where the motion taught nothing, about
``sqrt(2)`` where it knows as much as the chessboard, large where it knows far more.

A poorly informative motion. When no line parameter's 1-sigma shrinks by :data:`MIN_GAIN` or
more, the motion adds too little to move the lines by more than noise: they are left as
calibrated (the posterior is then the prior), and the report says which DOFs of the motion were
missing. A DOF is missing when the motion hardly moved in it: its RMS over the fit's rows below
:data:`MISSING_FRACTION` of the largest of its kind (rotations compared with rotations,
translations with translations, so that no length is needed to compare them), or all of its kind
below :data:`STILL` (no rotation, or no translation, at all).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike

from ldvtool._arrays import FloatArray
from ldvtool.core.calibration_error import PARAMS_PER_BEAM
from ldvtool.core.model import DOF_NAMES, Rig

if TYPE_CHECKING:
    from ldvtool.core.reference import TimeOffset
    from ldvtool.core.refine import RefineResult


#: The motion moves the lines only if it shrinks some line parameter's 1-sigma by this ratio.
MIN_GAIN = 1.25
#: A DOF whose RMS is below this fraction of the largest of its kind is missing.
MISSING_FRACTION = 0.1
#: Rotations (rad/s) and translations (mm/s) whose RMS all stay below these are all missing.
STILL = (1e-3, 0.1)
#: Typical sizes of the line parameters for the optimiser: angles (rad), shifts (mm).
LINE_SCALE = (1e-3, 1e-3, 1.0, 1.0)
_DEG = 180.0 / np.pi
_UNITS = np.array([_DEG] * 3 + [1.0] * 3)
_RMS_KEYS = ("wx_deg_s", "wy_deg_s", "wz_deg_s", "vx_mm_s", "vy_mm_s", "vz_mm_s")


@dataclass
class LineParameters:
    """How the fit's line parameters ``q`` give every beam's ``theta`` (4N,): ``theta = q``, or
    with the beams' mean pose held (against a tracker) ``theta = T q`` with ``T`` (4N, 4N - 6)
    from :func:`ldvtool.core.refine_frame.constrained_basis`.

    Attributes
    ----------
    basis:
        (4N, Q) ``T``, or None for ``theta = q``.
    scale:
        (Q,) typical sizes of ``q`` for the optimiser.
    precision:
        (Q, Q) the prior's precision on ``q`` (zeros without a prior).
    prior:
        (N, 4, 4) the prior's covariance, or None.
    """

    basis: FloatArray | None
    scale: FloatArray
    precision: FloatArray
    prior: FloatArray | None

    @classmethod
    def of(cls, rig: Rig, prior: ArrayLike | None, hold_mean_pose: bool) -> LineParameters:
        """The parametrisation of ``rig``'s lines, with the prior's covariance (N, 4, 4)."""
        n = rig.n_beams
        scale = np.tile(LINE_SCALE, n).astype(np.float64)
        C = None if prior is None else np.asarray(prior, dtype=np.float64).reshape(n, 4, 4)
        P0 = np.zeros((4 * n, 4 * n))
        if C is not None:
            for i in range(n):
                s = slice(4 * i, 4 * i + 4)
                P0[s, s] = _inverse(C[i])
        if not hold_mean_pose:
            return cls(None, scale, P0, C)
        from ldvtool.core.refine_frame import constrained_basis

        W = P0 if C is not None else np.diag(1.0 / scale**2)
        T = constrained_basis(rig, scale, W)
        return cls(T, np.ones(T.shape[1]), T.T @ P0 @ T, C)

    @property
    def size(self) -> int:
        return len(self.scale)

    def theta(self, q: ArrayLike) -> FloatArray:
        """(4N,) every beam's parameters at ``q`` (Q,)."""
        x = np.asarray(q, dtype=np.float64)
        return x if self.basis is None else np.asarray(self.basis @ x)

    def covariance(self, cov_q: ArrayLike) -> FloatArray:
        """(4N, 4N) the covariance of ``theta`` from that of ``q`` (Q, Q)."""
        C = np.asarray(cov_q, dtype=np.float64)
        return C if self.basis is None else np.asarray(self.basis @ C @ self.basis.T)

    def prior_covariance(self) -> FloatArray:
        """(4N, 4N) the prior's covariance of ``theta``, with the beams' mean pose held where it
        is (``T (T^T P0 T)^-1 T^T``): what the chessboard knows of the lines the fit can move.
        NaN without a prior."""
        if self.prior is None:
            m = len(self.scale) if self.basis is None else self.basis.shape[0]
            return np.full((m, m), np.nan)
        if self.basis is None:
            return np.asarray(np.linalg.inv(self.precision))
        return self.covariance(np.linalg.inv(self.precision))


def blocks(cov: ArrayLike) -> FloatArray:
    """(N, 4, 4) each beam's block of a (4N, 4N) covariance."""
    C = np.asarray(cov, dtype=np.float64)
    n = C.shape[0] // PARAMS_PER_BEAM
    idx = np.arange(n)
    return np.asarray(C.reshape(n, 4, n, 4)[idx, :, idx, :], dtype=np.float64)


def _inverse(C: FloatArray) -> FloatArray:
    """The inverse of a covariance (4, 4), its eigenvalues floored at 1e-12 of the largest."""
    ev, V = np.linalg.eigh(0.5 * (C + C.T))
    ev = np.maximum(ev, 1e-12 * max(float(ev.max()), 1e-300))
    return np.asarray((V / ev) @ V.T, dtype=np.float64)


@dataclass
class MotionReport:
    """What the reference motion excited, and whether it adds enough to the prior.

    Attributes
    ----------
    rms:
        (6,) per DOF, the reference twist's RMS over the fit's rows, rad/s and mm/s.
    relative:
        (6,) each over the largest of its kind (rotations, translations).
    missing:
        The DOFs (``wx`` ... ``vz``) below :data:`MISSING_FRACTION` of the largest.
    largest_gain:
        The largest ratio of prior to posterior 1-sigma over the line parameters (NaN without
        a prior).
    informative:
        False when a prior was given and ``largest_gain`` is below :data:`MIN_GAIN`: the
        lines are then left as calibrated.
    """

    rms: FloatArray
    relative: FloatArray
    missing: tuple[str, ...]
    largest_gain: float
    informative: bool

    def message(self) -> str | None:
        """One line for the user when the motion left the lines alone or missed DOFs."""
        what = (
            f"the motion hardly moved in {', '.join(self.missing)} ("
            + ", ".join(
                f"{DOF_NAMES[j]} {self.rms[j] * (_DEG if j < 3 else 1.0):.3g} "
                + ("deg/s" if j < 3 else "mm/s")
                for j in range(6)
                if DOF_NAMES[j] in self.missing
            )
            + f" RMS, against {self.rms[:3].max() * _DEG:.3g} deg/s and "
            + f"{self.rms[3:].max():.3g} mm/s for the largest rotation and translation)"
            if self.missing
            else "every DOF moved, but too little or too briefly against the noise"
        )
        if not self.informative:
            return (
                "the motion adds too little to what the chessboard calibration knew (no line's "
                f"1-sigma shrinks by {MIN_GAIN:g} times; at most {self.largest_gain:.3g}): the "
                f"lines are left as calibrated; {what}: record a longer or livelier motion, "
                "about and along every axis"
            )
        if self.missing:
            return (
                f"{what}: what those DOFs would determine stays near the chessboard "
                "calibration; a motion about and along every axis refines every line"
            )
        return None


def motion_report(
    twist: ArrayLike, posterior_sigma: ArrayLike | None, prior: ArrayLike | None
) -> MotionReport:
    """The :class:`MotionReport` of a fit.

    Parameters
    ----------
    twist:
        (K, 6) the reference twists of the fit's rows, in the rig's frame at c (rad/s, mm/s).
    posterior_sigma:
        (N, 4) the fit's 1-sigmas of the line parameters (rad, mm), or None.
    prior:
        (N, 4, 4) the prior's covariance, or None (then always informative).
    """
    X = np.asarray(twist, dtype=np.float64).reshape(-1, 6)
    X = X[np.all(np.isfinite(X), axis=1)]
    rms = np.sqrt(np.mean(X**2, axis=0)) if len(X) else np.zeros(6)
    relative = np.zeros(6)
    for part, still in ((slice(0, 3), STILL[0]), (slice(3, 6), STILL[1])):
        top = float(rms[part].max())
        if top > still:
            relative[part] = rms[part] / top
    missing = tuple(DOF_NAMES[j] for j in range(6) if not relative[j] >= MISSING_FRACTION)
    if prior is None or posterior_sigma is None:
        return MotionReport(rms, relative, missing, float("nan"), True)
    C = np.asarray(prior, dtype=np.float64).reshape(-1, 4, 4)
    prior_sigma = np.sqrt(np.einsum("nii->ni", C))
    post = np.asarray(posterior_sigma, dtype=np.float64).reshape(prior_sigma.shape)
    gain = float(np.max(prior_sigma / np.maximum(post, 1e-300)))
    return MotionReport(rms, relative, missing, gain, gain >= MIN_GAIN)


def prior_entries(res: RefineResult, k: int) -> dict[str, Any]:
    """Beam ``k``'s prior and posterior in ``refine --json``: ``theta_prior_sigma`` (4,),
    ``gain`` (4,: prior over posterior 1-sigma) and ``covariance`` (4, 4, rad and mm)."""
    gain = res.gain
    if res.prior_sigma is None or gain is None or res.theta_covariance is None:
        return {}
    return {
        "theta_prior_sigma": res.prior_sigma[k].tolist(),
        "gain": gain[k].tolist(),
        "covariance": res.theta_covariance[k].tolist(),
    }


def motion_entries(res: RefineResult, offset: TimeOffset) -> dict[str, Any]:
    """``refine --json``'s ``motion`` (what it excited, whether it moved the lines) and, against
    a tracker, ``reference`` (its fitted frame and offset, under ``replay``'s keys)."""
    out: dict[str, Any] = {}
    m = res.motion
    if m is not None:
        out["motion"] = {
            "prior": res.prior_sigma is not None,
            "lines_moved": m.informative,
            "largest_gain": None if np.isnan(m.largest_gain) else m.largest_gain,
            "missing_dofs": list(m.missing),
            "rms": dict(zip(_RMS_KEYS, (m.rms * _UNITS).tolist(), strict=True)),
            "relative": dict(zip(DOF_NAMES, m.relative.tolist(), strict=True)),
        }
    if offset.frame is not None:
        # the fit's window and degree are refine's own keys (window_s, polyorder)
        out["reference"] = {k: v for k, v in offset.to_dict().items() if k != "filter"}
    return out
