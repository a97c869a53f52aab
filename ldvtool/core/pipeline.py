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
   :func:`~ldvtool.core.solver.apply_pinv`: row by row, each component summed over the beams
   in order, so a row's result does not depend on the other rows. Otherwise the row is flagged
   (``ok = False``) and its twist is NaN (:func:`~ldvtool.core.solver.solve_rows`).

For simultaneous recordings every beam is known at its own instant, so this is the direct
solve of each instant. The latency is the time to the next sample of every beam: N - 1 slots
for a time-division rig of N beams (5 slots for 6 beams, 20 ms at 250 Hz per beam).

:class:`InterpolationPipeline` applies the definition to consecutive chunks with bounded memory;
its output does not depend on how the input is split (only on when rows are released), nor on
its threads. :func:`solve_samples` applies it to samples already in memory.

Both run one compiled pass (numba, compiled on first use and cached on disk;
:mod:`ldvtool.core._pipeline_kernels`) over the samples and the output times: per beam it keeps
its last valid sample at or before ``t_k`` and the difference to that beam's next valid sample,
so each row costs N beam values and the product with ``P_S`` of the full set, whatever the
acquisition (time-division or simultaneous, with or without invalid samples). Rows where a beam
is missing are solved afterwards with their own ``P_S``. The beam values and the product are
computed by the same compiled functions as :func:`beam_values_at` and
:func:`~ldvtool.core.solver.solve_rows`, with the same operations in the same order, so a
streaming solver that calls them on the same samples gets bit-identical twists. A beam's value
at ``t_k`` depends only on its samples within ``max_gap_s`` of ``t_k``, so each block of output
times is computed from the samples within ``2 max_gap_s`` of it. Beam ids become rows of A by
:meth:`ldvtool.core.model.Rig.rows_of`.

Optionally (``robust_sigma_mm_s``) step 3 uses the robust solve of :mod:`ldvtool.core.robust`
for the rows with more than six beams (:func:`~ldvtool.core.robust.solve_rows_robust`), so that
a rig of seven or more beams leaves out a beam whose value does not fit the others; rows of
six beams or fewer are solved as above. That runs the general functions instead of the fused
pass, and still gives the same output for any split of the input.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Iterable, Iterator
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ldvtool._arrays import BoolArray, FloatArray, IntArray
from ldvtool.core.model import Rig
from ldvtool.core.samples import BeamSamples, TwistSeries
from ldvtool.core.solver import SubsetSolver, solve_rows

#: Output rows per call of the compiled pass (larger releases are split).
RELEASE_BLOCK = 1 << 16
#: Fewest output rows per thread in :class:`InterpolationPipeline`.
THREAD_MIN_ROWS = 1 << 13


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


def _f64(x: ArrayLike) -> FloatArray:
    return np.ascontiguousarray(x, dtype=np.float64)


def distinct_times(t_s: FloatArray) -> FloatArray:
    """The distinct times of a non-decreasing array, in order (the output times, step 1)."""
    from ldvtool.core import _pipeline_kernels as kernels

    t = _f64(t_s)
    out = np.empty(len(t))
    m = kernels.distinct_times(t, out)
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
    from ldvtool.core import _pipeline_kernels as kernels

    t_out = _f64(t_out_s)
    t = _f64(t_s)
    K = len(t_out)
    values = np.zeros((K, n_beams))
    available = np.zeros((K, n_beams), dtype=bool)
    if K == 0 or len(t) == 0:
        return values, available
    kernels.values_block(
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
    robust_sigma_mm_s: FloatArray | None = None,
) -> tuple[FloatArray, BoolArray, IntArray]:
    """Twists at the output times ``t_out`` from the samples (the module's definition).

    The output rows are solved in blocks of ``block_rows``, each from the samples within
    ``2 max_gap_s`` of its times (the only ones its values can depend on), in ``n_parts``
    jobs of ``pool`` when one is given. Returns ``(twist (K, 6), ok (K,), n_used (K,))``; the
    twist is a view of a (6, K) array (columns contiguous, as the twist writers want them).
    With ``robust_sigma_mm_s`` each block is solved by :func:`beam_values_at` and
    :func:`~ldvtool.core.robust.solve_rows_robust` instead (in one job).
    """
    from ldvtool.core._pipeline_kernels import apply_rows, solve_block

    K = len(t_out)
    N = solver.n_beams
    reach = 2.0 * max_gap_s
    block_rows = max(1, int(block_rows))
    if robust_sigma_mm_s is not None:
        from ldvtool.core.robust import solve_rows_robust

        parts = []
        for a in range(0, K, block_rows):
            b = min(K, a + block_rows)
            w = slice(*_window(t, t_out[a], t_out[b - 1], reach))
            values, avail = beam_values_at(t_out[a:b], t[w], bi[w], v[w], valid[w], N, max_gap_s)
            parts.append(solve_rows_robust(values, avail, solver, robust_sigma_mm_s))
        return _joined(parts)
    out_t = np.empty((6, K))
    ok = np.zeros(K, dtype=bool)
    n_used = np.empty(K, dtype=np.int64)
    P_full = solver.matrix_for(solver.full_code)
    have_full = P_full is not None
    P = P_full if P_full is not None else np.zeros((6, N))
    gap = float(max_gap_s)

    def run(q0: int, q1: int) -> list[tuple[IntArray, IntArray, FloatArray]]:
        rests = []
        for a in range(q0, q1, block_rows):
            b = min(q1, a + block_rows)
            s_lo, s_hi = _window(t, t_out[a], t_out[b - 1], reach)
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


