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
   :func:`apply_pinv` (a batched product in zero-padded blocks of :data:`PRODUCT_BLOCK` rows,
   whose result for a row does not depend on the other rows in the call). Otherwise the row is
   flagged (``ok = False``) and its twist is NaN (:func:`solve_rows`).

For simultaneous recordings every beam is known at its own instant, so this is the direct
solve of each instant. The latency is the time to the next sample of every beam: N - 1 slots
for a time-division rig of N beams (5 slots for 6 beams, 20 ms at 250 Hz per beam).

:class:`InterpolationPipeline` applies the definition to consecutive chunks with bounded memory;
its output does not depend on how the input is split (only on when rows are released), nor on
its threads. For round-robin time-division buffers it takes a fast path (whole scans reshaped
into (scan, beam) blocks) that computes the same numbers with the same operations; rows near an
invalid sample or a long gap go through :func:`beam_values_at`. A streaming solver that calls
:func:`beam_values_at` and :func:`solve_rows` on the same samples gets bit-identical twists.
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

#: Default ``max_gap_s`` in beam periods: one lost sample is bridged, two are not.
DEFAULT_GAP_PERIODS = 2.5
#: Most output rows solved at once (larger releases are split; keeps the work in cache).
RELEASE_BLOCK = 1 << 15
#: Fewest output rows per thread in :class:`InterpolationPipeline`.
THREAD_MIN_ROWS = 1 << 13
#: Rank threshold for a beam subset, relative to the largest singular value.
RANK_RTOL = 1e-10


def beam_period_s(n_beams: int, mode: str, rate_hz: float) -> float:
    """Time between two samples of one beam, s: ``N / slot_rate`` or ``1 / sample_rate``."""
    return n_beams / rate_hz if mode == "time-division" else 1.0 / rate_hz


def default_max_gap_s(n_beams: int, mode: str, rate_hz: float) -> float:
    """``DEFAULT_GAP_PERIODS`` beam periods (see :func:`beam_period_s`), s."""
    return DEFAULT_GAP_PERIODS * beam_period_s(n_beams, mode, rate_hz)


def estimate_beam_period_s(samples: BeamSamples) -> float:
    """Median time between consecutive samples of the same beam, s (NaN if none)."""
    periods = []
    for b in np.unique(samples.beam):
        t = samples.t_s[samples.beam == b]
        if len(t) > 1:
            periods.append(np.diff(t))
    if not periods:
        return float("nan")
    d = np.concatenate(periods)
    d = d[d > 0]
    return float(np.median(d)) if len(d) else float("nan")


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
        (M,) the samples in non-decreasing time order; ``beam_index`` is the row of A (0 ... N-1).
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
    K = len(t_out_s)
    values = np.zeros((K, n_beams))
    available = np.zeros((K, n_beams), dtype=bool)
    for i in range(n_beams):
        sel = valid & (beam_index == i)
        T = t_s[sel]
        V = velocity_mm_s[sel]
        n = len(T)
        if n == 0:
            continue
        j = np.searchsorted(T, t_out_s, side="right")
        lo = np.maximum(j - 1, 0)
        hi = np.minimum(j, n - 1)
        T_lo = T[lo]
        exact = (j >= 1) & (T_lo == t_out_s)
        inside = (j >= 1) & (j < n)
        T_hi = T[hi]
        bridged = inside & ~exact & ((T_hi - T_lo) <= max_gap_s)
        with np.errstate(invalid="ignore", divide="ignore"):
            interp = interpolate_linear(T_lo, V[lo], T_hi, V[hi], t_out_s)
        values[:, i] = np.where(exact, V[lo], np.where(bridged, interp, 0.0))
        available[:, i] = exact | bridged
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
        self._weights = np.left_shift(np.int64(1), np.arange(self.n_beams, dtype=np.int64))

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


#: Rows per block of the batched matrix product in :func:`apply_pinv`.
PRODUCT_BLOCK = 256


