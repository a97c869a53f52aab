"""The streaming estimator: same twists as the batch pipeline, minimal latency, bounded memory."""

from __future__ import annotations

import numpy as np
import pytest

from ldvtool.core.estimators import ESTIMATORS, make_estimator
from ldvtool.core.model import beam_velocities
from ldvtool.core.motion import make_motion
from ldvtool.core.pipeline import solve_samples
from ldvtool.core.samples import BeamSamples, TwistSeries
from ldvtool.core.simulate import AcquisitionConfig, Simulator
from ldvtool.core.streaming import InterpolationEstimator, StreamingEstimator
from ldvtool.core.timing import default_max_gap_s
from ldvtool.errors import UnknownBeamError
from ldvtool.io.calibration import load_calibration


@pytest.fixture(scope="module")
def rig():
    from ldvtool.io.examples import example_rig_path

    return load_calibration(example_rig_path()).rig


def _simulate(rig, mode, duration_s=1.0, seed=3, **cfg):
    config = AcquisitionConfig(mode=mode, **cfg)
    motion = make_motion("random", seed=seed, origin_mm=rig.origin_mm)
    return Simulator(rig, motion, config, seed=seed).generate(0.0, duration_s), config


def _stream(est: StreamingEstimator, samples: BeamSamples, sizes) -> TwistSeries:
    parts, k, i = [], 0, 0
    while k < len(samples):
        n = sizes[i % len(sizes)]
        parts.append(est.update(samples.slice(k, k + n)))
        k += n
        i += 1
    parts.append(est.finish())
    return TwistSeries(
        np.concatenate([p.t_s for p in parts]),
        np.concatenate([p.twist for p in parts]),
        est.origin_mm,
        np.concatenate([p.ok for p in parts]),
    )


@pytest.mark.parametrize("mode", ["time-division", "simultaneous"])
@pytest.mark.parametrize("sizes", [[1], [7, 1, 30], [5000]])
def test_streaming_equals_batch_pipeline_bit_for_bit(rig, mode, sizes):
    # noise, detected and undetected speckle bursts, so missing beams and flagged rows occur
    samples, config = _simulate(
        rig, mode, noise_mm_s=1.0, dropout_rate_hz=4.0, dropout_detected=0.7
    )
    rate = config.row_rate_hz
    gap = default_max_gap_s(rig.n_beams, mode, rate)
    batch = solve_samples(samples, rig, gap)
    est = make_estimator("interp", rig, mode=mode, rate_hz=rate)
    out = _stream(est, samples, sizes)
    assert np.array_equal(out.t_s, batch.t_s)
    assert np.array_equal(out.ok, batch.ok)
    assert np.array_equal(out.twist, batch.twist, equal_nan=True)
    assert 0 < np.count_nonzero(~out.ok) < len(out) // 2


def test_noise_free_constant_twist_is_recovered_at_every_interior_sample(rig):
    X = np.array([0.2, -0.1, 0.3, 20.0, -10.0, 5.0])
    n = 600
    t = np.arange(n) / 1500.0
    idx = np.arange(n) % rig.n_beams
    v = beam_velocities(rig.matrix(), X)[idx]
    samples = BeamSamples(t, np.asarray(rig.ids)[idx], v)
    est = InterpolationEstimator(rig, "time-division", 1500.0)
    out = _stream(est, samples, [13])
    assert len(out) == n
    # the first and last N - 1 rows lack a sample on one side of some beam
    assert not out.ok[:5].any() and not out.ok[-5:].any()
    assert out.ok[5:-5].all()
    np.testing.assert_allclose(out.twist[5:-5], np.tile(X, (n - 10, 1)), rtol=1e-9, atol=1e-9)


def test_time_division_latency_is_n_minus_one_slots(rig):
    samples, _ = _simulate(rig, "time-division", duration_s=0.1)
    est = InterpolationEstimator(rig, "time-division", 1500.0)
    assert est.latency_slots == 5
    assert est.latency_s == pytest.approx(5 / 1500.0)
    released_at = {}
    for k in range(len(samples)):
        out = est.update(samples.slice(k, k + 1))
        for t in out.t_s:
            released_at[float(t)] = k
    # the estimate at sample k is released exactly when sample k + 5 arrives (the first five,
    # which lack an earlier sample of some beam and are flagged, go out sooner)
    assert all(released_at[float(samples.t_s[k])] <= k + 5 for k in range(5))
    for k in range(5, len(samples) - 5):
        assert released_at[float(samples.t_s[k])] == k + 5


def test_simultaneous_instant_released_when_complete(rig):
    samples, _ = _simulate(rig, "simultaneous", duration_s=0.05, sample_rate_hz=250.0)
    est = InterpolationEstimator(rig, "simultaneous", 250.0)
    assert est.latency_slots == 0 and est.latency_s == 0.0
    for k in range(0, len(samples), 6):
        out = est.update(samples.slice(k, k + 6))
        assert len(out) == 1 and out.t_s[0] == samples.t_s[k] and out.ok.all()


def test_memory_stays_bounded_on_a_long_stream_with_a_dead_beam(rig):
    samples, _ = _simulate(rig, "time-division", duration_s=4.0)
    valid = samples.valid.copy()
    valid[samples.beam == rig.ids[2]] = False  # one beam never valid: rows flagged, not kept
    samples = BeamSamples(samples.t_s, samples.beam, samples.velocity_mm_s, valid)
    est = InterpolationEstimator(rig, "time-division", 1500.0)
    peak, total = 0, 0
    for k in range(0, len(samples), 15):
        total += len(est.update(samples.slice(k, k + 15)))
        peak = max(peak, est.buffered_samples)
    total += len(est.finish())
    assert total == len(samples)
    assert est.stats.not_estimated == len(samples)
    assert peak < 200


def test_registry_and_errors(rig):
    assert "interp" in ESTIMATORS
    with pytest.raises(ValueError, match="unknown estimator"):
        make_estimator("nope", rig)
    with pytest.raises(ValueError, match="max_gap_s or rate_hz"):
        make_estimator("interp", rig)
    with pytest.raises(UnknownBeamError, match="unknown beam id 99"):
        InterpolationEstimator(rig, rate_hz=1500.0).update(
            BeamSamples(np.array([0.0]), np.array([99]), np.array([1.0]))
        )
    est = make_estimator("interp", rig, mode="time-division", rate_hz=1500.0)
    assert est.metadata()["latency_slots"] == 5
