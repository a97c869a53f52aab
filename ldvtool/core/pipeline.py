"""The paper's calculation pipeline (Sec. 3.5, Fig. 6): twists from a stream of beam samples.

Exact definition (the streaming solver must reproduce it bit for bit)
-------------------------------------------------------------------
Input: beam samples in non-decreasing time order, ``(t_s, beam index i, v_mm_s, valid)``,
and ``max_gap_s``. Only *valid* samples are used as data; invalid ones are left out entirely.

1. **Output times.** One twist per distinct sample time ``t_k`` of the recording (every row's
   time, valid or not; rows sharing a time, as in simultaneous acquisition, give one twist).
2. **Beam values at t_k.** For every beam i, let ``(T_lo, V_lo)`` be its last valid sample with
   ``T_lo <= t_k`` and ``(T_hi, V_hi)`` its first valid sample with ``T_hi > t_k``. Then

   - if ``T_lo == t_k`` the beam's value is known and is ``V_lo`` (the sampled beam in
     time-division, every beam in simultaneous acquisition);
   - else if both exist and ``T_hi - T_lo <= max_gap_s`` the value is the linear interpolation
     of Fig. 6, evaluated as ``V_lo + (V_hi - V_lo) * (t_k - T_lo) / (T_hi - T_lo)``
     (:func:`interpolate_linear`, in exactly that order of operations);
   - otherwise the beam is *missing* at t_k: before its first or after its last valid sample
     (the first and last N - 1 rows of a time-division recording, N - 1 slots each side), or
     across a silent stretch longer than ``max_gap_s`` (never interpolated across).

3. **Solve (Eq. 6).** With the set S of available beams: if ``rank A[S] = 6`` (so ``|S| >= 6``),
   ``X_k = P_S b_k`` where ``P_S = pseudo_inverse(A[S])`` (SVD,
   :func:`ldvtool.core.solver.pseudo_inverse`) is scattered into a (6, N) matrix with zero
   columns for the missing beams, and ``b_k`` has zeros for them; the product is evaluated by
   :func:`apply_pinv`: row by row, each component summed over the beams in order, so a row's
   result does not depend on the other rows. Otherwise the row is flagged (``ok = False``) and
   its twist is NaN (:func:`solve_rows`).

For simultaneous recordings every beam is known at its own instant, so this is the direct
solve of each instant. The latency is the time to the next sample of every beam: N - 1 slots
for a time-division rig of N beams (5 slots for 6 beams, 20 ms at 250 Hz per beam).

:class:`InterpolationPipeline` applies the definition to consecutive chunks with bounded memory;
its output does not depend on how the input is split (only on when rows are released), nor on
its threads. :func:`solve_samples` applies it to samples already in memory.

Both run one compiled pass (numba, compiled on first use and cached on disk) over the samples
and the output times: per beam it keeps its last valid sample at or before ``t_k`` and the
difference to that beam's next valid sample, so each row costs N beam values and the product
with ``P_S`` of the full set, whatever the acquisition (time-division or simultaneous, with or
without invalid samples). Rows where a beam is missing are solved afterwards with their own
``P_S``. The beam values and the product are computed by the same compiled functions as
:func:`beam_values_at` and :func:`solve_rows`, with the same operations in the same order, so
a streaming solver that calls :func:`beam_values_at` and :func:`solve_rows` on the same samples
gets bit-identical twists. A beam's value at ``t_k`` depends only on its samples within
``max_gap_s`` of ``t_k``, so each block of output times is computed from the samples within
``2 max_gap_s`` of it.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ldvtool.core.model import Rig
from ldvtool.core.samples import BeamSamples, TwistSeries
from ldvtool.core.solver import pseudo_inverse

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

#: Output rows per call of the compiled pass (larger releases are split).
RELEASE_BLOCK = 1 << 16
#: Fewest output rows per thread in :class:`InterpolationPipeline`.
THREAD_MIN_ROWS = 1 << 13
#: Rank threshold for a beam subset, relative to the largest singular value.
RANK_RTOL = 1e-10


def interpolate_linear(
    t_lo: ArrayLike, v_lo: ArrayLike, t_hi: ArrayLike, v_hi: ArrayLike, t: ArrayLike
) -> FloatArray:
    """Fig. 6's interpolation ``v_lo + (v_hi - v_lo) * (t - t_lo) / (t_hi - t_lo)``, elementwise."""
    t_lo_ = np.asarray(t_lo, dtype=np.float64)
    v_lo_ = np.asarray(v_lo, dtype=np.float64)
    return np.asarray(
        v_lo_ + (np.asarray(v_hi) - v_lo_) * (np.asarray(t) - t_lo_) / (np.asarray(t_hi) - t_lo_),
        dtype=np.float64,
    )


