"""Beam refinement against a reference motion."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import well_conditioned_rig

from ldvtool.core.model import beam_velocities
from ldvtool.core.motion import make_motion
from ldvtool.core.refine import RefineError, _twists, holdout_mask, perturbed_rig, refine_beams
from ldvtool.core.solver import predicted_sigma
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
    X_ref = X + rng.normal(0, 1, X.shape) * [1e-3] * 3 + rng.normal(0, 1, X.shape) * [0.3] * 3
    res = refine_beams(calib, t, B, X_ref)
    # the error the calibration adds on top of the noise floor (the true lines' error), in
    # units of each DOF's predicted sigma, is cut by far more than half
    held = holdout_mask(t)
    floor = np.sqrt(np.mean((_twists(true_rig, B[held]) - X_ref[held]) ** 2, axis=0))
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
    from ldvtool.core.refine import _basis

    e1, e2 = _basis(cb.direction)
    d = tb.direction / (tb.direction @ cb.direction)
    p = tb.origin_mm + ((cb.origin_mm - tb.origin_mm) @ tb.direction) * tb.direction
    return [np.arctan(d @ e1), np.arctan(d @ e2), (p - cb.origin_mm) @ e1, (p - cb.origin_mm) @ e2]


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
