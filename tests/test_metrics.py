"""Table 1 / Sec. 4.3 figures: bias, std, RMS per DOF and norm; pose drift."""

from __future__ import annotations

import numpy as np

from ldvtool.core.metrics import compare
from ldvtool.core.motion import make_motion
from ldvtool.core.samples import TwistSeries


def _truth(seed, t):
    m = make_motion("random", seed=seed)
    return TwistSeries(t, m.twist(t))


def test_perfect_estimate_has_zero_errors_and_drift():
    t = np.linspace(0, 12, 3001)
    for seed in range(3):
        truth = _truth(seed, t)
        m = compare(truth, truth)
        for st in m.errors.values():
            assert st.mean == 0 and st.std == 0 and st.rms == 0
        assert m.drift_rotation_angle_deg == 0 and m.drift_translation_norm_mm == 0
        assert m.drift_time_s == 10.0 and m.n_rows == len(t)


def test_bias_noise_and_drift_of_a_constant_error():
    rng = np.random.default_rng(1)
    t = np.linspace(0, 10, 5001)
    for seed in range(3):
        truth = _truth(seed, t)
        bias = np.concatenate([rng.normal(0, 0.01, 3), rng.normal(0, 1.0, 3)])
        noise = rng.normal(0, 1, (len(t), 6)) * [0.02, 0.02, 0.02, 2, 2, 2]
        est = TwistSeries(t, truth.twist + bias + noise)
        m = compare(est, truth)
        for k, name in enumerate(("wx", "wy", "wz", "vx", "vy", "vz")):
            st = m.errors[name]
            sd = 0.02 if k < 3 else 2.0
            assert abs(st.mean - bias[k]) < 5 * sd / np.sqrt(len(t))
            assert abs(st.std / sd - 1) < 0.05
            assert abs(st.rms - np.hypot(st.mean, st.std)) < 1e-9 * (1 + st.rms)
    # a static truth with a constant rotation-rate error drifts by error x time
    static = TwistSeries(t, np.zeros((len(t), 6)))
    est = TwistSeries(t, np.tile([0.0, 0.0, 0.01, 0.0, 0.0, 0.5], (len(t), 1)))
    m = compare(est, static)
    assert abs(m.drift_rotation_angle_deg - np.degrees(0.1)) < 1e-9
    np.testing.assert_allclose(m.drift_translation_mm, [0, 0, 5.0], atol=1e-9)
    assert abs(m.errors["|v|"].mean - 0.5) < 1e-12


def test_flagged_rows_are_counted_not_compared():
    t = np.linspace(0, 2, 101)
    truth = _truth(0, t)
    tw = truth.twist.copy()
    tw[10:20] = np.nan
    m = compare(TwistSeries(t, tw), truth)
    assert m.n_missing == 10 and m.n_rows == 91
    assert m.errors["wx"].rms == 0
