"""Reference twists from tracked poses, time offsets, resampling."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import random_twist

from ldvtool.core.motion import ConstantTwist, make_motion
from ldvtool.core.reference import (
    estimate_time_offset,
    poses_from_twist_truth,
    resample,
    se3_log,
    twist_from_poses,
)
from ldvtool.core.se3 import se3_exp


def board_start(rng: np.random.Generator) -> np.ndarray:
    G = se3_exp(np.concatenate([rng.normal(0, 0.3, 3), [0.0, 0.0, 0.0]]))
    G[:3, 3] = [rng.uniform(-100, 100), rng.uniform(-100, 100), 1500.0]
    return G


def test_se3_log_inverts_exp() -> None:
    rng = np.random.default_rng(0)
    xi = np.column_stack([rng.normal(0, 1.0, (50, 3)), rng.normal(0, 300, (50, 3))])
    np.testing.assert_allclose(se3_log(se3_exp(xi)), xi, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("seed", range(4))
def test_constant_screw_motion_is_recovered_exactly(seed: int) -> None:
    rng = np.random.default_rng(seed)
    c = rng.uniform(-200, 200, 3) + np.array([0.0, 0.0, 1000.0])
    X = random_twist(rng)
    motion = ConstantTwist(X, c)
    t = np.arange(0, 1.0, 1 / 500)
    T = poses_from_twist_truth(motion.pose(t), c, board_start(rng))
    out, ok = twist_from_poses(t, T, c, window_s=0.02, polyorder=1)
    assert ok[5:-5].all() and not ok[0]
    np.testing.assert_allclose(out[ok], np.tile(X, (ok.sum(), 1)), rtol=1e-7, atol=1e-6)


@pytest.mark.parametrize("name", ["wx", "vy", "random", "rotate-z"])
def test_smooth_motion_twist_from_exact_poses(name: str) -> None:
    rng = np.random.default_rng(3)
    c = np.array([10.0, -20.0, 1400.0])
    motion = make_motion(name, seed=1, origin_mm=c)
    t = np.arange(0, 4.0, 1 / 500)
    T = poses_from_twist_truth(motion.pose(t), c, board_start(rng))
    T[700:705] = np.nan  # the board lost for 5 frames
    out, ok = twist_from_poses(t, T, c, window_s=0.04, polyorder=2)
    assert not ok[700:705].any()
    truth = motion.twist(t)
    err = np.abs(out[ok] - truth[ok])
    # the window's bias (third derivative times window^2) is a few 1e-4 of the motion's size
    scale = np.abs(truth).max(axis=0)
    assert np.all(err.max(axis=0) < 2e-3 * np.maximum(scale, [0.1] * 3 + [10.0] * 3))


@pytest.mark.parametrize("offset", [0.0, 0.0123, -0.2371])
def test_time_offset_within_a_fraction_of_a_frame(offset: float) -> None:
    rng = np.random.default_rng(8)
    motion = make_motion("random", seed=2)
    t_est = np.arange(0, 20, 1 / 1500)
    X_est = motion.twist(t_est) + rng.normal(0, 0.01, (len(t_est), 6))
    t_ref = np.arange(0, 20, 1 / 500)  # reference clock: reads t_true - offset
    X_ref = motion.twist(t_ref + offset) + rng.normal(0, 0.01, (len(t_ref), 6))
    res = estimate_time_offset(t_est, X_est, t_ref, X_ref, max_offset_s=0.5)
    assert res.offset_s == pytest.approx(offset, abs=1e-3)  # half a frame at 500 fps
    assert np.isfinite(res.sigma_s) and res.sigma_s < 1e-3
    assert res.correlation > 0.99


def test_time_offset_refuses_streams_that_do_not_overlap() -> None:
    t = np.arange(0, 2, 0.001)
    X = np.column_stack([np.sin(t), np.zeros((len(t), 5))])
    with pytest.raises(ValueError, match="overlap"):
        estimate_time_offset(t, X, t + 10, X)


def test_resample_does_not_bridge_gaps() -> None:
    t = np.arange(10.0)
    X = np.tile(np.arange(10.0)[:, None], (1, 6))
    X[4] = np.nan
    out = resample(t, X, [0.5, 3.5, 4.5, 8.25, 20.0])
    assert out[0, 0] == pytest.approx(0.5) and out[3, 0] == pytest.approx(8.25)
    assert np.isnan(out[1, 0]) and np.isnan(out[2, 0]) and np.isnan(out[4, 0])
