"""Refining the beams' lines against a reference motion (after Hu et al., Sensors 19(3), 2019).

A chessboard calibration fixes each beam alone; small errors in its direction and position make
every twist slightly wrong. With a recording of the beams and a reference twist of the same
motion (for example from chessboard tracking), each beam's line can be adjusted so that the
twists reconstructed from the recording match the reference.

Parameters: four per beam, a small rotation of the direction ``l_i`` about two axes ``e1, e2``
perpendicular to it (rad) and a shift of the line's point ``o_i`` along the same axes (mm); a
shift along the line itself changes nothing (Eq. 4), so it is not a parameter. For parameters
``theta`` the rig ``A(theta)`` gives the twist of every reference time ``t_k`` as
``X_k(theta) = A(theta)^+ b_k`` from the beam values ``b_k`` interpolated at ``t_k`` (the
paper's pipeline), and the fit minimises ``sum_k |W (X_k(theta) - X_ref,k)|^2`` by
Levenberg-Marquardt (scipy ``least_squares``), where ``W`` divides each DOF by its predicted
1-sigma for unit beam noise, so that rotation and translation weigh alike. The parameters'
covariance is ``s^2 (J^T J)^-1`` at the optimum (``s^2`` the residual variance).

Part of the reference is held out of the fit (every third block of ``holdout_block_s``), and the
RMS error of the twists on it is reported before and after.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ldvtool.core.model import Beam, Rig
from ldvtool.core.solver import predicted_sigma

FloatArray = NDArray[np.float64]

#: Parameters per beam: two direction angles (rad) and two perpendicular shifts (mm).
PARAMS_PER_BEAM = 4
#: When the clock offset is fitted, rows are kept only if the reference is defined this far (s)
#: before and after them.
TAU_MARGIN_S = 0.05


def _basis(d: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Two unit vectors perpendicular to ``d`` and to each other."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(d, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    return e1, e2


def perturbed_rig(rig: Rig, theta: ArrayLike) -> Rig:
    """The rig with each beam's line moved by its four parameters (see the module docstring)."""
    th = np.asarray(theta, dtype=np.float64).reshape(rig.n_beams, PARAMS_PER_BEAM)
    beams = []
    for b, (a1, a2, s1, s2) in zip(rig.beams, th, strict=True):
        e1, e2 = _basis(b.direction)
        d = b.direction + math.tan(a1) * e1 + math.tan(a2) * e2
        beams.append(Beam(b.id, b.origin_mm + s1 * e1 + s2 * e2, d, dict(b.extra)))
    return rig.with_beams(beams)


@dataclass
class RefineResult:
    """Outcome of :func:`refine_beams`.

    Attributes
    ----------
    rig:
        The refined rig (same ids, origin and extras).
    theta:
        (N, 4) fitted parameters: direction angles (rad), shifts (mm).
    theta_sigma:
        (N, 4) their 1-sigma uncertainties.
    direction_change_deg, position_change_mm:
        (N,) angle between the old and new direction (deg), and the perpendicular shift of the
        line's point (mm).
    rms_before, rms_after:
        (6,) RMS twist error on the held-out data, rad/s and mm/s.
    rms_fit_before, rms_fit_after:
        (6,) the same on the data used in the fit.
    n_fit, n_holdout:
        Reference samples used in the fit and held out.
    iterations:
        Function evaluations of the optimiser.
    time_offset_s, time_offset_sigma_s:
        The fitted residual clock offset of the reference (it is read at ``t + tau``) and its
        1-sigma, s (0 when not fitted).
    """

    rig: Rig
    theta: FloatArray
    theta_sigma: FloatArray
    direction_change_deg: FloatArray
    position_change_mm: FloatArray
    rms_before: FloatArray
    rms_after: FloatArray
    rms_fit_before: FloatArray
    rms_fit_after: FloatArray
    n_fit: int
    n_holdout: int
    iterations: int
    time_offset_s: float = 0.0
    time_offset_sigma_s: float = 0.0


class RefineError(ValueError):
    """The refinement cannot be done or did not converge."""


def _twists(rig: Rig, B: FloatArray) -> FloatArray:
    A = rig.matrix()
    U, s, Vt = np.linalg.svd(A, full_matrices=False)
    if s[-1] <= s[0] * 1e-12:
        return np.full((B.shape[0], 6), np.nan)
    pinv = (Vt.T / s) @ U.T
    return np.asarray(B @ pinv.T)


def _rms(e: FloatArray) -> FloatArray:
    e = e[np.all(np.isfinite(e), axis=1)]
    return np.sqrt(np.mean(e**2, axis=0)) if len(e) else np.full(6, np.nan)


def holdout_mask(t_s: ArrayLike, block_s: float = 1.0) -> NDArray[np.bool_]:
    """(K,) True for the samples held out: every third block of ``block_s`` seconds."""
    t = np.asarray(t_s, dtype=np.float64)
    block = np.floor((t - t[0]) / block_s).astype(np.int64)
    return np.asarray(block % 3 == 2)


