"""Compiled loops of the paper's pipeline (numba), imported only when first needed.

:func:`values_block` (:func:`ldvtool.core.pipeline.beam_values_at`), :func:`apply_rows`
(:func:`ldvtool.core.solver.solve_rows`) and the pipeline's fused pass :func:`solve_block`
share the helpers :func:`_advance` (take in the samples up to ``t_k``), :func:`_row_values`
(every beam's value at ``t_k``; both as :func:`_values_at`) and :func:`_dot` (one row times
``P_S``), so they compute the same numbers with the same operations in the same order. They
are module-level functions so that numba's on-disk cache finds them again in every new process
(a jitted function that calls another one through a closure is compiled afresh).
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np

_njit = numba.njit(cache=True, nogil=True, fastmath=False)
_inline = numba.njit(cache=True, nogil=True, fastmath=False, inline="always")


@_njit
def _next_valid(bi: Any, valid: Any, s_lo: int, s_hi: int, n: int) -> Any:
    """For each sample of [s_lo, s_hi): the index of its beam's next valid sample, or -1."""
    nxt = np.empty(s_hi - s_lo, dtype=np.int64)
    seen = np.full(n, -1, dtype=np.int64)
    for p in range(s_hi - 1, s_lo - 1, -1):
        b = bi[p]
        if valid[p] and b >= 0 and b < n:
            nxt[p - s_lo] = seen[b]
            seen[b] = p
        else:
            nxt[p - s_lo] = -1
    return nxt


@_inline
def _beam_state(n: int) -> Any:
    """Per-beam state of a pass, nothing taken in yet: (has_lo, bridge, lo_t, lo_v, d_t, d_v)."""
    return (
        np.zeros(n, dtype=np.bool_),
        np.zeros(n, dtype=np.bool_),
        np.zeros(n),
        np.zeros(n),
        np.ones(n),
        np.zeros(n),
    )


@_inline
def _values_at(
    tk: float, p: int, s_lo: int, s_hi: int, t: Any, bi: Any, v: Any, valid: Any,
    nxt: Any, n: int, gap: float, state: Any, row: Any,
) -> tuple[int, int, int]:  # fmt: skip
    """:func:`_advance` to ``tk``, then :func:`_row_values`: (next p, mask, count)."""
    has_lo, bridge, lo_t, lo_v, d_t, d_v = state
    p = _advance(
        tk, p, s_lo, s_hi, t, bi, v, valid, nxt, n, gap, has_lo, lo_t, lo_v, bridge, d_t, d_v
    )
    code, count = _row_values(tk, n, has_lo, lo_t, lo_v, bridge, d_t, d_v, row)
    return p, code, count


@_inline
def _advance(
    tk: float, p: int, s_lo: int, s_hi: int, t: Any, bi: Any, v: Any, valid: Any,
    nxt: Any, n: int, gap: float,
    has_lo: Any, lo_t: Any, lo_v: Any, bridge: Any, d_t: Any, d_v: Any,
) -> int:  # fmt: skip
    """Take in the samples with ``t <= tk`` from ``p`` on; returns the next ``p``.

    Per beam: its last valid sample (``lo_t``, ``lo_v``) and, when its next valid sample
    is at most ``gap`` later, ``T_hi - T_lo`` and ``V_hi - V_lo`` (``bridge``)."""
    while p < s_hi and t[p] <= tk:
        b = bi[p]
        if valid[p] and b >= 0 and b < n:
            tp = t[p]
            vp = v[p]
            has_lo[b] = True
            lo_t[b] = tp
            lo_v[b] = vp
            h = nxt[p - s_lo]
            if h >= 0:
                dt = t[h] - tp
                bridge[b] = dt <= gap
                d_t[b] = dt
                d_v[b] = v[h] - vp
            else:
                bridge[b] = False
        p += 1
    return p


@_inline
def _row_values(
    tk: float, n: int, has_lo: Any, lo_t: Any, lo_v: Any, bridge: Any, d_t: Any, d_v: Any,
    row: Any,
) -> tuple[int, int]:  # fmt: skip
    """Every beam's value at ``tk`` into ``row`` (0 where missing); (mask, count)."""
    code = 0
    count = 0
    for i in range(n):
        x = 0.0
        if has_lo[i]:
            if lo_t[i] == tk:
                x = lo_v[i]
                code |= np.int64(1) << i
                count += 1
            elif bridge[i]:
                # interpolate_linear: v_lo + (v_hi - v_lo) * (t - t_lo) / (t_hi - t_lo)
                x = lo_v[i] + d_v[i] * (tk - lo_t[i]) / d_t[i]
                code |= np.int64(1) << i
                count += 1
        row[i] = x
    return code, count


