"""The paper's pipeline (Sec. 3.5, Fig. 6): accuracy, invalid samples, chunk independence."""

from __future__ import annotations

import numpy as np
from conftest import make_random_rig, well_conditioned_rig
from hypothesis import given, settings
from hypothesis import strategies as st

from ldvtool.core.motion import make_motion
from ldvtool.core.pipeline import (
    InterpolationPipeline,
    beam_values_at,
    concatenate_series,
    solve_samples,
)
from ldvtool.core.samples import BeamSamples
from ldvtool.core.silence import SilenceTracker
from ldvtool.core.simulate import AcquisitionConfig, simulate
from ldvtool.core.solver import predicted_sigma
from ldvtool.core.timing import default_max_gap_s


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
        sizes.append(pipe.buffered_samples)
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


# -- the compiled pass against the definition --------------------------------------------------
def _reference_beam_values(t_out, t, bi, v, valid, n_beams, max_gap_s):
    """The module docstring's step 2 with numpy (searchsorted per beam), for comparison."""
    from ldvtool.core.pipeline import interpolate_linear

    K = len(t_out)
    values = np.zeros((K, n_beams))
    available = np.zeros((K, n_beams), dtype=bool)
    for i in range(n_beams):
        sel = valid & (bi == i)
        T, V = t[sel], v[sel]
        n = len(T)
        if n == 0:
            continue
        j = np.searchsorted(T, t_out, side="right")
        lo, hi = np.maximum(j - 1, 0), np.minimum(j, n - 1)
        exact = (j >= 1) & (T[lo] == t_out)
        bridged = (j >= 1) & (j < n) & ~exact & ((T[hi] - T[lo]) <= max_gap_s)
        with np.errstate(invalid="ignore", divide="ignore"):
            interp = interpolate_linear(T[lo], V[lo], T[hi], V[hi], t_out)
        values[:, i] = np.where(exact, V[lo], np.where(bridged, interp, 0.0))
        available[:, i] = exact | bridged
    return values, available


