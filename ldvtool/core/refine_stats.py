"""The fit behind ``ldvtool refine``: whitened Levenberg-Marquardt with a Gaussian prior, and
honest uncertainties for residuals correlated in time.

Problem. Parameters ``p`` (P,) (the beams' line parameters, a clock offset, a frame) and a
function giving the residuals ``r(p)`` (K, N) of K reference times in beam space, whitened by a
matrix ``U`` (N, N) across the beams. The fit minimises

    F(p) = |U r(p)|^2 / k + p^T P0 p

with ``P0`` (P, P) the prior's precision (the chessboard calibration's inverse covariance for the
line parameters, zero for parameters without a prior; prior mean 0: the calibration itself) and
``k`` the data's variance inflation (below). Without a prior (``P0`` absent) it is the plain
least-squares fit of :func:`ldvtool.core.refine.refine_beams`.

Weights. ``U`` whitens the residuals by their covariance across the beams, estimated from the
data alone: the first fit (without the prior) weighs the beams alike, each further fit (up to
:data:`MAX_PASSES`) whitens by the covariance of the residuals at the previous optimum, until
the weighted residuals' covariance has eigenvalues within :data:`WHITE_ENOUGH` of each other.
With a prior the MAP fit follows with that weighting: the residuals at the MAP optimum would hold
whatever part of the lines' error the prior keeps from being fitted, and whitening by them would
weigh the data the less, the more the prior is wrong.

Correlation in time. Smoothed streams have residuals correlated over about the window: K rows
are worth far fewer independent ones, and ``J^T J`` (``J`` the whitened Jacobian) overstates the
data's information by about the long-run variance factor ``k``. The data weigh ``1 / k``
against the prior, with ``k`` the mean over the parameters of ``S_pp / (J^T J)_pp``, ``S`` the
long-run covariance of the scores (below): 1 for white residuals, the span of the correlation in
rows for smoothed ones, estimated at the fit on the data alone.

Uncertainty. The covariance of the estimate is the sandwich ``H^-1 (S / k^2 + P0) H^-1`` with
``H = J^T J / k + P0``: the estimate's error is ``-H^-1 (J^T e / k + P0 p_true)``, whose scores
``J^T e`` have the long-run covariance ``S`` (Newey-West: Bartlett weights over three times the
lag at which the residuals' autocorrelation falls below 0.05) and whose prior term has
covariance ``P0`` (a calibration's error is drawn from its covariance). Without a prior it is
``(J^T J)^-1 S (J^T J)^-1``, not ``s^2 (J^T J)^-1``, which would treat every row as independent.
The scores are those of the residuals that each block of that many rows has against the fit
linearised without it (a block jackknife), not of the fit's own residuals: with noise correlated
over the window, a recording of a few seconds holds only a few dozen independent windows for
the 4N + 1 parameters, the fit absorbs a sizeable part of their noise, and its own residuals made
the sigmas optimistic by 1.3 to 3 times in repeated simulations
(``benchmarks/bench_refine_sigma.py``).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ldvtool._arrays import FloatArray

#: Fits at most, each whitening the residuals by their covariance at the one before.
MAX_PASSES = 4
#: The weighting is final when the weighted residuals' covariance has eigenvalues within this
#: ratio of each other.
WHITE_ENOUGH = 1.2
#: A residual this large (whitened) marks a row whose reference is not defined at ``p``.
UNDEFINED = 1e3


class FitError(ValueError):
    """The fit did not converge, or the data and the prior do not determine every parameter."""


@dataclass
class PriorFit:
    """Outcome of :func:`fit_with_prior`.

    Attributes
    ----------
    x:
        (P,) the estimate (MAP with a prior, least squares without), in the parameters' units.
    cov:
        (P, P) its covariance (the posterior's with a prior), same units.
    information:
        (P, P) the data's information ``J^T J / k`` (its inverse's diagonal: what the motion
        alone would give), in the parameters' units.
    inflation:
        ``k``, the data's variance inflation from the residuals' correlation in time (1 without
        a prior: not needed).
    fun:
        (K * N,) whitened data residuals at the estimate.
    nfev:
        Function evaluations of the optimiser.
    """

    x: FloatArray
    cov: FloatArray
    information: FloatArray
    inflation: float
    fun: FloatArray
    nfev: int


def _segments(t: FloatArray) -> list[slice]:
    """Runs of ``t`` without a gap longer than 1.5 times the median step."""
    if len(t) < 2:
        return [slice(0, len(t))]
    d = np.diff(t)
    cut = np.flatnonzero(d > 1.5 * np.median(d)) + 1
    bounds = [0, *cut.tolist(), len(t)]
    return [slice(a, b) for a, b in itertools.pairwise(bounds) if b > a]


def correlation_lags(r: FloatArray, t: FloatArray) -> int:
    """Rows over which the residuals ``r`` (K, D) at times ``t`` (K,) stay correlated.

    The first lag at which their autocorrelation (all columns together, within runs of
    :func:`_segments`) drops below 0.05; at most a quarter of the longest run.
    """
    segs = _segments(t)
    longest = max(s.stop - s.start for s in segs)
    max_lag = max(longest // 4, 1)
    num = np.zeros(max_lag + 1)
    for s in segs:
        x = r[s]
        m = len(x)
        size = 1 << math.ceil(math.log2(2 * m))
        f = np.fft.rfft(x, size, axis=0)
        ac = np.fft.irfft(np.abs(f) ** 2, size, axis=0)[: min(m, max_lag + 1)].sum(axis=1)
        num[: len(ac)] += ac
    if num[0] <= 0:
        return 0
    below = np.flatnonzero(num / num[0] < 0.05)
    return int(below[0]) if len(below) else max_lag


def _left_out_residuals(
    J: FloatArray,
    fun: FloatArray,
    t: FloatArray,
    ncol: int,
    block: int,
    prior: FloatArray | None = None,
) -> FloatArray:
    """(K, ncol) residuals of every block of ``block`` consecutive rows against the fit without it.

    At the optimum the fit has absorbed part of every row's noise, the more where a row
    weighs more in it (its leverage). With noise correlated over the window, the residuals of
    one window are absorbed together, and with a few dozen windows for 4N + 1 parameters
    their scores understate the noise (by 1.3 to 3 times in sigma on 4-8 s recordings). The fit
    linearised without block ``b`` predicts its rows with residuals
    ``r_b + J_b (J^T J - J_b^T J_b)^-1 J_b^T r_b`` (Woodbury: ``(I - H_bb)^-1 r_b``), the
    block jackknife's (CR3 of the cluster-robust covariance, with the blocks as clusters).
    ``prior`` (P, P), when given, is added to ``J^T J`` (the prior's precision in the data's
    weighting), which stays in the fit without any block.
    """
    P = J.shape[1]
    J3 = J.reshape(-1, ncol, P)
    rr = fun.reshape(-1, ncol)
    out = rr.copy()
    JtJ = J.T @ J if prior is None else J.T @ J + prior
    for s in _segments(t):
        for a in range(s.start, s.stop, block):
            b = min(a + block, s.stop)
            Jb = J3[a:b].reshape(-1, P)
            rb = rr[a:b].ravel()
            rest = JtJ - Jb.T @ Jb
            step = np.linalg.lstsq(rest, Jb.T @ rb, rcond=1e-12)[0]
            out[a:b] = (rb + Jb @ step).reshape(-1, ncol)
    return out


def long_run_scores(
    J: FloatArray,
    fun: FloatArray,
    t: FloatArray,
    ncol: int = 6,
    prior: FloatArray | None = None,
) -> FloatArray:
    """(P, P) long-run covariance of the scores ``J_k^T r_k`` of the K residual rows.

    ``J`` (6K, P) and ``fun`` (6K,) are the weighted Jacobian and residuals, six per row; the
    rows are correlated over a span of :func:`correlation_lags` (both streams are smoothed),
    so the sum of the scores' products is taken over lags up to three times that span with
    Bartlett weights (Newey-West), within each run of consecutive rows. The residuals are those
    of every block of that many rows left out of the fit (:func:`_left_out_residuals`), not the
    fit's own, which it has partly absorbed (``prior``: see :func:`_left_out_residuals`).
    """
    P = J.shape[1]
    span = correlation_lags(fun.reshape(-1, ncol), t)
    L = 3 * span
    rr = _left_out_residuals(J, fun, t, ncol, max(L, 1), prior)
    g = np.einsum("kdp,kd->kp", J.reshape(-1, ncol, P), rr)
    S = np.zeros((P, P))
    for s in _segments(t):
        gs = g[s]
        S += gs.T @ gs
        for lag in range(1, min(L, len(gs) - 1) + 1):
            c = gs[:-lag].T @ gs[lag:]
            S += (1.0 - lag / (L + 1)) * (c + c.T)
    return S


def _inflation(
    J: FloatArray, fun: FloatArray, t: FloatArray, ncol: int, prior: FloatArray
) -> float:
    """The data's variance inflation ``k``: the mean over the parameters the data inform of
    ``S_pp / (J^T J)_pp`` (at least 1)."""
    S = long_run_scores(J, fun, t, ncol, prior)
    d = np.einsum("ij,ij->j", J, J)
    seen = d > 1e-12 * max(float(d.max()), 1e-300)
    if not seen.any():
        return 1.0
    return max(1.0, float(np.mean(np.diag(S)[seen] / d[seen])))


def _whitener(r: FloatArray) -> FloatArray | None:
    """``L^-1`` (N, N), with ``L L^T`` the covariance across the beams of the rows of ``r``
    (K, N) that are defined; None when it is singular."""
    rw = r[np.all(np.abs(r) < UNDEFINED, axis=1)]
    cov = rw.T @ rw / max(len(rw), 1)
    ev = np.linalg.eigvalsh(cov)
    if not (np.all(np.isfinite(ev)) and ev[0] > 1e-12 * ev[-1]):
        return None
    return np.asarray(np.linalg.inv(np.linalg.cholesky(cov)), dtype=np.float64)


def fit_with_prior(
    residual: Callable[[FloatArray, FloatArray], FloatArray],
    scale: ArrayLike,
    t_s: ArrayLike,
    n_beams: int,
    prior_precision: ArrayLike | None = None,
    max_evaluations: int = 2000,
    jacobian: Callable[[FloatArray, FloatArray], FloatArray] | None = None,
) -> PriorFit:
    """Minimise ``|U r(p)|^2 / k + p^T P0 p`` from ``p = 0`` (module docstring).

    Parameters
    ----------
    residual:
        ``residual(p, U)`` -> (K * N,) the residuals ``U r_k(p)`` of the K rows, row after row
        (:data:`UNDEFINED` where a row's reference is not defined at ``p``).
    scale:
        (P,) the parameters' typical sizes (the optimiser's ``x_scale``; the covariance is
        computed in these units, so that radians, millimetres and seconds compare).
    t_s:
        (K,) the rows' times, s (for the residuals' correlation in time).
    n_beams:
        N.
    prior_precision:
        (P, P) the prior's precision ``P0`` (inverse covariance, zero rows and columns for
        parameters without a prior); None: no prior (plain least squares).
    max_evaluations:
        Limit on the optimiser's function evaluations per pass.
    jacobian:
        ``jacobian(p, U)`` -> (K * N, P) the derivatives of ``residual`` (zero rows where it is
        :data:`UNDEFINED`); None: by finite differences.

    Raises
    ------
    FitError
        No convergence, or the data and the prior leave some parameter undetermined.
    """
    from scipy.optimize import least_squares

    sc = np.asarray(scale, dtype=np.float64).reshape(-1)
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    n, P = n_beams, len(sc)
    m = len(t) * n
    Ps: FloatArray | None = None
    rows = np.zeros((0, P))
    if prior_precision is not None:
        Ps = np.asarray(prior_precision, dtype=np.float64) * np.outer(sc, sc)
        Ps = 0.5 * (Ps + Ps.T)
        ev, V = np.linalg.eigh(Ps)
        keep = ev > 1e-12 * max(float(ev.max()), 1e-300)
        rows = np.sqrt(ev[keep])[:, None] * V[:, keep].T  # rows^T rows = Ps

    def objective(p: FloatArray, u: FloatArray, kk: float) -> FloatArray:
        r = residual(p, u) / math.sqrt(kk)
        return np.concatenate([r, rows @ (p / sc)]) if len(rows) else r

    def objective_jac(p: FloatArray, u: FloatArray, kk: float) -> FloatArray:
        assert jacobian is not None
        J = jacobian(p, u) / math.sqrt(kk)
        return np.vstack([J, rows / sc]) if len(rows) else J

    def solve(x0: FloatArray, u: FloatArray, kk: float, with_prior: bool) -> Any:
        jac: Any = "2-point"
        if jacobian is not None:
            jac = objective_jac if with_prior else jacobian
        res = least_squares(
            objective if with_prior else residual,
            x0,
            jac=jac,
            x_scale=sc,
            method="lm",
            max_nfev=max_evaluations,
            args=(u, kk) if with_prior else (u,),
        )
        if not res.success or res.status <= 0:
            raise FitError(f"the refinement did not converge ({res.message})")
        return res

    # the weighting from the data alone: with a prior, the residuals at its optimum would hold
    # whatever part of the lines' error the prior keeps from being fitted, and whitening by them
    # would weigh the data less the more the prior is wrong
    white = np.eye(n)  # the beams alike, to start with
    x0 = np.zeros(P)
    nfev = 0
    for _ in range(MAX_PASSES):
        res = solve(x0, white, 1.0, False)
        nfev += int(res.nfev)
        x0 = res.x
        # the residuals' covariance across the beams at this optimum: the noise of both
        # streams together (the beams' own, and the reference's seen through every beam)
        rw = res.fun.reshape(-1, n)
        rw = rw[np.all(np.abs(rw) < UNDEFINED, axis=1)]
        cov_w = rw.T @ rw / max(len(rw), 1)
        ev = np.linalg.eigvalsh(cov_w)
        if not (np.all(np.isfinite(ev)) and ev[0] > 1e-12 * ev[-1]):
            break
        if ev[-1] / ev[0] < WHITE_ENOUGH:
            break  # already whitened
        # whiten by it from now on: L^-1 U, with L L^T the covariance of the residuals U r
        L = np.linalg.cholesky(cov_w)
        white = np.asarray(np.linalg.solve(L, white), dtype=np.float64)
    k = 1.0
    if Ps is not None:
        # the data's inflation from the residuals of the data alone (regularised by the prior
        # where the data leave a parameter free), then the MAP fit from the calibration
        k = _inflation(res.jac * sc, res.fun, t, n, Ps)
        res = solve(np.zeros(P), white, k, True)
        nfev += int(res.nfev)
    # in the parameters' own scales, so that radians, millimetres and seconds compare
    J = res.jac[:m] * math.sqrt(k) * sc
    fun = res.fun[:m] * math.sqrt(k)
    data = J.T @ J / k
    H = data if Ps is None else data + Ps
    ev = np.linalg.eigvalsh(H)
    if ev[0] <= ev[-1] * 1e-12:
        raise FitError("undetermined")
    bread = np.linalg.inv(H)
    meat = long_run_scores(J, fun, t, n, None if Ps is None else k * Ps) / k**2
    if Ps is not None:
        meat = meat + Ps
    cov = bread @ meat @ bread * np.outer(sc, sc)
    return PriorFit(res.x, cov, data / np.outer(sc, sc), k, fun, nfev)
