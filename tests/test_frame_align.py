"""Frame and clock alignment of a tracker's twists (core.frame_align), on seeded simulations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ldvtool.core.frame_align import (
    FRAMES_PER_WINDOW,
    FrameError,
    TrackerReference,
    align_frame,
    twists_in_rig,
    wahba_rotation,
)
from ldvtool.core.motion import SmoothMotion, make_motion
from ldvtool.core.reference import AlignmentError, align_reference, twist_from_poses
from ldvtool.core.samples import TwistSeries
from ldvtool.core.se3 import so3_exp, so3_log
from ldvtool.core.trajectory import SimulatedTracker, reference_twists, simulated_trajectory

C_MM = np.array([70.0, -70.0, 840.0])


def _tracker(seed: int, angle_deg: float = 40.0, distance_mm: float = 2000.0, **kw):
    """A tracker whose W is turned by ``angle_deg`` about a random axis, its origin
    ``distance_mm`` from R's in a random direction."""
    rng = np.random.default_rng([seed, 7])
    axis = tuple(rng.normal(size=3))
    away = tuple(rng.normal(size=3))
    return SimulatedTracker(
        angle_deg=angle_deg, axis=axis, distance_mm=distance_mm, direction=away, **kw
    )


def _frame(seed: int, angle_deg: float = 40.0) -> np.ndarray:
    return _tracker(seed, angle_deg).T_R_W()


def simulated_tracker(motion, duration_s, tracker, seed, window_s=None):
    """The tracker's reference of ``motion`` (0 to ``duration_s`` on the motion's clock)."""
    rng = np.random.default_rng([seed, 3])
    traj = simulated_trajectory(motion, motion.origin_mm, duration_s, tracker, rng)
    rt = reference_twists(traj, window_s)
    return TrackerReference(rt.series(), rt.window_s, rt.polyorder)


def _rig_twists(motion, seed: int, rate_hz=1500.0, duration_s=8.0, w_noise=0.01, v_noise=1.0):
    """The rig's twist stream at c: the truth with white noise (rad/s, mm/s per sample)."""
    rng = np.random.default_rng([seed, 11])
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    X = motion.twist(t)
    X = X + rng.normal(0, 1, X.shape) * np.r_[[w_noise] * 3, [v_noise] * 3]
    return TwistSeries(t, X, C_MM)


def _errors(fa, T):
    rot = so3_log(fa.rotation_matrix @ T[:3, :3].T)
    return rot, fa.translation_mm - T[:3, 3]


@pytest.mark.parametrize(
    ("seed", "rate_hz", "offset_s", "angle_deg"),
    [
        (0, 240.0, 0.012, 40.0),
        (1, 120.0, -0.035, 120.0),
        (2, 360.0, 0.25, 10.0),
        (3, 240.0, 0.0, 170.0),
    ],
)
def test_frame_and_offset_recovered_within_their_sigmas(seed, rate_hz, offset_s, angle_deg):
    c = C_MM
    motion = make_motion("random", seed=seed, origin_mm=c, scale=2.0)
    tracker = _tracker(seed, angle_deg, rate_hz=rate_hz, offset_s=offset_s)
    T = tracker.T_R_W()
    est = _rig_twists(motion, seed)
    ref = simulated_tracker(motion, 8.5, tracker, seed)
    fa = align_frame(est, ref)
    rot, trans = _errors(fa, T)
    off_err = fa.offset_s - offset_s
    assert np.degrees(np.linalg.norm(rot)) < 0.05
    assert np.linalg.norm(trans) < 1.0
    assert abs(off_err) < 5e-4
    assert np.all(np.abs(rot) < 4 * fa.rotation_sigma_rad)
    assert np.all(np.abs(trans) < 4 * fa.translation_sigma_mm)
    assert abs(off_err) < 4 * fa.offset_sigma_s
    # the sigmas are those of this motion and noise, not a floor: well below the limits
    assert np.all(fa.rotation_sigma_rad > 0) and np.all(fa.rotation_sigma_rad < math.radians(0.05))
    assert np.all(fa.translation_sigma_mm > 0) and np.all(fa.translation_sigma_mm < 1.0)
    assert not fa.given
    # the residual is the noise's: rig's (smoothed) and the tracker's, far below the motion
    assert np.all(fa.residual_rms[:3] < 0.02) and np.all(fa.residual_rms[3:] < 3.0)
    # the frames kept: FRAMES_PER_WINDOW per fitting window, or all of a slower tracker's
    per_s = min(rate_hz, FRAMES_PER_WINDOW / ref.window_s)
    assert 0.85 * (8.0 - abs(offset_s)) * per_s < fa.rows <= 8.5 * per_s