def _jittered_samples(seed, simultaneous=False, n_rows=6000):
    """Noisy samples of a random rig with detected and undetected dropouts, a beam silent for
    a stretch, and time stamps that are not periodic (jitter), as (rig, samples, gap)."""
    rng = np.random.default_rng(seed)
    rig = make_random_rig(rng, beams_per_viewpoint=int(rng.integers(2, 4)))
    motion = make_motion("random", seed=seed, origin_mm=rig.origin_mm)
    mode = "simultaneous" if simultaneous else "time-division"
    rate = 400.0 if simultaneous else 3000.0
    cfg = AcquisitionConfig(
        mode=mode,
        slot_rate_hz=rate,
        sample_rate_hz=rate,
        noise_mm_s=0.5,
        dropout_rate_hz=6.0,
        dropout_detected=0.6,
    )
    n = n_rows / (rig.n_beams if simultaneous else 1) / rate
    s = simulate(rig, motion, n, cfg, seed=seed).samples
    gap = default_max_gap_s(rig.n_beams, mode, rate)
    t = s.t_s.copy()
    if not simultaneous:
        t = np.sort(t + rng.uniform(-0.3, 0.3, len(t)) / rate)
    valid = s.valid.copy()
    dead = (s.beam == rig.ids[0]) & (t > t[len(t) // 3]) & (t < t[len(t) // 3] + 5 * gap)
    valid[dead] = False
    return rig, BeamSamples(t, s.beam, s.velocity_mm_s, valid), gap


@settings(max_examples=12, deadline=None)
@given(st.integers(0, 10_000), st.booleans())
def test_beam_values_equal_the_numpy_definition_bit_for_bit(seed, simultaneous):
    rig, s, gap = _jittered_samples(seed, simultaneous, n_rows=3000)
    bi = np.searchsorted(np.sort(rig.ids), s.beam)
    order = np.argsort(rig.ids)
    bi = order[bi]
    t_out = np.unique(s.t_s)
    # also times between and beyond the samples
    rng = np.random.default_rng(seed)
    extra = np.sort(rng.uniform(t_out[0] - 0.01, t_out[-1] + 0.01, 200))
    for times in (t_out, extra):
        got = beam_values_at(times, s.t_s, bi, s.velocity_mm_s, s.valid, rig.n_beams, gap)
        ref = _reference_beam_values(times, s.t_s, bi, s.velocity_mm_s, s.valid, rig.n_beams, gap)
        np.testing.assert_array_equal(got[1], ref[1])
        np.testing.assert_array_equal(got[0], ref[0])


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 10_000), st.booleans(), st.integers(1, 700))
def test_fused_pass_equals_the_general_functions_for_any_split_and_threads(
    seed, simultaneous, chunk
):
    from ldvtool.core.pipeline import run_pipeline
    from ldvtool.core.solver import solve_rows

    rig, s, gap = _jittered_samples(seed, simultaneous)
    ref = solve_samples(s, rig, gap, fast=False)
    # the general functions, on all the samples at once
    pipe = InterpolationPipeline(rig, gap)
    bi = rig.rows_of(s.beam)
    t_out = np.unique(s.t_s)
    values, avail = beam_values_at(t_out, s.t_s, bi, s.velocity_mm_s, s.valid, rig.n_beams, gap)
    twist, ok, n_used = solve_rows(values, avail, pipe.solver)
    np.testing.assert_array_equal(ref.twist, twist)
    np.testing.assert_array_equal(ref.n_used, n_used)
    assert ok.any() and (n_used < rig.n_beams).any()
    # the fused pass: in memory (blocks of any size, two threads) and chunk by chunk
    chunks = [s.slice(k, k + chunk) for k in range(0, len(s), chunk)]
    runs = [
        solve_samples(s, rig, gap, chunk_rows=chunk),
        solve_samples(s, rig, gap, chunk_rows=chunk, threads=2),
        concatenate_series(list(run_pipeline(chunks, rig, gap)), rig.origin_mm),
    ]
    for got in runs:
        np.testing.assert_array_equal(got.t_s, t_out)
        np.testing.assert_array_equal(got.twist, ref.twist)
        np.testing.assert_array_equal(got.ok, ref.ok)
        np.testing.assert_array_equal(got.n_used, ref.n_used)
    # and the twists are the least-squares solutions of the beams used
    A = rig.matrix()
    for k in np.flatnonzero(ref.ok)[:: max(1, int(ref.ok.sum()) // 50)]:
        use = avail[k]
        x = np.linalg.lstsq(A[use], values[k, use], rcond=None)[0]
        np.testing.assert_allclose(ref.twist[k], x, rtol=1e-9, atol=1e-9)


def test_threads_in_the_chunked_pipeline_give_the_same_result(monkeypatch):
    import ldvtool.core.pipeline as pipeline

    monkeypatch.setattr(pipeline, "THREAD_MIN_ROWS", 16)
    monkeypatch.setattr(pipeline, "RELEASE_BLOCK", 100)
    monkeypatch.setattr(pipeline.os, "cpu_count", lambda: 2)
    rig, s, gap = _jittered_samples(5)
    ref = solve_samples(s, rig, gap, fast=False)
    for threads in (1, 2):
        pipe = InterpolationPipeline(rig, gap, threads=threads)
        parts = [pipe.push(s.slice(k, k + 1500)) for k in range(0, len(s), 1500)]
        got = concatenate_series([*parts, pipe.finish()], rig.origin_mm)
        np.testing.assert_array_equal(got.twist, ref.twist)
        np.testing.assert_array_equal(got.n_used, ref.n_used)


def test_apply_pinv_is_the_matrix_product():
    from ldvtool.core.solver import apply_pinv

    rng = np.random.default_rng(3)
    values = rng.normal(size=(1000, 7))
    P = rng.normal(size=(6, 7))
    got = apply_pinv(values, P)
    np.testing.assert_allclose(got, values @ P.T, rtol=1e-12, atol=1e-12)
    # a row's result does not depend on the others
    np.testing.assert_array_equal(apply_pinv(values[3:4], P), got[3:4])


def test_silence_tracker_compiled_pass_equals_the_general_one(monkeypatch):
    rig, s, gap = _jittered_samples(11)
    found = []
    for compiled in (True, False):
        tr = SilenceTracker(rig.ids, gap)
        if not compiled:
            monkeypatch.setattr(tr, "_index", lambda beam: None)
        for k in range(0, len(s), 777):
            tr.update(s.slice(k, k + 777))
        found.append([(x.beam, x.t_from_s, x.t_to_s) for x in tr.finish()])
    assert found[0] == found[1]
    assert any(b == rig.ids[0] for b, _, _ in found[0])
