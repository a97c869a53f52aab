"""Speckle-robust least squares for over-determined rigs: elimination, then Huber IRLS.

With N > 6 beams each instant's solve has N - 6 redundant beams, so a beam hit by a speckle
spike, or biased, can be found and left out. First backward elimination: while the largest
studentised residual ``|e_i| / (sigma_i sqrt(1 - h_i))`` (``h_i`` the beam's leverage) exceeds
``reject`` and more than six beams remain, that beam is dropped and the row solved again (a
single spike is removed exactly). Then Huber M-estimation on the beams left, for milder
outliers: for residuals ``e_i = b_i - a_i^T X`` scaled by the beam noise ``sigma_i``, the
weight is ``w_i = min(1, k / |e_i / sigma_i|)`` (``k = 1.345`` gives 95 % efficiency on
Gaussian noise), and iteratively reweighted least squares re-solves ``(A^T W A) X = A^T W b``
until the row's twist stops changing. With N = 6 there is no redundancy and the result is the
ordinary solution.

A residual beyond ``reject`` sigmas after convergence marks that beam's value as an outlier
(weight 0) for the count reported to the user. :func:`solve_rows_robust` is the pipeline's
step 3 with this solve for the rows of more than six beams (the ``interp`` estimator's robust
option, :class:`ldvtool.core.pipeline.InterpolationPipeline`); each row's result depends on
that row only.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ldvtool._arrays import BoolArray, FloatArray
from ldvtool.core.solver import SubsetSolver, solve_rows

HUBER_K = 1.345


def huber_solve_rows(
    values_mm_s: ArrayLike,
    available: ArrayLike,
    A: ArrayLike,
    sigma_mm_s: ArrayLike = 1.0,
    k: float = HUBER_K,
    reject: float = 5.0,
    max_iter: int = 20,
    tol: float = 1e-9,
) -> tuple[FloatArray, BoolArray, NDArray[np.int64]]:
    """Huber IRLS twist for many instants at once.

    Parameters
    ----------
    values_mm_s:
        (K, N) beam velocities at each instant, mm/s (anything where not available).
    available:
        (K, N) which beams are known at each instant.
    A:
        (N, 6) measurement matrix.
    sigma_mm_s:
        Beam noise 1-sigma, scalar or (N,), mm/s.
    k:
        Huber threshold in sigmas.
    reject:
        Residuals beyond this many sigmas count as outliers.
    max_iter, tol:
        IRLS stops after ``max_iter`` iterations or when no twist component changes by more
        than ``tol`` (relative to its size plus one).

    Returns
    -------
    twist:
        (K, 6) rad/s, mm/s; NaN where the available beams have rank < 6.
    ok:
        (K,) rows that could be solved.
    n_outliers:
        (K,) beams whose final residual exceeds ``reject`` sigmas.
    """
    B = np.asarray(values_mm_s, dtype=np.float64)
    avail = np.asarray(available, dtype=bool)
    A_ = np.asarray(A, dtype=np.float64)
    K, N = B.shape
    sig = np.broadcast_to(np.asarray(sigma_mm_s, dtype=np.float64), (N,))
    if A_.shape != (N, 6):
        raise ValueError(f"A must have shape ({N}, 6), got {A_.shape}")
    if not (k > 0 and reject > 0):
        raise ValueError("k and reject must be positive")
    Bz = np.where(avail, B, 0.0)
    w = avail / sig**2  # (K, N) weights: inverse variance, 0 where missing or rejected
    X, Minv, ok = _subset_wls(A_, w, Bz)
    # 1. backward elimination: drop the beam with the largest studentised residual while it
    #    exceeds `reject` and at least six beams remain (a single spike is removed exactly)
    removed = np.zeros(K, dtype=np.int64)
    rows = np.flatnonzero(ok)
    for _ in range(max(N - 6, 0)):
        if rows.size == 0:
            break
        wr = w[rows]
        h = wr * np.einsum("ni,kij,nj->kn", A_, Minv[rows], A_)  # leverage of each beam
        e = (Bz[rows] - _predict(X[rows], A_)) / sig
        t = np.where(wr > 0, np.abs(e) / np.sqrt(np.maximum(1.0 - h, 1e-12)), 0.0)
        worst = np.argmax(t, axis=1)
        n_active = np.count_nonzero(wr > 0, axis=1)
        drop = (t[np.arange(rows.size), worst] > reject) & (n_active > 6)
        if not np.any(drop):
            break
        rows, cols = rows[drop], worst[drop]
        kept = w[rows, cols].copy()
        w[rows, cols] = 0.0
        X_r, Minv_r, good_r = _subset_wls(A_, w[rows], Bz[rows])
        # a drop that would leave the twist undetermined is undone, and that row stops
        w[rows[~good_r], cols[~good_r]] = kept[~good_r]
        rows = rows[good_r]
        X[rows], Minv[rows] = X_r[good_r], Minv_r[good_r]
        removed[rows] += 1
    # 2. Huber IRLS on what remains, for milder outliers; each row stops when it converged,
    #    so that its result does not depend on the other rows solved with it
    rows = np.flatnonzero(ok)
    for _ in range(max_iter):
        if rows.size == 0:
            break
        wr = w[rows]
        r = np.where(wr > 0, (Bz[rows] - _predict(X[rows], A_)) / sig, 0.0)
        hw = np.minimum(1.0, k / np.maximum(np.abs(r), 1e-300))
        X_new, _, good = _subset_wls(A_, wr * hw, Bz[rows])
        X_new = np.where(good[:, None], X_new, X[rows])
        change = np.abs(X_new - X[rows]) / (np.abs(X[rows]) + 1.0)
        X[rows] = X_new
        rows = rows[np.any(np.where(np.isfinite(change), change, 0.0) > tol, axis=1)]
    X = np.where(ok[:, None], X, np.nan)
    r = np.abs((Bz - _predict(np.where(ok[:, None], X, 0.0), A_)) / sig)
    n_out = removed + np.sum((w > 0) & (r > reject), axis=1).astype(np.int64)
    n_out[~ok] = 0
    return X, ok, n_out


def _predict(X: FloatArray, A: FloatArray) -> FloatArray:
    """(K, N) beam velocities of (K, 6) twists; a loop of numpy's own (einsum, no BLAS), so a
    row's numbers do not depend on how many rows are computed with it."""
    return np.einsum("ki,ni->kn", X, A)


