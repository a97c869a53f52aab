"""Refining the beams' lines against a reference motion (after Hu et al., Sensors 19(3), 2019).

A chessboard calibration fixes each beam alone; small errors in its direction and position make
every twist slightly wrong. With a recording of the beams and a reference twist of the same
motion (for example from chessboard tracking), each beam's line can be adjusted so that the
twists reconstructed from the recording match the reference.

Parameters: four per beam, a small rotation of the direction ``l_i`` about two axes ``e1, e2``
perpendicular to it (rad) and a shift of the line's point ``o_i`` along the same axes (mm); a
shift along the line itself changes nothing (Eq. 4), so it is not a parameter; optionally the
reference's residual clock offset ``tau`` (s). For parameters ``theta`` the rig ``A(theta)``
(N, 6) predicts the beam values of every reference time ``t_k`` from the reference twist,
``A(theta) X_ref(t_k + tau)``, and the fit minimises ``sum_k |U (b_k - A(theta) X_ref(t_k +
tau))|^2`` over the measured beam values ``b_k`` (N,) by Levenberg-Marquardt (scipy
``least_squares``). The residual is taken in beam space, where the LDV's noise is plain
additive noise: in twist space, ``A(theta)^+ b_k - X_ref``, the beams' noise is multiplied by
``A(theta)^+``, whose size depends on ``theta``, and the fit then trades calibration for a
smaller noise gain, which biases the lines and the offset (by about two of their sigmas on a
seeded random rig with 1 mm/s of beam noise). The reference is the regressor: its own noise
must be small against the motion (a tracked camera's is: hundredths of a deg/s and tenths of a
mm/s, against tens of deg/s and mm/s). The twist errors before and after are reported in twist
space.

Like with like. A reference from tracked poses is a local polynomial fit over a window
(:func:`ldvtool.core.reference.twist_from_poses`): a low-pass filter. Beam values interpolated
at ``t_k`` keep the beams' full noise, which no calibration can remove, and against which a
calibration error of similar size is hard to see. :func:`smoothed_beam_values` gives instead
each beam's samples seen through the reference's own filter (same window and degree); since
the twist is linear in the beam values for a fixed rig, this is the LDV's twist through that
filter, with the same bandwidth as the reference. Use it for the fit and for the held-out
error.

Weights, prior and uncertainty (:mod:`ldvtool.core.refine_stats`). ``U`` whitens the
residuals by their covariance across the beams, which is the noise of both streams together:
each beam's own (after smoothing) and the reference's seen through every beam (for a camera far
from the LDV's: depth is seen much worse than motion across the view, and its noise reaches every
beam at once); it is estimated from the data over a few passes. With ``prior`` (each beam's 4 x 4
covariance of its line parameters from the chessboard calibration,
:func:`ldvtool.core.refine_prior.line_prior`) the fit is a MAP fit: the prior's
``theta^T Sigma^-1 theta`` is added, the data weighed by their information once the residuals'
correlation in time is allowed for, so that a motion that determines a line poorly leaves it
near the chessboard's, and the covariance reported is the posterior's. The covariance is a
sandwich over the residuals' correlation in time (block-jackknife scores, Newey-West), honest
within the Monte-Carlo of ``benchmarks/bench_refine_sigma.py``.

Against a tracker (``frame_start``: the reference in the tracker's world frame W), ``T_R_W`` is
fitted with the lines, the beams' mean pose held at the calibration's
(:mod:`ldvtool.core.refine_frame`).

Part of the reference is held out of the fit (every third block of ``holdout_block_s``), and the
RMS error of the twists on it is reported before and after.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ldvtool._arrays import FloatArray
from ldvtool.core.calibration_error import PARAMS_PER_BEAM, perturbed_rig
from ldvtool.core.model import Beam, Rig
from ldvtool.core.se3 import perpendicular_basis

if TYPE_CHECKING:
    from ldvtool.core.frame_align import TrackerReference
    from ldvtool.core.reference import TimeOffset
    from ldvtool.core.refine_prior import MotionReport
    from ldvtool.core.samples import BeamSamples, TwistSeries


#: When the clock offset is fitted, rows are kept only if the reference is defined this far (s)
#: before and after them.
TAU_MARGIN_S = 0.05
#: Step of the central difference of the reference by its clock offset, s.
TAU_STEP_S = 1e-5


def line_row_derivatives(rig: Rig, theta: ArrayLike) -> FloatArray:
    """(N, 4, 6) the derivatives of the rows of ``perturbed_rig(rig, theta).matrix()`` (at
    ``rig``'s origin) by each beam's four parameters at ``theta`` (4N,): by central differences
    of each beam's own row (steps of 1e-7 rad and 1e-4 mm)."""
    th = np.asarray(theta, dtype=np.float64).reshape(rig.n_beams, PARAMS_PER_BEAM)
    c = rig.origin_mm
    steps = (1e-7, 1e-7, 1e-4, 1e-4)
    out = np.zeros((rig.n_beams, PARAMS_PER_BEAM, 6))
    for i, b in enumerate(rig.beams):
        e1, e2 = perpendicular_basis(b.direction)

        def row(q: FloatArray, b: Beam = b, e1: FloatArray = e1, e2: FloatArray = e2) -> FloatArray:
            d = b.direction + np.tan(q[0]) * e1 + np.tan(q[1]) * e2
            d = d / np.linalg.norm(d)
            o = b.point_mm + q[2] * e1 + q[3] * e2
            return np.concatenate([np.cross(o - c, d), d])

        for j, h in enumerate(steps):
            dq = np.zeros(PARAMS_PER_BEAM)
            dq[j] = h
            out[i, j] = (row(th[i] + dq) - row(th[i] - dq)) / (2 * h)
    return out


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
        (6,) RMS twist error against the reference (its own noise included) on the held-out
        data, rad/s and mm/s.
    rms_fit_before, rms_fit_after:
        (6,) the same on the data used in the fit.
    n_fit, n_holdout:
        Reference samples used in the fit and held out.
    iterations:
        Function evaluations of the optimiser.
    time_offset_s, time_offset_sigma_s:
        The fitted residual clock offset of the reference (it is read at ``t + tau``) and its
        1-sigma, s (0 when not fitted).
    theta_covariance:
        (N, 4, 4) each beam's covariance of its parameters (the posterior's with a prior; the
        prior itself where the lines were left as calibrated).
    covariance:
        (4N, 4N) the covariance of all beams' parameters together (the blocks of
        ``theta_covariance`` on its diagonal).
    prior_sigma:
        (N, 4) the prior's 1-sigmas (None without a prior).
    motion:
        What the motion excited, and whether it added enough to move the lines
        (:class:`ldvtool.core.refine_prior.MotionReport`).
    T_R_W, frame_covariance:
        Against a tracker: the fitted (4, 4) transform from its world frame to the rig's (mm),
        and the (6, 6) covariance of its rotation (rad, about R's axes, on the left) and
        translation (mm); None otherwise.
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
    theta_covariance: FloatArray | None = None
    covariance: FloatArray | None = None
    prior_sigma: FloatArray | None = None
    motion: MotionReport | None = None
    T_R_W: FloatArray | None = None
    frame_covariance: FloatArray | None = None

    @property
    def gain(self) -> FloatArray | None:
        """(N, 4) how much the motion added to what the chessboard knew: the prior's 1-sigma
        over the posterior's, per line parameter (1: nothing; None without a prior)."""
        if self.prior_sigma is None:
            return None
        return np.asarray(self.prior_sigma / np.maximum(self.theta_sigma, 1e-300))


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


def smoothed_beam_values(
    t_out_s: ArrayLike,
    t_s: ArrayLike,
    beam_index: ArrayLike,
    velocity_mm_s: ArrayLike,
    valid: ArrayLike,
    n_beams: int,
    window_s: float,
    polyorder: int,
    max_gap_s: float,
    chunk: int = 20_000,
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Every beam's velocity at ``t_out_s``, smoothed with the reference's own filter.

    Each beam's valid samples ``v_j`` at ``t_j`` within ``window_s / 2`` of an output time
    ``t`` are averaged with the weights ``K(t_j - t)`` of
    :func:`ldvtool.core.reference.derivative_fit_kernel` (normalised to sum to one): the
    filter that :func:`ldvtool.core.reference.twist_from_poses` applies to the velocity when it
    differentiates the poses over the same window and degree. Since the twist is linear in the
    beam values for a fixed rig, the twists solved from these values are the LDV's twists seen
    through the reference's filter. A value is given only where the beam's samples reach three
    window's ends (to within 1.5 sample spacings: a normalised kernel over a cut window would not
    be the reference's filter) with no gap longer than ``max_gap_s`` inside.

    Parameters
    ----------
    t_out_s:
        (K,) output times, s.
    t_s, beam_index, velocity_mm_s, valid:
        (M,) the samples in non-decreasing time order; ``beam_index`` is the row of A
        (0 ... N-1).
    n_beams:
        N.
    window_s, polyorder:
        The reference's fitting window (s) and degree.
    max_gap_s:
        Longest stretch between two valid samples of a beam inside a window, s.
    chunk:
        Output times handled at once (memory only).

    Returns
    -------
    values:
        (K, N) smoothed beam velocities, mm/s; NaN where not available.
    available:
        (K, N) where a value was computed.
    """
    from ldvtool.core.reference import WINDOW_EDGE_TOL, derivative_fit_weights

    tq = np.asarray(t_out_s, dtype=np.float64).reshape(-1)
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    col = np.asarray(beam_index, dtype=np.int64).reshape(-1)
    v = np.asarray(velocity_mm_s, dtype=np.float64).reshape(-1)
    ok = np.asarray(valid, dtype=bool).reshape(-1) & np.isfinite(v)
    h = window_s / 2
    values = np.full((len(tq), n_beams), np.nan)
    for i in range(n_beams):
        sel = ok & (col == i)
        tb, vb = t[sel], v[sel]
        if len(tb) < 2:
            continue
        gaps = np.append(np.diff(tb), 0.0)
        # the window must be whole, to within 1.5 sample spacings: cut, the normalised kernel
        # would no longer be the reference's filter
        reach = 1.5 * float(np.median(gaps[:-1]))
        for c0 in range(0, len(tq), chunk):
            q = tq[c0 : c0 + chunk]
            lo = np.searchsorted(tb, q - h * (1 + WINDOW_EDGE_TOL), side="left")
            hi = np.searchsorted(tb, q + h * (1 + WINDOW_EDGE_TOL), side="right")
            m = int(np.max(hi - lo)) if len(q) else 0
            if m < 2:
                continue
            idx = lo[:, None] + np.arange(m)
            inside = idx < hi[:, None]
            idx = np.minimum(idx, len(tb) - 1)
            w = np.where(
                inside, derivative_fit_weights(tb[idx] - q[:, None], window_s, polyorder), 0.0
            )
            den = w.sum(axis=1)
            num = (w * vb[idx]).sum(axis=1)
            # coverage: samples near both ends, and no long gap between consecutive samples
            last = np.maximum(hi - 1, lo)
            first_t = tb[np.minimum(lo, len(tb) - 1)]
            last_t = tb[np.minimum(last, len(tb) - 1)]
            inner = inside & (idx < (hi - 1)[:, None])
            worst = np.where(inner, gaps[idx], 0.0).max(axis=1)
            good = (
                (hi - lo >= polyorder + 2)
                & (first_t <= q - h + reach)
                & (last_t >= q + h - reach)
                & (worst <= max_gap_s + 1e-12)
                & (den > 0)
            )
            out = np.full(len(q), np.nan)
            out[good] = num[good] / den[good]
            values[c0 : c0 + chunk, i] = out
    return values, np.isfinite(values)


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
    prior: ArrayLike | None = None,
    frame_start: ArrayLike | None = None,
) -> RefineResult:
    """Fit every beam's line so that the recording matches the reference (module docstring).

    Parameters
    ----------
    rig:
        The chessboard calibration (start of the fit), with its computation origin.
    t_s:
        (K,) reference times, s.
    values_mm_s:
        (K, N) every beam's velocity at those times, mm/s, in the rig's beam order: smoothed
        like the reference (:func:`smoothed_beam_values`) or interpolated
        (:func:`ldvtool.core.pipeline.beam_values_at`); rows with a missing beam must be left
        out by the caller.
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
    prior:
        Optional (N, 4, 4) covariance of each beam's line parameters from the chessboard
        calibration (:func:`ldvtool.core.calibration_error.error_model`): a MAP fit with this
        prior (mean: the calibration), the posterior covariance reported, and the lines left as
        calibrated when the motion adds too little to it
        (:func:`ldvtool.core.refine_prior.motion_report`). None: the motion alone.
    frame_start:
        Optional (4, 4) ``T_R_W`` (mm) to start from: the reference twists are then spatial
        twists in a tracker's world frame W at W's origin, and ``T_R_W`` is fitted with the
        lines, the beams' mean pose held at the calibration's (:mod:`ldvtool.core.refine_frame`).

    Raises
    ------
    RefineError
        Too little data, a reference without enough motion to determine the lines, or no
        convergence.
    """
    from ldvtool.core.refine_frame import FRAME_SCALE, FRAME_STEP, FrameParameters
    from ldvtool.core.refine_prior import LineParameters, blocks, motion_report
    from ldvtool.core.refine_stats import UNDEFINED, FitError, PriorFit, fit_with_prior

    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    n = rig.n_beams
    if len(t) == 0:
        raise RefineError("no reference time has a value of every beam")
    B = np.asarray(values_mm_s, dtype=np.float64).reshape(len(t), -1)
    Xr = np.asarray(twist_ref, dtype=np.float64).reshape(len(t), 6)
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

    def residual(p: FloatArray, white: FloatArray) -> FloatArray:
        target = ref_at(t_fit, p[n_par]) if fit_tau else X_fit
        r = (B_fit - target @ perturbed_rig(rig, p[:n_par]).matrix().T) @ white.T
        return np.where(np.isfinite(r), r, 1e3).ravel()

    lines = LineParameters.of(rig, prior, frame_start is not None)
    frame = None
    if frame_start is not None:
        frame = FrameParameters(np.asarray(frame_start, dtype=np.float64), rig.origin_mm)

    def fitted(p: FloatArray, with_lines: bool) -> tuple[Rig, FloatArray, float]:
        """The rig, the frame's transform of the reference (6, 6) and the offset at ``p``."""
        nl = lines.size if with_lines else 0
        theta = lines.theta(p[:nl]) if with_lines else np.zeros(n_par)
        M = np.eye(6) if frame is None else frame.matrix(p[nl : nl + 6])
        return perturbed_rig(rig, theta), M, float(p[-1]) if fit_tau else 0.0

    def run(with_lines: bool) -> PriorFit:
        def residual(p: FloatArray, white: FloatArray) -> FloatArray:
            r_, M, tau = fitted(p, with_lines)
            target = ref_at(t_fit, tau) if fit_tau else X_fit
            r = (B_fit - target @ (r_.matrix() @ M).T) @ white.T
            return np.where(np.isfinite(r), r, UNDEFINED).ravel()

        def jacobian(p: FloatArray, white: FloatArray) -> FloatArray:
            """(K * N, P) of ``residual``: the lines' columns from the rows' derivatives, the
            frame's and the offset's by central differences of ``M`` and of the reference."""
            r_, M, tau = fitted(p, with_lines)
            target = ref_at(t_fit, tau) if fit_tau else X_fit
            bad = ~np.all(np.isfinite(target), axis=1)
            target = np.where(bad[:, None], 0.0, target)
            A = r_.matrix()
            cols = []
            if with_lines:
                nl = lines.size
                G = line_row_derivatives(rig, lines.theta(p[:nl]))  # (N, 4, 6)
                T = target @ M.T
                d = -np.einsum("kf,ijf->kij", T, G)  # (K, N, 4): row i's value by theta_ij
                Jt = np.einsum("kij,mi->kmij", d, white).reshape(len(T) * n, n_par)
                cols.append(Jt if lines.basis is None else Jt @ lines.basis)
            if frame is not None:
                nl = lines.size if with_lines else 0
                for j in range(6):
                    h = np.zeros(len(p))
                    h[nl + j] = FRAME_STEP[j]
                    dM = (fitted(p + h, with_lines)[1] - fitted(p - h, with_lines)[1]) / (
                        2 * FRAME_STEP[j]
                    )
                    cols.append((-(target @ (A @ dM).T) @ white.T).reshape(-1, 1))
            if fit_tau:
                hi, lo = ref_at(t_fit, tau + TAU_STEP_S), ref_at(t_fit, tau - TAU_STEP_S)
                dT = np.nan_to_num((hi - lo) / (2 * TAU_STEP_S))
                cols.append((-(dT @ (A @ M).T) @ white.T).reshape(-1, 1))
            J = np.hstack(cols)
            J.reshape(len(target), n, -1)[bad] = 0.0
            return J

        scale = np.concatenate(
            [
                lines.scale if with_lines else np.zeros(0),
                np.zeros(0) if frame is None else FRAME_SCALE,
                [1e-3] if fit_tau else [],  # 1 ms
            ]
        )
        P0 = None
        if prior is not None:
            P0 = np.zeros((len(scale), len(scale)))
            if with_lines:
                P0[: lines.size, : lines.size] = lines.precision
        try:
            return fit_with_prior(residual, scale, t_fit, n, P0, max_evaluations, jacobian)
        except FitError as exc:
            if str(exc) != "undetermined":
                raise RefineError(str(exc)) from None
            raise RefineError(
                "the reference motion does not determine every beam's line "
                "(it needs rotation and translation about several axes)"
            ) from None

    out = run(True)
    post = np.sqrt(np.maximum(np.diag(lines.covariance(out.cov[: lines.size, : lines.size])), 0))
    report = motion_report(
        X_fit @ fitted(out.x, True)[1].T,
        post.reshape(n, PARAMS_PER_BEAM),
        None if prior is None else blocks(lines.prior_covariance()),
    )
    if not report.informative:
        # the motion adds too little to what the chessboard knew: the lines stay where they
        # were (and the frame and the offset are fitted with them held)
        out = run(False) if (frame is not None or fit_tau) else out
    with_lines = report.informative
    new, M, tau = fitted(out.x, with_lines)
    nl = lines.size if with_lines else 0
    if with_lines:
        theta = lines.theta(out.x[:nl]).reshape(n, PARAMS_PER_BEAM)
        cov = lines.covariance(out.cov[:nl, :nl])
    else:
        theta = np.zeros((n, PARAMS_PER_BEAM))
        cov = lines.prior_covariance()
    sigma = np.sqrt(np.maximum(np.diag(cov), 0.0)).reshape(n, PARAMS_PER_BEAM)
    tau_sigma = float(np.sqrt(out.cov[-1, -1])) if fit_tau else 0.0
    M0 = np.eye(6) if frame is None else frame.matrix(np.zeros(6))
    if fit_tau:
        Xr = ref_at(t, tau)
        X_fit = ref_at(t_fit, tau)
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
        rms_before=_rms(_twists(rig, B[held]) - Xr[held] @ M0.T),
        rms_after=_rms(_twists(new, B[held]) - Xr[held] @ M.T),
        rms_fit_before=_rms(_twists(rig, B_fit) - X_fit @ M0.T),
        rms_fit_after=_rms(_twists(new, B_fit) - X_fit @ M.T),
        n_fit=int(fit.sum()),
        n_holdout=int(held.sum()),
        iterations=out.nfev,
        time_offset_s=tau,
        time_offset_sigma_s=tau_sigma,
        theta_covariance=blocks(cov),
        covariance=cov,
        prior_sigma=None
        if prior is None
        else np.sqrt(np.diag(lines.prior_covariance())).reshape(n, PARAMS_PER_BEAM),
        motion=report,
        T_R_W=None if frame is None else frame.transform(out.x[nl : nl + 6]),
        frame_covariance=None if frame is None else out.cov[nl : nl + 6, nl : nl + 6],
    )


# -- against a reference twist table (``ldvtool refine``) ------------------------------------
class UncoveredWindowError(RefineError):
    """No reference time has every beam's samples over a whole smoothing window.

    Attributes
    ----------
    window_s, polyorder:
        The window (s) and the degree of the fit.
    beam_period_s:
        Time between two samples of one beam, s.
    overlap_s:
        How long the recording and the reference overlap, s.
    """

    def __init__(self, window_s: float, polyorder: int, beam_period_s: float, overlap_s: float):
        self.window_s = window_s
        self.polyorder = polyorder
        self.beam_period_s = beam_period_s
        self.overlap_s = overlap_s
        super().__init__(
            f"no reference time has every beam smoothed over a whole window (a fit of degree "
            f"{polyorder} needs {polyorder + 2} samples of each beam in it; each is sampled "
            f"every {beam_period_s * 1e3:.3g} ms, and the streams overlap {overlap_s:.3g} s)"
        )


@dataclass
class ReferenceRefinement:
    """The outcome of :func:`refine_against_reference`.

    Attributes
    ----------
    result:
        The fit (:class:`RefineResult`).
    offset:
        The offset to add to the reference's times: the cross-correlation's, less the residual
        fitted with the lines, with the fit's 1-sigma.
    window_s, polyorder:
        The filter the beams were smoothed with (``window_s`` 0: interpolated, unsmoothed).
    prior_warnings:
        The error model's warnings (beams whose prior is the stated default).
    """

    result: RefineResult
    offset: TimeOffset
    window_s: float
    polyorder: int
    prior_warnings: list[str] = field(default_factory=list)

    def to_dict(self, warnings: list[str], written: str | None) -> dict[str, Any]:
        """The ``--json`` object of ``ldvtool refine``."""
        from ldvtool.core.refine_prior import motion_entries, prior_entries
        from ldvtool.core.refine_report import rms_by_dof

        res, off = self.result, self.offset
        return {
            "time_offset_s": off.offset_s,
            "time_offset_sigma_s": off.sigma_s,
            "correlation": off.correlation,
            "window_s": self.window_s,
            "polyorder": self.polyorder,
            "samples_fit": res.n_fit,
            "samples_held_out": res.n_holdout,
            "holdout_rms_before": rms_by_dof(res.rms_before),
            "holdout_rms_after": rms_by_dof(res.rms_after),
            "beams": [
                {
                    "id": b.id,
                    "direction_change_deg": float(res.direction_change_deg[k]),
                    "position_change_mm": float(res.position_change_mm[k]),
                    "theta": res.theta[k].tolist(),
                    "theta_sigma": res.theta_sigma[k].tolist(),
                    **prior_entries(res, k),
                }
                for k, b in enumerate(res.rig.beams)
            ],
            **motion_entries(res, off),
            "warnings": warnings,
            "written": written,
        }


def refine_against_reference(
    rig: Rig,
    samples: BeamSamples,
    reference: TwistSeries | TrackerReference,
    *,
    mode: str,
    rate_hz: float,
    max_offset_s: float | None = None,
    holdout_block_s: float = 1.0,
    window_s: float = 0.0,
    polyorder: int = 2,
    use_prior: bool = True,
) -> ReferenceRefinement:
    """Refine the beams' lines so that a recording matches a reference twist table or a
    tracker's twists.

    The reference is put on the recording's clock first
    (:func:`ldvtool.core.reference.align_reference`, on the twists of the paper's pipeline; for
    a tracker whose frame is not given, :func:`ldvtool.core.refine_frame.tracker_start`, whose
    ``T_R_W`` is only the fit's start);
    each beam's value at the reference's times inside the recording is then its samples through
    the reference's filter (:func:`smoothed_beam_values`, ``window_s`` > 0) or interpolated
    (:func:`ldvtool.core.pipeline.beam_values_at`), and :func:`refine_beams` fits the lines,
    with the clock offset's residual (and a tracker's ``T_R_W``, the beams' mean pose held at
    the calibration's), with the calibration's covariance as a prior
    (:func:`ldvtool.core.calibration_error.error_model`) unless ``use_prior`` is False.

    Parameters
    ----------
    rig:
        The calibration (start of the fit).
    samples:
        The recording (:class:`~ldvtool.core.samples.BeamSamples`, in time order).
    reference:
        The reference: a twist table in the rig's frame
        (:class:`~ldvtool.core.samples.TwistSeries`, at any origin), or a tracker's spatial
        twists in its world frame (:class:`~ldvtool.core.frame_align.TrackerReference`; give
        its ``window_s`` and ``polyorder`` below, so that the beams are seen alike).
    mode, rate_hz:
        The recording's timing (:func:`ldvtool.core.timing.acquisition_timing`); the gap
        interpolated across is the default 2.5 beam periods.
    max_offset_s:
        Largest clock offset searched, s.
    holdout_block_s:
        Every third block of this length (s) is held out of the fit.
    window_s, polyorder:
        The reference's filter: a local polynomial fit of this degree over this window (s).
    use_prior:
        Fit with the calibration's covariance as a prior (MAP); False: the motion alone.

    Raises
    ------
    ldvtool.core.calibration_error.CovarianceError
        A beam's stored covariance is unusable (naming the beam).
    ldvtool.core.reference.AlignmentError
        The reference does not overlap the recording, or its offset cannot be estimated (for a
        tracker: :class:`ldvtool.core.frame_align.FrameError`, the motion cannot fix its frame).
    UncoveredWindowError
        With ``window_s`` > 0: no reference time has every beam over a whole window.
    RefineError
        The fit cannot be done (see :func:`refine_beams`).
    """
    from ldvtool.core.calibration_error import error_model
    from ldvtool.core.pipeline import beam_values_at, solve_samples
    from ldvtool.core.reference import TimeOffset, align_reference, at_origin
    from ldvtool.core.refine_frame import fitted_frame, tracker_start
    from ldvtool.core.samples import TwistSeries
    from ldvtool.core.timing import default_max_gap_s

    gap = default_max_gap_s(rig.n_beams, mode, rate_hz)
    model = error_model(rig) if use_prior else None
    estimate = solve_samples(samples, rig, gap)
    start = None
    if isinstance(reference, TwistSeries):
        # the cross-correlation gives the offset to a frame or so; the fit refines it together
        # with the lines, so that a timing error is not absorbed into them
        ref = at_origin(reference, rig.origin_mm)
        shifted, off = align_reference(rig.matrix(), estimate, ref, max_offset_s)
    else:
        if reference.T_R_W is not None:  # a known frame: the offset only, then as above
            shifted, off = align_reference(rig.matrix(), estimate, reference, max_offset_s)
        else:
            shifted, off, start = tracker_start(estimate, reference, max_offset_s, gap)
    inside = (shifted.t_s > samples.t_s[0]) & (shifted.t_s < samples.t_s[-1]) & shifted.ok
    t_ref = shifted.t_s[inside]
    cols = rig.rows_of(samples.beam)
    args = (t_ref, samples.t_s, cols, samples.velocity_mm_s, samples.valid, rig.n_beams)
    if window_s > 0:
        values, available = smoothed_beam_values(*args, window_s, polyorder, gap)
    else:
        values, available = beam_values_at(*args, gap)
    full = available.all(axis=1)
    if not full.any() and window_s > 0:
        period = float(np.median(np.diff(np.unique(samples.t_s)))) * (
            rig.n_beams if mode == "time-division" else 1
        )
        overlap = min(samples.t_s[-1], t_ref[-1]) - max(samples.t_s[0], t_ref[0])
        raise UncoveredWindowError(window_s, polyorder, period, float(overlap))
    res = refine_beams(
        rig,
        t_ref[full],
        values[full],
        shifted.twist[inside][full],
        holdout_block_s,
        reference=(shifted.t_s[shifted.ok], shifted.twist[shifted.ok]),
        prior=None if model is None else model.line_covariance,
        frame_start=start,
    )
    # the shifted reference is read at t + tau: the offset to add is the first one less tau
    offset = TimeOffset(
        off.offset_s - res.time_offset_s,
        res.time_offset_sigma_s,
        off.correlation,
        off.segments,
        off.frame if start is None else fitted_frame(res, off),
    )
    return ReferenceRefinement(
        res, offset, window_s, polyorder, [] if model is None else model.warnings
    )
