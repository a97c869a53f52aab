"""A causal speckle-spike test on each beam's own samples, for the paper's pipeline.

A 6-beam rig has no redundancy at an instant, so a spike cannot be seen in the solve's
residual. It can be seen in time: a beam's velocity changes smoothly between its samples, so
each sample is compared with the straight-line extrapolation of the beam's two previous
accepted samples. The extrapolation error of white noise of 1-sigma ``sigma`` is
``sigma * sqrt(1 + (1 + a)^2 + a^2)`` for a step ``a`` (in units of the previous interval;
``sqrt(6)`` for evenly spaced samples); the motion's curvature adds ``h a (1 + a)``, with ``h``
(half the second derivative times the interval squared) taken from the extrapolation errors
of the last two accepted samples (the smaller, so that one sample cannot widen the test, less
what the noise alone would give). A sample further than ``threshold`` times the noise term plus the
curvature term from the prediction is marked invalid, so that the pipeline leaves it out
(interpolating across it, as across a detected dropout). When three rejected samples in a row
lie on one line (the third passing the same extrapolation test from the two before it), the
motion really changed, since random spikes do not line up: the third is accepted and the
beam's history starts again from the last two.

A beam's first two samples cannot be tested: they are left out, and the history starts with
the first three consecutive samples that lie on one line. The test is causal (it needs no later
sample), so ``replay`` and ``measure`` flag the same samples, and it runs as a compiled loop.
Only samples that fail the test after the start are counted as rejected.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ldvtool.core.model import BeamRows
from ldvtool.core.samples import BeamSamples

_KERNEL: Any = None


def _kernel() -> Any:
    global _KERNEL
    if _KERNEL is None:
        import numba

        @numba.njit(cache=True, nogil=True)
        def run(
            t: Any, rows: Any, v: Any, valid: Any, sigma: Any, thr: float,
            h_t: Any, h_v: Any, h_n: Any, h_c: Any, h_e: Any, rej_t: Any, rej_v: Any, rej_n: Any,
            out_valid: Any,
        ) -> int:  # fmt: skip
            n_rej = 0
            for k in range(t.shape[0]):
                b = rows[k]
                if not valid[k] or math.isnan(v[k]):
                    out_valid[k] = False
                    continue
                if h_n[b] < 2:
                    # nothing to extrapolate from yet: the first samples wait for a third
                    # that lies on their line (below) before any is vouched for
                    h_t[b, 0] = h_t[b, 1]
                    h_v[b, 0] = h_v[b, 1]
                    h_t[b, 1] = t[k]
                    h_v[b, 1] = v[k]
                    h_n[b] += 1
                    out_valid[k] = False
                    continue
                dt1 = h_t[b, 1] - h_t[b, 0]
                a = (t[k] - h_t[b, 1]) / dt1 if dt1 > 0.0 else 0.0
                pred = h_v[b, 1] + (h_v[b, 1] - h_v[b, 0]) * a
                # noise of the extrapolation, plus the motion's own curvature seen last time
                tol = thr * sigma[b] * math.sqrt(1.0 + (1.0 + a) ** 2 + a * a)
                tol += h_c[b] * a * (1.0 + a)
                err = abs(v[k] - pred)
                accept = err <= tol
                restart = False
                if h_n[b] == 2:
                    # the start: three samples on one line establish the history; otherwise
                    # drop the oldest and wait for the next
                    if accept:
                        h_n[b] = 3
                    else:
                        h_t[b, 0] = h_t[b, 1]
                        h_v[b, 0] = h_v[b, 1]
                        h_t[b, 1] = t[k]
                        h_v[b, 1] = v[k]
                        out_valid[k] = False
                        continue
                if not accept and rej_n[b] >= 2:
                    # a third rejected sample on the line of the two before it: the motion
                    # really changed (random spikes do not line up); restart from them
                    dr = rej_t[b, 1] - rej_t[b, 0]
                    ar = (t[k] - rej_t[b, 1]) / dr if dr > 0.0 else 0.0
                    pr = rej_v[b, 1] + (rej_v[b, 1] - rej_v[b, 0]) * ar
                    tol_r = thr * sigma[b] * math.sqrt(1.0 + (1.0 + ar) ** 2 + ar * ar)
                    if abs(v[k] - pr) <= tol_r:
                        accept = True
                        restart = True
                if accept:
                    rej_n[b] = 0
                    if restart:
                        h_t[b, 1] = rej_t[b, 1]
                        h_v[b, 1] = rej_v[b, 1]
                        h_c[b] = 0.0
                        h_e[b] = 0.0
                    elif a > 0.0:
                        # half the second derivative times the step squared, from this sample;
                        # the smaller of the last two, so that one sample cannot widen the test
                        raw = err / (a * (1.0 + a))
                        # less what the noise alone gives (its 2-sigma at a = 1)
                        h_c[b] = max(0.0, min(raw, h_e[b]) - math.sqrt(6.0) * sigma[b])
                        h_e[b] = raw
                    h_t[b, 0] = h_t[b, 1]
                    h_v[b, 0] = h_v[b, 1]
                    h_t[b, 1] = t[k]
                    h_v[b, 1] = v[k]
                    out_valid[k] = True
                else:
                    rej_t[b, 0] = rej_t[b, 1]
                    rej_v[b, 0] = rej_v[b, 1]
                    rej_t[b, 1] = t[k]
                    rej_v[b, 1] = v[k]
                    rej_n[b] = min(rej_n[b] + 1, 2)
                    out_valid[k] = False
                    n_rej += 1
            return n_rej

        _KERNEL = run
    return _KERNEL


class Despiker:
    """Flags speckle spikes in a stream of beam samples (see the module docstring).

    Parameters
    ----------
    beam_ids:
        The rig's beam ids.
    sigma_mm_s:
        Beam noise 1-sigma, scalar or one per beam (in ``beam_ids`` order), mm/s.
    threshold:
        Test threshold in standard deviations of the prediction error.
    """

    def __init__(
        self, beam_ids: ArrayLike, sigma_mm_s: ArrayLike = 1.0, threshold: float = 5.0
    ) -> None:
        self._rows = BeamRows(beam_ids)
        n = self._rows.n
        sig = np.broadcast_to(np.asarray(sigma_mm_s, dtype=np.float64), (n,))
        if not np.all(np.isfinite(sig)) or np.any(sig <= 0):
            raise ValueError("sigma_mm_s must be finite and positive")
        if not (math.isfinite(threshold) and threshold > 0):
            raise ValueError(f"threshold must be a positive number, got {threshold}")
        self.sigma = np.ascontiguousarray(sig, dtype=np.float64)
        self.threshold = float(threshold)
        self._h_t = np.zeros((n, 2))
        self._h_v = np.zeros((n, 2))
        self._h_n = np.zeros(n, dtype=np.int64)
        self._h_c = np.zeros(n)
        self._h_e = np.zeros(n)
        self._rej_t = np.zeros((n, 2))
        self._rej_v = np.zeros((n, 2))
        self._rej_n = np.zeros(n, dtype=np.int64)
        self.n_rejected = 0

    def apply(self, block: BeamSamples) -> BeamSamples:
        """The block with the spikes it finds marked ``valid = False`` (a new object).

        Raises :class:`~ldvtool.errors.UnknownBeamError` for a beam id not in ``beam_ids``.
        """
        if len(block) == 0:
            return block
        out_valid = np.empty(len(block), dtype=np.bool_)
        n = _kernel()(
            np.ascontiguousarray(block.t_s), self._rows(block.beam),
            np.ascontiguousarray(block.velocity_mm_s), np.ascontiguousarray(block.valid),
            self.sigma, self.threshold, self._h_t, self._h_v, self._h_n, self._h_c, self._h_e,
            self._rej_t, self._rej_v, self._rej_n, out_valid,
        )  # fmt: skip
        self.n_rejected += int(n)
        return BeamSamples(block.t_s, block.beam, block.velocity_mm_s, out_valid)
