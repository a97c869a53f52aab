"""The twist Kalman filter and smoother against a plain dense reference, and their statistics."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from conftest import random_twist, well_conditioned_rig
from scipy import stats

from ldvtool.core.kalman import (
    KalmanSettings,
    TwistKalman,
    estimate_beam_noise,
    kalman_filter,
    process_noise_from_motion,
    smooth,
)


def dense_model(settings: KalmanSettings, dt: float) -> tuple[np.ndarray, np.ndarray]:
    q = settings.psd()
    if settings.order == 1:
        return np.eye(6), np.diag(q * dt)
    F = np.eye(12)
    F[:6, 6:] = dt * np.eye(6)
    Q = np.zeros((12, 12))
    for d in range(6):
        Q[d, d] = q[d] * dt**3 / 3
        Q[d, d + 6] = Q[d + 6, d] = q[d] * dt**2 / 2
        Q[d + 6, d + 6] = q[d] * dt
    return F, Q


def reference_filter_smoother(A, rows, t, z, use, sigma, settings):
    """Textbook Kalman filter and RTS smoother with dense matrices and explicit inverses."""
    n = settings.n_states
    x, P = settings.prior()
    xs_f, Ps_f, xs_p, Ps_p, Fs = [], [], [], [], []
    t_last = None
    for k in range(len(t)):
        dt = 0.0 if t_last is None else t[k] - t_last
        F, Q = dense_model(settings, dt) if dt > 0 else (np.eye(n), np.zeros((n, n)))
        x = F @ x
        P = F @ P @ F.T + Q
        t_last = t[k]
        xs_p.append(x.copy())
        Ps_p.append(P.copy())
        Fs.append(F)
        if use[k]:
            h = np.zeros(n)
            h[:6] = A[rows[k]]
            S = h @ P @ h + sigma[rows[k]] ** 2
            K = P @ h / S
            x = x + K * (z[k] - h @ x)
            P = P - np.outer(K, h) @ P
        xs_f.append(x.copy())
        Ps_f.append(P.copy())
    xs_s = [None] * len(t)
    Ps_s = [None] * len(t)
    xs_s[-1], Ps_s[-1] = xs_f[-1], Ps_f[-1]
    for k in range(len(t) - 2, -1, -1):
        C = Ps_f[k] @ Fs[k + 1].T @ np.linalg.inv(Ps_p[k + 1])
        xs_s[k] = xs_f[k] + C @ (xs_s[k + 1] - xs_p[k + 1])
        Ps_s[k] = Ps_f[k] + C @ (Ps_s[k + 1] - Ps_p[k + 1]) @ C.T
    return (
        np.array(xs_f)[:, :6],
        np.array(Ps_f)[:, :6, :6],
        np.array(xs_s)[:, :6],
        np.array(Ps_s)[:, :6, :6],
    )


def scan_samples(rng, rig, n_slots, slot_s, twist_fn, sigma, p_invalid=0.0):
    N = rig.n_beams
    A = rig.matrix()
    t = np.arange(n_slots) * slot_s + rng.uniform(0, 0.2 * slot_s, n_slots)
    t.sort()
    rows = np.arange(n_slots) % N
    X = twist_fn(t)
    z = np.einsum("ij,ij->i", A[rows], X) + rng.normal(0, 1, n_slots) * sigma[rows]
    use = rng.uniform(size=n_slots) >= p_invalid
    return A, rows, t, z, use, X


@pytest.mark.parametrize("model", ["cv", "ca"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_filter_and_smoother_match_dense_reference(model: str, seed: int) -> None:
    rng = np.random.default_rng(seed)
    rig = well_conditioned_rig(rng, beams_per_viewpoint=int(rng.integers(2, 4)))
    sigma = rng.uniform(0.5, 2.0, rig.n_beams)
    X0 = random_twist(rng)
    dX = random_twist(rng)
    settings = KalmanSettings(
        model=model, block_samples=37, lookahead_s=0.05, gate=np.inf, huber=np.inf
    )
    A, rows, t, z, use, _ = scan_samples(
        rng, rig, 150, 1 / 1500, lambda t: X0 + np.outer(np.sin(5 * t), dX), sigma, p_invalid=0.1
    )
    xf, Pf, xs, Ps = reference_filter_smoother(A, rows, t, z, use, sigma, settings)
    res_f = kalman_filter(A, rows, t, z, use, sigma, settings)
    np.testing.assert_allclose(res_f.twist, xf, rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(res_f.covariance, Pf, rtol=1e-6, atol=1e-9)
    # whole-sequence smoother (one block) matches the dense RTS
    whole = KalmanSettings(model=model, block_samples=10_000, gate=np.inf, huber=np.inf)
    res_s = smooth(A, rows, t, z, use, sigma, whole)
    np.testing.assert_allclose(res_s.twist, xs, rtol=1e-6, atol=1e-6)
    # the first samples, under the diffuse prior, lose digits to cancellation in both forms
    np.testing.assert_allclose(res_s.covariance[20:], Ps[20:], rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(res_s.covariance, Ps, rtol=2e-2, atol=1e-6)
    assert np.array_equal(res_s.used, use)


def test_block_smoother_equals_whole_smoother() -> None:
    rng = np.random.default_rng(5)
    rig = well_conditioned_rig(rng)
    sigma = np.full(rig.n_beams, 1.0)
    X0, dX = random_twist(rng), random_twist(rng)
    A, rows, t, z, use, _ = scan_samples(
        rng, rig, 15000, 1 / 1500, lambda t: X0 + np.outer(np.sin(7 * t), dX), sigma
    )
    whole = smooth(A, rows, t, z, use, sigma, KalmanSettings(block_samples=100_000))
    blocks = smooth(A, rows, t, z, use, sigma, KalmanSettings(block_samples=500, lookahead_s=1.2))
    assert len(t) / 1500 > 3 * 2.4  # several blocks
    np.testing.assert_allclose(blocks.twist, whole.twist, rtol=1e-8, atol=1e-8)


def test_filter_in_blocks_equals_one_call() -> None:
    rng = np.random.default_rng(8)
    rig = well_conditioned_rig(rng)
    sigma = np.ones(rig.n_beams)
    X0 = random_twist(rng)
    A, rows, t, z, use, _ = scan_samples(
        rng, rig, 3000, 1 / 1500, lambda t: X0 + 0 * t[:, None], sigma, 0.05
    )
    one = kalman_filter(A, rows, t, z, use, sigma)
    kf = TwistKalman(A, sigma)
    parts = [
        kf.update(rows[s:e], t[s:e], z[s:e], use[s:e]) for s, e in [(0, 1), (1, 700), (700, 3000)]
    ]
    np.testing.assert_array_equal(np.concatenate([p.twist for p in parts]), one.twist)
    assert kf.n_invalid == one.n_invalid
    with pytest.raises(ValueError, match="before the previous sample"):
        kf.update(rows[:5], t[:5], z[:5])


@pytest.mark.parametrize("model", ["cv", "ca"])
def test_noise_free_constant_twist_is_recovered_exactly(model: str) -> None:
    rng = np.random.default_rng(3)
    rig = well_conditioned_rig(rng)
    X = random_twist(rng)
    A, rows, t, z, use, _ = scan_samples(
        rng, rig, 3000, 1 / 1500, lambda t: np.tile(X, (len(t), 1)), np.zeros(6) + 1e-12
    )
    z = A[rows] @ X  # exactly noise-free
    # the random-walk (CV) model with the hand-motion default lets the twist wander between
    # samples; a slow-motion tuning suits a constant twist
    q = None if model == "ca" else tuple(process_noise_from_motion("cv", 0.01, 3.0, 0.5))
    s = KalmanSettings(model=model, process_psd=q)
    res = kalman_filter(A, rows, t, z, use, 1e-3, s)
    np.testing.assert_allclose(res.twist[-1], X, rtol=1e-6, atol=1e-6)
    res_s = smooth(A, rows, t, z, use, 1e-3, s)
    np.testing.assert_allclose(res_s.twist[100:], np.tile(X, (2900, 1)), rtol=1e-6, atol=1e-5)


def test_static_steady_state_covariance_matches_analytic() -> None:
    # with no process noise to speak of, after K full scans the covariance is that of least
    # squares over K repetitions of every beam: sigma^2 (A^T A)^-1 / K
    rng = np.random.default_rng(4)
    rig = well_conditioned_rig(rng)
    A = rig.matrix()
    K = 200
    n = K * rig.n_beams
    t = np.arange(n) / 1500
    rows = np.arange(n) % rig.n_beams
    s = KalmanSettings(model="cv", process_psd=(1e-30,) * 6, initial_sigma=(100.0, 1e5))
    res = kalman_filter(A, rows, t, np.zeros(n), None, 2.0, s)
    expected = 4.0 * np.linalg.inv(A.T @ A) / K
    np.testing.assert_allclose(res.covariance[-1], expected, rtol=1e-4)
    # and with process noise the steady state is the fixed point of the periodic Riccati
    # recursion: one more scan brings it back to itself
    s2 = KalmanSettings(model="ca")
    kf = TwistKalman(A, 2.0, s2)
    for _ in range(300):
        res2 = kf.update(
            rows[:6],
            t[:6] + kf.t_last_s[0] + 1 / 1500 if not np.isnan(kf.t_last_s[0]) else t[:6],
            np.zeros(6),
        )
    P_a = res2.covariance[-1].copy()
    res3 = kf.update(rows[:6], t[:6] + kf.t_last_s[0] + 1 / 1500, np.zeros(6))
    np.testing.assert_allclose(res3.covariance[-1], P_a, rtol=1e-8)


def test_spikes_are_rejected_and_clean_samples_kept() -> None:
    rng = np.random.default_rng(6)
    rig = well_conditioned_rig(rng)
    sigma = np.ones(rig.n_beams)
    X0, dX = random_twist(rng, 0.5, 100), random_twist(rng, 0.5, 100)
    A, rows, t, z, use, _ = scan_samples(
        rng, rig, 15000, 1 / 1500, lambda t: X0 + np.outer(np.sin(2 * np.pi * 0.5 * t), dX), sigma
    )
    spikes = rng.choice(np.arange(500, 15000), 150, replace=False)
    z_bad = z.copy()
    z_bad[spikes] += rng.choice([-1, 1], 150) * rng.uniform(200, 2000, 150)
    res = kalman_filter(A, rows, t, z_bad, use, sigma)
    rejected = np.flatnonzero(~res.used)
    assert set(spikes) <= set(rejected)
    assert len(rejected) == len(spikes)  # no clean sample rejected
    clean = kalman_filter(A, rows, t, z, use, sigma)
    np.testing.assert_allclose(res.twist[-1], clean.twist[-1], rtol=0.05, atol=0.05)


def test_nees_is_consistent_over_monte_carlo() -> None:
    """Truth drawn from the filter's own process model: NEES within its 95 % chi-square band."""
    rng = np.random.default_rng(11)
    rig = well_conditioned_rig(rng)
    A = rig.matrix()
    s = KalmanSettings(model="ca")
    runs, n = 40, 3000
    nees = []
    for _ in range(runs):
        dt = 1 / 1500
        t = np.arange(n) * dt
        rows = np.arange(n) % rig.n_beams
        # integrated random walk: X' = R, R' = white noise of PSD q (exact discretisation)
        F, Q = dense_model(s, dt)
        Lq = np.linalg.cholesky(Q)
        state = np.concatenate([random_twist(rng), rng.normal(0, 1, 6)])
        X = np.empty((n, 6))
        for k in range(n):
            if k:
                state = F @ state + Lq @ rng.normal(size=12)
            X[k] = state[:6]
        z = np.einsum("ij,ij->i", A[rows], X) + rng.normal(0, 1.0, n)
        res = kalman_filter(A, rows, t, z, None, 1.0, s)
        e = res.twist[-1] - X[-1]
        nees.append(e @ np.linalg.solve(res.covariance[-1], e))
    mean = np.mean(nees)
    lo, hi = stats.chi2.ppf([0.025, 0.975], 6 * runs) / runs
    assert lo < mean < hi, (mean, lo, hi)