@_inline
def _dot(P: Any, row: Any, n: int, out_t: Any, k: int) -> None:
    """``out_t[:, k] = P @ row``, each component summed over the beams in order."""
    a0 = a1 = a2 = a3 = a4 = a5 = 0.0
    for j in range(n):
        x = row[j]
        a0 += P[0, j] * x
        a1 += P[1, j] * x
        a2 += P[2, j] * x
        a3 += P[3, j] * x
        a4 += P[4, j] * x
        a5 += P[5, j] * x
    out_t[0, k] = a0
    out_t[1, k] = a1
    out_t[2, k] = a2
    out_t[3, k] = a3
    out_t[4, k] = a4
    out_t[5, k] = a5


@_njit
def values_block(
    t_out: Any, t: Any, bi: Any, v: Any, valid: Any, s_lo: int, s_hi: int, n: int,
    gap: float, values: Any, avail: Any,
) -> None:  # fmt: skip
    """Beam values (K, N) and availability at the times ``t_out`` (beam_values_at)."""
    nxt = _next_valid(bi, valid, s_lo, s_hi, n)
    state = _beam_state(n)
    row = np.empty(n)
    p = s_lo
    for k in range(t_out.shape[0]):
        p, code, _ = _values_at(t_out[k], p, s_lo, s_hi, t, bi, v, valid, nxt, n, gap, state, row)
        for i in range(n):
            values[k, i] = row[i]
            avail[k, i] = (code >> i) & 1 == 1


@_njit
def solve_block(
    t_out: Any, q0: int, q1: int, t: Any, bi: Any, v: Any, valid: Any, s_lo: int,
    s_hi: int, n: int, gap: float, P_full: Any, have_full: bool, out_t: Any, ok: Any,
    n_used: Any, rest_idx: Any, rest_code: Any, rest_values: Any,
) -> int:  # fmt: skip
    """Rows ``q0 ... q1 - 1`` of ``t_out`` from the samples ``[s_lo, s_hi)``.

    Rows with every beam are solved with ``P_full`` into ``out_t`` (6, K) and ``ok``; the
    others are returned (index, availability mask, beam values) for their own ``P_S``.
    Returns how many."""
    full = (np.int64(1) << n) - 1
    n_rest = 0
    nxt = _next_valid(bi, valid, s_lo, s_hi, n)
    state = _beam_state(n)
    row = np.empty(n)
    p = s_lo
    for k in range(q0, q1):
        p, code, count = _values_at(
            t_out[k], p, s_lo, s_hi, t, bi, v, valid, nxt, n, gap, state, row
        )
        n_used[k] = count
        if code == full and have_full:
            _dot(P_full, row, n, out_t, k)
            ok[k] = True
        else:
            rest_idx[n_rest] = k
            rest_code[n_rest] = code
            for i in range(n):
                rest_values[n_rest, i] = row[i]
            n_rest += 1
    return n_rest


@_njit
def apply_rows(values: Any, idx: Any, slot: Any, P_stack: Any, n: int, out_t: Any, ok: Any) -> None:
    """Row r of ``values`` times ``P_stack[slot[r]]`` into ``out_t[:, idx[r]]`` (NaN and
    not ok where ``slot[r] < 0``)."""
    for r in range(values.shape[0]):
        k = idx[r]
        s = slot[r]
        if s < 0:
            for d in range(6):
                out_t[d, k] = np.nan
            ok[k] = False
        else:
            _dot(P_stack[s], values[r], n, out_t, k)
            ok[k] = True


@_njit
def distinct_times(t: Any, out: Any) -> int:
    """The distinct values of the non-decreasing ``t`` into ``out``; returns how many."""
    m = 0
    for p in range(t.shape[0]):
        if p == 0 or t[p] != t[p - 1]:
            out[m] = t[p]
            m += 1
    return m


@_njit
def silence_scan(
    t: Any, bidx: Any, valid: Any, last: Any, t_first: float, gap: float,
    out_b: Any, out_from: Any, out_to: Any,
) -> int:  # fmt: skip
    """Stretches longer than ``gap`` between valid samples of one beam (SilenceTracker)."""
    m = 0
    for p in range(t.shape[0]):
        if not valid[p]:
            continue
        b = bidx[p]
        prev = last[b]
        begin = t_first if np.isnan(prev) else prev
        if t[p] - begin > gap:
            out_b[m] = b
            out_from[m] = begin
            out_to[m] = t[p]
            m += 1
        last[b] = t[p]
    return m
