"""SE(3) maths: exponential map, integration exact for constant twists, conversions."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from ldvtool.core.motion import random_smooth_motion
from ldvtool.core.se3 import (
    integrate_twists,
    invert,
    quaternion_to_rotation,
    rotation_to_quaternion,
    se3_exp,
    so3_exp,
    so3_log,
)

seeds = st.integers(0, 2**31 - 1)


def screw_pose(axis, point_mm, rate_rad_s, pitch_mm_rad, t_s):
    """Closed-form screw motion: rotation about the line (point, axis) and advance along it."""
    a = np.asarray(axis) / np.linalg.norm(axis)
    R = so3_exp(a * rate_rad_s * t_s)
    q = np.asarray(point_mm)
    G = np.eye(4)
    G[:3, :3] = R
    G[:3, 3] = (np.eye(3) - R) @ q + pitch_mm_rad * rate_rad_s * t_s * a
    return G


@settings(max_examples=25, deadline=None)
@given(seeds)
def test_constant_twist_integration_equals_closed_form_screw(seed):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    a = axis / np.linalg.norm(axis)
    point = rng.uniform(-500, 500, 3)
    rate = rng.uniform(-3, 3)
    pitch = rng.uniform(-50, 50)
    # twist at the origin of the pose frame: w = rate a, v = velocity of the body point at 0
    w = rate * a
    v = np.cross(w, -point) + pitch * rate * a
    X = np.concatenate([w, v])
    t = np.sort(rng.uniform(0, 5, 40))
    t[0] = 0.0
    G = integrate_twists(t, np.tile(X, (len(t), 1)))
    for k in (1, len(t) // 2, len(t) - 1):
        expect = screw_pose(a, point, rate, pitch, t[k])
        np.testing.assert_allclose(G[k], expect, atol=1e-9 * (1 + np.abs(expect).max()))
    np.testing.assert_allclose(G[-1], se3_exp(X, t[-1]), atol=1e-9 * 500)


@settings(max_examples=25, deadline=None)
@given(seeds)
def test_log_quaternion_round_trips(seed):
    rng = np.random.default_rng(seed)
    r = rng.normal(size=(20, 3))
    r *= (rng.uniform(0, np.pi - 1e-3, 20) / np.linalg.norm(r, axis=1))[:, None]
    R = so3_exp(r)
    np.testing.assert_allclose(so3_log(R), r, atol=1e-9)
    q = rotation_to_quaternion(R)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0)
    np.testing.assert_allclose(quaternion_to_rotation(q), R, atol=1e-12)
    G = se3_exp(rng.normal(size=(20, 6)))
    np.testing.assert_allclose(G @ invert(G), np.broadcast_to(np.eye(4), G.shape), atol=1e-12)


def test_integration_of_smooth_motion_converges_to_exact_pose():
    """Trapezoid-on-the-algebra integration is second order: 4x finer -> ~16x smaller error."""
    for seed in range(3):
        m = random_smooth_motion(seed, origin_mm=(10.0, -20.0, 1500.0))
        errs = []
        for n in (200, 800):
            t = np.linspace(0, 4, n + 1)
            G = integrate_twists(t, m.twist(t))
            errs.append(np.abs(G[-1] - m.pose(t[-1:])[0]).max())
        assert errs[1] < errs[0] / 8
        size_mm = np.abs(m.pose(np.linspace(0, 4, 50))[:, :3, 3]).max()
        assert errs[1] < 1e-3 * size_mm


def test_motion_twist_is_the_derivative_of_its_pose():
    m = random_smooth_motion(7)
    t = np.array([0.3, 1.7, 2.9])
    h = 1e-6
    Gp, Gm, G = m.pose(t + h), m.pose(t - h), m.pose(t)
    xi = ((Gp - Gm) / (2 * h)) @ invert(G)  # dG/dt G^-1 = X^
    X = m.twist(t)
    np.testing.assert_allclose(xi[:, 2, 1], X[:, 0], atol=1e-6)
    np.testing.assert_allclose(xi[:, 0, 2], X[:, 1], atol=1e-6)
    np.testing.assert_allclose(xi[:, 1, 0], X[:, 2], atol=1e-6)
    np.testing.assert_allclose(xi[:, :3, 3], X[:, 3:], atol=1e-4)