def test_noise_free_alignment_is_exact():
    motion = make_motion("random", seed=5, origin_mm=C_MM, scale=2.0)
    tracker = _tracker(5, noise_mm=0.0, noise_deg=0.0, offset_s=0.02)
    T = tracker.T_R_W()
    est = _rig_twists(motion, 5, w_noise=0.0, v_noise=0.0)
    ref = simulated_tracker(motion, 8.0, tracker, 5)
    fa = align_frame(est, ref)
    rot, trans = _errors(fa, T)
    assert np.degrees(np.linalg.norm(rot)) < 2e-3
    assert np.linalg.norm(trans) < 0.05
    assert abs(fa.offset_s - 0.02) < 1e-5


def test_known_frame_only_the_clock_is_estimated():
    motion = make_motion("random", seed=6, origin_mm=C_MM, scale=2.0)
    tracker = _tracker(6, offset_s=-0.012)
    T = tracker.T_R_W()
    est = _rig_twists(motion, 6)
    ref = simulated_tracker(motion, 8.0, tracker, 6)
    given = TrackerReference(ref.series, ref.window_s, ref.polyorder, T)
    fa = align_frame(est, given)
    assert fa.given
    np.testing.assert_allclose(fa.T_R_W, T)
    assert np.all(fa.rotation_sigma_rad == 0) and np.all(fa.translation_sigma_mm == 0)
    assert abs(fa.offset_s + 0.012) < 4 * fa.offset_sigma_s
    assert abs(fa.offset_s + 0.012) < 5e-4


def test_align_reference_puts_a_tracker_in_the_rig_frame_on_the_ldv_clock():
    motion = make_motion("random", seed=8, origin_mm=C_MM, scale=2.0)
    est = _rig_twists(motion, 8)
    ref = simulated_tracker(motion, 8.0, _tracker(8), 8)
    shifted, off = align_reference(np.eye(6), est, ref)
    assert off.frame is not None and off.offset_s == off.frame.offset_s
    np.testing.assert_allclose(shifted.origin_mm, C_MM)
    good = shifted.ok & (shifted.t_s > 0.3) & (shifted.t_s < 7.7)
    truth = motion.twist(shifted.t_s[good])
    err = shifted.twist[good] - truth
    scale = np.sqrt(np.mean(truth**2, axis=0))
    # the tracker's own noise (0.1 mm, about 1 mrad per frame) through its 0.2 s fit
    assert np.all(np.sqrt(np.mean(err**2, axis=0)) < 0.05 * scale)
    d = off.frame.to_dict()
    assert set(d) >= {"rotation_matrix", "translation_mm", "rotation_sigma_rad"}
    assert np.asarray(d["rotation_matrix"]).shape == (3, 3)
    assert len(d["translation_sigma_mm"]) == 3


