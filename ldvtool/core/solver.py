"""Least-squares twist solve (paper Eq. 6) and its predicted covariance.

All functions take the measurement matrix A (N, 6) built at the computation origin c and beam
velocities in mm/s; twists are ``(wx, wy, wz [rad/s], vx, vy, vz [mm/s])`` at c.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def _as_matrix(A: ArrayLike) -> FloatArray:
    arr = np.asarray(A, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 6:
        raise ValueError(f"A must have shape (N, 6), got {arr.shape}")
    if arr.shape[0] < 6:
        raise ValueError(f"A needs at least 6 rows for a 6-DOF solve, got {arr.shape[0]}")
    return arr


def pseudo_inverse(A: ArrayLike) -> FloatArray:
    """``A^+ = (A^T A)^-1 A^T`` (6, N), computed by SVD for numerical stability.

    Raises ``numpy.linalg.LinAlgError`` when A does not have rank 6.
    """
    A_ = _as_matrix(A)
    U, s, Vt = np.linalg.svd(A_, full_matrices=False)
    if s[-1] <= s[0] * 1e-12:
        raise np.linalg.LinAlgError(f"A has rank < 6 (singular values {s})")
    return np.asarray((Vt.T / s) @ U.T, dtype=np.float64)


def solve(A: ArrayLike, b_mm_s: ArrayLike) -> FloatArray:
    """Twist from beam velocities by least squares, ``X = A^+ b`` (Eq. 6).

    Parameters
    ----------
    A:
        (N, 6) measurement matrix, N >= 6, rank 6.
    b_mm_s:
        (N,) beam velocities, or (M, N) for M instants at once, mm/s.

    Returns
    -------
    (6,) or (M, 6) twist(s): rad/s then mm/s, at the origin A was built for.
    """
    pinv = pseudo_inverse(A)
    b = np.asarray(b_mm_s, dtype=np.float64)
    if b.shape[-1] != pinv.shape[1]:
        raise ValueError(f"b has {b.shape[-1]} beams, A has {pinv.shape[1]}")
    return np.asarray(b @ pinv.T, dtype=np.float64)


def solve_weighted(A: ArrayLike, b_mm_s: ArrayLike, variances_mm2_s2: ArrayLike) -> FloatArray:
    """Weighted least squares ``X = (A^T W A)^-1 A^T W b`` with ``W = diag(1 / var_i)``.

    Parameters
    ----------
    A:
        (N, 6) measurement matrix.
    b_mm_s:
        (N,) or (M, N) beam velocities, mm/s.
    variances_mm2_s2:
        (N,) noise variance of each beam, (mm/s)^2, all > 0.
    """
    A_ = _as_matrix(A)
    var = np.asarray(variances_mm2_s2, dtype=np.float64)
    if var.shape != (A_.shape[0],):
        raise ValueError(f"variances must have shape ({A_.shape[0]},), got {var.shape}")
    if not np.all(np.isfinite(var)) or np.any(var <= 0):
        raise ValueError("variances must be finite and positive")
    w = 1.0 / np.sqrt(var)
    return solve(A_ * w[:, None], np.asarray(b_mm_s, dtype=np.float64) * w)


def covariance(A: ArrayLike, sigma_mm_s: float | ArrayLike = 1.0) -> FloatArray:
    """Predicted covariance of the least-squares twist, ``(A^T W A)^-1`` (6, 6).

    Parameters
    ----------
    A:
        (N, 6) measurement matrix.
    sigma_mm_s:
        1-sigma noise of each beam, mm/s: a scalar (the same for all) or (N,).

    Returns
    -------
    (6, 6) covariance in (rad/s, mm/s) units. For equal noise this is ``sigma^2 (A^T A)^-1``.
    """
    A_ = _as_matrix(A)
    sig = np.broadcast_to(np.asarray(sigma_mm_s, dtype=np.float64), (A_.shape[0],))
    if not np.all(np.isfinite(sig)) or np.any(sig <= 0):
        raise ValueError("sigma must be finite and positive")
    Aw = A_ / sig[:, None]
    _, s, Vt = np.linalg.svd(Aw, full_matrices=False)
    if s[-1] <= s[0] * 1e-12:
        raise np.linalg.LinAlgError("A has rank < 6: the covariance is unbounded")
    return np.asarray((Vt.T / s**2) @ Vt, dtype=np.float64)


def predicted_sigma(A: ArrayLike, sigma_mm_s: float | ArrayLike = 1.0) -> FloatArray:
    """Predicted 1-sigma error of each DOF (6,): rad/s for w, mm/s for v."""
    return np.sqrt(np.diag(covariance(A, sigma_mm_s)))


def condition_number(A: ArrayLike) -> float:
    """kappa(A) = ||A||_2 ||A^+||_2, the ratio of the extreme singular values (Eq. 12).

    It depends on the length unit; the paper's figures are for mm with rad/s. ``inf`` when A
    has rank < 6.
    """
    s = np.linalg.svd(np.asarray(A, dtype=np.float64), compute_uv=False)
    if s.size < 6 or s[-1] <= s[0] * 1e-15:
        return float("inf")
    return float(s[0] / s[-1])
