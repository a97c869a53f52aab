"""Compiled loop of :func:`ldvtool.core.reference.twist_from_poses` (numba), imported only
when first needed.

For every frame k the poses of its window are taken relative to the frame's pose C,
``xi_j = log(T_j C^-1)`` (rotation vector, then ``J(r)^-1`` applied to the translation), and a
polynomial in ``(t_j - t_k) / h`` is fitted to each of the six components by least squares
(normal equations; the scaling by the half window ``h`` keeps them well conditioned). The
relative rotation is formed as the quaternion product ``q_j q_C^*`` rather than as a matrix:
the fit over a window of tens of frames needs tens of logarithms per frame, and this is where
the time goes. Module-level functions so that numba's on-disk cache finds them again.
"""

from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np

_njit = numba.njit(cache=True, nogil=True, fastmath=False)
_inline = numba.njit(cache=True, nogil=True, fastmath=False, inline="always")


@_inline
def _log_rel(q: Any, R: Any, p: Any, j: int, qc: Any, a: Any, out: Any) -> None:
    """``out[:] = log(T_j C^-1)`` with ``C^-1 = [R_C^T, -a]``, ``a = R_C^T p_C``, ``qc`` the
    quaternion (x, y, z, w) of ``R_C``."""
    # q_rel = q_j * conj(qc)
    x1, y1, z1, w1 = q[j, 0], q[j, 1], q[j, 2], q[j, 3]
    x2, y2, z2, w2 = -qc[0], -qc[1], -qc[2], qc[3]
    w = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
    x = w1 * x2 + w2 * x1 + y1 * z2 - z1 * y2
    y = w1 * y2 + w2 * y1 + z1 * x2 - x1 * z2
    z = w1 * z2 + w2 * z1 + x1 * y2 - y1 * x2
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        half = s / w
        scale = 2.0
    else:
        half = math.atan2(s, w)
        scale = 2.0 * half / s
    rx, ry, rz = x * scale, y * scale, z * scale
    # translation of T_j C^-1: p_j - R_j a
    px = p[j, 0] - (R[j, 0, 0] * a[0] + R[j, 0, 1] * a[1] + R[j, 0, 2] * a[2])
    py = p[j, 1] - (R[j, 1, 0] * a[0] + R[j, 1, 1] * a[1] + R[j, 1, 2] * a[2])
    pz = p[j, 2] - (R[j, 2, 0] * a[0] + R[j, 2, 1] * a[1] + R[j, 2, 2] * a[2])
    # J(r)^-1 p = p - r x p / 2 + d r x (r x p)
    # d = (1 - th sin(th) / (2 (1 - cos th))) / th^2, with sin(th) = 2 s w and
    # 1 - cos(th) = 2 s^2 for the unit quaternion (no more trigonometry)
    th = 2.0 * half
    th2 = th * th
    if th2 < 1e-4:
        d = 1.0 / 12.0 + th2 / 720.0 + th2 * th2 / 30240.0
    else:
        d = (1.0 - th * w / (2.0 * s)) / th2
    cx = ry * pz - rz * py
    cy = rz * px - rx * pz
    cz = rx * py - ry * px
    ccx = ry * cz - rz * cy
    ccy = rz * cx - rx * cz
    ccz = rx * cy - ry * cx
    out[0] = rx
    out[1] = ry
    out[2] = rz
    out[3] = px - 0.5 * cx + d * ccx
    out[4] = py - 0.5 * cy + d * ccy
    out[5] = pz - 0.5 * cz + d * ccz


