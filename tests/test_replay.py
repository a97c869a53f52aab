"""The replay library: timing, the one estimator dispatch, reference alignment, replay_recording."""

from __future__ import annotations

import contextlib
import math

import numpy as np
import pytest

from ldvtool.core.estimators import EstimatorSpec, build_estimator
from ldvtool.core.motion import make_motion
from ldvtool.core.pipeline import solve_samples
from ldvtool.core.reference import AlignmentError, align_reference
from ldvtool.core.replay import ReplayError, replay_recording
from ldvtool.core.samples import BeamSamples, TwistSeries
from ldvtool.core.simulate import AcquisitionConfig, simulate
from ldvtool.core.solver import covariance
from ldvtool.core.timing import (
    AcquisitionTiming,
    TimingError,
    acquisition_timing,
    default_max_gap_s,
)
from ldvtool.io.calibration import load_calibration
from ldvtool.io.examples import example_rig_path


@pytest.fixture(scope="module")
def rig():
    return load_calibration(example_rig_path()).rig


@pytest.fixture(scope="module")
def recording(rig):
    cfg = AcquisitionConfig(mode="time-division", slot_rate_hz=1500.0, dropout_rate_hz=3.0)
    return simulate(rig, make_motion("random", seed=3), 3.0, cfg, seed=3)


class _Reader:
    """A recording in memory, in chunks of ``rows`` samples."""

    def __init__(self, samples: BeamSamples, metadata: dict, rows: int = 1000) -> None:
        self.samples, self.metadata, self.rows = samples, metadata, rows

    def chunks(self):
        for lo in range(0, len(self.samples), self.rows):
            yield self.samples.slice(lo, min(lo + self.rows, len(self.samples)))


class _Table:
    def __init__(self) -> None:
        self.parts: list[TwistSeries] = []
        self.metadata: dict | None = None

    def write(self, series: TwistSeries) -> None:
        self.parts.append(series)


def _opener(table: _Table):
    @contextlib.contextmanager
    def open_output(meta):
        table.metadata = meta
        yield table

    return open_output


def _spec(name: str = "interp", **kw) -> EstimatorSpec:
    args = {"beam_noise_mm_s": None, "bandwidth_hz": 0.5, "model": "ca", "gate": math.inf}
    args.update(kw)
    return EstimatorSpec(name, covariance=args.pop("covariance", False), **args)


def test_timing_from_metadata_else_calibration_else_samples(recording, rig):
    s = recording.samples
    md = {"mode": "simultaneous", "sample_rate_hz": 250}
    acq = {"mode": "time-division", "slot_rate_hz": 1500}
    assert acquisition_timing(md, acq, s, 6) == AcquisitionTiming("simultaneous", 250.0)
    # a mode the recording states wins; the rate then comes from the samples
    got = acquisition_timing({"mode": "simultaneous"}, acq, s, 6)
    assert got.mode == "simultaneous" and got.rate_hz == pytest.approx(250.0, rel=1e-9)
    mode, rate = acquisition_timing({}, {}, s, rig.n_beams)
    assert mode == "time-division" and abs(rate - 1500.0) < 1e-6
    one = BeamSamples(np.zeros(1), np.ones(1, dtype=np.int64), np.zeros(1), np.ones(1, bool))
    with pytest.raises(TimingError, match="cannot tell the beam sampling period"):
        acquisition_timing({}, {}, one, 6)


def test_batch_release_gives_the_live_estimates_bit_for_bit(recording, rig):
    gap = default_max_gap_s(rig.n_beams, "time-division", 1500.0)
    spec = _spec(covariance=True)
    parts = {}
    for batch in (False, True):
        est = build_estimator(spec, rig, "time-division", 1500.0, 0.7, gap, batch=batch)
        blocks = [est.update(recording.samples.slice(a, a + 700)) for a in range(0, 4500, 700)]
        parts[batch] = [*blocks, est.finish()]
        assert est.latency_slots == 5 and est.stats.samples == len(recording.samples)
    for key in ("t_s", "twist", "ok", "covariance"):
        a, b = (np.concatenate([getattr(p, key) for p in parts[k]]) for k in (False, True))
        np.testing.assert_array_equal(a, b)
    cov = np.concatenate([p.covariance for p in parts[True]])
    used = np.concatenate([p.n_used for p in parts[True]])
    full = np.concatenate([p.ok for p in parts[True]]) & (used == rig.n_beams)
    assert full.any() and not full.all()
    np.testing.assert_array_equal(cov[full][0], covariance(rig.matrix(), np.full(6, 0.7)))
    assert np.isnan(cov[~full]).all()


def test_replay_recording_is_the_pipeline_and_reports_its_timing(recording, rig):
    table = _Table()
    progress: list[int] = []
    meta = {"mode": "time-division", "slot_rate_hz": 1500.0}
    res = replay_recording(
        _Reader(recording.samples, meta),
        rig,
        _spec(beam_noise_mm_s=1.0),
        open_output=_opener(table),
        truth=recording.truth,
        on_progress=progress.append,
    )
    gap = default_max_gap_s(rig.n_beams, "time-division", 1500.0)
    want = solve_samples(recording.samples, rig, gap)
    got = TwistSeries(
        np.concatenate([p.t_s for p in table.parts]),
        np.concatenate([p.twist for p in table.parts]),
        rig.origin_mm,
        np.concatenate([p.ok for p in table.parts]),
    )
    np.testing.assert_array_equal(got.twist, want.twist)
    assert (res.samples, res.twists, res.solved) == (
        len(recording.samples),
        len(want),
        want.ok.sum(),
    )
    assert progress[-1] == len(recording.samples) and len(progress) == 5
    assert table.metadata is not None and table.metadata["max_gap_s"] == gap == res.max_gap_s
    assert res.latency_slots == 5 and res.metrics is not None and res.metrics.n_rows > 1000
    assert res.estimator["spike_test_sigma"] == math.inf and res.estimator["rejected"] == 0
    assert res.to_dict("r.csv", "o.csv", None, None)["beam_period_s"] == 6 / 1500.0


