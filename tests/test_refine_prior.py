"""refine with the chessboard calibration's covariance as a prior (MAP)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import well_conditioned_rig
from test_refine import true_params

from ldvtool.core.calibration_error import ErrorModel, default_line_covariance
from ldvtool.core.motion import make_motion
from ldvtool.core.reference import resample, tracked_twist
from ldvtool.core.refine import holdout_mask, refine_beams, smoothed_beam_values
from ldvtool.core.refine_prior import MIN_GAIN, motion_report
from ldvtool.core.refine_report import refine_warnings
from ldvtool.core.simulate import AcquisitionConfig, perturb_rig, simulate
from ldvtool.core.solver import pseudo_inverse
from ldvtool.io.calibration import load_rig
from ldvtool.io.examples import example_rig_path

SIGMA_RAD, SIGMA_MM = math.radians(0.2), 1.0
HONEST = np.diag([SIGMA_RAD**2] * 2 + [SIGMA_MM**2] * 2)


def _case(seed: int, pattern: str, duration: float, scale: float):
    """A calibration, its true beams (0.2 deg and 1 mm per beam off), and a camera-like
    reference of the motion with the beams smoothed like it."""
    rng = np.random.default_rng(seed)
    rig = load_rig(example_rig_path()) if seed == 0 else well_conditioned_rig(rng)
    c = rig.origin_mm
    true_rig = perturb_rig(rig, seed=seed, angle_sigma_rad=SIGMA_RAD, offset_sigma_mm=SIGMA_MM)
    motion = make_motion(pattern, seed=seed, origin_mm=c, scale=scale)
    cfg = AcquisitionConfig(mode="time-division", slot_rate_hz=1500.0, noise_mm_s=1.0)
    s = simulate(rig, motion, duration, cfg, seed=seed, true_rig=true_rig).samples
    t_cam = np.arange(0.0, duration, 1 / 500)
    ref, ok = tracked_twist(motion, c, t_cam + 0.004, 0.3, rng=np.random.default_rng([seed, 7]))
    t_ref, ref = t_cam[ok] + 0.001, ref[ok]
    cols = rig.rows_of(s.beam)
    vals, avail = smoothed_beam_values(
        t_ref, s.t_s, cols, s.velocity_mm_s, s.valid, rig.n_beams, 0.3, 3, 0.01
    )
    full = avail.all(axis=1)
    tk, B = t_ref[full], vals[full]
    return rig, true_rig, tk, B, (t_ref, ref)


def _calibration_error(rig, true_rig, B) -> np.ndarray:
    """(6,) per DOF, the RMS twist error the lines alone cause on the rows of B (the beam
    noise cancels: both rigs see the same values)."""
    diff = B @ (pseudo_inverse(rig.matrix()) - pseudo_inverse(true_rig.matrix())).T
    return np.asarray(np.sqrt(np.mean(diff**2, axis=0)))


def _noise_band(res, X) -> np.ndarray:
    """(6,) the RMS twist error that the fit's own posterior covariance predicts on twists X."""
    model = ErrorModel(res.rig, res.theta_covariance, ("refined",) * res.rig.n_beams)
    M = np.einsum("ape,ke->kap", model.tensor(), X)
    C = np.einsum("kap,pq,kbq->kab", M, res.covariance, M)
    return np.asarray(np.sqrt(np.mean(np.einsum("kaa->ka", C), axis=0)))


@pytest.mark.slow
def test_a_barely_moved_board_leaves_the_lines_as_calibrated() -> None:
    """0.75 deg of back-and-forth about z for 4 s: on its own the fit moves the lines by noise
    and makes every DOF worse; with the prior they stay as calibrated, the posterior is the
    prior, and the message names the DOFs the motion missed."""
    rig, true_rig, tk, B, ref = _case(1, "wz", 4.0, 0.05)
    prior = np.repeat(default_line_covariance()[None], rig.n_beams, axis=0)
    X = resample(*ref, tk)
    alone = refine_beams(rig, tk, B, X, reference=ref)
    res = refine_beams(rig, tk, B, X, reference=ref, prior=prior)
    held = holdout_mask(tk)
    before = _calibration_error(rig, true_rig, B[held])
    assert np.sum(_calibration_error(alone.rig, true_rig, B[held]) ** 2) > 2 * np.sum(before**2)
    assert res.motion is not None and not res.motion.informative
    assert res.motion.largest_gain < MIN_GAIN
    assert np.all(res.theta == 0) and np.allclose(res.rig.directions, rig.directions)
    assert res.theta_covariance is not None
    assert np.allclose(res.theta_covariance, prior)
    assert np.allclose(res.rms_after, res.rms_before)
    message = refine_warnings(rig, res)[0]
    assert "the lines are left as calibrated" in message
    assert "the motion hardly moved in" in message


