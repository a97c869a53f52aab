"""refine against a tracker: the lines, T_R_W and the clock offset together."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import well_conditioned_rig
from test_refine import true_params

from ldvtool.core.calibration_error import perturbed_rig
from ldvtool.core.frame_align import TrackerReference, align_frame
from ldvtool.core.model import Beam
from ldvtool.core.motion import make_motion
from ldvtool.core.pipeline import solve_samples
from ldvtool.core.refine import holdout_mask, refine_against_reference, smoothed_beam_values
from ldvtool.core.refine_frame import constrained_basis, rigid_motion_basis, without_rigid_part
from ldvtool.core.se3 import so3_exp, so3_log
from ldvtool.core.simulate import AcquisitionConfig, simulate
from ldvtool.core.solver import predicted_sigma, pseudo_inverse
from ldvtool.core.trajectory import SimulatedTracker, reference_twists, simulated_trajectory
from ldvtool.io.calibration import load_rig
from ldvtool.io.examples import example_rig_path

SIGMA_RAD, SIGMA_MM = math.radians(0.2), 1.0


@pytest.mark.parametrize("seed", range(3))
def test_a_common_rigid_motion_of_the_beams_is_the_rigid_basis(seed: int) -> None:
    """Every beam moved by one small rigid motion (about c): its line parameters are G g to
    first order, and the subspace the fit keeps has no such part."""
    rng = np.random.default_rng(seed)
    rig = well_conditioned_rig(rng)
    g = np.concatenate([rng.normal(0, 1e-4, 3), rng.normal(0, 0.05, 3)])  # rad, mm
    R, c = so3_exp(g[:3]), rig.origin_mm
    moved = rig.with_beams(
        [Beam(b.id, R @ (b.point_mm - c) + c + g[3:], R @ b.direction) for b in rig.beams]
    )
    theta = np.ravel([true_params(a, b) for a, b in zip(rig.beams, moved.beams, strict=True)])
    G = rigid_motion_basis(rig)
    assert np.allclose(theta, G @ g, rtol=1e-3, atol=1e-8)
    scale = np.tile([1e-3, 1e-3, 1.0, 1.0], rig.n_beams)
    W = np.diag(rng.uniform(0.5, 2.0, 4 * rig.n_beams) / scale**2)
    T = constrained_basis(rig, scale, W)
    assert T.shape == (4 * rig.n_beams, 4 * rig.n_beams - 6)
    assert np.allclose(G.T @ W @ T, 0, atol=1e-6 * np.abs(G.T @ W).max())
    th = rng.normal(0, 1, 4 * rig.n_beams) * scale
    left = without_rigid_part(rig, th, W)
    assert np.allclose(G.T @ W @ left, 0, atol=1e-9 * np.abs(G.T @ W @ th).max())
    q = np.linalg.lstsq(T, left, rcond=None)[0]
    assert np.allclose(T @ q, left)


def held_out_error(rig, s, window_s: float, polyorder: int, motion, duration_s: float):
    """A function of a rig: its twists' RMS error against the truth on the held-out rows of a
    240 Hz grid (the beams through the reference's filter), in units of each DOF's noise
    1-sigma for 1 mm/s of beam noise."""
    t = np.arange(0.5, duration_s - 0.5, 1 / 240)
    cols = rig.rows_of(s.beam)
    vals, avail = smoothed_beam_values(
        t, s.t_s, cols, s.velocity_mm_s, s.valid, rig.n_beams, window_s, polyorder, 0.01
    )
    full = avail.all(axis=1)
    held = holdout_mask(t[full])
    B, X = vals[full][held], motion.twist(t[full][held])
    sig = predicted_sigma(rig.matrix(), 1.0)

    def err(r) -> float:
        return float(np.sqrt(np.mean(((B @ pseudo_inverse(r.matrix()).T - X) / sig) ** 2)))

    return err


def _honest(rig):
    """The rig with each beam's 1-sigma stated (0.2 deg and 1 mm per axis, as refine writes)."""
    stats = {"direction_sigma_deg": 0.2 * math.sqrt(2), "position_sigma_mm": math.sqrt(2)}
    return rig.with_beams(
        [Beam(b.id, b.point_mm, b.direction, {**b.extra, "refined": stats}) for b in rig.beams]
    )


@pytest.mark.slow
def test_refine_against_a_tracker_finds_its_frame_and_halves_the_error() -> None:
    """10 s of a lively motion, a tracker at 240 Hz (0.1 mm, 0.05 deg per frame) whose world
    frame is turned 40 deg and 2 m away, 12 ms behind; the beams 0.2 deg and 1 mm off each (their
    common rigid part removed): a first alignment with the calibrated beams absorbs their
    error, the joint fit finds T_R_W within 0.1 deg and 3 mm and halves the twist error against
    the truth on held-out data."""
    rig = _honest(load_rig(example_rig_path()))
    n, c = rig.n_beams, rig.origin_mm
    rng = np.random.default_rng(0)
    theta = np.column_stack([rng.normal(0, SIGMA_RAD, (n, 2)), rng.normal(0, SIGMA_MM, (n, 2))])
    W = np.diag(np.tile([SIGMA_RAD**-2] * 2 + [SIGMA_MM**-2] * 2, n))
    true_rig = perturbed_rig(rig, without_rigid_part(rig, theta.ravel(), W))
    motion = make_motion("random", seed=0, origin_mm=c)
    cfg = AcquisitionConfig(mode="time-division", slot_rate_hz=1500.0, noise_mm_s=1.0)
    s = simulate(rig, motion, 10.0, cfg, seed=0, true_rig=true_rig).samples
    tracker = SimulatedTracker()
    T_true = tracker.T_R_W()
    tw = reference_twists(simulated_trajectory(motion, c, 10.0, tracker, np.random.default_rng(5)))
    ref = TrackerReference(tw.series(), tw.window_s, tw.polyorder)

    def frame_error(T: np.ndarray) -> tuple[float, float]:
        angle = math.degrees(float(np.linalg.norm(so3_log(T[:3, :3] @ T_true[:3, :3].T))))
        return angle, float(np.linalg.norm(T[:3, 3] - T_true[:3, 3]))

    first = align_frame(solve_samples(s, rig, 0.01), ref, check_frame=False)
    fit = refine_against_reference(
        rig,
        s,
        ref,
        mode="time-division",
        rate_hz=1500.0,
        window_s=tw.window_s,
        polyorder=tw.polyorder,
    )
    frame = fit.offset.frame
    assert frame is not None
    angle, shift = frame_error(frame.T_R_W)
    assert angle < 0.1 and shift < 3.0, (angle, shift)
    a0, s0 = frame_error(first.T_R_W)
    assert a0 > 5 * angle and s0 > 5 * shift  # the first alignment took the beams' error
    assert abs(fit.offset.offset_s - tracker.offset_s) < 5e-4
    # held out, against the truth (beams through the tracker's filter)
    err = held_out_error(rig, s, tw.window_s, tw.polyorder, motion, 10.0)
    assert err(fit.result.rig) <= 0.5 * err(rig), (err(fit.result.rig), err(rig))
    # --json: the fitted frame under replay's keys
    data = fit.to_dict([], None)["reference"]
    assert np.allclose(data["frame"]["rotation_matrix"], frame.T_R_W[:3, :3])
    assert np.allclose(data["frame"]["translation_mm"], frame.T_R_W[:3, 3])
    assert len(data["frame"]["rotation_sigma_rad"]) == 3
    assert 0 < max(data["frame"]["translation_sigma_mm"]) < 3
    assert data["offset_s"] == fit.offset.offset_s and data["offset_sigma_s"] > 0
    # the beams' mean pose is the calibration's: no common rigid part in the refined lines
    G = rigid_motion_basis(rig)
    assert np.allclose(G.T @ W @ fit.result.theta.ravel(), 0, atol=1e-6)