def test_a_reference_far_in_time_is_one_error(recording, rig):
    t = recording.truth
    far = TwistSeries(t.t_s + 100.0, t.twist, t.origin_mm)
    est = solve_samples(recording.samples, rig, 0.01)
    with pytest.raises(AlignmentError) as err:
        align_reference(rig.matrix(), est, far)
    assert not err.value.overlap and "does not overlap" in str(err.value)
    with pytest.raises(ReplayError, match="the truth file does not overlap"):
        replay_recording(
            _Reader(recording.samples, {"mode": "time-division", "slot_rate_hz": 1500.0}),
            rig,
            _spec(beam_noise_mm_s=1.0),
            open_output=_opener(_Table()),
            truth=far,
        )


def _rigs():
    from conftest import well_conditioned_rig

    rng = np.random.default_rng(17)
    return {
        "paper": load_calibration(example_rig_path()).rig,
        "random6": well_conditioned_rig(rng),
        "random9": well_conditioned_rig(rng, beams_per_viewpoint=3),
    }


RIGS = _rigs()


def _replay_against(rig, samples, truth, mode="time-division"):
    rate = {"slot_rate_hz": 1500.0} if mode == "time-division" else {"sample_rate_hz": 500.0}
    return replay_recording(
        _Reader(samples, {"mode": mode, **rate}, rows=4000), rig, _spec(), truth=truth
    )


def _config(mode: str, noise: float, dropouts: float = 0.0) -> AcquisitionConfig:
    rate = {"slot_rate_hz": 1500.0} if mode == "time-division" else {"sample_rate_hz": 500.0}
    return AcquisitionConfig(mode=mode, noise_mm_s=noise, dropout_rate_hz=dropouts, **rate)


@pytest.mark.parametrize("rig_name", sorted(RIGS))
@pytest.mark.parametrize("noise", [0.0, 0.5, 5.0])
@pytest.mark.parametrize("pattern", ["wx", "vy", "wz", "random", "static", "rotate-z"])
def test_the_right_truth_agrees(rig_name, noise, pattern):
    rig = RIGS[rig_name]
    mode = "simultaneous" if pattern == "wz" else "time-division"
    sim = simulate(rig, make_motion(pattern, seed=5), 2.0, _config(mode, noise, 2.0), seed=9)
    res = _replay_against(rig, sim.samples, sim.truth, mode)
    assert res.agreement is not None and res.agreement.problems() == []
    assert res.agreement.rows > 0.9 * res.solved
    assert res.to_dict("r.csv", None, None, None)["agreement"]["agrees"] is True


@pytest.mark.parametrize("rig_name", sorted(RIGS))
@pytest.mark.parametrize("pattern", ["wx", "random", "vz"])
@pytest.mark.parametrize("seed", [3, 4])
def test_the_right_truth_agrees_with_a_miscalibrated_rig(rig_name, pattern, seed):
    """0.2 deg and 1 mm of calibration error per beam, as the docs' refine example has."""
    from ldvtool.core.simulate import perturb_rig

    rig = RIGS[rig_name]
    true_rig = perturb_rig(rig, seed, np.deg2rad(0.2), 1.0)
    cfg = _config("time-division", 0.5)
    sim = simulate(rig, make_motion(pattern, seed=seed), 3.0, cfg, seed=9, true_rig=true_rig)
    res = _replay_against(rig, sim.samples, sim.truth)
    assert res.agreement is not None and res.agreement.problems() == []


@pytest.mark.parametrize("rig_name", sorted(RIGS))
@pytest.mark.parametrize("noise", [0.05, 0.5, 5.0])
@pytest.mark.parametrize(
    ("pattern", "other", "seed"),
    [("wx", "vx", 5), ("vy", "wy", 5), ("random", "random", 6), ("static", "wz", 5),
     ("rotate-z", "translate-z", 5), ("wz", "static", 5), ("wx", "wx", 8)],
)  # fmt: skip
def test_a_truth_of_another_recording_disagrees(rig_name, noise, pattern, other, seed):
    rig = RIGS[rig_name]
    sim = simulate(rig, make_motion(pattern, seed=5), 2.0, _config("time-division", noise), seed=9)
    wrong = simulate(rig, make_motion(other, seed=seed), 2.0, _config("time-division", noise))
    res = _replay_against(rig, sim.samples, wrong.truth)
    assert res.agreement is not None and res.agreement.disagreeing, res.agreement
    assert "differ from the recording" in " ".join(res.agreement.problems())


def test_a_truth_that_covers_part_of_the_recording_is_named(rig):
    sim = simulate(rig, make_motion("wx", seed=5), 2.0, _config("time-division", 0.5), seed=9)
    t = sim.truth
    k = len(t) // 2
    half = TwistSeries(t.t_s[:k], t.twist[:k], t.origin_mm)
    res = _replay_against(rig, sim.samples, half)
    assert res.agreement is not None and not res.agreement.covers
    assert res.agreement.disagreeing == []
    assert "it covers 50% of the recording" in res.agreement.problems()[0]
