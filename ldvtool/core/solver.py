"""Least-squares twist solve (paper Eq. 6) and its predicted covariance.

All functions take the measurement matrix A (N, 6) built at the computation origin c and beam
velocities in mm/s; twists are ``(wx, wy, wz [rad/s], vx, vy, vz [mm/s])`` at c.

Many rows at once, each with its own set of beams (the pipeline's step 3,
:mod:`ldvtool.core.pipeline`): :class:`SubsetSolver` keeps the pseudo-inverse of each beam
subset met, :func:`solve_rows` applies them row by row (a compiled loop, so a row's result
does not depend on the other rows), :func:`apply_pinv` is that product for one matrix.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from ldvtool._arrays import BoolArray, FloatArray, IntArray

#: Rank threshold for a beam subset, relative to the largest singular value.
RANK_RTOL = 1e-10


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


@dataclass
class SubsetSolver:
    """Pseudo-inverses of A restricted to beam subsets, cached by availability mask.

    Attributes
    ----------
    A:
        (N, 6) the measurement matrix at the computation origin.
    """

    A: FloatArray
    _cache: dict[int, FloatArray | None] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.A = np.asarray(self.A, dtype=np.float64)
        self.n_beams = self.A.shape[0]
        if self.n_beams > 62:
            raise ValueError(f"at most 62 beams are supported, got {self.n_beams}")
        self._weights = np.left_shift(np.int64(1), np.arange(self.n_beams, dtype=np.int64))

    @property
    def full_code(self) -> int:
        """The mask of the set of all beams."""
        return (1 << self.n_beams) - 1

    def matrix_for(self, code: int) -> FloatArray | None:
        """(6, N) ``P_S`` for the subset whose bit i is beam i, zero columns elsewhere; None if
        the subset has rank < 6."""
        if code in self._cache:
            return self._cache[code]
        cols = np.flatnonzero((code >> np.arange(self.n_beams)) & 1)
        P: FloatArray | None = None
        if len(cols) >= 6:
            sub = self.A[cols]
            s = np.linalg.svd(sub, compute_uv=False)
            if s[-1] > s[0] * RANK_RTOL:
                P = np.zeros((6, self.n_beams))
                P[:, cols] = pseudo_inverse(sub)
        self._cache[code] = P
        return P

    def codes(self, available: BoolArray) -> IntArray:
        """(K,) the availability mask of each row as an integer (bit i = beam i)."""
        return np.asarray(available.astype(np.int64) @ self._weights, dtype=np.int64)

    def stack(self, codes: IntArray) -> tuple[IntArray, FloatArray]:
        """For rows with the masks ``codes``: the slot of each row in a (S, 6, N) stack of the
        distinct ``P_S`` (-1 where the subset has rank < 6), and the stack."""
        uniq, inverse = np.unique(codes, return_inverse=True)
        mats = [self.matrix_for(int(c)) for c in uniq]
        slot_of = np.full(len(uniq), -1, dtype=np.int64)
        have = [P for P in mats if P is not None]
        slot_of[[k for k, P in enumerate(mats) if P is not None]] = np.arange(len(have))
        stack = np.stack(have) if have else np.zeros((1, 6, self.n_beams))
        return np.ascontiguousarray(slot_of[inverse.reshape(-1)]), stack


def _f64(x: ArrayLike) -> FloatArray:
    return np.ascontiguousarray(x, dtype=np.float64)


def apply_pinv(values: FloatArray, P: FloatArray) -> FloatArray:
    """``values @ P.T`` for (K, N) values and a (6, N) matrix, row by row.

    Each component is the sum over the beams in order (compiled loop), so the result of a row
    does not depend on the other rows or on how rows are grouped into calls (needed for
    chunk-independent output and for the streaming solver to match the batch one).
    """
    from ldvtool.core import _pipeline_kernels as kernels

    vals = _f64(values)
    K, N = vals.shape
    out_t = np.empty((6, K))
    kernels.apply_rows(
        vals,
        np.arange(K, dtype=np.int64),
        np.zeros(K, dtype=np.int64),
        _f64(P).reshape(1, 6, N),
        N,
        out_t,
        np.empty(K, dtype=bool),
    )
    return out_t.T


def solve_rows(
    values: FloatArray, available: BoolArray, solver: SubsetSolver
) -> tuple[FloatArray, BoolArray, IntArray]:
    """Eq. 6 for every row with the beams available in it (the pipeline's step 3).

    Parameters
    ----------
    values:
        (K, N) beam velocities, mm/s (0 where missing).
    available:
        (K, N) which beams are known.
    solver:
        The rig's :class:`SubsetSolver`.

    Returns
    -------
    twist:
        (K, 6) rad/s, mm/s, ``values @ P_S.T`` as in :func:`apply_pinv`; NaN where not ``ok``.
    ok:
        (K,) False where the available beams do not determine the twist.
    n_used:
        (K,) number of beams used.
    """
    from ldvtool.core import _pipeline_kernels as kernels

    K, N = values.shape
    available = np.asarray(available, dtype=bool)
    n_used = np.asarray(available.sum(axis=1), dtype=np.int64)
    out_t = np.empty((6, K))
    ok = np.zeros(K, dtype=bool)
    if K == 0:
        return out_t.T, ok, n_used
    if available.all():
        P = solver.matrix_for(solver.full_code)
        slot = np.zeros(K, dtype=np.int64) if P is not None else np.full(K, -1, dtype=np.int64)
        stack = P.reshape(1, 6, N) if P is not None else np.zeros((1, 6, N))
        vals = _f64(values)
    else:
        slot, stack = solver.stack(solver.codes(available))
        vals = np.where(available, values, 0.0)
    kernels.apply_rows(vals, np.arange(K, dtype=np.int64), slot, stack, N, out_t, ok)
    return out_t.T, ok, n_used