def _subset_wls(
    A: FloatArray, weights: FloatArray, Bz: FloatArray
) -> tuple[FloatArray, FloatArray, BoolArray]:
    """Weighted solves of many rows: twist (K, 6), inverse normal matrix (K, 6, 6), solvable."""
    K = weights.shape[0]
    M = np.einsum("kn,ni,nj->kij", weights, A, A)
    rhs = np.einsum("kn,ni,kn->ki", weights, A, Bz)
    ev = np.linalg.eigvalsh(M) if K else np.zeros((0, 6))
    good = ev[:, 0] > np.abs(ev[:, -1]) * 1e-20
    Minv = np.zeros((K, 6, 6))
    if np.any(good):
        Minv[good] = np.linalg.inv(M[good])
    return np.einsum("kij,kj->ki", Minv, rhs), Minv, good


def solve_rows_robust(
    values: FloatArray, available: BoolArray, solver: SubsetSolver, sigma_mm_s: ArrayLike
) -> tuple[FloatArray, BoolArray, NDArray[np.int64]]:
    """:func:`~ldvtool.core.solver.solve_rows`, with the rows of more than six available beams
    solved by :func:`huber_solve_rows` (default threshold and rejection) instead.

    Rows of six beams or fewer have no redundancy: their results are those of ``solve_rows``,
    bit for bit.

    Parameters
    ----------
    values, available, solver:
        As for :func:`~ldvtool.core.solver.solve_rows`: (K, N) beam velocities (mm/s), (K, N)
        which beams are known, the rig's :class:`~ldvtool.core.solver.SubsetSolver`.
    sigma_mm_s:
        Beam noise 1-sigma, scalar or (N,) in the rig's beam order, mm/s.

    Returns
    -------
    twist:
        (K, 6) rad/s, mm/s; NaN where not ``ok``.
    ok:
        (K,) False where the available beams do not determine the twist.
    n_used:
        (K,) beams used: those available, less those found to be outliers.
    """
    twist, ok, n_used = solve_rows(values, available, solver)
    many = np.flatnonzero(n_used > 6)
    if many.size:
        X, ok_r, n_out = huber_solve_rows(values[many], available[many], solver.A, sigma_mm_s)
        twist[many] = X
        ok[many] = ok_r
        n_used[many] -= n_out
    return twist, ok, n_used
