"""Eq. 15 and the line fits, on seeded synthetic lines and points."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ldvtool.calibration.geometry import (
    angle_between_deg,
    fit_line_paper,
    fit_line_robust,
    fit_line_tls,
    intersect_rays_with_board,
    point_line_distances,
)
from ldvtool.calibration.render import random_orientation


def _random_line(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    o = np.array([rng.uniform(-500, 500), rng.uniform(-500, 500), 0.0])
    target = np.array([rng.uniform(-100, 100), rng.uniform(-100, 100), 1500.0])
    d = target - o
    return o, d / np.linalg.norm(d)


def _points(rng, o, d, n, z0=1250.0, z1=1750.0, noise=0.1):
    z = np.sort(rng.uniform(z0, z1, n))
    P = o + ((z - o[2]) / d[2])[:, None] * d
    return P + rng.normal(0, noise, P.shape)


def test_ray_board_intersection_recovers_board_points(rng: np.random.Generator) -> None:
    for _ in range(50):
        R = random_orientation(rng, 40, 180)
        t = np.array([rng.uniform(-300, 300), rng.uniform(-300, 300), rng.uniform(500, 3000)])
        uv = np.column_stack([rng.uniform(-200, 200, 20), rng.uniform(-200, 200, 20), np.zeros(20)])
        X = uv @ R.T + t
        rays = X / X[:, 2:3] * rng.uniform(0.1, 10, (20, 1))  # any positive scale
        P = intersect_rays_with_board(rays, R, t)
        np.testing.assert_allclose(P, X, atol=1e-8 * np.abs(X).max())
        assert np.allclose(intersect_rays_with_board(rays[0], R, t), X[0])


def test_ray_parallel_to_board_or_behind_gives_nan() -> None:
    R = np.eye(3)
    t = np.array([0.0, 0.0, 1000.0])
    assert np.all(np.isnan(intersect_rays_with_board(np.array([1.0, 0.0, 0.0]), R, t)))
    assert np.all(np.isnan(intersect_rays_with_board(np.array([0.0, 0.0, 1.0]), R, -t)))


@pytest.mark.parametrize("fit", [fit_line_paper, fit_line_tls, fit_line_robust])
def test_fits_recover_exact_lines(rng: np.random.Generator, fit) -> None:
    for _ in range(30):
        o, d = _random_line(rng)
        P = _points(rng, o, d, int(rng.integers(2, 12)), noise=0.0)
        f = fit(P)
        assert angle_between_deg(f.direction, d) < 1e-6
        np.testing.assert_allclose(f.point_mm, o, atol=1e-6)
        assert f.point_mm[2] == pytest.approx(0.0, abs=1e-9)
        assert f.direction[2] > 0
        assert f.rms_mm < 1e-6


def test_fit_statistics_and_covariance_match_monte_carlo(rng: np.random.Generator) -> None:
    """The predicted direction and position sigmas agree with the spread over repeated trials."""
    for noise in (0.05, 0.3):
        o, d = _random_line(rng)
        z = np.linspace(1250, 1750, 8)
        clean = o + ((z - o[2]) / d[2])[:, None] * d
        dirs, pos, pred_dir, pred_pos, rms = [], [], [], [], []
        for _ in range(300):
            P = clean + rng.normal(0, noise, clean.shape)
            f = fit_line_tls(P)
            dirs.append(angle_between_deg(f.direction, d))
            pos.append(np.linalg.norm((f.point_at_z(1500.0) - (o + (1500 - o[2]) / d[2] * d))[:2]))
            pred_dir.append(f.direction_sigma_deg)
            pred_pos.append(f.position_sigma_mm(1500.0))
            rms.append(f.rms_mm)
        # angle of a 2-D isotropic error: RMS = sqrt(2) sigma_axis; the reported sigma is per axis
        emp_dir = math.sqrt(np.mean(np.square(dirs)) / 2)
        emp_pos = math.sqrt(np.mean(np.square(pos)) / 2)
        assert 0.75 < np.mean(pred_dir) / emp_dir < 1.33
        assert 0.75 < np.mean(pred_pos) / emp_pos < 1.33
        # residual spread: sum of squares of 2-D residuals with 2 (K - 2) dof
        assert np.mean(rms) == pytest.approx(noise * math.sqrt(2 * 6 / 8), rel=0.15)


def test_robust_fit_rejects_wrong_points_the_paper_fit_does_not(rng: np.random.Generator) -> None:
    worse = 0
    for _ in range(40):
        o, d = _random_line(rng)
        P = _points(rng, o, d, 8, noise=0.1)
        bad = rng.choice(8, 2, replace=False)
        # a wrong spot moves its point off the line (along it, it would still be on the line)
        off = rng.normal(0, 1, (2, 3))
        off -= np.outer(off @ d, d)
        P[bad] += off / np.linalg.norm(off, axis=1, keepdims=True) * rng.uniform(3, 20, (2, 1))
        rob = fit_line_robust(P)
        pap = fit_line_paper(P)
        assert set(np.flatnonzero(~rob.inliers)) == set(bad)
        assert angle_between_deg(rob.direction, d) < 0.1
        assert rob.n_used == 6 and rob.n_rejected == 2
        worse += angle_between_deg(pap.direction, d) > angle_between_deg(rob.direction, d)
    assert worse >= 36


def test_robust_fit_keeps_clean_points(rng: np.random.Generator) -> None:
    kept = []
    for _ in range(100):
        o, d = _random_line(rng)
        P = _points(rng, o, d, 8, noise=0.1)
        kept.append(fit_line_robust(P).n_used)
    assert np.mean(kept) > 7.9


def test_distances_and_bad_inputs() -> None:
    P = np.array([[1.0, 0, 5], [0, 2.0, 7], [0, 0, 9]])
    np.testing.assert_allclose(point_line_distances(P, [0, 0, 0], [0, 0, 2]), [1, 2, 0])
    with pytest.raises(ValueError, match="at least 2"):
        fit_line_robust(P[:1])
    with pytest.raises(ValueError, match="more than one depth"):
        fit_line_paper(np.array([[0.0, 0, 5], [1.0, 0, 5]]))