def test_adjoint_matches_the_poses_differentiated_in_the_rig_frame():
    motion = make_motion("random", seed=9, origin_mm=C_MM, scale=2.0)
    tracker = _tracker(9, 75.0, rate_hz=500.0, noise_mm=0.0, noise_deg=0.0, offset_s=0.0)
    T = tracker.T_R_W()
    ref = simulated_tracker(motion, 2.0, tracker, 9, window_s=0.05)
    t = ref.series.t_s
    start = np.eye(4)
    start[:3, 3] = C_MM
    # the same marker seen in R directly, differentiated there
    from ldvtool.core.reference import poses_from_twist_truth

    T_R_M = poses_from_twist_truth(motion.pose(t), C_MM, start)
    in_R, ok = twist_from_poses(t, T_R_M, C_MM, 0.05)
    assert ok.sum() > 900 and np.array_equal(ok, ref.series.ok)
    got = twists_in_rig(T, ref.series.twist[ok], C_MM)
    np.testing.assert_allclose(got, in_R[ok], atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_wahba_recovers_a_rotation(seed):
    rng = np.random.default_rng(seed)
    R = so3_exp(rng.normal(size=3))
    a = rng.normal(size=(50, 3))
    np.testing.assert_allclose(wahba_rotation(a, a @ R.T), R, atol=1e-12)


def _one_axis_motion(seed: int) -> SmoothMotion:
    """Rotation about the z axis only, translation in every direction."""
    rng = np.random.default_rng([seed, 5])
    r_amp = np.zeros((3, 3))
    r_amp[2] = rng.normal(0, 0.5, 3)
    p_amp = rng.normal(0, 60.0, (3, 3))
    freq = rng.uniform(0.3, 1.0, (3, 3))
    phase = rng.uniform(0, 2 * np.pi, (3, 3))
    return SmoothMotion(r_amp, freq, phase, p_amp, freq[::-1], phase[::-1], C_MM)


@pytest.mark.parametrize("seed", [0, 1])
def test_rotation_about_one_axis_names_that_axis(seed):
    motion = _one_axis_motion(seed)
    tracker = _tracker(seed, offset_s=0.01)
    T = tracker.T_R_W()
    est = _rig_twists(motion, seed)
    ref = simulated_tracker(motion, 8.0, tracker, seed)
    with pytest.raises(FrameError, match="stays along one axis") as info:
        align_frame(est, ref)
    assert "rotation" in info.value.part and "translation" in info.value.part
    assert info.value.overlap
    # the axis named in the tracker's frame is R's z seen from W
    axis_W = T[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    text = str(info.value)
    named = np.array([float(x) for x in text.split("(")[1].split(")")[0].split(",")])
    assert abs(abs(named @ axis_W) - 1.0) < 0.02


def _translation_motion(seed: int) -> SmoothMotion:
    """Translation in every direction, no rotation."""
    rng = np.random.default_rng([seed, 6])
    p_amp = rng.normal(0, 60.0, (3, 3))
    freq = rng.uniform(0.3, 1.0, (3, 3))
    phase = rng.uniform(0, 2 * np.pi, (3, 3))
    return SmoothMotion(np.zeros((3, 3)), freq, phase, p_amp, freq, phase, C_MM)


def test_no_rotation_leaves_the_translation_unobservable():
    motion = _translation_motion(4)
    est = _rig_twists(motion, 4)
    ref = simulated_tracker(motion, 8.0, _tracker(4), 4)
    with pytest.raises(FrameError, match="translation of T_R_W") as info:
        align_frame(est, ref)
    assert "translation" in info.value.part


def test_a_known_frame_aligns_the_clock_without_rotation():
    motion = _translation_motion(12)
    tracker = _tracker(12, offset_s=0.03)
    T = tracker.T_R_W()
    est = _rig_twists(motion, 12)
    ref = simulated_tracker(motion, 8.0, tracker, 12)
    fa = align_frame(est, TrackerReference(ref.series, T_R_W=T))
    assert abs(fa.offset_s - 0.03) < 1e-3
    assert abs(fa.offset_s - 0.03) < 4 * fa.offset_sigma_s


def test_a_reference_not_overlapping_in_time_is_refused():
    motion = make_motion("random", seed=2, origin_mm=C_MM, scale=2.0)
    est = _rig_twists(motion, 2)
    # the tracker's clock 20 s ahead of the LDV's: its frames of the recording's 8 s are
    # stamped 20-28 s, and the offset searched is at most a second
    ref = simulated_tracker(motion, 8.0, _tracker(2, offset_s=-20.0), 2)
    ref = TrackerReference(
        TwistSeries(ref.series.t_s + 40.0, ref.series.twist, np.zeros(3), ref.series.ok)
    )
    with pytest.raises(AlignmentError, match="does not overlap") as info:
        align_frame(est, ref)
    assert not info.value.overlap


def test_a_short_overlap_is_refused_not_fitted():
    motion = make_motion("random", seed=3, origin_mm=C_MM, scale=2.0)
    est = _rig_twists(motion, 3)
    ref = simulated_tracker(motion, 8.0, _tracker(3), 3)
    late = ref.series.t_s > 7.7
    ref = TrackerReference(
        TwistSeries(ref.series.t_s[late], ref.series.twist[late], np.zeros(3), ref.series.ok[late])
    )
    with pytest.raises(AlignmentError, match="needed to align it"):
        align_frame(est, ref)


def test_replay_aligns_a_tracker_and_reports_the_frame():
    from ldvtool.core.estimators import EstimatorSpec
    from ldvtool.core.replay import replay_recording
    from ldvtool.core.simulate import AcquisitionConfig, simulate
    from ldvtool.io.calibration import load_calibration
    from ldvtool.io.examples import example_rig_path

    rig = load_calibration(example_rig_path()).rig
    motion = make_motion("random", seed=4, origin_mm=rig.origin_mm, scale=2.0)
    cfg = AcquisitionConfig(mode="time-division", slot_rate_hz=1500.0, noise_mm_s=1.0)
    sim = simulate(rig, motion, 6.0, cfg, seed=4)
    tracker = _tracker(4)
    T = tracker.T_R_W()
    ref = simulated_tracker(motion, 6.0, tracker, 4)

    class Reader:
        def __init__(self) -> None:
            self.metadata = {"mode": "time-division", "slot_rate_hz": 1500.0}

        def chunks(self):
            for lo in range(0, len(sim.samples), 20000):
                yield sim.samples.slice(lo, lo + 20000)

    spec = EstimatorSpec("interp", None, 0.5, "ca", math.inf, False)
    res = replay_recording(Reader(), rig, spec, reference=ref)
    assert res.offset is not None and res.offset.frame is not None
    fa = res.offset.frame
    rot, trans = _errors(fa, T)
    assert np.degrees(np.linalg.norm(rot)) < 0.05 and np.linalg.norm(trans) < 1.0
    assert abs(fa.offset_s - 0.012) < 5e-4
    d = res.to_dict("rec.h5", None, None, None)["reference"]
    assert d["offset_s"] == fa.offset_s and d["offset_sigma_s"] == fa.offset_sigma_s
    np.testing.assert_allclose(d["frame"]["rotation_matrix"], fa.rotation_matrix)
    np.testing.assert_allclose(d["frame"]["translation_mm"], fa.translation_mm)
    assert len(d["frame"]["rotation_sigma_rad"]) == 3
    # the metrics compare the LDV with the tracker in the rig's frame: small against the motion
    assert res.metrics is not None and res.agreement is not None
    assert res.agreement.problems() == []


def test_a_part_known_too_poorly_is_named_with_its_direction():
    from ldvtool.core.frame_align import _check_sigmas

    R = so3_exp([0.3, -0.2, 0.5])
    cov = np.diag([1e-8, 1e-8, 1e-8, 0.01, 0.01, 0.01, 1e-10])
    _check_sigmas(R, cov)  # 0.006 deg and 0.1 mm: fine
    u = np.array([0.0, 0.6, 0.8])
    cov[:3, :3] += math.radians(2.0) ** 2 * np.outer(u, u)
    with pytest.raises(FrameError, match=r"rotation about \(\+0.00, \+0.60, \+0.80\)") as info:
        _check_sigmas(R, cov)
    assert info.value.part == "rotation" and "2 deg (1-sigma)" in str(info.value)
    cov[3:6, 3:6] += 400.0 * np.outer([1.0, 0, 0], [1.0, 0, 0])
    with pytest.raises(FrameError, match=r"\(1-sigma\); the translation along \(\+1.00") as info:
        _check_sigmas(R, cov)
    assert info.value.part == "rotation and translation"


def test_dropped_frames_and_gaps_in_the_tracker_are_aligned_around():
    from ldvtool.core.trajectory import PoseTrajectory

    motion = make_motion("random", seed=13, origin_mm=C_MM, scale=2.0)
    tracker = _tracker(13)
    rng = np.random.default_rng(13)
    traj = simulated_trajectory(motion, C_MM, 8.0, tracker, rng)
    keep = rng.random(len(traj)) > 0.05  # 5 % of the frames dropped
    keep &= ~((traj.t_s > 2.0) & (traj.t_s < 2.4)) & ~((traj.t_s > 5.0) & (traj.t_s < 5.5))
    rt = reference_twists(PoseTrajectory(traj.t_s[keep], traj.T_W_M[keep]))
    assert rt.dropped > 0 and len(rt.gaps_s) == 2
    fa = align_frame(_rig_twists(motion, 13), TrackerReference(rt.series(), rt.window_s))
    rot, trans = _errors(fa, tracker.T_R_W())
    assert np.degrees(np.linalg.norm(rot)) < 0.05 and np.linalg.norm(trans) < 1.0
    assert abs(fa.offset_s - tracker.offset_s) < 5e-4
    assert np.all(np.abs(rot) < 4 * fa.rotation_sigma_rad)


def test_like_reference_drift_is_not_spoiled_by_the_filter_s_missing_ends():
    from ldvtool.core.estimators import EstimatorSpec
    from ldvtool.core.replay import replay_recording
    from ldvtool.core.simulate import AcquisitionConfig, simulate
    from ldvtool.io.calibration import load_calibration
    from ldvtool.io.examples import example_rig_path

    rig = load_calibration(example_rig_path()).rig
    motion = make_motion("random", seed=3, origin_mm=rig.origin_mm, scale=2.0)
    cfg = AcquisitionConfig(mode="time-division", slot_rate_hz=1500.0, noise_mm_s=1.0)
    sim = simulate(rig, motion, 6.0, cfg, seed=3)
    ref = simulated_tracker(motion, 6.0, _tracker(3), 3)

    class Reader:
        def __init__(self) -> None:
            self.metadata = {"mode": "time-division", "slot_rate_hz": 1500.0}

        def chunks(self):
            yield sim.samples

    spec = EstimatorSpec("interp", None, 0.5, "ca", math.inf, False)
    plain = replay_recording(Reader(), rig, spec, reference=ref).metrics
    like = replay_recording(Reader(), rig, spec, reference=ref, reference_filter=(0.2, 3)).metrics
    assert plain is not None and like is not None
    # the rows the filter cannot give (its half window at each end) are left out, not zeros
    assert like.n_missing > 0
    assert like.drift_rotation_angle_deg < max(1.0, 3 * plain.drift_rotation_angle_deg)
    assert like.drift_translation_norm_mm < max(3.0, 3 * plain.drift_translation_norm_mm)