# --------------------------------------------------------------------------- compiled kernels


def _kernels() -> dict[str, Any]:
    """Compile (once, cached on disk) and return the numba kernels of the pipeline.

    ``beam_values_at``, ``solve_rows`` and the pipeline's fused pass share the helpers
    ``_nb_advance`` (take in the samples up to ``t_k``), ``_nb_row_values`` (every beam's value
    at ``t_k``) and ``_nb_dot`` (one row times ``P_S``), so they compute the same numbers. The
    helpers are module globals, not closure variables, so that the kernels calling them are
    found in numba's on-disk cache by later processes.
    """
    global _KERNELS, _nb_next_valid, _nb_advance, _nb_row_values, _nb_dot
    if _KERNELS is not None:
        return _KERNELS
    import numba

    njit = numba.njit(cache=True, nogil=True, fastmath=False)
    inline = numba.njit(cache=True, nogil=True, fastmath=False, inline="always")

    @njit
    def _nb_next_valid(bi: Any, valid: Any, s_lo: int, s_hi: int, n: int) -> Any:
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

    @inline
    def _nb_advance(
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

    @inline
    def _nb_row_values(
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

    @inline
    def _nb_dot(P: Any, row: Any, n: int, out_t: Any, k: int) -> None:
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

    @njit
    def values_block(
        t_out: Any, t: Any, bi: Any, v: Any, valid: Any, s_lo: int, s_hi: int, n: int,
        gap: float, values: Any, avail: Any,
    ) -> None:  # fmt: skip
        """Beam values (K, N) and availability at the times ``t_out`` (beam_values_at)."""
        nxt = _nb_next_valid(bi, valid, s_lo, s_hi, n)
        has_lo = np.zeros(n, dtype=np.bool_)
        bridge = np.zeros(n, dtype=np.bool_)
        lo_t = np.zeros(n)
        lo_v = np.zeros(n)
        d_t = np.ones(n)
        d_v = np.zeros(n)
        row = np.empty(n)
        p = s_lo
        for k in range(t_out.shape[0]):
            tk = t_out[k]
            p = _nb_advance(
                tk, p, s_lo, s_hi, t, bi, v, valid, nxt, n, gap, has_lo, lo_t, lo_v, bridge,
                d_t, d_v,
            )  # fmt: skip
            code, _ = _nb_row_values(tk, n, has_lo, lo_t, lo_v, bridge, d_t, d_v, row)
            for i in range(n):
                values[k, i] = row[i]
                avail[k, i] = (code >> i) & 1 == 1

    @njit
    def solve_block(
        t_out: Any, q0: int, q1: int, t: Any, bi: Any, v: Any, valid: Any, s_lo: int,
        s_hi: int, n: int, gap: float, P_full: Any, have_full: bool, out_t: Any, ok: Any,
        n_used: Any, rest_idx: Any, rest_code: Any, rest_values: Any,
    ) -> int:  # fmt: skip
        """Rows ``q0 ... q1 - 1`` of ``t_out`` from the samples ``[s_lo, s_hi)``.

        Rows with every beam are solved with ``P_full`` into ``out_t`` (6, K) and ``ok``; the
        others are returned (index, availability mask, beam values) for their own ``P_S``.
        Returns how many."""
        nxt = _nb_next_valid(bi, valid, s_lo, s_hi, n)
        has_lo = np.zeros(n, dtype=np.bool_)
        bridge = np.zeros(n, dtype=np.bool_)
        lo_t = np.zeros(n)
        lo_v = np.zeros(n)
        d_t = np.ones(n)
        d_v = np.zeros(n)
        row = np.empty(n)
        full = (np.int64(1) << n) - 1
        n_rest = 0
        p = s_lo
        for k in range(q0, q1):
            tk = t_out[k]
            p = _nb_advance(
                tk, p, s_lo, s_hi, t, bi, v, valid, nxt, n, gap, has_lo, lo_t, lo_v, bridge,
                d_t, d_v,
            )  # fmt: skip
            code, count = _nb_row_values(tk, n, has_lo, lo_t, lo_v, bridge, d_t, d_v, row)
            n_used[k] = count
            if code == full and have_full:
                _nb_dot(P_full, row, n, out_t, k)
                ok[k] = True
            else:
                rest_idx[n_rest] = k
                rest_code[n_rest] = code
                for i in range(n):
                    rest_values[n_rest, i] = row[i]
                n_rest += 1
        return n_rest

    @njit
    def apply_rows(
        values: Any, idx: Any, slot: Any, P_stack: Any, n: int, out_t: Any, ok: Any
    ) -> None:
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
                _nb_dot(P_stack[s], values[r], n, out_t, k)
                ok[k] = True

    @njit
    def distinct_times(t: Any, out: Any) -> int:
        """The distinct values of the non-decreasing ``t`` into ``out``; returns how many."""
        m = 0
        for p in range(t.shape[0]):
            if p == 0 or t[p] != t[p - 1]:
                out[m] = t[p]
                m += 1
        return m

    @njit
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

    _KERNELS = {
        "values_block": values_block,
        "solve_block": solve_block,
        "apply_rows": apply_rows,
        "distinct_times": distinct_times,
        "silence_scan": silence_scan,
    }
    return _KERNELS


_KERNELS: dict[str, Any] | None = None
_nb_next_valid: Any = None
_nb_advance: Any = None
_nb_row_values: Any = None
_nb_dot: Any = None


def _f64(x: ArrayLike) -> FloatArray:
    return np.ascontiguousarray(x, dtype=np.float64)


def distinct_times(t_s: FloatArray) -> FloatArray:
    """The distinct times of a non-decreasing array, in order (the output times, step 1)."""
    t = _f64(t_s)
    out = np.empty(len(t))
    m = _kernels()["distinct_times"](t, out)
    return out[:m] if m < len(t) else out


def beam_values_at(
    t_out_s: FloatArray,
    t_s: FloatArray,
    beam_index: IntArray,
    velocity_mm_s: FloatArray,
    valid: BoolArray,
    n_beams: int,
    max_gap_s: float,
) -> tuple[FloatArray, BoolArray]:
    """Every beam's value at the times ``t_out_s`` (step 2 of the module's definition).

    Parameters
    ----------
    t_out_s:
        (K,) increasing output times, s.
    t_s, beam_index, velocity_mm_s, valid:
        (M,) the samples in non-decreasing time order; ``beam_index`` is the row of A (0 ... N-1;
        samples with other indices are ignored).
    n_beams:
        N.
    max_gap_s:
        Longest stretch between two valid samples of a beam that is interpolated across, s.

    Returns
    -------
    values:
        (K, N) beam velocities, mm/s; 0 where missing.
    available:
        (K, N) True where the value is known or interpolated.
    """
    t_out = _f64(t_out_s)
    t = _f64(t_s)
    K = len(t_out)
    values = np.zeros((K, n_beams))
    available = np.zeros((K, n_beams), dtype=bool)
    if K == 0 or len(t) == 0:
        return values, available
    _kernels()["values_block"](
        t_out,
        t,
        np.ascontiguousarray(beam_index, dtype=np.int64),
        _f64(velocity_mm_s),
        np.ascontiguousarray(valid, dtype=np.bool_),
        0,
        len(t),
        int(n_beams),
        float(max_gap_s),
        values,
        available,
    )
    return values, available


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


def apply_pinv(values: FloatArray, P: FloatArray) -> FloatArray:
    """``values @ P.T`` for (K, N) values and a (6, N) matrix, row by row.

    Each component is the sum over the beams in order (compiled loop), so the result of a row
    does not depend on the other rows or on how rows are grouped into calls (needed for
    chunk-independent output and for the streaming solver to match the batch one).
    """
    vals = _f64(values)
    K, N = vals.shape
    out_t = np.empty((6, K))
    _kernels()["apply_rows"](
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
    """Step 3 of the module's definition: the twist of every row.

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
    _kernels()["apply_rows"](vals, np.arange(K, dtype=np.int64), slot, stack, N, out_t, ok)
    return out_t.T, ok, n_used


def _solve_times(
    t_out: FloatArray,
    t: FloatArray,
    bi: IntArray,
    v: FloatArray,
    valid: BoolArray,
    solver: SubsetSolver,
    max_gap_s: float,
    block_rows: int,
    pool: Any = None,
    n_parts: int = 1,
) -> tuple[FloatArray, BoolArray, IntArray]:
    """Twists at the output times ``t_out`` from the samples (the module's definition).

    The output rows are solved in blocks of ``block_rows``, each from the samples within
    ``2 max_gap_s`` of its times (the only ones its values can depend on), in ``n_parts``
    jobs of ``pool`` when one is given. Returns ``(twist (K, 6), ok (K,), n_used (K,))``; the
    twist is a view of a (6, K) array (columns contiguous, as the twist writers want them).
    """
    k = _kernels()
    solve_block, apply_rows = k["solve_block"], k["apply_rows"]
    K = len(t_out)
    N = solver.n_beams
    out_t = np.empty((6, K))
    ok = np.zeros(K, dtype=bool)
    n_used = np.empty(K, dtype=np.int64)
    P_full = solver.matrix_for(solver.full_code)
    have_full = P_full is not None
    P = P_full if P_full is not None else np.zeros((6, N))
    reach = 2.0 * max_gap_s
    gap = float(max_gap_s)
    block_rows = max(1, int(block_rows))

    def run(q0: int, q1: int) -> list[tuple[IntArray, IntArray, FloatArray]]:
        rests = []
        for a in range(q0, q1, block_rows):
            b = min(q1, a + block_rows)
            s_lo = int(np.searchsorted(t, t_out[a] - reach, side="left"))
            s_hi = int(np.searchsorted(t, t_out[b - 1] + reach, side="right"))
            idx = np.empty(b - a, dtype=np.int64)
            code = np.empty(b - a, dtype=np.int64)
            vals = np.empty((b - a, N))
            m = solve_block(
                t_out, a, b, t, bi, v, valid, s_lo, s_hi, N, gap, P, have_full, out_t, ok,
                n_used, idx, code, vals,
            )  # fmt: skip
            if m:
                rests.append((idx[:m], code[:m], vals[:m]))
        return rests

    if pool is not None and n_parts > 1 and K >= 2 * n_parts:
        bounds = np.linspace(0, K, n_parts + 1).astype(int)
        jobs = [pool.submit(run, int(a), int(b)) for a, b in itertools.pairwise(bounds)]
        rests = [r for j in jobs for r in j.result()]
    else:
        rests = run(0, K)
    if rests:
        idx = np.concatenate([r[0] for r in rests])
        code = np.concatenate([r[1] for r in rests])
        vals = np.concatenate([r[2] for r in rests])
        slot, stack = solver.stack(code)
        apply_rows(vals, idx, slot, stack, N, out_t, ok)
    return out_t.T, ok, n_used


def solve_samples(
    samples: BeamSamples,
    rig: Rig,
    max_gap_s: float,
    chunk_rows: int = 1 << 16,
    fast: bool = True,
    threads: int | None = None,
) -> TwistSeries:
    """The whole pipeline on in-memory samples (in blocks of output rows); see the module
    docstring.

    Returns a :class:`TwistSeries` with one row per distinct sample time, plus an attribute
    ``n_used`` (K,) with the number of beams used in each row. ``fast=False`` computes the same
    numbers with :func:`beam_values_at` and :func:`solve_rows` on all the samples (to check);
    ``threads`` (default 1, at most the number of CPUs) does not change the result.
    """
    pipe = InterpolationPipeline(rig, max_gap_s, fast=fast, threads=threads)
    if len(samples) == 0:
        return concatenate_series([], rig.origin_mm)
    t = _f64(samples.t_s)
    bi = pipe.beam_index(samples.beam)
    v = _f64(samples.velocity_mm_s)
    valid = np.ascontiguousarray(samples.valid, dtype=np.bool_)
    t_out = distinct_times(t)
    if fast:
        try:
            twist, ok, n_used = _solve_times(
                t_out,
                t,
                bi,
                v,
                valid,
                pipe.solver,
                max_gap_s,
                chunk_rows,
                pipe.pool(),
                pipe.threads,
            )
        finally:
            if pipe._pool is not None:
                pipe._pool.shutdown()
    else:
        parts = []
        for a in range(0, len(t_out), max(1, int(chunk_rows))):
            values, avail = beam_values_at(
                t_out[a : a + chunk_rows], t, bi, v, valid, rig.n_beams, max_gap_s
            )
            parts.append(solve_rows(values, avail, pipe.solver))
        twist = np.concatenate([p[0] for p in parts])
        ok = np.concatenate([p[1] for p in parts])
        n_used = np.concatenate([p[2] for p in parts])
    out = TwistSeries(t_out, twist, rig.origin_mm, ok)
    out.n_used = n_used  # type: ignore[attr-defined]
    return out


def concatenate_series(parts: list[TwistSeries], origin_mm: ArrayLike) -> TwistSeries:
    """Join consecutive :class:`TwistSeries` (extra attribute ``n_used`` is kept)."""
    parts = [p for p in parts if len(p)]
    if not parts:
        out = TwistSeries(np.zeros(0), np.zeros((0, 6)), np.asarray(origin_mm), np.zeros(0, bool))
        out.n_used = np.zeros(0, dtype=np.int64)  # type: ignore[attr-defined]
        return out
    out = TwistSeries(
        np.concatenate([p.t_s for p in parts]),
        np.concatenate([p.twist for p in parts]),
        np.asarray(origin_mm),
        np.concatenate([p.ok for p in parts]),
    )
    out.n_used = np.concatenate(  # type: ignore[attr-defined]
        [p.n_used if p.n_used is not None else np.zeros(len(p), np.int64) for p in parts]
    )
    return out


class InterpolationPipeline:
    """Chunk-by-chunk application of the pipeline, with bounded memory.

    ``push(chunk)`` returns the twists of the output times that are final (no later sample can
    change them: ``t_k < t_last - max_gap_s * (1 + 1e-6)``, where ``t_last`` is the latest time
    seen); ``finish()`` returns the rest. Only samples within ``2 max_gap_s`` before the first
    unreleased time are kept. The concatenated output is the same for any split of the input.

    Parameters
    ----------
    rig:
        Beams (the rows of A) and computation origin.
    max_gap_s:
        See the module docstring (> 0), s.
    fast:
        Use the compiled single pass (False: :func:`beam_values_at` and :func:`solve_rows`;
        the same results, only to check that).
    threads:
        Solve large releases in this many threads (default 1; at most the number of CPUs);
        the result does not depend on it.
    """

    def __init__(
        self, rig: Rig, max_gap_s: float, fast: bool = True, threads: int | None = None
    ) -> None:
        self.fast = fast
        self.threads = 1 if threads is None else max(1, min(int(threads), os.cpu_count() or 1))
        self._pool: Any = None
        if not (np.isfinite(max_gap_s) and max_gap_s > 0):
            raise ValueError(f"max_gap_s must be a positive number, got {max_gap_s}")
        self.rig = rig
        self.max_gap_s = float(max_gap_s)
        self.n_beams = rig.n_beams
        self.solver = SubsetSolver(rig.matrix())
        ids = np.asarray(rig.ids, dtype=np.int64)
        self._ids_sorted = np.sort(ids)
        self._index_of_sorted = np.argsort(ids)
        # ids k0, k0 + 1, ... in rig order map to rows by a subtraction
        consecutive = np.array_equal(ids, ids[0] + np.arange(len(ids)))
        self._consecutive: int | None = int(ids[0]) if consecutive else None
        self._t = np.zeros(0)
        self._bi = np.zeros(0, dtype=np.int64)
        self._v = np.zeros(0)
        self._valid = np.zeros(0, dtype=bool)
        self._released = -np.inf  # last output time released
        self.rows_in = 0

    def pool(self) -> Any:
        """The thread pool (None with one thread)."""
        if self.threads > 1 and self._pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(self.threads)
        return self._pool

    def beam_index(self, beam_ids: IntArray) -> IntArray:
        """Row of A for each beam id; raises ``KeyError`` for an id the rig does not have."""
        if self._consecutive is not None:
            bi = np.asarray(beam_ids, dtype=np.int64) - self._consecutive
            if len(bi) == 0 or (bi.min() >= 0 and bi.max() < self.n_beams):
                return bi
        pos = np.searchsorted(self._ids_sorted, beam_ids)
        pos = np.minimum(pos, len(self._ids_sorted) - 1)
        bad = self._ids_sorted[pos] != beam_ids
        if np.any(bad):
            raise KeyError(int(np.asarray(beam_ids)[np.argmax(bad)]))
        return np.asarray(self._index_of_sorted[pos], dtype=np.int64)

    def push(self, chunk: BeamSamples) -> TwistSeries:
        """Add samples (continuing in time order) and return the twists now final."""
        if len(chunk):
            self.rows_in += len(chunk)
            bi = self.beam_index(chunk.beam)
            if len(self._t):
                self._t = np.concatenate([self._t, chunk.t_s])
                self._bi = np.concatenate([self._bi, bi])
                self._v = np.concatenate([self._v, chunk.velocity_mm_s])
                self._valid = np.concatenate([self._valid, chunk.valid])
            else:
                self._t = _f64(chunk.t_s)
                self._bi = np.ascontiguousarray(bi)
                self._v = _f64(chunk.velocity_mm_s)
                self._valid = np.ascontiguousarray(chunk.valid, dtype=np.bool_)
        if len(self._t) == 0:
            return self._empty()
        limit = self._t[-1] - self.max_gap_s * (1.0 + 1e-6)
        return self._release(limit, final=False)

    def finish(self) -> TwistSeries:
        """The twists of all output times not yet returned."""
        return self._release(np.inf, final=True)

    def _solve(self, t_out: FloatArray) -> tuple[FloatArray, BoolArray, IntArray]:
        """Twists at the output times ``t_out`` from the buffered samples."""
        if self.fast:
            threaded = self.threads > 1 and len(t_out) >= 2 * THREAD_MIN_ROWS
            return _solve_times(
                t_out,
                self._t,
                self._bi,
                self._v,
                self._valid,
                self.solver,
                self.max_gap_s,
                RELEASE_BLOCK,
                self.pool() if threaded else None,
                self.threads,
            )
        values, avail = beam_values_at(
            t_out, self._t, self._bi, self._v, self._valid, self.n_beams, self.max_gap_s
        )
        return solve_rows(values, avail, self.solver)

    def _empty(self) -> TwistSeries:
        return concatenate_series([], self.rig.origin_mm)

    def _release(self, limit: float, final: bool) -> TwistSeries:
        t = self._t
        if len(t) == 0:
            return self._empty()
        first = int(np.searchsorted(t, self._released, side="right"))
        stop = len(t) if final else int(np.searchsorted(t, limit, side="left"))
        if stop <= first:
            return self._empty()
        t_out = distinct_times(t[first:stop])
        twist, ok, n_used = self._solve(t_out)
        self._released = float(t_out[-1])
        # drop samples that can no longer bracket an unreleased time
        cut = np.searchsorted(t, self._released - 2.0 * self.max_gap_s, side="left")
        if cut > 0:
            self._t = t[cut:]
            self._bi = self._bi[cut:]
            self._v = self._v[cut:]
            self._valid = self._valid[cut:]
        out = TwistSeries(t_out, twist, self.rig.origin_mm, ok)
        out.n_used = n_used  # type: ignore[attr-defined]
        return out


def run_pipeline(
    chunks: Iterable[BeamSamples], rig: Rig, max_gap_s: float
) -> Iterator[TwistSeries]:
    """Apply :class:`InterpolationPipeline` to an iterable of chunks, yielding twist blocks."""
    pipe = InterpolationPipeline(rig, max_gap_s)
    for chunk in chunks:
        out = pipe.push(chunk)
        if len(out):
            yield out
    out = pipe.finish()
    if len(out):
        yield out


@dataclass
class SilentStretch:
    """A stretch longer than ``max_gap_s`` without a valid sample of one beam.

    Attributes
    ----------
    beam:
        The beam id.
    t_from_s, t_to_s:
        Last valid sample before and first after the stretch, s (``t_to_s`` is NaN if the beam
        never came back; ``t_from_s`` is the recording start if it was silent from the start).
    """

    beam: int
    t_from_s: float
    t_to_s: float

    @property
    def duration_s(self) -> float:
        return float(self.t_to_s - self.t_from_s)


class SilenceTracker:
    """Finds silent stretches of each beam while chunks stream past (for reporting).

    Parameters
    ----------
    beam_ids:
        The rig's beam ids.
    max_gap_s:
        Longest normal gap between valid samples of one beam, s.
    """

    def __init__(self, beam_ids: Iterable[int], max_gap_s: float) -> None:
        self.max_gap_s = float(max_gap_s)
        self.last_valid: dict[int, float] = {int(b): np.nan for b in beam_ids}
        self.stretches: list[SilentStretch] = []
        self.t_first = np.nan
        self.t_last = np.nan
        ids = np.array(sorted(self.last_valid), dtype=np.int64)
        self._ids = ids
        consecutive = len(ids) > 0 and bool(np.all(np.diff(ids) == 1))
        self._lo_id: int | None = int(ids[0]) if consecutive else None

    def update(self, chunk: BeamSamples) -> None:
        if len(chunk) == 0:
            return
        if np.isnan(self.t_first):
            self.t_first = float(chunk.t_s[0])
        self.t_last = float(chunk.t_s[-1])
        index = self._index(chunk.beam)
        if index is not None:
            self._update_compiled(chunk, index)
            return
        sel = chunk.valid
        bv = chunk.beam[sel]
        if len(bv) == 0:
            return
        lo = int(bv.min())
        # small keys sort by radix (linear time) when narrowed to int16
        key = (bv - lo).astype(np.int16) if int(bv.max()) - lo < 1 << 15 else bv
        order = np.argsort(key, kind="stable")
        ts, bs = chunk.t_s[sel][order], bv[order]
        same = bs[1:] == bs[:-1]
        for k in np.flatnonzero(same & ((ts[1:] - ts[:-1]) > self.max_gap_s)):
            self.stretches.append(SilentStretch(int(bs[k]), float(ts[k]), float(ts[k + 1])))
        starts = np.flatnonzero(np.concatenate([[True], ~same]))
        ends = np.concatenate([starts[1:], [len(bs)]]) - 1
        for a, z in zip(starts, ends, strict=True):
            b = int(bs[a])
            if b not in self.last_valid:
                continue
            prev = self.last_valid[b]
            begin = self.t_first if np.isnan(prev) else prev
            if ts[a] - begin > self.max_gap_s:
                self.stretches.append(SilentStretch(b, float(begin), float(ts[a])))
            self.last_valid[b] = float(ts[z])

    def _index(self, beam: IntArray) -> IntArray | None:
        """Position of each id in the sorted ids; None if an id is not tracked."""
        ids = self._ids
        if len(ids) == 0 or len(beam) == 0:
            return None
        if self._lo_id is not None:
            index = np.asarray(beam, dtype=np.int64) - self._lo_id
            if index.min() >= 0 and index.max() < len(ids):
                return index
            return None
        pos = np.minimum(np.searchsorted(ids, beam), len(ids) - 1)
        if np.any(ids[pos] != beam):
            return None
        return np.asarray(pos, dtype=np.int64)

    def _update_compiled(self, chunk: BeamSamples, index: IntArray) -> None:
        """One compiled pass over the chunk (every id tracked); the same stretches."""
        ids = self._ids
        last = np.array([self.last_valid[int(b)] for b in ids], dtype=np.float64)
        n = len(chunk)
        out_b = np.empty(n, dtype=np.int64)
        out_from = np.empty(n)
        out_to = np.empty(n)
        m = _kernels()["silence_scan"](
            _f64(chunk.t_s),
            index,
            np.ascontiguousarray(chunk.valid, dtype=np.bool_),
            last,
            float(self.t_first),
            self.max_gap_s,
            out_b,
            out_from,
            out_to,
        )
        for k in range(m):
            self.stretches.append(
                SilentStretch(int(ids[out_b[k]]), float(out_from[k]), float(out_to[k]))
            )
        for b, x in zip(ids.tolist(), last.tolist(), strict=True):
            self.last_valid[b] = x

    def finish(self) -> list[SilentStretch]:
        """All stretches, including beams silent until the end; sorted by start time."""
        for b, last in self.last_valid.items():
            start = self.t_first if np.isnan(last) else last
            if not np.isnan(self.t_last) and self.t_last - start > self.max_gap_s:
                self.stretches.append(SilentStretch(b, float(start), float("nan")))
        self.stretches.sort(key=lambda s: (s.t_from_s, s.beam))
        return self.stretches
