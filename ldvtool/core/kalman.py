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

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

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
    """Compile (once, cached on disk) and return the numba kernels."""
    global _KERNELS
    if _KERNELS is not None:
        return _KERNELS
    import numba

    njit = numba.njit(cache=True, nogil=True, fastmath=False)

    @njit
    def predict(x: Any, P: Any, dt: float, q: Any, order: int) -> None:
        n = x.shape[0]
        if order == 2:
            for i in range(6):
                x[i] += dt * x[i + 6]
            for i in range(6):
                for j in range(n):
                    P[i, j] += dt * P[i + 6, j]
            for i in range(n):
                for j in range(6):
                    P[i, j] += dt * P[i, j + 6]
            dt2 = dt * dt
            for d in range(6):
                P[d, d] += q[d] * dt2 * dt / 3.0
                P[d, d + 6] += q[d] * dt2 / 2.0
                P[d + 6, d] += q[d] * dt2 / 2.0
                P[d + 6, d + 6] += q[d] * dt
        else:
            for d in range(6):
                P[d, d] += q[d] * dt

    @njit
    def forward(
        t: Any,
        H: Any,
        z: Any,
        r: Any,
        use: Any,
        x: Any,
        P: Any,
        t_last: Any,
        q: Any,
        order: int,
        gate: float,
        huber: float,
        max_reject: int,
        reject_run: Any,
        beam_row: Any,
        rej_z: Any,
        out_x: Any,
        out_cov: Any,
        out_ok: Any,
        want_cov: bool,
        store: bool,
        st_xp: Any,
        st_Pp: Any,
        st_S: Any,
        st_nu: Any,
        st_used: Any,
    ) -> int:
        """Run the filter over M samples; state (x, P, t_last, reject_run) is updated in place.

        Returns the number of samples rejected by the innovation test.
        """
        n = x.shape[0]
        m = t.shape[0]
        ph = np.empty(n)
        n_rej = 0
        for k in range(m):
            if not math.isnan(t_last[0]):
                dt = t[k] - t_last[0]
                if dt > 0.0:
                    predict(x, P, dt, q, order)
            t_last[0] = t[k]
            if store:
                for i in range(6):
                    st_xp[k, i] = x[i]
                for i in range(6):
                    for j in range(n):
                        st_Pp[k, i, j] = P[i, j]
            used = False
            if use[k]:
                for i in range(n):
                    acc = 0.0
                    for j in range(6):
                        acc += P[i, j] * H[k, j]
                    ph[i] = acc
                s = r[k]
                hx = 0.0
                for j in range(6):
                    s += H[k, j] * ph[j]
                    hx += H[k, j] * x[j]
                nu = z[k] - hx
                b = beam_row[k]
                outlier = nu * nu > gate * gate * s and reject_run[0] < max_reject
                if outlier and reject_run[1 + b] > 0:
                    # the beam's previous sample was rejected too: if the two agree, the
                    # motion changed faster than the model expected; speckle spikes do not
                    # repeat themselves
                    dz = z[k] - rej_z[b]
                    if dz * dz <= 2.0 * gate * gate * r[k]:
                        outlier = False
                if outlier:
                    reject_run[0] += 1
                    reject_run[1 + b] = 1
                    rej_z[b] = z[k]
                    n_rej += 1
                else:
                    reject_run[0] = 0
                    reject_run[1 + b] = 0
                    used = True
                    # Huber-clipped innovation: a sample far out in the tail (a small spike
                    # that passed the gate) moves the estimate no more than ``huber`` sigmas
                    lim = huber * math.sqrt(s)
                    if nu > lim:
                        nu = lim
                    elif nu < -lim:
                        nu = -lim
                    for i in range(n):
                        x[i] += ph[i] * nu / s
                    # rank-one downdate P - ph ph^T / s, computed on one triangle and mirrored
                    # so that P stays exactly symmetric
                    for i in range(n):
                        c = ph[i] / s
                        for j in range(i, n):
                            v = P[i, j] - c * ph[j]
                            P[i, j] = v
                            P[j, i] = v
                    if store:
                        st_S[k] = s
                        st_nu[k] = nu
            if store:
                st_used[k] = used
            out_ok[k] = used
            for i in range(6):
                out_x[k, i] = x[i]
            if want_cov:
                for i in range(6):
                    for j in range(6):
                        out_cov[k, i, j] = P[i, j]
        return n_rej

    @njit
    def backward(
        t: Any,
        H: Any,
        order: int,
        st_xp: Any,
        st_Pp: Any,
        st_S: Any,
        st_nu: Any,
        st_used: Any,
        lam: Any,
        Lam: Any,
        out_x: Any,
        out_cov: Any,
        n_out: int,
        want_cov: bool,
    ) -> None:
        """Modified Bryson-Frazier backward pass; writes smoothed twist for samples < n_out."""
        m = t.shape[0]
        n = lam.shape[0]
        u = np.empty(n)
        h = np.zeros(n)
        kg = np.empty(n)
        PL = np.empty((6, n))
        for k in range(m - 1, -1, -1):
            if st_used[k]:
                for j in range(6):
                    h[j] = H[k, j]
                # gain K = P_pred h / S from the stored rows P_pred[:6, :] (P is symmetric)
                for i in range(n):
                    acc = 0.0
                    for j in range(6):
                        acc += st_Pp[k, j, i] * h[j]
                    kg[i] = acc / st_S[k]
                kl = 0.0
                for i in range(n):
                    kl += kg[i] * lam[i]
                c = kl + st_nu[k] / st_S[k]
                for j in range(6):
                    lam[j] -= h[j] * c
                for i in range(n):
                    acc = 0.0
                    for j in range(n):
                        acc += Lam[i, j] * kg[j]
                    u[i] = acc
                kk = 0.0
                for i in range(n):
                    kk += kg[i] * u[i]
                cc = kk + 1.0 / st_S[k]
                # Lam - h u^T - u h^T + cc h h^T; h is zero past the first six states, so only
                # the first six rows and columns change
                for i in range(6):
                    hi = h[i]
                    for j in range(i, 6):
                        v = Lam[i, j] - hi * u[j] - u[i] * h[j] + cc * hi * h[j]
                        Lam[i, j] = v
                        Lam[j, i] = v
                    for j in range(6, n):
                        v = Lam[i, j] - hi * u[j]
                        Lam[i, j] = v
                        Lam[j, i] = v
            if k < n_out:
                for i in range(6):
                    acc = 0.0
                    for j in range(n):
                        acc += st_Pp[k, i, j] * lam[j]
                    out_x[k, i] = st_xp[k, i] - acc
            if k < n_out and want_cov:
                # covariance of the twist: Pp[:6, :6] - Pp[:6, :] Lam Pp[:6, :]^T
                for i in range(6):
                    for j in range(n):
                        acc = 0.0
                        for m2 in range(n):
                            acc += st_Pp[k, i, m2] * Lam[m2, j]
                        PL[i, j] = acc
                for i in range(6):
                    for j in range(6):
                        acc = 0.0
                        for m2 in range(n):
                            acc += PL[i, m2] * st_Pp[k, j, m2]
                        out_cov[k, i, j] = st_Pp[k, i, j] - acc
            # to the previous sample: lam <- F^T lam, Lam <- F^T Lam F
            if k > 0 and order == 2:
                dt = t[k] - t[k - 1]
                if dt > 0.0:
                    for i in range(6):
                        lam[i + 6] += dt * lam[i]
                    for i in range(6):
                        for j in range(n):
                            Lam[i + 6, j] += dt * Lam[i, j]
                    for i in range(n):
                        for j in range(6):
                            Lam[i, j + 6] += dt * Lam[i, j]

    _KERNELS = {"forward": forward, "backward": backward}
    return _KERNELS


_KERNELS: dict[str, Any] | None = None


# --------------------------------------------------------------------------- public API


@dataclass
class FilterResult:
    """Estimates at every input sample time.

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
) -> FilterResult:
    """Filter a whole sample sequence at once (see :class:`TwistKalman`).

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
    """
    return TwistKalman(A, sigma_mm_s, settings).update(rows, t_s, z_mm_s, valid, covariance)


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


def smooth(
    A: ArrayLike,
    rows: ArrayLike,
    t_s: ArrayLike,
    z_mm_s: ArrayLike,
    valid: ArrayLike | None = None,
    sigma_mm_s: ArrayLike = 1.0,
    settings: KalmanSettings | None = None,
    covariance: bool = True,
) -> FilterResult:
    """Forward filter plus backward (Rauch-Tung-Striebel) pass: the fixed-interval smoother.

    Same parameters as :func:`kalman_filter`; see :class:`FixedIntervalSmoother`.
    """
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
