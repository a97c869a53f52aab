"""Motion generators: named patterns, reproducibility, constant motions."""

from __future__ import annotations

import numpy as np
import pytest

from ldvtool.core.motion import MOTION_NAMES, PAPER_PATTERNS, make_motion


@pytest.mark.parametrize("name", MOTION_NAMES)
def test_every_motion_is_finite_reproducible_and_starts_at_identity(name):
    t = np.linspace(0, 10, 501)
    a = make_motion(name, seed=3, origin_mm=(1.0, 2.0, 1500.0))
    b = make_motion(name, seed=3, origin_mm=(1.0, 2.0, 1500.0))
    X = a.twist(t)
    assert X.shape == (501, 6) and np.all(np.isfinite(X))
    np.testing.assert_array_equal(X, b.twist(t))
    np.testing.assert_allclose(a.pose(np.array([0.0]))[0], np.eye(4), atol=1e-12)


@pytest.mark.parametrize("dominant", PAPER_PATTERNS)
def test_paper_patterns_are_dominated_by_their_dof(dominant):
    t = np.linspace(0, 10, 2001)
    k = ("wx", "wy", "wz", "vx", "vy", "vz").index(dominant)
    for seed in range(5):
        X = make_motion(dominant, seed=seed).twist(t)
        rms = np.sqrt(np.mean(X**2, axis=0))
        group = slice(0, 3) if k < 3 else slice(3, 6)
        others = np.delete(rms[group], k % 3)
        assert rms[k] > 2 * others.max()


def test_seeds_differ_and_numbers_name_patterns():
    t = np.linspace(0, 5, 100)
    assert not np.allclose(
        make_motion("random", seed=1).twist(t), make_motion("random", seed=2).twist(t)
    )
    np.testing.assert_array_equal(
        make_motion("3", seed=4).twist(t), make_motion("wy", seed=4).twist(t)
    )
    with pytest.raises(ValueError, match="unknown motion"):
        make_motion("spin")


def test_constant_motions():
    c = np.array([5.0, -3.0, 1500.0])
    t = np.linspace(0, 2, 11)
    rot = make_motion("rotate-z", origin_mm=c, rate_rad_s=1.5)
    np.testing.assert_allclose(rot.twist(t), np.tile([0, 0, 1.5, 0, 0, 0], (11, 1)))
    G = rot.pose(t)
    np.testing.assert_allclose(np.arctan2(G[:, 1, 0], G[:, 0, 0]), np.unwrap(1.5 * t), atol=1e-12)
    tr = make_motion("translate-z", origin_mm=c, speed_mm_s=80.0)
    np.testing.assert_allclose(tr.pose(t)[:, 2, 3], 80.0 * t)
    assert np.all(make_motion("static").twist(t) == 0)
