"""The kalman and smoother estimators behind the streaming interface."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from conftest import random_twist, well_conditioned_rig

from ldvtool.core.estimators import make_estimator
from ldvtool.core.kalman import KalmanSettings, kalman_filter, smooth
from ldvtool.core.motion import ConstantTwist, make_motion
from ldvtool.core.samples import BeamSamples, TwistSeries
from ldvtool.core.simulate import AcquisitionConfig, simulate
from ldvtool.errors import UnknownBeamError


def run(est, samples: BeamSamples, cuts: list[int]) -> TwistSeries:
    parts = [est.update(samples.slice(a, b)) for a, b in itertools.pairwise(cuts)]
    parts.append(est.finish())
    parts = [p for p in parts if len(p)]
    cov = [p.covariance for p in parts if p.covariance is not None]
    return TwistSeries(
        np.concatenate([p.t_s for p in parts]),
        np.concatenate([p.twist for p in parts]),
        parts[0].origin_mm,
        np.concatenate([p.ok for p in parts]),
        np.concatenate(cov) if cov else None,
    )


@pytest.mark.parametrize("seed", [0, 1])
def test_streaming_kalman_and_smoother_equal_the_batch_functions(seed: int) -> None:
    rng = np.random.default_rng(seed)
    rig = well_conditioned_rig(rng)
    motion = make_motion("random", seed=seed, origin_mm=rig.origin_mm)
    cfg = AcquisitionConfig(
        mode="time-division",
        slot_rate_hz=1500,
        noise_mm_s=1.0,
        dropout_rate_hz=2.0,
        dropout_detected=0.5,
    )
    sim = simulate(rig, motion, 3.0, cfg, seed=seed)
    s = sim.samples
    rows = rig.rows_of(s.beam)
    settings = KalmanSettings(block_samples=700, lookahead_s=0.2)
    cuts = [0, 3, 1000, 1001, 2500, len(s)]
    k = run(make_estimator("kalman", rig, sigma_mm_s=1.0, settings=settings), s, cuts)
    ref = kalman_filter(rig.matrix(), rows, s.t_s, s.velocity_mm_s, s.valid, 1.0, settings)
    assert not k.ok[0] and k.ok[-1]  # flagged (NaN) until every beam has been seen
    assert np.isnan(k.twist[~k.ok]).all()
    np.testing.assert_array_equal(k.twist[k.ok], ref.twist[k.ok])
    assert k.covariance is not None and ref.covariance is not None
    np.testing.assert_array_equal(k.covariance[k.ok], ref.covariance[k.ok])
    sm = run(make_estimator("smoother", rig, sigma_mm_s=1.0, settings=settings), s, cuts)
    ref_s = smooth(rig.matrix(), rows, s.t_s, s.velocity_mm_s, s.valid, 1.0, settings)
    np.testing.assert_array_equal(sm.twist[sm.ok], ref_s.twist[sm.ok])
    np.testing.assert_array_equal(sm.t_s, s.t_s)


@pytest.mark.parametrize("name", ["interp", "kalman", "smoother"])
@pytest.mark.parametrize("mode", ["time-division", "simultaneous"])
def test_noise_free_constant_twist_is_recovered_exactly(name: str, mode: str) -> None:
    rng = np.random.default_rng(4)
    rig = well_conditioned_rig(rng)
    X = random_twist(rng)
    motion = ConstantTwist(X, rig.origin_mm)
    cfg = AcquisitionConfig(mode=mode, slot_rate_hz=1500.0, sample_rate_hz=250.0)
    sim = simulate(rig, motion, 4.0, cfg, seed=1)
    kwargs = {} if name == "interp" else {"sigma_mm_s": 0.01}
    rate = 1500.0 if mode == "time-division" else 250.0
    est = make_estimator(name, rig, mode=mode, rate_hz=rate, **kwargs)
    out = run(est, sim.samples, [0, 777, len(sim.samples)])
    if mode == "simultaneous":
        assert len(out) == len(np.unique(sim.samples.t_s))  # one estimate per instant
    late = out.ok & (out.t_s > 1.0)
    assert late.sum() > 100
    np.testing.assert_allclose(out.twist[late], np.tile(X, (late.sum(), 1)), rtol=1e-6, atol=1e-6)


def test_kalman_has_no_latency_and_unknown_beams_are_refused() -> None:
    rng = np.random.default_rng(5)
    rig = well_conditioned_rig(rng)
    est = make_estimator("kalman", rig, rate_hz=1500.0)
    assert est.latency_slots == 0 and est.latency_s == 0.0
    assert make_estimator("interp", rig, rate_hz=1500.0).latency_slots == rig.n_beams - 1
    block = BeamSamples(np.array([0.0]), np.array([999]), np.array([1.0]), np.array([True]))
    with pytest.raises(UnknownBeamError, match="unknown beam id 999"):
        est.update(block)
    with pytest.raises(ValueError, match="unknown estimator"):
        make_estimator("magic", rig)


def test_build_estimator_passes_the_beam_noise_to_interps_robust_solve() -> None:
    import math

    from ldvtool.core.estimators import EstimatorSpec, build_estimator

    rig = well_conditioned_rig(np.random.default_rng(3), beams_per_viewpoint=3)
    sigma = np.linspace(0.5, 1.3, rig.n_beams)
    plain = EstimatorSpec("interp", None, 0.5, "ca", math.inf, False)
    robust = EstimatorSpec("interp", None, 0.5, "ca", math.inf, False, robust=True)
    est = build_estimator(robust, rig, "simultaneous", 500.0, sigma)
    np.testing.assert_array_equal(est.robust_sigma_mm_s, sigma)
    assert build_estimator(plain, rig, "simultaneous", 500.0, sigma).robust_sigma_mm_s is None
    assert "Huber" in robust.method and "Huber" not in plain.method
    # behind the spike test too
    despiked = build_estimator(
        EstimatorSpec("interp", None, 0.5, "ca", 5.0, False, robust=True),
        rig,
        "simultaneous",
        500.0,
        sigma,
    )
    np.testing.assert_array_equal(despiked.inner.robust_sigma_mm_s, sigma)
    with pytest.raises(ValueError, match="robust"):
        build_estimator(
            EstimatorSpec("kalman", None, 0.5, "ca", 5.0, False, robust=True),
            rig,
            "simultaneous",
            500.0,
            sigma,
        )
