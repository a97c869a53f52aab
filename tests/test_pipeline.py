"""The paper's pipeline (Sec. 3.5, Fig. 6): accuracy, invalid samples, chunk independence."""

from __future__ import annotations

import numpy as np
from conftest import make_random_rig, well_conditioned_rig
from hypothesis import given, settings
from hypothesis import strategies as st

from ldvtool.core.motion import make_motion
from ldvtool.core.pipeline import (
    InterpolationPipeline,
    SilenceTracker,
    beam_values_at,
    default_max_gap_s,
    solve_samples,
)
from ldvtool.core.samples import BeamSamples
from ldvtool.core.simulate import AcquisitionConfig, simulate
from ldvtool.core.solver import predicted_sigma


def _run(rig, motion, mode, rate, duration, seed=0, **kw):
    cfg = AcquisitionConfig(mode=mode, slot_rate_hz=rate, sample_rate_hz=rate, **kw)
    sim = simulate(rig, motion, duration, cfg, seed=seed)
    est = solve_samples(sim.samples, rig, default_max_gap_s(rig.n_beams, mode, rate))
    return sim, est


def test_simultaneous_noise_free_recovers_the_twist_to_rounding():
    for seed in range(6):
        rng = np.random.default_rng(seed)
        rig = well_conditioned_rig(rng, beams_per_viewpoint=int(rng.integers(2, 4)))
        motion = make_motion("random", seed=seed, origin_mm=rig.origin_mm)
        sim, est = _run(rig, motion, "simultaneous", 200.0, 1.0)
        assert est.ok.all() and len(est) == 200
        np.testing.assert_array_equal(est.t_s, sim.truth.t_s)
        scale = np.abs(sim.truth.twist).max(axis=0)
        kappa = np.linalg.cond(rig.matrix())
        assert np.all(np.abs(est.twist - sim.truth.twist) <= 1e-13 * kappa * (1 + scale))


def test_time_division_error_is_interpolation_error_and_shrinks_with_slot_rate():
    for seed in range(4):
        rng = np.random.default_rng(100 + seed)
        rig = well_conditioned_rig(rng)
        motion = make_motion("random", seed=seed, origin_mm=rig.origin_mm)
        rms = []
        for rate in (1000.0, 4000.0):
            sim, est = _run(rig, motion, "time-division", rate, 2.0)
            ok = est.ok
            assert ok.sum() == len(est) - 2 * (rig.n_beams - 1)  # first/last N-1 rows flagged
            assert not ok[: rig.n_beams - 1].any() and not ok[-(rig.n_beams - 1) :].any()
            err = est.twist[ok] - sim.truth.twist[ok]
            rms.append(np.sqrt(np.mean(err**2, axis=0)))
        # linear interpolation: error ~ 1 / rate^2 -> 16x for 4x the rate
        assert np.all(rms[1] < rms[0] / 8)


def test_noisy_errors_match_the_predicted_covariance():
    for seed in range(4):
        rng = np.random.default_rng(200 + seed)
        rig = well_conditioned_rig(rng, beams_per_viewpoint=3)
        motion = make_motion("random", seed=seed, origin_mm=rig.origin_mm)
        sim, est = _run(rig, motion, "simultaneous", 1000.0, 4.0, seed=seed, noise_mm_s=0.7)
        err = est.twist - sim.truth.twist
        sigma = predicted_sigma(rig.matrix(), 0.7)
        ratio = np.std(err, axis=0) / sigma
        assert np.all(np.abs(ratio - 1) < 0.1), ratio
        assert np.all(np.abs(np.mean(err, axis=0)) < 5 * sigma / np.sqrt(len(err)))


def test_paper_interpolation_formula_for_one_beam():
    # beam 0 sampled at 0.0 and 0.6, beam 1 at 0.1 (value wanted there)
    t = np.array([0.0, 0.1, 0.6])
    bi = np.array([0, 1, 0])
    v = np.array([2.0, 5.0, 8.0])
    values, avail = beam_values_at(np.array([0.1]), t, bi, v, np.ones(3, bool), 2, 1.0)
    assert avail.all()
    assert values[0, 0] == 2.0 + (8.0 - 2.0) * (0.1 - 0.0) / (0.6 - 0.0)
    assert values[0, 1] == 5.0
    # a gap longer than max_gap_s is not bridged
    _, avail = beam_values_at(np.array([0.1]), t, bi, v, np.ones(3, bool), 2, 0.5)
    assert not avail[0, 0] and avail[0, 1]


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 10_000), st.integers(5, 5000), st.booleans())
def test_output_does_not_depend_on_chunking_or_fast_path(seed, chunk, simultaneous):
    rng = np.random.default_rng(seed)
    rig = make_random_rig(rng, beams_per_viewpoint=int(rng.integers(2, 4)))
    motion = make_motion("random", seed=seed, origin_mm=rig.origin_mm)
    mode = "simultaneous" if simultaneous else "time-division"
    cfg = AcquisitionConfig(
        mode=mode, slot_rate_hz=2000.0, sample_rate_hz=300.0, noise_mm_s=0.5, dropout_rate_hz=3.0
    )
    s = simulate(rig, motion, 3.0, cfg, seed=seed).samples
    gap = default_max_gap_s(rig.n_beams, mode, 2000.0 if mode == "time-division" else 300.0)
    ref = solve_samples(s, rig, gap, chunk_rows=len(s) + 1, fast=False)
    got = solve_samples(s, rig, gap, chunk_rows=chunk)
    np.testing.assert_array_equal(got.t_s, ref.t_s)
    np.testing.assert_array_equal(got.twist, ref.twist)
    np.testing.assert_array_equal(got.ok, ref.ok)
    assert (~s.valid).any()  # the dropouts did something