@pytest.mark.parametrize("seed", range(2))
def test_one_dominant_dof_makes_no_dof_worse_and_the_posterior_is_honest(seed: int) -> None:
    """4 s of mostly wz at a third of the paper's amplitude: with the prior no held-out DOF's
    calibration error grows beyond what the posterior allows, the total error is cut, and the
    true lines lie within the posterior's sigmas."""
    rig, true_rig, tk, B, ref = _case(seed, "wz", 4.0, 1 / 3)
    prior = np.repeat(HONEST[None], rig.n_beams, axis=0)
    res = refine_beams(rig, tk, B, resample(*ref, tk), reference=ref, prior=prior)
    assert res.motion is not None and res.motion.informative
    held = holdout_mask(tk)
    before = _calibration_error(rig, true_rig, B[held])
    after = _calibration_error(res.rig, true_rig, B[held])
    X = B[held] @ pseudo_inverse(true_rig.matrix()).T
    assert np.all(after <= before + 2 * _noise_band(res, X)), (after, before)
    assert np.sum(after**2) < 0.25 * np.sum(before**2)
    truth = np.array([true_params(a, b) for a, b in zip(rig.beams, true_rig.beams, strict=True)])
    z = (res.theta - truth) / res.theta_sigma
    assert 0.6 < float(np.sqrt(np.mean(z**2))) < 1.5, z
    # the posterior is tighter than the prior everywhere, and the gain says by how much
    assert res.gain is not None and np.all(res.gain >= 1 - 1e-9)
    assert np.allclose(res.prior_sigma, np.sqrt(np.diag(HONEST))[None].repeat(rig.n_beams, 0))


@pytest.mark.slow
def test_a_rich_motion_still_halves_the_error() -> None:
    """6 s of the random motion: with the prior (even the default, smaller than the true
    error) the error against the truth on held-out data is cut by more than half, as on the
    motion alone."""
    rig, true_rig, tk, B, ref = _case(0, "random", 6.0, 0.5)
    held = holdout_mask(tk)
    before = np.sum(_calibration_error(rig, true_rig, B[held]) ** 2)
    for one in (HONEST, default_line_covariance()):
        prior = np.repeat(one[None], rig.n_beams, axis=0)
        res = refine_beams(rig, tk, B, resample(*ref, tk), reference=ref, prior=prior)
        assert res.motion is not None and res.motion.informative
        after = np.sum(_calibration_error(res.rig, true_rig, B[held]) ** 2)
        assert after < 0.25 * before


def test_missing_dofs_are_those_the_motion_hardly_moved_in() -> None:
    """Each DOF against the largest of its kind (rotations, translations), all of a kind when
    none moved; the lines are left when no parameter's 1-sigma shrinks enough."""
    t = np.linspace(0, 1, 200)
    X = np.zeros((200, 6))
    X[:, 2] = 0.5 * np.sin(6 * t)  # rad/s about z
    X[:, 5] = 40.0 * np.cos(5 * t)  # mm/s along z
    X[:, 0] = 0.001  # hardly any rotation about x
    rep = motion_report(X, None, None)
    assert rep.missing == ("wx", "wy", "vx", "vy") and rep.informative
    assert rep.relative[2] == 1 and rep.relative[5] == 1
    sigma = np.full((6, 4), 1e-3)
    prior = np.repeat(np.diag([1.1e-6, 1.1e-6, 1.1e-6, 1.1e-6])[None], 6, axis=0)
    rep = motion_report(X, sigma, prior)
    assert not rep.informative and rep.largest_gain == pytest.approx(math.sqrt(1.1), rel=1e-9)
    assert "the motion hardly moved in wx, wy, vx, vy (wx 0.0573 deg/s" in (rep.message() or "")
    X[:, 3:] = 0.0  # no translation at all
    assert motion_report(X, None, None).missing == ("wx", "wy", "vx", "vy", "vz")


def test_the_fits_row_derivatives_are_the_error_models() -> None:
    """The rows' derivatives the fit's Jacobian is built from are, at the calibration, those of
    the calibration error model (one parametrisation), and away from it those of
    perturbed_rig."""
    from ldvtool.core.calibration_error import perturbed_rig, row_gradients
    from ldvtool.core.refine import line_row_derivatives

    rig = well_conditioned_rig(np.random.default_rng(4))
    G = line_row_derivatives(rig, np.zeros(4 * rig.n_beams))
    assert np.allclose(G, row_gradients(rig), rtol=1e-6, atol=1e-6)
    theta = np.random.default_rng(5).normal(0, 1, (rig.n_beams, 4)) * [3e-3, 3e-3, 2.0, 2.0]
    G = line_row_derivatives(rig, theta)
    for j, h in enumerate((1e-6, 1e-6, 1e-3, 1e-3)):
        step = np.zeros_like(theta)
        step[:, j] = h
        num = perturbed_rig(rig, theta + step).matrix() - perturbed_rig(rig, theta - step).matrix()
        assert np.allclose(G[:, j], num / (2 * h), rtol=1e-5, atol=1e-5)