@_inline
def _fit_rows(
    t: Any, a_idx: int, b_idx: int, tk: float, h: float, order: int, M: Any, c: Any
) -> None:
    """``c[r] = M^-1 e_r`` (r = 0, 1) for the normal matrix ``M = sum_j v_j v_j^T``,
    ``v_j = (1, u_j, ..., u_j^order)``, ``u_j = (t_j - tk) / h``, of frames ``a_idx..b_idx-1``:
    the coefficients of the fit's value (r = 0) and slope (r = 1) at ``tk`` are then
    ``sum_j (c[r] . v_j) xi_j``."""
    n1 = order + 1
    S = np.zeros(2 * order + 1)
    for j in range(a_idx, b_idx):
        u = (t[j] - tk) / h
        pw = 1.0
        for m in range(2 * order + 1):
            S[m] += pw
            pw *= u
    for i in range(n1):
        for m in range(n1):
            M[i, m] = S[i + m]
        c[0, i] = 1.0 if i == 0 else 0.0
        c[1, i] = 1.0 if i == 1 else 0.0
    # Gaussian elimination with partial pivoting, in place, on both right-hand sides
    for col in range(n1):
        piv = col
        for r in range(col + 1, n1):
            if abs(M[r, col]) > abs(M[piv, col]):
                piv = r
        if piv != col:
            for m in range(n1):
                M[col, m], M[piv, m] = M[piv, m], M[col, m]
            for r in range(2):
                c[r, col], c[r, piv] = c[r, piv], c[r, col]
        for r in range(col + 1, n1):
            f = M[r, col] / M[col, col]
            for m in range(col, n1):
                M[r, m] -= f * M[col, m]
            for e in range(2):
                c[e, r] -= f * c[e, col]
    for col in range(n1 - 1, -1, -1):
        for e in range(2):
            acc = c[e, col]
            for m in range(col + 1, n1):
                acc -= M[col, m] * c[e, m]
            c[e, col] = acc / M[col, col]


@_inline
def _fit_at(
    t: Any,
    q: Any,
    R: Any,
    p: Any,
    a_idx: int,
    b_idx: int,
    tk: float,
    h: float,
    order: int,
    qc: Any,
    ac: Any,
    cr: Any,
    xi: Any,
    res: Any,
) -> None:
    """``res`` (6,): ``sum_j (cr . v_j) log(T_j C^-1)`` over the window (see :func:`_fit_rows`)."""
    for e in range(6):
        res[e] = 0.0
    for j in range(a_idx, b_idx):
        _log_rel(q, R, p, j, qc, ac, xi)
        u = (t[j] - tk) / h
        wgt = cr[order]
        for i in range(order - 1, -1, -1):
            wgt = wgt * u + cr[i]
        for e in range(6):
            res[e] += wgt * xi[e]


@_inline
def _centre(q: Any, R: Any, p: Any, j: int, qc: Any, ac: Any) -> None:
    """``qc``, ``ac = R_j^T p_j`` of frame j as the centre C."""
    for i in range(4):
        qc[i] = q[j, i]
    for i in range(3):
        ac[i] = R[j, 0, i] * p[j, 0] + R[j, 1, i] * p[j, 1] + R[j, 2, i] * p[j, 2]


@_inline
def _bridged_centre(
    q: Any, R: Any, p: Any, near: int, xi0: Any, qc: Any, ac: Any, Rc: Any, pc: Any
) -> None:
    """The centre ``C = exp(xi0^) T_near``: its quaternion ``qc`` and ``ac = R_C^T p_C``."""
    rx, ry, rz = xi0[0], xi0[1], xi0[2]
    th2 = rx * rx + ry * ry + rz * rz
    th = math.sqrt(th2)
    if th < 1e-4:
        A = 1.0 - th2 / 6.0
        B = 0.5 - th2 / 24.0
        Cc = 1.0 / 6.0 - th2 / 120.0
    else:
        A = math.sin(th) / th
        B = (1.0 - math.cos(th)) / th2
        Cc = (th - math.sin(th)) / (th2 * th)
    K = np.array([[0.0, -rz, ry], [rz, 0.0, -rx], [-ry, rx, 0.0]])
    K2 = K @ K
    Re = np.eye(3) + A * K + B * K2
    V = np.eye(3) + B * K + Cc * K2
    te = V @ xi0[3:6]
    # quaternion of exp(r): (sin(th/2) r / th, cos(th/2))
    if th < 1e-8:
        hs = 0.5
    else:
        hs = math.sin(0.5 * th) / th
    x1, y1, z1, w1 = rx * hs, ry * hs, rz * hs, math.cos(0.5 * th)
    x2, y2, z2, w2 = q[near, 0], q[near, 1], q[near, 2], q[near, 3]
    qc[3] = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
    qc[0] = w1 * x2 + w2 * x1 + y1 * z2 - z1 * y2
    qc[1] = w1 * y2 + w2 * y1 + z1 * x2 - x1 * z2
    qc[2] = w1 * z2 + w2 * z1 + x1 * y2 - y1 * x2
    for i in range(3):
        for m in range(3):
            Rc[i, m] = (
                Re[i, 0] * R[near, 0, m] + Re[i, 1] * R[near, 1, m] + Re[i, 2] * R[near, 2, m]
            )
        pc[i] = Re[i, 0] * p[near, 0] + Re[i, 1] * p[near, 1] + Re[i, 2] * p[near, 2] + te[i]
    for i in range(3):
        ac[i] = Rc[0, i] * pc[0] + Rc[1, i] * pc[1] + Rc[2, i] * pc[2]