def apply_pinv(values: FloatArray, P: FloatArray) -> FloatArray:
    """``values @ P.T`` for (K, N) values and a (6, N) matrix, as a batched product.

    The rows are zero-padded to a multiple of :data:`PRODUCT_BLOCK` and multiplied block by
    block, so every row is computed by the same kernel whatever K is: the result of a row does
    not depend on how rows are grouped into calls (needed for chunk-independent output).
    """
    K, N = values.shape
    nb = -(-K // PRODUCT_BLOCK)
    if nb * PRODUCT_BLOCK == K and values.flags.c_contiguous:
        padded = values
    else:
        padded = np.zeros((nb * PRODUCT_BLOCK, N))
        padded[:K] = values
    out = np.matmul(padded.reshape(nb, PRODUCT_BLOCK, N), P.T)
    return np.asarray(out.reshape(nb * PRODUCT_BLOCK, 6)[:K], dtype=np.float64)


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
        (K, 6) rad/s, mm/s, ``values @ P_S.T`` by :func:`apply_pinv`; NaN where not ``ok``.
    ok:
        (K,) False where the available beams do not determine the twist.
    n_used:
        (K,) number of beams used.
    """
    K, N = values.shape
    if available.all():
        n_all = np.full(K, N, dtype=np.int64)
        P = solver.matrix_for((1 << N) - 1)
        if P is None:
            return np.full((K, 6), np.nan), np.zeros(K, dtype=bool), n_all
        return apply_pinv(values, P), np.ones(K, dtype=bool), n_all
    n_used = available.sum(axis=1)
    twist = np.full((K, 6), np.nan)
    ok = np.zeros(K, dtype=bool)
    codes = solver.codes(available)
    for code in np.unique(codes):
        P = solver.matrix_for(int(code))
        if P is None:
            continue
        rows = np.flatnonzero(codes == code)
        twist[rows] = apply_pinv(np.where(available[rows], values[rows], 0.0), P)
        ok[rows] = True
    return twist, ok, n_used


def _periodic_phase(beam_index: IntArray, n_beams: int) -> int | None:
    """``p`` if ``beam_index[r] == (r + p) % N`` for every r, else None."""
    if len(beam_index) == 0:
        return None
    p = int(beam_index[0])
    expect = (np.arange(len(beam_index)) + p) % n_beams
    return p if np.array_equal(beam_index, expect) else None


def _time_division_values(
    t: FloatArray,
    v: FloatArray,
    valid: BoolArray,
    bi: IntArray,
    first: int,
    stop: int,
    n_beams: int,
    max_gap_s: float,
) -> tuple[int, int, FloatArray, BoolArray] | None:
    """Fast path of :func:`beam_values_at` for a round-robin (time-division) buffer.

    For buffer rows ``[a, b)`` (a sub-range of ``[first, stop)`` aligned to whole scans) returns
    ``(a, b, values (b - a, N), bad (b - a,))``; rows flagged ``bad`` (an invalid sample or a long
    gap in reach) must be recomputed by :func:`beam_values_at`. The values of the other rows are
    those of the definition, bit for bit. None when the buffer is not round-robin.
    """
    N = n_beams
    M = len(t)
    lo_row, hi_row = max(0, first - N), min(M, stop + N)
    phase = _periodic_phase(bi[lo_row:hi_row], N)
    if phase is None:
        return None
    seg_t = t[lo_row:hi_row]
    if np.any(seg_t[1:] <= seg_t[:-1]):
        return None
    # first row at or after max(first, N) whose beam is 0
    start = max(first, N)
    if start >= M:
        return None
    a = start + (-int(bi[start])) % N
    m = (min(stop, M - N) - a) // N
    if m <= 0:
        return None
    b = a + m * N
    # beam-major copies: row i holds beam i's samples, column k its k-th scan of the range
    tB = np.ascontiguousarray(t[a - N : b + N].reshape(m + 2, N).T)
    vB = np.ascontiguousarray(v[a - N : b + N].reshape(m + 2, N).T)
    # a scan is suspect if any beam's gap to the next scan is too long; rows of the scans on
    # either side of such a gap are recomputed by the general path (the same values otherwise)
    long_gap = np.any((tB[:, 1:] - tB[:, :-1]) > max_gap_s, axis=0)  # (m + 1,)
    values = np.empty((N, N, m))  # [own beam j, beam i, scan]
    bad = np.zeros((N, m), dtype=bool)
    if long_gap.any():
        bad[:] = (long_gap[:-1] | long_gap[1:])[None, :]
    for j in range(N):
        tj = tB[j, 1 : m + 1]
        values[j, j] = vB[j, 1 : m + 1]
        # beams i < j were last sampled in the same scan, beams i > j in the scan before
        for cols, k0 in ((slice(0, j), 1), (slice(j + 1, N), 0)):
            if cols.start == cols.stop:
                continue
            values[j, cols] = interpolate_linear(
                tB[cols, k0 : k0 + m],
                vB[cols, k0 : k0 + m],
                tB[cols, k0 + 1 : k0 + 1 + m],
                vB[cols, k0 + 1 : k0 + 1 + m],
                tj,
            )
    out_values = np.ascontiguousarray(values.transpose(2, 0, 1)).reshape(m * N, N)
    bad_rows = np.ascontiguousarray(bad.T).reshape(-1)
    invalid = ~valid[a - N : b + N]
    if np.any(invalid):
        # a row is affected by any invalid sample within N - 1 rows of it
        c = np.concatenate([[0], np.cumsum(invalid)])
        r = np.arange(N, N + m * N)
        bad_rows |= (c[r + N] - c[r - N + 1]) > 0
    return a, b, out_values, bad_rows


def solve_samples(
    samples: BeamSamples,
    rig: Rig,
    max_gap_s: float,
    chunk_rows: int = 1 << 16,
    fast: bool = True,
    threads: int | None = None,
) -> TwistSeries:
    """The whole pipeline on in-memory samples (chunked internally); see the module docstring.

    Returns a :class:`TwistSeries` with one row per distinct sample time, plus an attribute
    ``n_used`` (K,) with the number of beams used in each row.
    """
    pipe = InterpolationPipeline(rig, max_gap_s, fast=fast, threads=threads)
    parts = [
        pipe.push(samples.slice(k, k + chunk_rows)) for k in range(0, len(samples), chunk_rows)
    ]
    parts.append(pipe.finish())
    return concatenate_series(parts, rig.origin_mm)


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
        [getattr(p, "n_used", np.zeros(len(p), np.int64)) for p in parts]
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
        Use the round-robin fast path for time-division buffers (same results; False only to
        check that).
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
            self._t = np.concatenate([self._t, chunk.t_s])
            self._bi = np.concatenate([self._bi, self.beam_index(chunk.beam)])
            self._v = np.concatenate([self._v, chunk.velocity_mm_s])
            self._valid = np.concatenate([self._valid, chunk.valid])
        if len(self._t) == 0:
            return self._empty()
        limit = self._t[-1] - self.max_gap_s * (1.0 + 1e-6)
        return self._release(limit, final=False)

    def finish(self) -> TwistSeries:
        """The twists of all output times not yet returned."""
        return self._release(np.inf, final=True)

    def _solve_parts(
        self, t_out: FloatArray, keep: BoolArray, first: int, stop: int
    ) -> tuple[FloatArray, BoolArray, IntArray]:
        """Solve the output times in parts of at most :data:`RELEASE_BLOCK` rows (cache-sized),
        in ``self.threads`` threads. Rows are independent, so the result is the same as in one
        part; numpy releases the GIL in the array work."""
        n_parts = max(-(-len(t_out) // RELEASE_BLOCK), min(self.threads, len(t_out)))
        pos = np.flatnonzero(keep)
        bounds = np.linspace(0, len(t_out), n_parts + 1).astype(int)

        def part(q0: int, q1: int) -> tuple[FloatArray, BoolArray, IntArray]:
            r0 = first + int(pos[q0])
            r1 = stop if q1 == len(t_out) else first + int(pos[q1])
            values, avail = self._values(t_out[q0:q1], r0, r1)
            return solve_rows(values, avail, self.solver)

        if self.threads > 1:
            from concurrent.futures import ThreadPoolExecutor

            if self._pool is None:
                self._pool = ThreadPoolExecutor(self.threads)
            self.solver.matrix_for((1 << self.n_beams) - 1)
            jobs = [self._pool.submit(part, int(a), int(b)) for a, b in itertools.pairwise(bounds)]
            parts = [j.result() for j in jobs]
        else:
            parts = [part(int(a), int(b)) for a, b in itertools.pairwise(bounds)]
        return (
            np.concatenate([p[0] for p in parts]),
            np.concatenate([p[1] for p in parts]),
            np.concatenate([p[2] for p in parts]),
        )

    def _values(self, t_out: FloatArray, first: int, stop: int) -> tuple[FloatArray, BoolArray]:
        """Beam values at the output times of buffer rows ``[first, stop)``."""
        args = (self._t, self._bi, self._v, self._valid, self.n_beams, self.max_gap_s)
        fast = None
        if self.fast and len(t_out) == stop - first:
            fast = _time_division_values(
                self._t,
                self._v,
                self._valid,
                self._bi,
                first,
                stop,
                self.n_beams,
                self.max_gap_s,
            )
        if fast is None:
            return beam_values_at(t_out, *args)
        a, b, fv, bad = fast
        values = np.empty((len(t_out), self.n_beams))
        avail = np.ones((len(t_out), self.n_beams), dtype=bool)
        values[a - first : b - first] = fv
        redo = np.ones(len(t_out), dtype=bool)
        redo[a - first : b - first] = bad
        rows = np.flatnonzero(redo)
        if len(rows) == 0:
            return values, avail
        # recompute in clusters, each from the samples within reach of it only
        reach = 2.0 * self.max_gap_s
        tr = t_out[rows]
        breaks = np.flatnonzero(np.diff(tr) > 2.0 * reach) + 1
        for part in np.split(np.arange(len(rows)), breaks):
            sel = rows[part]
            lo = np.searchsorted(self._t, tr[part[0]] - reach, side="left")
            hi = np.searchsorted(self._t, tr[part[-1]] + reach, side="right")
            rv, ra = beam_values_at(
                t_out[sel],
                self._t[lo:hi],
                self._bi[lo:hi],
                self._v[lo:hi],
                self._valid[lo:hi],
                self.n_beams,
                self.max_gap_s,
            )
            values[sel] = rv
            avail[sel] = ra
        return values, avail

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
        seg = t[first:stop]
        keep = np.empty(len(seg), dtype=bool)
        keep[0] = True
        keep[1:] = seg[1:] != seg[:-1]
        t_out = seg[keep]
        if len(t_out) > RELEASE_BLOCK or (self.threads > 1 and len(t_out) >= 2 * THREAD_MIN_ROWS):
            twist, ok, n_used = self._solve_parts(t_out, keep, first, stop)
        else:
            values, avail = self._values(t_out, first, stop)
            twist, ok, n_used = solve_rows(values, avail, self.solver)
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

    def update(self, chunk: BeamSamples) -> None:
        if len(chunk) == 0:
            return
        if np.isnan(self.t_first):
            self.t_first = float(chunk.t_s[0])
        self.t_last = float(chunk.t_s[-1])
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

    def finish(self) -> list[SilentStretch]:
        """All stretches, including beams silent until the end; sorted by start time."""
        for b, last in self.last_valid.items():
            start = self.t_first if np.isnan(last) else last
            if not np.isnan(self.t_last) and self.t_last - start > self.max_gap_s:
                self.stretches.append(SilentStretch(b, float(start), float("nan")))
        self.stretches.sort(key=lambda s: (s.t_from_s, s.beam))
        return self.stretches
