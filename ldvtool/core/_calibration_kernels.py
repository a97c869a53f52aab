"""Compiled loops of the calibration error model (numba), imported only when first needed.

Each takes the twists transposed, ``XT`` (6, K): the estimators' twist blocks are column-major,
so that their transpose is contiguous without a copy, and each DOF's values are read in order.

- :func:`quadratic_forms` and :func:`sigma_columns`: each row's ``X_k^T W_a X_k``
  (:func:`ldvtool.core.calibration_error.calibration_variance`), and the 1-sigma columns of a
  twist table from them;
- :func:`row_moments`: one pass over a replayed block for
  :class:`ldvtool.core.calibration_error.ReplayTracker`;
- :func:`window_steps`: the trapezoid steps summed over windows, for the pose drift.
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np

_njit = numba.njit(cache=True, nogil=True, fastmath=False)
_inline = numba.njit(cache=True, nogil=True, fastmath=False, inline="always")


@_inline
def _weights(W: Any) -> Any:
    """(A, 21) the forms' weights on the products ``X_e X_f``, e <= f (off-diagonal ones twice)."""
    A = W.shape[0]
    C = np.empty((A, 21))
    for a in range(A):
        m = 0
        for e in range(6):
            for f in range(e, 6):
                C[a, m] = W[a, e, f] if e == f else W[a, e, f] + W[a, f, e]
                m += 1
    return C


@_inline
def _products(XT: Any, k: int, prod: Any) -> None:
    """Row k's 21 distinct products ``X_e X_f``, e <= f, into ``prod``."""
    m = 0
    for e in range(6):
        for f in range(e, 6):
            prod[m] = XT[e, k] * XT[f, k]
            m += 1


@_inline
def _form(C: Any, a: int, prod: Any) -> float:
    s = 0.0
    for m in range(21):
        s += C[a, m] * prod[m]
    return s


@_njit
def quadratic_forms(XT: Any, W: Any) -> Any:
    """(A, K) ``X_k^T W_a X_k`` for (6, K) transposed rows and (A, 6, 6) symmetric forms:
    the row's 21 distinct products once, then each form's weighted sum of them."""
    K = XT.shape[1]
    A = W.shape[0]
    C = _weights(W)
    out = np.empty((A, K))
    prod = np.empty(21)
    for k in range(K):
        _products(XT, k, prod)
        for a in range(A):
            out[a, k] = _form(C, a, prod)
    return out


@_njit
def sigma_columns(XT: Any, W: Any, ok: Any, noise: Any) -> Any:
    """(6, K) ``sqrt(X_k^T W_a X_k)`` and (6, K) ``sqrt(noise_ka^2 + X_k^T W_a X_k)`` for the
    rows ``ok`` (NaN elsewhere), ``noise`` (K, 6) the noise's 1-sigma: the calibration's and
    the total's 1-sigma columns of a twist table, in one pass, as float32 (a 1-sigma needs
    no more digits)."""
    K = XT.shape[1]
    C = _weights(W)
    cal = np.empty((6, K), dtype=np.float32)
    total = np.empty((6, K), dtype=np.float32)
    prod = np.empty(21)
    for k in range(K):
        if not ok[k]:
            for a in range(6):
                cal[a, k] = np.nan
                total[a, k] = np.nan
            continue
        _products(XT, k, prod)
        for a in range(6):
            v = max(_form(C, a, prod), 0.0)
            n = noise[k, a]
            cal[a, k] = np.sqrt(v)
            total[a, k] = np.sqrt(n * n + v)
    return cal, total


@_njit
def window_steps(t0: float, x0: Any, t: Any, XT: Any, step_s: float) -> Any:
    """(W, 6) the trapezoid steps ``dt_k (X_k-1 + X_k) / 2`` from the row (``t0``, ``x0`` (6,))
    through the rows (K,) times, (6, K) transposed twists, summed over windows of ``step_s``
    from ``t0`` (``step_s`` <= 0: each step its own)."""
    K = t.shape[0]
    out = np.zeros((K, 6))
    n = -1
    bound = -np.inf
    tp = t0
    for k in range(K):
        if step_s <= 0:
            n += 1
        elif tp >= bound:
            n += 1
            bound = t0 + (np.floor((tp - t0) / step_s) + 1.0) * step_s
        h = 0.5 * (t[k] - tp)
        for j in range(6):
            prev = x0[j] if k == 0 else XT[j, k - 1]
            out[n, j] += h * (prev + XT[j, k])
        tp = t[k]
    return out[: n + 1]


@_njit
def row_moments(XT: Any, ok: Any, cov: Any, ls: Any) -> Any:
    """One pass over a block: the rows to use (``ok`` and finite), the sum of their ``X X^T``
    (6, 6), the sum of their noise variances (6,) (the diagonal of ``cov`` (K, 6, 6) where it
    is finite, else ``ls`` (6,); ``cov`` of shape (0, 6, 6): ``ls`` for all) and their count."""
    K = XT.shape[1]
    good = np.zeros(K, dtype=np.bool_)
    S = np.zeros((6, 6))
    noise = np.zeros(6)
    n = 0
    with_cov = cov.shape[0] == K
    for k in range(K):
        if not ok[k]:
            continue
        fin = True
        for j in range(6):
            if not np.isfinite(XT[j, k]):
                fin = False
        if not fin:
            continue
        good[k] = True
        n += 1
        for a in range(6):
            for b in range(a, 6):
                S[a, b] += XT[a, k] * XT[b, k]
        use = with_cov
        if use:
            for j in range(6):
                if not np.isfinite(cov[k, j, j]):
                    use = False
        for j in range(6):
            noise[j] += cov[k, j, j] if use else ls[j]
    for a in range(6):
        for b in range(a):
            S[a, b] = S[b, a]
    return good, S, noise, n