def test_threads_give_the_same_result(monkeypatch):
    import ldvtool.core.pipeline as pipeline

    monkeypatch.setattr(pipeline, "THREAD_MIN_ROWS", 64)
    monkeypatch.setattr(pipeline.os, "cpu_count", lambda: 2)
    for seed, mode in ((1, "time-division"), (2, "simultaneous")):
        rng = np.random.default_rng(seed)
        rig = make_random_rig(rng, beams_per_viewpoint=3)
        motion = make_motion("random", seed=seed, origin_mm=rig.origin_mm)
        cfg = AcquisitionConfig(
            mode=mode, slot_rate_hz=3000.0, sample_rate_hz=400.0, dropout_rate_hz=4.0
        )
        s = simulate(rig, motion, 2.0, cfg, seed=seed).samples
        gap = default_max_gap_s(rig.n_beams, mode, 3000.0 if mode == "time-division" else 400.0)
        one = solve_samples(s, rig, gap, chunk_rows=2000, threads=1)
        two = solve_samples(s, rig, gap, chunk_rows=2000, threads=2)
        np.testing.assert_array_equal(one.twist, two.twist)
        np.testing.assert_array_equal(one.n_used, two.n_used)


def test_invalid_samples_are_left_out_and_rows_flagged_not_invented():
    for seed in range(4):
        rng = np.random.default_rng(300 + seed)
        motion_seed = seed
        for per_vp, expect_solved in ((2, False), (3, True)):
            rig = well_conditioned_rig(rng, beams_per_viewpoint=per_vp)
            motion = make_motion("random", seed=motion_seed, origin_mm=rig.origin_mm)
            sim, est = _run(
                rig,
                motion,
                "time-division",
                2000.0,
                3.0,
                seed=seed,
                dropout_rate_hz=5.0,
                dropout_mean_samples=4.0,
                spike_mm_s=1e4,
            )
            assert (~sim.samples.valid).any()
            n_used = est.n_used
            assert (n_used < rig.n_beams).any()
            assert np.isnan(est.twist[~est.ok]).all()
            if expect_solved:  # 9 beams: rows with a missing beam are still solved
                assert est.ok[(n_used >= rig.n_beams - 2) & (n_used < rig.n_beams)].all()
            else:  # 6 beams: every row with a missing beam is flagged
                np.testing.assert_array_equal(est.ok, n_used == rig.n_beams)
            # invalid samples are left out entirely: their values change nothing
            s = sim.samples
            other = BeamSamples(s.t_s, s.beam, np.where(s.valid, s.velocity_mm_s, -7.0), s.valid)
            again = solve_samples(
                other, rig, default_max_gap_s(rig.n_beams, "time-division", 2000.0)
            )
            np.testing.assert_array_equal(again.twist, est.twist)


def test_pipeline_memory_is_bounded():
    rng = np.random.default_rng(9)
    rig = make_random_rig(rng)
    motion = make_motion("wz", origin_mm=rig.origin_mm)
    from ldvtool.core.simulate import Simulator

    sim = Simulator(rig, motion, AcquisitionConfig(slot_rate_hz=6000.0))
    pipe = InterpolationPipeline(rig, default_max_gap_s(6, "time-division", 6000.0))
    sizes = []
    out = 0
    for k in range(20):
        out += len(pipe.push(sim.generate_rows(k * 3000, (k + 1) * 3000)))
        sizes.append(len(pipe._t))
    out += len(pipe.finish())
    assert out == 60000
    assert max(sizes) < 3000 + 50


def test_silence_tracker_reports_stretches():
    t = np.arange(0, 1, 0.01)
    beam = np.where(np.arange(100) % 2 == 0, 1, 2)
    valid = ~((beam == 2) & (t > 0.3) & (t < 0.6))
    tr = SilenceTracker([1, 2, 3], max_gap_s=0.05)
    tr.update(BeamSamples(t[:50], beam[:50], np.zeros(50), valid[:50]))
    tr.update(BeamSamples(t[50:], beam[50:], np.zeros(50), valid[50:]))
    found = tr.finish()
    assert [(s.beam, round(s.t_from_s, 2), round(s.t_to_s, 2)) for s in found if s.beam == 2] == [
        (2, 0.29, 0.61)
    ]
    assert any(s.beam == 3 and np.isnan(s.t_to_s) for s in found)
