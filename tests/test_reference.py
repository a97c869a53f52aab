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


@pytest.mark.parametrize("seed", range(3))
def test_lost_frames_inside_a_bridged_gap_get_the_twist_too(seed: int) -> None:
    """Frames where the body was lost, in gaps up to max_gap_s, get a twist from the fit
    around their own (fitted) pose: exact for a constant screw motion."""
    rng = np.random.default_rng(seed)
    c = rng.uniform(-200, 200, 3) + np.array([0.0, 0.0, 1000.0])
    X = random_twist(rng)
    t = np.arange(0, 0.6, 1 / 500)
    T = poses_from_twist_truth(ConstantTwist(X, c).pose(t), c, board_start(rng))
    T[[100, 200, 201, 250, 251, 252, 253, 254, 255]] = np.nan
    out, ok = twist_from_poses(t, T, c, window_s=0.03, polyorder=1, max_gap_s=0.006)
    assert ok[[100, 200, 201]].all()  # one and two lost frames: bridged
    assert not ok[250:256].any()  # six: a gap longer than max_gap_s
    np.testing.assert_allclose(out[[100, 200, 201]], np.tile(X, (3, 1)), rtol=1e-7, atol=1e-6)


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


@pytest.mark.parametrize(("window", "polyorder"), [(0.04, 2), (0.2, 3), (0.3, 3), (0.1, 1)])
def test_derivative_fit_kernel_is_the_fits_filter_on_the_velocity(
    window: float, polyorder: int
) -> None:
    from ldvtool.core.reference import derivative_fit_weights

    s = np.linspace(-window / 2, window / 2, 4001)
    k = derivative_fit_weights(s, window, polyorder)
    ds = s[1] - s[0]
    assert np.sum(k) * ds == pytest.approx(1.0, abs=1e-3)
    assert k[0] == pytest.approx(0.0, abs=1e-9) and k[-1] == pytest.approx(0.0, abs=1e-9)
    assert derivative_fit_weights([window], window, polyorder)[0] == 0.0
    # the slope of the fit to the positions is their velocity smoothed with the kernel: a
    # translation along random sinusoids (no rotation, so the pose log is the position)
    rng = np.random.default_rng(polyorder)
    amp, freq, phase = (
        rng.normal(0, 50, (3, 4)),
        rng.uniform(1, 6, (3, 4)),
        rng.uniform(0, 6, (3, 4)),
    )

    def position(t: np.ndarray) -> np.ndarray:
        return np.einsum("dn,kdn->kd", amp, np.sin(2 * np.pi * freq * t[:, None, None] + phase))

    def velocity(t: np.ndarray) -> np.ndarray:
        w = 2 * np.pi * freq
        return np.einsum("dn,kdn->kd", amp * w, np.cos(w * t[:, None, None] + phase))

    t = np.arange(0, 2.2 * window, window / 400)  # dense: the discrete fit ~ the continuous one
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, 3] = position(t)
    out, ok = twist_from_poses(t, T, np.zeros(3), window, polyorder)
    full = ok & (t >= t[0] + window / 2) & (t <= t[-1] - window / 2)  # whole windows only
    tk = t[full][::20]
    smoothed = np.array([np.sum(k[:, None] * velocity(tq + s), axis=0) * ds for tq in tk])
    fit = out[full][::20, 3:]
    filtered = np.abs(smoothed - velocity(tk)).max()
    assert filtered > 1.0  # the filter does change these fast motions (mm/s) ...
    np.testing.assert_allclose(fit, smoothed, atol=2e-2 * filtered)  # ... exactly so


@pytest.mark.parametrize("seed", range(3))
def test_beam_offset_is_robust_to_a_calibration_error(seed: int) -> None:
    """With beams 0.2 deg and 1 mm off, the measured angular velocity holds some translation and
    its correlation peak moves by several ms; the beam values' stays within a frame."""
    import math

    from ldvtool.core.pipeline import InterpolationPipeline
    from ldvtool.core.simulate import AcquisitionConfig, perturb_rig, simulate
    from ldvtool.core.timing import default_max_gap_s
    from ldvtool.io.calibration import load_rig
    from ldvtool.io.examples import example_rig_path

    rig = load_rig(example_rig_path())
    c = rig.origin_mm
    true_rig = perturb_rig(rig, seed=seed, angle_sigma_rad=math.radians(0.2), offset_sigma_mm=1.0)
    motion = make_motion("random", seed=seed, origin_mm=c, scale=0.5)
    cfg = AcquisitionConfig(mode="time-division", slot_rate_hz=1500.0, noise_mm_s=1.0)
    s = simulate(rig, motion, 6.0, cfg, seed=seed, true_rig=true_rig).samples
    pipe = InterpolationPipeline(rig, default_max_gap_s(6, "time-division", 1500.0))
    parts = [pipe.push(s), pipe.finish()]
    t = np.concatenate([p.t_s for p in parts])
    X = np.concatenate([p.twist for p in parts])
    lag = 0.005
    t_ref = np.arange(0.0, 6.0, 1 / 500)
    X_ref = motion.twist(t_ref + lag)
    beams = estimate_time_offset(t, X, t_ref, X_ref, max_offset_s=0.5, A=rig.matrix())
    omega = estimate_time_offset(t, X, t_ref, X_ref, max_offset_s=0.5)
    assert abs(beams.offset_s - lag) < 2e-3  # one frame at 500 fps
    assert abs(beams.offset_s - lag) < abs(omega.offset_s - lag)


@pytest.mark.parametrize("fps", [100.0, 250.0, 500.0])
def test_windows_of_whole_frame_periods_give_every_interior_frame(fps: float) -> None:
    """A window of six frame periods holds seven frames at every frame, whatever the rounding
    of ``k / fps``: no interior frame loses its twist."""
    t = np.arange(60) / fps
    G = np.tile(np.eye(4), (len(t), 1, 1))
    G[:, 0, 3] = 10.0 * t  # 10 mm/s along x
    twist, ok = twist_from_poses(t, G, window_s=6 / fps, polyorder=2)
    assert ok[3:-3].all() and not ok[:2].any() and not ok[-2:].any()
    assert np.allclose(twist[ok, 3], 10.0) and np.allclose(twist[ok, :3], 0.0, atol=1e-9)
