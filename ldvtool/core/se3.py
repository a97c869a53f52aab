"""Rigid-body poses on SE(3): exponential map, pose integration of twists, conversions.

Conventions (see the design contract): a twist ``X = (w, v)`` is the *spatial* twist at the
computation origin c, w in rad/s and v in mm/s (velocity of the body point at c). A pose is a
(4, 4) homogeneous matrix ``G = [[R, p], [0, 1]]`` in the frame with origin c and axes parallel
to the calibration frame, p in mm. It maps the position of a body point at the first output time
to its position at time t, so ``dG/dt = X^ G`` with ``X^ = [[w x, v], [0, 0]]`` and the pose
starts from the identity.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ldvtool._arrays import FloatArray

#: The live pose (:class:`PoseIntegrator`) is integrated from twists averaged over windows of
#: this length, s.
POSE_STEP_S = 1e-3
#: Rows per block in :func:`integrate_twists` (bounds the memory of the prefix product).
INTEGRATION_BLOCK = 1 << 15


def hat(w: ArrayLike) -> FloatArray:
    """Skew-symmetric matrices ``[w x]``: (3,) -> (3, 3) or (M, 3) -> (M, 3, 3)."""
    w_ = np.asarray(w, dtype=np.float64)
    out = np.zeros((*w_.shape[:-1], 3, 3))
    out[..., 0, 1] = -w_[..., 2]
    out[..., 0, 2] = w_[..., 1]
    out[..., 1, 0] = w_[..., 2]
    out[..., 1, 2] = -w_[..., 0]
    out[..., 2, 0] = -w_[..., 1]
    out[..., 2, 1] = w_[..., 0]
    return out


def perpendicular_basis(direction: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Two unit vectors (3,) perpendicular to the unit vector ``direction`` (3,) and to each
    other, ``e2 = direction x e1``: the axes along which a beam's line is tilted and shifted."""
    d = np.asarray(direction, dtype=np.float64)
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(d, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    return e1, e2


def _series(theta: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``sin(t)/t``, ``(1 - cos t)/t^2`` and ``(t - sin t)/t^3``, with Taylor series near 0."""
    t2 = theta * theta
    small = theta < 1e-4
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - t2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    c = np.where(small, 1.0 / 6.0 - t2 / 120.0, (safe - np.sin(safe)) / (safe**3))
    return a, b, c


def _rodrigues(K: FloatArray, K2: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    """``I + a K + b K^2`` for stacks (..., 3, 3) of K and K^2 and coefficients (...,): Rodrigues'
    form, that of the exponential of SO(3), of its Jacobian and of SE(3)'s V."""
    eye = np.broadcast_to(np.eye(3), K.shape)
    return np.asarray(eye + a[..., None, None] * K + b[..., None, None] * K2)


def so3_exp(rotvec: ArrayLike) -> FloatArray:
    """Rotation matrices from rotation vectors (rad): (3,) -> (3, 3), (M, 3) -> (M, 3, 3)."""
    r = np.asarray(rotvec, dtype=np.float64)
    a, b, _ = _series(np.linalg.norm(r, axis=-1))
    K = hat(r)
    return _rodrigues(K, K @ K, a, b)


def so3_left_jacobian(rotvec: ArrayLike) -> FloatArray:
    """Left Jacobian J(r) of SO(3): ``d exp(r)/dt exp(r)^T = (J(r) dr/dt)^``; shape as so3_exp."""
    r = np.asarray(rotvec, dtype=np.float64)
    _, b, c = _series(np.linalg.norm(r, axis=-1))
    K = hat(r)
    return _rodrigues(K, K @ K, b, c)


def so3_log(R: ArrayLike) -> FloatArray:
    """Rotation vectors (rad) of rotation matrices: (3, 3) -> (3,), (M, 3, 3) -> (M, 3)."""
    R_ = np.asarray(R, dtype=np.float64)
    q = rotation_to_quaternion(R_)
    xyz = q[..., :3]
    s = np.linalg.norm(xyz, axis=-1)
    w = q[..., 3]
    angle = 2.0 * np.arctan2(s, w)
    small = s < 1e-12
    scale = np.where(small, 2.0, angle / np.where(small, 1.0, s))
    return np.asarray(xyz * scale[..., None])


def se3_exp(twist: ArrayLike, dt_s: ArrayLike = 1.0) -> FloatArray:
    """``exp(dt X^)`` for twists X = (w [rad/s], v [mm/s]): (6,) -> (4, 4), (M, 6) -> (M, 4, 4).

    ``dt_s`` (scalar or (M,)) scales the twist, so the result is the exact pose change over a time
    ``dt_s`` under a constant twist (a screw motion).
    """
    X = np.asarray(twist, dtype=np.float64)
    dt = np.asarray(dt_s, dtype=np.float64)
    w = X[..., :3] * dt[..., None]
    v = X[..., 3:] * dt[..., None]
    theta = np.linalg.norm(w, axis=-1)
    a, b, c = _series(theta)
    K = hat(w)
    K2 = K @ K
    V = _rodrigues(K, K2, b, c)
    out = np.zeros((*w.shape[:-1], 4, 4))
    out[..., :3, :3] = _rodrigues(K, K2, a, b)
    out[..., :3, 3] = np.einsum("...ij,...j->...i", V, v)
    out[..., 3, 3] = 1.0
    return out


def integrate_twists(
    t_s: ArrayLike, twist: ArrayLike, start: ArrayLike | None = None
) -> FloatArray:
    """Integrate spatial twists over time on SE(3), starting from ``start`` (identity) at t_s[0].

    Between consecutive times the twist is taken as the mean of its two end values (trapezoid
    rule on the Lie algebra) and the step is the exact exponential of that constant twist, so
    the result is exact for a constant twist and second-order accurate otherwise:
    ``G_k = exp((t_k - t_{k-1}) (X_{k-1} + X_k) / 2 ^) G_{k-1}``.

    Parameters
    ----------
    t_s:
        (K,) non-decreasing times, s.
    twist:
        (K, 6) twists at the computation origin (rad/s, mm/s); must be finite.
    start:
        Optional (4, 4) pose at t_s[0] (default identity).

    Returns
    -------
    (K, 4, 4) poses, translation in mm. Works in blocks of :data:`INTEGRATION_BLOCK` rows with a
    log-depth prefix product, so it is vectorised and its memory is bounded per block.
    """
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    X = np.asarray(twist, dtype=np.float64).reshape(-1, 6)
    if len(t) != len(X):
        raise ValueError(f"t_s has {len(t)} rows, twist {len(X)}")
    out = np.empty((len(t), 4, 4))
    if len(t) == 0:
        return out
    G = np.eye(4) if start is None else np.asarray(start, dtype=np.float64).reshape(4, 4)
    out[0] = G
    n = len(t)
    for lo in range(1, n, INTEGRATION_BLOCK):
        hi = min(n, lo + INTEGRATION_BLOCK)
        dt = t[lo:hi] - t[lo - 1 : hi - 1]
        steps = se3_exp(0.5 * (X[lo:hi] + X[lo - 1 : hi - 1]), dt)
        prefix = _prefix_product(steps)
        block = prefix @ G
        out[lo:hi] = block
        G = block[-1]
    return out


class PoseIntegrator:
    """Integrates estimated twists on SE(3) block by block, for live views and live outputs.

    Rows with ``ok = False`` are skipped. At high rates the twists are first averaged over
    windows of ``step_s`` (each window's mean twist at its mean time), which keeps the cost at
    most ``1 / step_s`` exponentials a second; the integration itself is the trapezoid rule
    with exact exponentials of :func:`integrate_twists`, so a constant twist is integrated
    exactly either way. (``replay --pose-out`` integrates every estimate.)

    Attributes
    ----------
    G:
        (4, 4) the pose after the last block (translation mm), identity before the first.
    """

    def __init__(self, step_s: float = POSE_STEP_S) -> None:
        self.step_s = float(step_s)
        self.G = np.eye(4)
        self._t_last: float | None = None
        self._X_last: FloatArray | None = None

    def add(self, series: Any) -> tuple[FloatArray, FloatArray]:
        """Integrate the estimated rows of a :class:`~ldvtool.core.samples.TwistSeries`;
        returns the times (P,) and the poses (P, 4, 4) reached in it (P = 0 without a row)."""
        ok = series.ok
        if not np.any(ok):
            return np.zeros(0), np.zeros((0, 4, 4))
        t, X = series.t_s[ok], series.twist[ok]
        if len(t) > 2 and t[-1] - t[0] > self.step_s:
            window = np.floor((t - t[0]) / self.step_s).astype(np.int64)
            counts = np.bincount(window)
            used = counts > 0
            t_mean = np.bincount(window, weights=t)[used] / counts[used]
            X_mean = (
                np.column_stack([np.bincount(window, weights=X[:, k])[used] for k in range(6)])
                / counts[used][:, None]
            )
            # keep the first and last estimate so the integral spans exactly their times
            t = np.concatenate([t[:1], t_mean, t[-1:]]).astype(np.float64)
            X = np.vstack([X[:1], X_mean, X[-1:]])
        if self._t_last is None or self._X_last is None:
            poses = integrate_twists(t, X, self.G)
        else:
            poses = integrate_twists(
                np.concatenate([[self._t_last], t]), np.vstack([self._X_last, X]), self.G
            )[1:]
        self.G = poses[-1]
        self._t_last, self._X_last = float(t[-1]), X[-1].copy()
        return t, poses


def _prefix_product(E: FloatArray) -> FloatArray:
    """``P_k = E_k E_{k-1} ... E_0`` for (M, 4, 4) ``E`` (Hillis-Steele scan, log2 M passes)."""
    P = E.copy()
    d = 1
    while d < len(P):
        P[d:] = P[d:] @ P[:-d]
        d *= 2
    return P


def relative_to_first(poses: ArrayLike) -> FloatArray:
    """Poses re-based so the first is the identity: ``G_k G_0^-1`` (spatial convention)."""
    G = np.asarray(poses, dtype=np.float64)
    if len(G) == 0:
        return G.copy()
    return np.asarray(G @ invert(G[0]))


def invert(G: ArrayLike) -> FloatArray:
    """Inverse of (4, 4) or (M, 4, 4) rigid transforms."""
    G_ = np.asarray(G, dtype=np.float64)
    R = G_[..., :3, :3]
    p = G_[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros_like(G_)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, p)
    out[..., 3, 3] = 1.0
    return out


def rotation_to_quaternion(R: ArrayLike) -> FloatArray:
    """Unit quaternions ``(qx, qy, qz, qw)`` with qw >= 0 of (3, 3) or (M, 3, 3) rotations."""
    R_ = np.asarray(R, dtype=np.float64)
    m = R_.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    # Shepperd's method: pick the largest of 4 candidate denominators for stability
    cand = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    k = np.argmax(cand, axis=1)
    q = np.empty((len(m), 4))
    for case in range(4):
        sel = k == case
        if not np.any(sel):
            continue
        a = m[sel]
        if case == 0:
            s = 2.0 * np.sqrt(1.0 + tr[sel])
            q[sel] = np.stack(
                [
                    (a[:, 2, 1] - a[:, 1, 2]) / s,
                    (a[:, 0, 2] - a[:, 2, 0]) / s,
                    (a[:, 1, 0] - a[:, 0, 1]) / s,
                    0.25 * s,
                ],
                axis=1,
            )
        elif case == 1:
            s = 2.0 * np.sqrt(1.0 + a[:, 0, 0] - a[:, 1, 1] - a[:, 2, 2])
            q[sel] = np.stack(
                [
                    0.25 * s,
                    (a[:, 0, 1] + a[:, 1, 0]) / s,
                    (a[:, 0, 2] + a[:, 2, 0]) / s,
                    (a[:, 2, 1] - a[:, 1, 2]) / s,
                ],
                axis=1,
            )
        elif case == 2:
            s = 2.0 * np.sqrt(1.0 + a[:, 1, 1] - a[:, 0, 0] - a[:, 2, 2])
            q[sel] = np.stack(
                [
                    (a[:, 0, 1] + a[:, 1, 0]) / s,
                    0.25 * s,
                    (a[:, 1, 2] + a[:, 2, 1]) / s,
                    (a[:, 0, 2] - a[:, 2, 0]) / s,
                ],
                axis=1,
            )
        else:
            s = 2.0 * np.sqrt(1.0 + a[:, 2, 2] - a[:, 0, 0] - a[:, 1, 1])
            q[sel] = np.stack(
                [
                    (a[:, 0, 2] + a[:, 2, 0]) / s,
                    (a[:, 1, 2] + a[:, 2, 1]) / s,
                    0.25 * s,
                    (a[:, 1, 0] - a[:, 0, 1]) / s,
                ],
                axis=1,
            )
    q *= np.where(q[:, 3:4] < 0, -1.0, 1.0)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q.reshape((*R_.shape[:-2], 4))


def continuous_quaternions(R: ArrayLike, before: ArrayLike | None = None) -> FloatArray:
    """(M, 4) quaternions ``(qx, qy, qz, qw)`` of (M, 3, 3) rotations, each on the side of the
    one before (``q`` and ``-q`` are the same rotation), the first on the side of ``before``
    (4,) when given, so that the columns are continuous as trajectory tools and plots expect."""
    q = rotation_to_quaternion(R)
    if len(q) == 0:
        return q
    first = q[:1] if before is None else np.asarray(before, dtype=np.float64).reshape(1, 4)
    flips = np.einsum("ij,ij->i", q, np.concatenate([first, q[:-1]])) < 0
    return q * np.cumprod(np.where(flips, -1.0, 1.0))[:, None]


def quaternion_to_rotation(q: ArrayLike) -> FloatArray:
    """Rotation matrices of quaternions ``(qx, qy, qz, qw)``; (M, 4) -> (M, 3, 3)."""
    q_ = np.asarray(q, dtype=np.float64)
    q_ = q_ / np.linalg.norm(q_, axis=-1, keepdims=True)
    x, y, z, w = q_[..., 0], q_[..., 1], q_[..., 2], q_[..., 3]
    out = np.empty((*q_.shape[:-1], 3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - z * w)
    out[..., 0, 2] = 2 * (x * z + y * w)
    out[..., 1, 0] = 2 * (x * y + z * w)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - x * w)
    out[..., 2, 0] = 2 * (x * z - y * w)
    out[..., 2, 1] = 2 * (y * z + x * w)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def pose_components(poses: ArrayLike) -> FloatArray:
    """(M, 6) ``(rx, ry, rz [rad], x, y, z [mm])``: rotation vector and translation of poses."""
    G = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    return np.hstack([so3_log(G[:, :3, :3]), G[:, :3, 3]])