@_njit
def window_slopes(
    t_all: Any,
    tracked_pos: Any,
    t: Any,
    q: Any,
    R: Any,
    p: Any,
    lo: Any,
    hi: Any,
    reach: float,
    gap: float,
    h: float,
    order: int,
    out: Any,
    ok: Any,
) -> None:
    """Slopes of the local fits at every frame (see :func:`twist_from_poses`).

    ``t_all`` (K,) all frame times; ``tracked_pos`` (K,) the index of frame k among the tracked
    frames, or -1 when it is not tracked; ``t``, ``q``, ``R``, ``p`` the tracked frames' times,
    quaternions (x, y, z, w), rotations and translations; ``lo``, ``hi`` (K,) each window's
    first and past-last tracked frame. Writes ``out`` (K, 6) (twist at the frame origin) and
    ``ok`` (K,).
    """
    n1 = order + 1
    M = np.empty((n1, n1))
    c = np.empty((2, n1))
    res = np.empty(6)
    xi = np.empty(6)
    qc = np.empty(4)
    ac = np.empty(3)
    Rc = np.empty((3, 3))
    pc = np.empty(3)
    for k in range(t_all.shape[0]):
        a_idx, b_idx = lo[k], hi[k]
        if b_idx - a_idx < order + 2:
            continue
        tk = t_all[k]
        if not (t[a_idx] <= tk - reach and t[b_idx - 1] >= tk + reach):
            continue
        big = False
        for j in range(a_idx + 1, b_idx):
            if t[j] - t[j - 1] > gap + 1e-12:
                big = True
                break
        if big:
            continue
        _fit_rows(t, a_idx, b_idx, tk, h, order, M, c)
        if tracked_pos[k] >= 0:
            _centre(q, R, p, tracked_pos[k], qc, ac)
        else:
            # a frame without a pose inside a bridged gap: its pose from the fit around the
            # nearest tracked frame, then the fit around that pose as around a tracked one
            near = a_idx
            for j in range(a_idx + 1, b_idx):
                if abs(t[j] - tk) < abs(t[near] - tk):
                    near = j
            _centre(q, R, p, near, qc, ac)
            _fit_at(t, q, R, p, a_idx, b_idx, tk, h, order, qc, ac, c[0], xi, res)
            _bridged_centre(q, R, p, near, res, qc, ac, Rc, pc)
        _fit_at(t, q, R, p, a_idx, b_idx, tk, h, order, qc, ac, c[1], xi, res)
        for e in range(6):
            out[k, e] = res[e] / h
        ok[k] = True


@_njit
def quaternions_of(R: Any, out: Any) -> None:
    """``out`` (K, 4): unit quaternions (x, y, z, w) of the rotations ``R`` (K, 3, 3), by
    Shepperd's method (the largest of the four denominators), sign left as it falls."""
    for k in range(R.shape[0]):
        m00, m01, m02 = R[k, 0, 0], R[k, 0, 1], R[k, 0, 2]
        m10, m11, m12 = R[k, 1, 0], R[k, 1, 1], R[k, 1, 2]
        m20, m21, m22 = R[k, 2, 0], R[k, 2, 1], R[k, 2, 2]
        tr = m00 + m11 + m22
        if tr >= m00 and tr >= m11 and tr >= m22:
            s = 2.0 * math.sqrt(1.0 + tr)
            x, y, z, w = (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, 0.25 * s
        elif m00 >= m11 and m00 >= m22:
            s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
            x, y, z, w = 0.25 * s, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s
        elif m11 >= m22:
            s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
            x, y, z, w = (m01 + m10) / s, 0.25 * s, (m12 + m21) / s, (m02 - m20) / s
        else:
            s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
            x, y, z, w = (m02 + m20) / s, (m12 + m21) / s, 0.25 * s, (m10 - m01) / s
        n = math.sqrt(x * x + y * y + z * z + w * w)
        out[k, 0], out[k, 1], out[k, 2], out[k, 3] = x / n, y / n, z / n, w / n