def refine_beams(
    rig: Rig,
    t_s: ArrayLike,
    values_mm_s: ArrayLike,
    twist_ref: ArrayLike,
    holdout_block_s: float = 1.0,
    max_evaluations: int = 2000,
    reference: tuple[ArrayLike, ArrayLike] | None = None,
) -> RefineResult:
    """Fit every beam's line so that the recording's twists match the reference.

    Parameters
    ----------
    rig:
        The chessboard calibration (start of the fit), with its computation origin.
    t_s:
        (K,) reference times, s.
    values_mm_s:
        (K, N) every beam's velocity at those times (interpolated from the recording), mm/s,
        in the rig's beam order; rows with a missing beam must be left out by the caller.
    twist_ref:
        (K, 6) reference twists at the rig's origin (rad/s, mm/s).
    holdout_block_s:
        Length of the blocks of which every third is held out, s.
    max_evaluations:
        Limit on the optimiser's function evaluations.
    reference:
        Optional ``(t_ref_s (L,), twist_ref (L, 6))``: the reference series itself, so that a
        residual clock offset ``tau`` is fitted with the lines (the reference is then taken at
        ``t_s + tau`` by linear interpolation, and ``twist_ref`` only gives the rows to use).
        Fitting it keeps a timing error from being absorbed into the lines.

    Raises
    ------
    RefineError
        Too little data, a reference without enough motion to determine the lines, or no
        convergence.
    """
    from scipy.optimize import least_squares

    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    B = np.asarray(values_mm_s, dtype=np.float64).reshape(len(t), -1)
    Xr = np.asarray(twist_ref, dtype=np.float64).reshape(len(t), 6)
    n = rig.n_beams
    if B.shape[1] != n:
        raise RefineError(f"values have {B.shape[1]} beams, the rig {n}")
    good = np.all(np.isfinite(B), axis=1) & np.all(np.isfinite(Xr), axis=1)
    t, B, Xr = t[good], B[good], Xr[good]
    n_par = PARAMS_PER_BEAM * n
    if len(t) < 3 * n_par:
        raise RefineError(f"{len(t)} usable reference samples; at least {3 * n_par} are needed")
    held = holdout_mask(t, holdout_block_s)
    fit = ~held
    if held.sum() < 10 or fit.sum() < 2 * n_par:
        raise RefineError("the reference is too short to hold data out of the fit")
    weight = 1.0 / predicted_sigma(rig.matrix(), 1.0)
    B_fit, X_fit = B[fit], Xr[fit]
    fit_tau = reference is not None
    t_fit = t[fit]
    t_ref = np.zeros(0)
    X_refs = np.zeros((0, 6))
    if reference is not None:
        t_ref = np.asarray(reference[0], dtype=np.float64)
        X_refs = np.asarray(reference[1], dtype=np.float64)

    def ref_at(times: FloatArray, tau: float) -> FloatArray:
        from ldvtool.core.reference import resample

        return resample(t_ref, X_refs, times + tau)

    if fit_tau:
        # only rows whose reference stays defined for offsets of up to TAU_MARGIN_S either way,
        # so that no row drops in or out of the fit as the offset moves
        lo, hi = ref_at(t_fit, -TAU_MARGIN_S), ref_at(t_fit, TAU_MARGIN_S)
        keep = np.all(np.isfinite(lo), axis=1) & np.all(np.isfinite(hi), axis=1)
        B_fit, X_fit, t_fit = B_fit[keep], X_fit[keep], t_fit[keep]
        if len(t_fit) < 2 * n_par:
            raise RefineError("too little of the reference overlaps the recording")

    def residual(p: FloatArray) -> FloatArray:
        X = _twists(perturbed_rig(rig, p[:n_par]), B_fit)
        target = ref_at(t_fit, p[n_par]) if fit_tau else X_fit
        r = (X - target) * weight
        return np.where(np.isfinite(r), r, 1e3).ravel()

    scale = np.tile([1e-3, 1e-3, 1.0, 1.0], n)  # ~0.06 deg and 1 mm
    if fit_tau:
        scale = np.append(scale, 1e-3)  # 1 ms
    res = least_squares(
        residual, np.zeros(len(scale)), x_scale=scale, method="lm", max_nfev=max_evaluations
    )
    if not res.success or res.status <= 0:
        raise RefineError(f"the refinement did not converge ({res.message})")
    # in the parameters' own scales, so that radians, millimetres and seconds compare
    J = res.jac * scale
    dof = max(J.shape[0] - len(scale), 1)
    s2 = float(res.fun @ res.fun) / dof
    JtJ = J.T @ J
    ev = np.linalg.eigvalsh(JtJ)
    if ev[0] <= ev[-1] * 1e-12:
        raise RefineError(
            "the reference motion does not determine every beam's line "
            "(it needs rotation and translation about several axes)"
        )
    cov = np.linalg.inv(JtJ) * s2 * np.outer(scale, scale)
    theta = res.x[:n_par].reshape(n, PARAMS_PER_BEAM)
    sigma = np.sqrt(np.diag(cov))[:n_par].reshape(n, PARAMS_PER_BEAM)
    tau = float(res.x[n_par]) if fit_tau else 0.0
    tau_sigma = float(np.sqrt(cov[n_par, n_par])) if fit_tau else 0.0
    if fit_tau:
        Xr = ref_at(t, tau)
        X_fit = ref_at(t_fit, tau)
    new = perturbed_rig(rig, res.x[:n_par])
    ang = np.degrees(
        np.arccos(np.clip(np.einsum("ij,ij->i", rig.directions, new.directions), -1.0, 1.0))
    )
    shift = np.hypot(theta[:, 2], theta[:, 3])
    return RefineResult(
        rig=new,
        theta=theta,
        theta_sigma=sigma,
        direction_change_deg=ang,
        position_change_mm=shift,
        rms_before=_rms(_twists(rig, B[held]) - Xr[held]),
        rms_after=_rms(_twists(new, B[held]) - Xr[held]),
        rms_fit_before=_rms(_twists(rig, B_fit) - X_fit),
        rms_fit_after=_rms(_twists(new, B_fit) - X_fit),
        n_fit=int(fit.sum()),
        n_holdout=int(held.sum()),
        iterations=int(res.nfev),
        time_offset_s=tau,
        time_offset_sigma_s=tau_sigma,
    )
