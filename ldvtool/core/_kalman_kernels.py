"""Compiled loops of :mod:`ldvtool.core.kalman` (numba), imported only when first needed.

They are module-level functions so that numba's on-disk cache finds them again in every new
process (a jitted function that calls another one through a closure is compiled afresh).
"""

from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np

_njit = numba.njit(cache=True, nogil=True, fastmath=False)


@_njit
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


@_njit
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


@_njit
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
