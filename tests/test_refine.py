"""Beam refinement against a reference motion."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import well_conditioned_rig

from ldvtool.core.model import beam_velocities
from ldvtool.core.motion import make_motion
from ldvtool.core.reference import tracked_twist
from ldvtool.core.refine import RefineError, holdout_mask, perturbed_rig, refine_beams
from ldvtool.core.se3 import perpendicular_basis
from ldvtool.core.solver import predicted_sigma, solve
from ldvtool.io.calibration import load_rig
from ldvtool.io.examples import example_rig_path


def perturb(rig, rng, deg: float, mm: float):
    n = rig.n_beams
    theta = np.column_stack(
        [rng.normal(0, np.radians(deg), (n, 2)), rng.normal(0, mm, (n, 2))]
    ).ravel()
    return perturbed_rig(rig, theta)


@pytest.mark.parametrize("seed", range(3))
def test_refinement_recovers_perturbed_lines(seed: int) -> None:
    rng = np.random.default_rng(seed)
    true_rig = load_rig(example_rig_path()) if seed == 0 else well_conditioned_rig(rng)
    calib = perturb(true_rig, rng, 0.2, 1.0)
    motion = make_motion("random", seed=seed, origin_mm=true_rig.origin_mm, scale=2.0)
    t = np.arange(0, 12, 1 / 500)
    X = motion.twist(t)
    B = beam_velocities(true_rig.matrix(), X) + rng.normal(0, 0.3, (len(t), true_rig.n_beams))
    X_ref = X + rng.normal(0, 1, X.shape) * np.array([1e-3] * 3 + [0.3] * 3)  # rad/s, mm/s
    res = refine_beams(calib, t, B, X_ref)
    # the error the calibration adds on top of the noise floor (the true lines' error), in
    # units of each DOF's predicted sigma, is cut by far more than half
    held = holdout_mask(t)
    floor = np.sqrt(np.mean((solve(true_rig.matrix(), B[held]) - X_ref[held]) ** 2, axis=0))
    w = 1.0 / predicted_sigma(true_rig.matrix(), 0.3) ** 2
    added_before = np.sum(w * (res.rms_before**2 - floor**2))
    added_after = np.sum(w * np.maximum(res.rms_after**2 - floor**2, 0.0))
    assert added_after <= 0.25 * added_before
    # the true lines lie within the reported uncertainty of the refined ones
    truth = np.array(
        [true_params(c, tb) for c, tb in zip(calib.beams, true_rig.beams, strict=True)]
    )
    z = np.abs(res.theta - truth) / res.theta_sigma
    assert np.mean(z < 3.0) > 0.8, z


def true_params(cb, tb) -> list[float]:
    """The four parameters that move calibrated beam ``cb`` onto the true line ``tb``."""
    e1, e2 = perpendicular_basis(cb.direction)
    d = tb.direction / (tb.direction @ cb.direction)
    p = tb.point_mm + ((cb.point_mm - tb.point_mm) @ tb.direction) * tb.direction
    return [np.arctan(d @ e1), np.arctan(d @ e2), (p - cb.point_mm) @ e1, (p - cb.point_mm) @ e2]


def test_refinement_refuses_too_little_motion() -> None:
    rng = np.random.default_rng(1)
    rig = well_conditioned_rig(rng)
    t = np.arange(0, 5, 1 / 500)
    X = np.zeros((len(t), 6))
    X[:, 2] = 0.5  # rotation about one axis only
    B = beam_velocities(rig.matrix(), X)
    with pytest.raises(RefineError):
        refine_beams(rig, t, B, X)
    with pytest.raises(RefineError, match="usable reference samples"):
        refine_beams(rig, t[:10], B[:10], X[:10])


def _samples(rig, motion, duration: float, noise: float, seed: int, true_rig=None):
    from ldvtool.core.simulate import AcquisitionConfig, simulate

    cfg = AcquisitionConfig(mode="time-division", slot_rate_hz=1500.0, noise_mm_s=noise)
    s = simulate(rig, motion, duration, cfg, seed=seed, true_rig=true_rig).samples
    cols = rig.rows_of(s.beam)
    return s, cols


@pytest.mark.parametrize("seed", range(3))
def test_smoothed_beams_see_the_motion_through_the_references_filter(seed: int) -> None:
    from ldvtool.core.reference import derivative_fit_weights
    from ldvtool.core.refine import smoothed_beam_values

    rng = np.random.default_rng(seed)
    rig = load_rig(example_rig_path()) if seed == 0 else well_conditioned_rig(rng)
    motion = make_motion("random", seed=seed, origin_mm=rig.origin_mm, scale=2.0)
    s, cols = _samples(rig, motion, 3.0, 0.0, seed)
    valid = s.valid.copy()
    valid[(cols == 2) & (s.t_s > 1.5) & (s.t_s < 1.55)] = False  # one beam lost for 50 ms
    window = 0.6  # long enough for the filter to change this motion visibly
    t = np.arange(0.0, 3.0, 1 / 100)
    vals, avail = smoothed_beam_values(t, s.t_s, cols, s.velocity_mm_s, valid, 6, window, 3, 0.01)
    # only whole windows (to within a sample spacing), none cut by the ends or the gap
    assert not avail[t < 0.29].any() and not avail[t > 2.71].any()
    lost = (t > 1.21) & (t < 1.84)
    assert not avail[lost, 2].any() and avail[lost, 0].all()
    both = avail.all(axis=1)
    assert both.sum() > 0.4 * len(t)
    # each beam's true velocity through the reference's filter, by quadrature (the twists
    # follow: they are linear in the beam values)
    u = np.linspace(-window / 2, window / 2, 2001)
    k = derivative_fit_weights(u, window, 3) * (u[1] - u[0])
    A = rig.matrix()
    filtered = np.array([k @ (motion.twist(tq + u) @ A.T) for tq in t[both]])
    d_same = np.abs(vals[both] - filtered).max(axis=0)
    d_raw = np.abs(motion.twist(t[both]) @ A.T - filtered).max(axis=0)
    assert np.all(d_same < 0.05 * d_raw), (d_same, d_raw)


@pytest.mark.parametrize("seed", range(3))
def test_refinement_against_a_camera_like_reference(seed: int) -> None:
    """A reference much noisier in one DOF than the LDV (depth), with a clock offset: the
    smoothed fit halves the twist error against the truth, finds the offset, and its
    uncertainties are honest."""
    from ldvtool.core.reference import resample
    from ldvtool.core.refine import smoothed_beam_values
    from ldvtool.core.simulate import perturb_rig

    rng = np.random.default_rng(seed)
    rig = load_rig(example_rig_path()) if seed == 0 else well_conditioned_rig(rng)
    c = rig.origin_mm
    true_rig = perturb_rig(rig, seed=seed, angle_sigma_rad=np.radians(0.2), offset_sigma_mm=1.0)
    motion = make_motion("random", seed=seed, origin_mm=c, scale=0.5)
    s, cols = _samples(rig, motion, 6.0, 1.0, seed, true_rig)
    lag, window = 0.004, 0.3
    t_cam = np.arange(0.0, 6.0, 1 / 500)
    ref, ok = tracked_twist(motion, c, t_cam + lag, window, rng=np.random.default_rng(seed))
    t_ref, ref = t_cam[ok] + 0.001, ref[ok]  # the cross-correlation left 3 ms of offset
    vals, avail = smoothed_beam_values(
        t_ref, s.t_s, cols, s.velocity_mm_s, s.valid, 6, window, 3, 0.01
    )
    full = avail.all(axis=1)
    tk, B = t_ref[full], vals[full]
    res = refine_beams(rig, tk, B, resample(t_ref, ref, tk), reference=(t_ref, ref))
    offset = 0.001 - res.time_offset_s
    assert abs(offset - lag) < 2e-3  # one frame
    assert abs(offset - lag) < 3 * res.time_offset_sigma_s
    held = holdout_mask(tk)
    sig = predicted_sigma(rig.matrix(), 1.0)

    def err(r) -> float:
        e = (solve(r.matrix(), B[held]) - motion.twist(tk[held])) / sig
        return float(np.sqrt(np.mean(e**2)))

    assert err(res.rig) <= 0.5 * err(rig)
    truth = np.array(
        [true_params(cb, tb) for cb, tb in zip(rig.beams, true_rig.beams, strict=True)]
    )
    z = np.abs(res.theta - truth) / res.theta_sigma
    assert np.mean(z < 3.0) > 0.8, z


def _offset_and_line_z(seed: int, duration: float, window: float) -> tuple[float, np.ndarray]:
    """One seeded run of the camera-like refinement: (offset error, line errors) in sigmas."""
    from ldvtool.core.reference import resample
    from ldvtool.core.refine import smoothed_beam_values
    from ldvtool.core.simulate import perturb_rig

    rng = np.random.default_rng(seed)
    rig = well_conditioned_rig(rng)
    c = rig.origin_mm
    true_rig = perturb_rig(rig, seed=seed, angle_sigma_rad=np.radians(0.2), offset_sigma_mm=1.0)
    motion = make_motion("random", seed=seed, origin_mm=c, scale=0.5)
    s, cols = _samples(rig, motion, duration, 1.0, seed, true_rig)
    t_cam = np.arange(0.0, duration, 1 / 250)
    ref, ok = tracked_twist(motion, c, t_cam + 0.004, window, rng=np.random.default_rng(seed))
    t_ref, ref = t_cam[ok] + 0.001, ref[ok]  # true offset: -3 ms
    vals, avail = smoothed_beam_values(
        t_ref, s.t_s, cols, s.velocity_mm_s, s.valid, 6, window, 3, 0.01
    )
    full = avail.all(axis=1)
    tk, B = t_ref[full], vals[full]
    res = refine_beams(rig, tk, B, resample(t_ref, ref, tk), reference=(t_ref, ref))
    truth = np.array(
        [true_params(cb, tb) for cb, tb in zip(rig.beams, true_rig.beams, strict=True)]
    )
    z_tau = (res.time_offset_s + 0.003) / res.time_offset_sigma_s
    return z_tau, ((res.theta - truth) / res.theta_sigma).ravel()


def test_refinement_uncertainties_are_not_optimistic() -> None:
    """A small seeded Monte-Carlo on short recordings with a long window (few windows for 24
    lines and an offset, where the fit's own residuals understate the noise): the errors in
    units of the reported sigmas have an RMS near 1 (benchmarks/bench_refine_sigma.py for
    more runs; with the fit's own residuals it was 2.2 for both)."""
    runs = [_offset_and_line_z(seed, 3.5, 0.5) for seed in range(12)]
    z_tau = np.array([r[0] for r in runs])
    z_lines = np.concatenate([r[1] for r in runs])
    assert 0.6 < np.sqrt(np.mean(z_tau**2)) < 1.6, z_tau
    assert 0.7 < np.sqrt(np.mean(z_lines**2)) < 1.4