def _window(t: FloatArray, t_first: float, t_last: float, reach: float) -> tuple[int, int]:
    """The samples ``[s_lo, s_hi)`` of the sorted times ``t`` within ``reach`` of
    ``[t_first, t_last]``."""
    s_lo = int(np.searchsorted(t, t_first - reach, side="left"))
    return s_lo, int(np.searchsorted(t, t_last + reach, side="right"))


def _joined(
    parts: list[tuple[FloatArray, BoolArray, IntArray]],
) -> tuple[FloatArray, BoolArray, IntArray]:
    """Consecutive ``(twist, ok, n_used)`` blocks as one."""
    if len(parts) == 1:
        return parts[0]
    twist, ok, n_used = (np.concatenate([p[i] for p in parts]) for i in range(3))
    return twist, ok, n_used


def solve_samples(
    samples: BeamSamples,
    rig: Rig,
    max_gap_s: float,
    chunk_rows: int = 1 << 16,
    fast: bool = True,
    threads: int | None = None,
    robust_sigma_mm_s: ArrayLike | None = None,
) -> TwistSeries:
    """The whole pipeline on in-memory samples (in blocks of output rows); see the module
    docstring.

    Returns a :class:`TwistSeries` with one row per distinct sample time and its ``n_used``,
    the number of beams used in each row. ``fast=False`` computes the same numbers with
    :func:`beam_values_at` and :func:`~ldvtool.core.solver.solve_rows` on all the samples (to
    check); ``threads`` (default 1, at most the number of CPUs) does not change the result.
    ``robust_sigma_mm_s``: see :class:`InterpolationPipeline`.
    """
    pipe = InterpolationPipeline(
        rig, max_gap_s, fast=fast, threads=threads, robust_sigma_mm_s=robust_sigma_mm_s
    )
    if len(samples) == 0:
        return concatenate_series([], rig.origin_mm)
    t = _f64(samples.t_s)
    bi = rig.rows_of(samples.beam)
    v = _f64(samples.velocity_mm_s)
    valid = np.ascontiguousarray(samples.valid, dtype=np.bool_)
    t_out = distinct_times(t)
    if fast or pipe.robust_sigma_mm_s is not None:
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
                pipe.robust_sigma_mm_s,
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
        twist, ok, n_used = _joined(parts)
    return TwistSeries(t_out, twist, rig.origin_mm, ok, n_used=n_used)


def concatenate_series(parts: list[TwistSeries], origin_mm: ArrayLike) -> TwistSeries:
    """Join consecutive :class:`TwistSeries`, with their ``n_used`` (0 for a part without)."""
    parts = [p for p in parts if len(p)]
    if not parts:
        return TwistSeries(
            np.zeros(0),
            np.zeros((0, 6)),
            np.asarray(origin_mm),
            np.zeros(0, bool),
            n_used=np.zeros(0, dtype=np.int64),
        )
    return TwistSeries(
        np.concatenate([p.t_s for p in parts]),
        np.concatenate([p.twist for p in parts]),
        np.asarray(origin_mm),
        np.concatenate([p.ok for p in parts]),
        n_used=np.concatenate(
            [p.n_used if p.n_used is not None else np.zeros(len(p), np.int64) for p in parts]
        ),
    )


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
        Use the compiled single pass (False: :func:`beam_values_at` and
        :func:`~ldvtool.core.solver.solve_rows`; the same results, only to check that).
    threads:
        Solve large releases in this many threads (default 1; at most the number of CPUs);
        the result does not depend on it.
    robust_sigma_mm_s:
        ``None`` (default): least squares on every row. Otherwise the beam noise 1-sigma
        (scalar or (N,) in the rig's beam order, mm/s) for the robust solve of the rows with
        more than six beams (:func:`~ldvtool.core.robust.solve_rows_robust`): a beam whose value
        does not fit the others is left out, and ``n_used`` does not count it. Rows of six
        beams or fewer give the same results as without.
    """

    def __init__(
        self,
        rig: Rig,
        max_gap_s: float,
        fast: bool = True,
        threads: int | None = None,
        robust_sigma_mm_s: ArrayLike | None = None,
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
        self.robust_sigma_mm_s: FloatArray | None = None
        if robust_sigma_mm_s is not None:
            sig = np.broadcast_to(np.asarray(robust_sigma_mm_s, dtype=np.float64), (rig.n_beams,))
            if not np.all(np.isfinite(sig)) or np.any(sig <= 0):
                raise ValueError("robust_sigma_mm_s must be finite and positive")
            self.robust_sigma_mm_s = sig.copy()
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

    @property
    def buffered_samples(self) -> int:
        """Samples held in memory now."""
        return len(self._t)

    def push(self, chunk: BeamSamples) -> TwistSeries:
        """Add samples (continuing in time order) and return the twists now final.

        Raises :class:`~ldvtool.errors.UnknownBeamError` for a beam id the rig does not have.
        """
        if len(chunk):
            self.rows_in += len(chunk)
            bi = self.rig.rows_of(chunk.beam)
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
        if self.fast or self.robust_sigma_mm_s is not None:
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
                self.robust_sigma_mm_s,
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
        return TwistSeries(t_out, twist, self.rig.origin_mm, ok, n_used=n_used)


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
