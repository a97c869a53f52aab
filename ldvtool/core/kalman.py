"""Recursive twist estimation: a Kalman filter over the twist and a fixed-interval smoother.

The paper's pipeline (Sec. 3.5) waits five slots to interpolate every beam at each sample time.
The filter here instead updates the twist with each scalar beam sample the moment it arrives,
using that beam's row ``a_i`` of A(c) as the measurement model::

    z_k = a_i(k)^T X(t_k) + e_k,      e_k ~ N(0, sigma_i^2)

so it gives one estimate per sample with no added latency, and its covariance.

Process models (per DOF, the six DOFs independent a priori)
------------------------------------------------------------
- ``"cv"`` (constant velocity): the state is the twist X (6), a random walk,
  ``dX/dt = n(t)`` with white noise of power spectral density ``q`` (units (rad/s)^2/s for w,
  (mm/s)^2/s for v). Discrete process noise ``Q = q dt``.
- ``"ca"`` (constant acceleration, the default): the state is ``(X, dX/dt)`` (12), the twist's
  rate is a random walk, ``d^2X/dt^2 = n(t)`` with PSD ``q`` ((rad/s^2)^2/s, (mm/s^2)^2/s).
  ``Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]``.

Tuning. :func:`process_noise_from_motion` derives ``q`` from the motion one expects: twist
components of typical size ``W`` (rad/s) and ``V`` (mm/s) that change over a bandwidth ``f``
(Hz). With ``omega = 2 pi f``, a random walk of PSD ``q`` drifts by ``sqrt(q / omega)`` over
the time ``1 / omega`` in which the motion changes; matching that to the expected change of the
modelled random-walk quantity over that time (``W`` for the twist itself in the CV model,
``W omega`` for its rate in the CA model) gives ``q = W^2 omega`` (CV) and ``q = W^2 omega^3``
(CA), and the same with ``V`` for the linear components. The defaults, ``W = 1 rad/s``,
``V = 300 mm/s``, ``f = 0.5 Hz``, describe an object moved by hand, as in the paper's six
motion patterns (a few back-and-forth cycles in 10 s, peak rates near 1 rad/s and 300 mm/s).
Faster motion needs a larger ``f`` (the filter then follows it more closely and averages less
noise); slower motion, a smaller one. The beam noise ``sigma`` must be the real one:
:func:`estimate_beam_noise` measures it from a recording.

Outliers (speckle spikes). A sample whose innovation ``nu = z - a^T x`` exceeds ``gate``
standard deviations (``nu^2 > gate^2 S``) is not used, unless the same beam's previous sample
was rejected too and the two agree within ``gate * sqrt(2) * sigma``: speckle spikes do not
repeat themselves, so two agreeing samples mean that the motion changed faster than the model
expected. Within the gate, innovations beyond ``huber`` standard deviations are clipped to it
(a Huber-type update), so that a small spike that passes the gate moves the estimate little.
After ``2 N`` rejections in a row (N beams) the next sample is accepted whatever its
innovation. Samples marked invalid are skipped.

Smoother. The Rauch-Tung-Striebel fixed-interval smoother is computed in its modified
Bryson-Frazier form (no matrix inverse per step) over blocks: each block is smoothed with a
look-ahead of ``lookahead_s`` seconds of later samples, whose influence on the block decays
exponentially with the filter's time constant, so the result equals the whole-recording
smoother to rounding while memory stays bounded.

Speed. The per-sample recursions are sequential by nature; they run as compiled loops
(numba, compiled on first use and cached) over preallocated arrays, and the smoother's
backward pass of one block runs on a second thread while the filter goes on with the next.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ldvtool._arrays import FloatArray

#: Number of twist components.
NDOF = 6


def process_noise_from_motion(
    model: str = "ca", w_rad_s: float = 1.0, v_mm_s: float = 300.0, bandwidth_hz: float = 0.5
) -> FloatArray:
    """Process-noise PSD per DOF (6,) for the expected motion (see the module docstring).

    Parameters
    ----------
    model:
        ``"cv"`` or ``"ca"``.
    w_rad_s, v_mm_s:
        Typical size of the angular (rad/s) and linear (mm/s) velocity components.
    bandwidth_hz:
        How fast the motion changes, Hz.

    Returns
    -------
    (6,) PSD: ``(rad/s)^2/s`` and ``(mm/s)^2/s`` (CV) or ``(rad/s^2)^2/s`` and
    ``(mm/s^2)^2/s`` (CA).
    """
    if model not in ("cv", "ca"):
        raise ValueError(f"model must be 'cv' or 'ca', got {model!r}")
    for name, val in (("w_rad_s", w_rad_s), ("v_mm_s", v_mm_s), ("bandwidth_hz", bandwidth_hz)):
        if not (math.isfinite(val) and val > 0):
            raise ValueError(f"{name} must be finite and positive, got {val}")
    omega = 2 * math.pi * bandwidth_hz
    power = 1 if model == "cv" else 3
    scale = omega**power
    return np.array([w_rad_s**2 * scale] * 3 + [v_mm_s**2 * scale] * 3, dtype=np.float64)


@dataclass(frozen=True)
class KalmanSettings:
    """Settings of :class:`TwistKalman` and :func:`smooth`.

    Attributes
    ----------
    model:
        ``"ca"`` (constant acceleration, default) or ``"cv"`` (constant velocity).
    process_psd:
        (6,) process-noise PSD per DOF; ``None`` takes :func:`process_noise_from_motion`.
    gate:
        Innovation test threshold in standard deviations (``inf`` disables rejection).
    huber:
        Innovations beyond this many standard deviations (but within the gate) are clipped to
        it before the update (``inf``: plain Kalman update).
    initial_sigma:
        (2,) prior 1-sigma of the twist: rad/s for w and mm/s for v. The rates' prior is that
        divided by 0.1 s.
    lookahead_s:
        Smoother look-ahead beyond each block, s: many times the filter's time constant (tens
        of milliseconds for the defaults), so that cutting the recording into blocks changes
        nothing measurable.
    block_samples:
        Smallest smoother block, in samples; a block also spans at least twice the look-ahead
        (working memory: about 0.7 kB per sample of block plus look-ahead, twice).
    """

    model: str = "ca"
    process_psd: tuple[float, ...] | None = None
    gate: float = 5.0
    huber: float = 3.0
    initial_sigma: tuple[float, float] = (10.0, 3000.0)
    lookahead_s: float = 3.0
    block_samples: int = 65536

    def __post_init__(self) -> None:
        if self.model not in ("cv", "ca"):
            raise ValueError(f"model must be 'cv' or 'ca', got {self.model!r}")
        if self.process_psd is not None:
            q = np.asarray(self.process_psd, dtype=np.float64)
            if q.shape != (NDOF,) or not np.all(np.isfinite(q)) or np.any(q <= 0):
                raise ValueError("process_psd must be 6 finite positive numbers")
        if not (self.gate > 0):
            raise ValueError(f"gate must be positive, got {self.gate}")
        if not (self.huber > 0):
            raise ValueError(f"huber must be positive, got {self.huber}")
        if not (self.lookahead_s >= 0 and math.isfinite(self.lookahead_s)):
            raise ValueError("lookahead_s must be finite and >= 0")
        if self.block_samples < 16:
            raise ValueError("block_samples must be at least 16")

    @property
    def order(self) -> int:
        return 1 if self.model == "cv" else 2

    @property
    def n_states(self) -> int:
        return NDOF * self.order

    def psd(self) -> FloatArray:
        if self.process_psd is None:
            return process_noise_from_motion(self.model)
        return np.asarray(self.process_psd, dtype=np.float64)

    def prior(self) -> tuple[FloatArray, FloatArray]:
        """Initial state (n,) and covariance (n, n)."""
        n = self.n_states
        sw, sv = self.initial_sigma
        var = [sw**2] * 3 + [sv**2] * 3
        if self.order == 2:
            var += [(sw / 0.1) ** 2] * 3 + [(sv / 0.1) ** 2] * 3
        return np.zeros(n), np.diag(np.asarray(var, dtype=np.float64))


# --------------------------------------------------------------------------- compiled kernels


def _kernels() -> dict[str, Any]:
    """The compiled kernels (:mod:`ldvtool.core._kalman_kernels`, cached on disk by numba)."""
    global _KERNELS
    if _KERNELS is None:
        from ldvtool.core import _kalman_kernels as k

        _KERNELS = {"forward": k.forward, "backward": k.backward}
    return _KERNELS


_KERNELS: dict[str, Any] | None = None


# --------------------------------------------------------------------------- public API


@dataclass
class FilterResult:
    """Estimates at every input sample time.

    What :func:`kalman_filter` returns, for the filter and for the smoother alike.

    Attributes
    ----------
    t_s:
        (M,) sample times, s.
    twist:
        (M, 6) estimated twist right after each sample (rad/s, mm/s) at the rig origin.
    covariance:
        (M, 6, 6) covariance of each estimate (None when not asked for).
    used:
        (M,) True where the sample updated the estimate (False: invalid, rejected or, for the
        smoother, the same flags as the filter).
    n_rejected:
        Samples rejected by the innovation test.
    n_invalid:
        Samples skipped because they were marked invalid.
    """

    t_s: FloatArray
    twist: FloatArray
    covariance: FloatArray | None
    used: NDArray[np.bool_]
    n_rejected: int = 0
    n_invalid: int = 0


def _prepare(
    A: ArrayLike,
    rows: ArrayLike,
    t_s: ArrayLike,
    z: ArrayLike,
    valid: ArrayLike | None,
    sigma: ArrayLike,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, NDArray[np.bool_], NDArray[np.int64]]:
    A_ = np.asarray(A, dtype=np.float64)
    if A_.ndim != 2 or A_.shape[1] != NDOF:
        raise ValueError(f"A must have shape (N, 6), got {A_.shape}")
    idx = np.asarray(rows, dtype=np.int64).reshape(-1)
    t = np.ascontiguousarray(t_s, dtype=np.float64).reshape(-1)
    zz = np.ascontiguousarray(z, dtype=np.float64).reshape(-1)
    if not (idx.shape == t.shape == zz.shape):
        raise ValueError("rows, t_s and z must have the same length")
    if idx.size and (idx.min() < 0 or idx.max() >= A_.shape[0]):
        raise ValueError("rows must index rows of A")
    use = (
        np.ones(t.shape, dtype=bool) if valid is None else np.asarray(valid, dtype=bool).reshape(-1)
    )
    if use.shape != t.shape:
        raise ValueError("valid must have the same length as t_s")
    sig = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (A_.shape[0],))
    if not np.all(np.isfinite(sig)) or np.any(sig <= 0):
        raise ValueError("beam noise sigma must be finite and positive")
    use = use & np.isfinite(zz)
    if t.size > 1 and np.any(np.diff(t) < 0):
        raise ValueError("sample times must be non-decreasing")
    H = np.ascontiguousarray(A_[idx])
    r = np.ascontiguousarray((sig**2)[idx])
    return t, H, zz, r, use, np.ascontiguousarray(idx)


class TwistKalman:
    """Causal twist filter, fed sample by sample or block by block (see the module docstring).

    Parameters
    ----------
    A:
        (N, 6) measurement matrix at the computation origin.
    sigma_mm_s:
        Beam noise 1-sigma, mm/s: scalar or (N,).
    settings:
        :class:`KalmanSettings`.

    Feeding consecutive blocks gives exactly the same estimates as one call on their
    concatenation.
    """

    def __init__(
        self, A: ArrayLike, sigma_mm_s: ArrayLike = 1.0, settings: KalmanSettings | None = None
    ) -> None:
        self.A = np.asarray(A, dtype=np.float64)
        n_beams = self.A.shape[0]
        self.sigma = np.broadcast_to(np.asarray(sigma_mm_s, dtype=np.float64), (n_beams,)).copy()
        self.settings = settings or KalmanSettings()
        self.x, self.P = self.settings.prior()
        self.t_last_s = np.array([np.nan])
        # [0]: rejections in a row; [1 + i]: 1 if beam i's last sample was rejected
        self._reject_run = np.zeros(1 + n_beams, dtype=np.int64)
        self._rejected_z = np.zeros(n_beams)
        self._q = self.settings.psd()
        self.n_rejected = 0
        self.n_invalid = 0

    @property
    def max_reject(self) -> int:
        return 2 * self.A.shape[0]

    def _run(
        self,
        t: FloatArray,
        H: FloatArray,
        z: FloatArray,
        r: FloatArray,
        use: NDArray[np.bool_],
        idx: NDArray[np.int64],
        out_x: FloatArray,
        out_cov: FloatArray,
        out_ok: NDArray[np.bool_],
        want_cov: bool,
        store: tuple[Any, ...] | None,
    ) -> int:
        if store is None:
            e1, e2, e3 = np.empty(0), np.empty((0, 0)), np.empty((0, 0, 0))
            store = (e2, e3, e1, e1, np.empty(0, dtype=bool))
        n_rej = _kernels()["forward"](
            t, H, z, r, use, self.x, self.P, self.t_last_s, self._q, self.settings.order,
            float(self.settings.gate), float(self.settings.huber), self.max_reject,
            self._reject_run, idx, self._rejected_z,
            out_x, out_cov, out_ok, want_cov, store[0].size > 0, *store,
        )  # fmt: skip
        self.n_rejected += int(n_rej)
        return int(n_rej)

    def update(
        self,
        rows: ArrayLike,
        t_s: ArrayLike,
        z_mm_s: ArrayLike,
        valid: ArrayLike | None = None,
        covariance: bool = True,
    ) -> FilterResult:
        """Process a block of samples: rows of A, times (s), velocities (mm/s), valid flags.

        ``covariance=False`` skips the (M, 6, 6) covariance output (faster).
        """
        t, H, z, r, use, idx = _prepare(self.A, rows, t_s, z_mm_s, valid, self.sigma)
        last = self.t_last_s[0]
        if t.size and not math.isnan(last) and t[0] < last:
            raise ValueError(f"sample time {t[0]} s is before the previous sample's {last} s")
        m = t.size
        out_x = np.empty((m, NDOF))
        out_cov = np.empty((m, NDOF, NDOF) if covariance else (0, NDOF, NDOF))
        out_ok = np.empty(m, dtype=bool)
        n_rej = self._run(t, H, z, r, use, idx, out_x, out_cov, out_ok, covariance, None)
        n_inv = int(np.count_nonzero(~use))
        self.n_invalid += n_inv
        return FilterResult(t, out_x, out_cov if covariance else None, out_ok, n_rej, n_inv)


def kalman_filter(
    A: ArrayLike,
    rows: ArrayLike,
    t_s: ArrayLike,
    z_mm_s: ArrayLike,
    valid: ArrayLike | None = None,
    sigma_mm_s: ArrayLike = 1.0,
    settings: KalmanSettings | None = None,
    covariance: bool = True,
    *,
    smoother: bool = False,
) -> FilterResult:
    """Filter a whole sample sequence at once (see :class:`TwistKalman`), or with
    ``smoother=True`` smooth it (see :class:`FixedIntervalSmoother`; :func:`smooth`).

    Parameters
    ----------
    A:
        (N, 6) measurement matrix at the computation origin.
    rows:
        (M,) row of A (beam index, not id) of each sample.
    t_s, z_mm_s:
        (M,) sample times (s, non-decreasing) and beam velocities (mm/s).
    valid:
        (M,) False for samples to skip.
    sigma_mm_s:
        Beam noise 1-sigma, scalar or (N,), mm/s.
    covariance:
        Also return the (M, 6, 6) covariance of every estimate.
    smoother:
        Forward filter plus backward (Rauch-Tung-Striebel) pass: the fixed-interval smoother.
    """
    if not smoother:
        return TwistKalman(A, sigma_mm_s, settings).update(rows, t_s, z_mm_s, valid, covariance)
    sm = FixedIntervalSmoother(A, sigma_mm_s, settings, covariance)
    parts = [sm.push(rows, t_s, z_mm_s, valid), sm.finish()]
    cov = None
    if covariance:
        cov = np.concatenate([p.covariance for p in parts if p.covariance is not None])
    return FilterResult(
        np.concatenate([p.t_s for p in parts]),
        np.concatenate([p.twist for p in parts]),
        cov,
        np.concatenate([p.used for p in parts]),
        sm.n_rejected,
        sm.n_invalid,
    )


#: The fixed-interval smoother over a whole sample sequence: :func:`kalman_filter` with
#: ``smoother=True`` (same parameters).
smooth = functools.partial(kalman_filter, smoother=True)


class FixedIntervalSmoother:
    """The fixed-interval (RTS) smoother, fed block by block with bounded memory.

    Samples are filtered forward as they come; every ``settings.block_samples`` samples, once
    ``settings.lookahead_s`` of later samples have arrived too, the block is smoothed by a
    backward pass over the block and its look-ahead, on a worker thread while the filter goes
    on. :meth:`push` returns the smoothed estimates that became final, :meth:`finish` the rest.

    Parameters are those of :class:`TwistKalman`.
    """

    def __init__(
        self,
        A: ArrayLike,
        sigma_mm_s: ArrayLike = 1.0,
        settings: KalmanSettings | None = None,
        covariance: bool = True,
    ) -> None:
        self.kf = TwistKalman(A, sigma_mm_s, settings)
        self.settings = self.kf.settings
        self.covariance = covariance
        self._buf: list[Any] = [
            np.empty(0),
            np.empty((0, NDOF)),
            np.empty(0),
            np.empty(0),
            np.empty(0, dtype=np.int64),
        ]
        self._use = np.empty(0, dtype=bool)
        self.n_invalid = 0
        self._pool: list[tuple[Any, ...]] = []

    @property
    def n_rejected(self) -> int:
        return self.kf.n_rejected

    def push(
        self, rows: ArrayLike, t_s: ArrayLike, z_mm_s: ArrayLike, valid: ArrayLike | None = None
    ) -> FilterResult:
        """Add samples; return the smoothed estimates of the blocks that became complete."""
        t, H, z, r, use, idx = _prepare(self.kf.A, rows, t_s, z_mm_s, valid, self.kf.sigma)
        if t.size and self._buf[0].size and t[0] < self._buf[0][-1]:
            raise ValueError(f"sample time {t[0]} s is before the previous sample's")
        self.n_invalid += int(np.count_nonzero(~use))
        new = (t, H, z, r, idx)
        self._buf = [np.concatenate([a, b]) for a, b in zip(self._buf, new, strict=True)]
        self._use = np.concatenate([self._use, use])
        return self._process(final=False)

    def finish(self) -> FilterResult:
        """Smooth what is left (the end of the recording has no look-ahead)."""
        return self._process(final=True)

    def _buffers(self, cap: int) -> tuple[Any, ...]:
        n = self.settings.n_states
        return (
            np.empty((cap, NDOF)),
            np.empty((cap, NDOF, n)),
            np.ones(cap),
            np.zeros(cap),
            np.zeros(cap, dtype=bool),
        )

    def _process(self, final: bool) -> FilterResult:
        from concurrent.futures import Future, ThreadPoolExecutor

        cfg = self.settings
        t, H, z, r, idx = self._buf
        use = self._use
        m = t.size
        spans = []
        start = 0
        while start < m:
            stop = min(start + cfg.block_samples, m)
            # a block spans at least twice the look-ahead, so that recomputing the look-ahead
            # costs at most half as much again
            stop = max(stop, min(m, int(np.searchsorted(t, t[start] + 2 * cfg.lookahead_s))))
            if stop == m and not final:
                break  # wait for a full block
            ahead = int(np.searchsorted(t, t[stop - 1] + cfg.lookahead_s, side="right"))
            if ahead >= m and not final:
                break  # wait for the look-ahead
            spans.append((start, stop, max(stop, min(ahead, m))))
            start = stop
        done = start
        cov = self.covariance
        out_x = np.empty((done, NDOF))
        out_cov = np.empty((done, NDOF, NDOF) if cov else (0, NDOF, NDOF))
        out_ok = np.empty(done, dtype=bool)
        if not spans:
            return FilterResult(t[:0], out_x, out_cov if cov else None, out_ok, 0, 0)
        cap = max(c - a for a, _, c in spans)
        while len(self._pool) < 2 or self._pool[0][0].shape[0] < cap:
            self._pool = [self._buffers(cap), self._buffers(cap)]
        n = cfg.n_states
        no_cov = np.empty((0, NDOF, NDOF))
        fx = np.empty((cap, NDOF))
        fok = np.empty(cap, dtype=bool)
        backward = _kernels()["backward"]
        kf = self.kf
        rejected_before = kf.n_rejected

        def run_backward(span: tuple[int, int, int], buf: tuple[Any, ...]) -> None:
            a, b, c = span
            ms = c - a
            backward(
                t[a:c], H[a:c], cfg.order, *(arr[:ms] for arr in buf), np.zeros(n),
                np.zeros((n, n)), out_x[a:b], out_cov[a:b] if cov else no_cov, b - a, cov,
            )  # fmt: skip
            out_ok[a:b] = buf[4][: b - a]

        pending: Future[None] | None = None
        with ThreadPoolExecutor(max_workers=1) as executor:
            for k, (a, b, c) in enumerate(spans):
                # pool[k % 2] was last used by block k - 2, whose backward pass has finished
                buf = self._pool[k % 2]
                checkpoint: tuple[Any, ...] = ()
                for lo, hi, off in ((a, b, 0), (b, c, b - a)):
                    if hi > lo:
                        part = tuple(arr[off : off + hi - lo] for arr in buf)
                        kf._run(t[lo:hi], H[lo:hi], z[lo:hi], r[lo:hi], use[lo:hi], idx[lo:hi],
                                fx[off:], no_cov, fok[off:], False, part)  # fmt: skip
                    if off == 0:
                        checkpoint = (kf.x.copy(), kf.P.copy(), kf.t_last_s.copy(),
                                      kf._reject_run.copy(), kf._rejected_z.copy(),
                                      kf.n_rejected)  # fmt: skip
                if pending is not None:
                    pending.result()
                pending = executor.submit(run_backward, (a, b, c), buf)
                (kf.x, kf.P, kf.t_last_s, kf._reject_run, kf._rejected_z,
                 kf.n_rejected) = checkpoint  # fmt: skip
            if pending is not None:
                pending.result()
        n_inv = int(np.count_nonzero(~use[:done]))
        res = FilterResult(
            t[:done].copy(), out_x, out_cov if cov else None, out_ok,
            kf.n_rejected - rejected_before, n_inv,
        )  # fmt: skip
        self._buf = [arr[done:] for arr in self._buf]
        self._use = use[done:]
        return res


def estimate_beam_noise(
    rows: ArrayLike,
    z_mm_s: ArrayLike,
    n_beams: int,
    valid: ArrayLike | None = None,
    floor_mm_s: float = 0.01,
) -> FloatArray:
    """Robust per-beam noise estimate (N,), mm/s, from each beam's own sample sequence.

    For a motion that is smooth on the scale of a beam's sampling interval, the second
    difference of a beam's samples is dominated by the noise, with variance ``6 sigma^2``; its
    median absolute deviation (times 1.4826) is immune to speckle spikes. Beams with fewer than
    10 valid samples get the median of the others. The result is at least ``floor_mm_s``
    (0.01 mm/s, below any real LDV's noise), so that noise-free synthetic data do not make the
    outlier tests reject the motion's own curvature.
    """
    idx = np.asarray(rows, dtype=np.int64).reshape(-1)
    zz = np.asarray(z_mm_s, dtype=np.float64).reshape(-1)
    ok = (
        np.ones(idx.shape, dtype=bool)
        if valid is None
        else np.asarray(valid, dtype=bool).reshape(-1)
    )
    ok &= np.isfinite(zz)
    est = np.full(n_beams, np.nan)
    for b in range(n_beams):
        seq = zz[(idx == b) & ok]
        if seq.size >= 10:
            d2 = np.diff(seq, 2)
            mad = np.median(np.abs(d2 - np.median(d2)))
            est[b] = 1.4826 * mad / math.sqrt(6.0)
    good = np.isfinite(est) & (est > 0)
    fill = float(np.median(est[good])) if np.any(good) else 1.0
    est[~good] = fill
    return np.maximum(est, floor_mm_s)


__all__ = [
    "FilterResult",
    "KalmanSettings",
    "TwistKalman",
    "estimate_beam_noise",
    "kalman_filter",
    "process_noise_from_motion",
    "smooth",
]