def test_noise_estimate_from_second_differences() -> None:
    rng = np.random.default_rng(2)
    rig = well_conditioned_rig(rng)
    sigma = np.array([0.5, 1.0, 1.5, 2.0, 0.8, 1.2])
    X0, dX = random_twist(rng), random_twist(rng)
    _, rows, _, z, use, _ = scan_samples(
        rng, rig, 30000, 1 / 1500, lambda t: X0 + np.outer(np.sin(2 * np.pi * t), dX), sigma
    )
    z[::97] += 1e4  # spikes must not matter
    est = estimate_beam_noise(rows, z, rig.n_beams, use)
    np.testing.assert_allclose(est, sigma, rtol=0.1)


def test_settings_validation() -> None:
    with pytest.raises(ValueError):
        KalmanSettings(model="xx")
    with pytest.raises(ValueError):
        KalmanSettings(process_psd=(1.0, 2.0))
    with pytest.raises(ValueError):
        process_noise_from_motion("ca", w_rad_s=-1)
    q_cv = process_noise_from_motion("cv", 1.0, 300.0, 2.0)
    assert q_cv[0] == pytest.approx(2 * np.pi * 2)
    assert q_cv[3] == pytest.approx(300.0**2 * 2 * np.pi * 2)


def test_streamed_smoother_equals_one_call() -> None:
    from ldvtool.core.kalman import FixedIntervalSmoother

    rng = np.random.default_rng(21)
    rig = well_conditioned_rig(rng)
    sigma = np.ones(rig.n_beams)
    X0, dX = random_twist(rng), random_twist(rng)
    A, rows, t, z, use, _ = scan_samples(
        rng, rig, 5000, 1 / 1500, lambda t: X0 + np.outer(np.sin(3 * t), dX), sigma, 0.02
    )
    settings = KalmanSettings(block_samples=400, lookahead_s=0.3)  # blocks of 0.6 s
    one = smooth(A, rows, t, z, use, sigma, settings)
    sm = FixedIntervalSmoother(A, sigma, settings)
    cuts = [0, 1, 50, 1234, 1300, 4999, 5000]
    parts = [sm.push(rows[a:b], t[a:b], z[a:b], use[a:b]) for a, b in itertools.pairwise(cuts)]
    parts.append(sm.finish())
    np.testing.assert_array_equal(np.concatenate([p.twist for p in parts]), one.twist)
    np.testing.assert_array_equal(np.concatenate([p.t_s for p in parts]), t)
    assert sum(p.n_invalid for p in parts) == int(np.count_nonzero(~use))
