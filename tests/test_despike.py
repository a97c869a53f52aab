"""The per-beam causal spike test."""

from __future__ import annotations

import numpy as np
from conftest import well_conditioned_rig

from ldvtool.core.despike import Despiker
from ldvtool.core.kalman import estimate_beam_noise
from ldvtool.core.motion import make_motion
from ldvtool.core.samples import BeamSamples
from ldvtool.core.simulate import AcquisitionConfig, simulate


def test_spikes_flagged_clean_samples_kept_and_blocks_do_not_matter() -> None:
    rng = np.random.default_rng(3)
    rig = well_conditioned_rig(rng)
    motion = make_motion("wz", seed=2, origin_mm=rig.origin_mm)
    cfg = AcquisitionConfig(mode="time-division", slot_rate_hz=1500.0, noise_mm_s=1.0)
    s = simulate(rig, motion, 10.0, cfg, seed=4).samples
    v = s.velocity_mm_s.copy()
    spikes = rng.choice(np.arange(100, len(s)), 150, replace=False)
    v[spikes] += rng.choice([-1, 1], 150) * rng.uniform(30, 1000, 150)
    dirty = BeamSamples(s.t_s, s.beam, v, s.valid)
    rows = rig.rows_of(s.beam)
    sigma = estimate_beam_noise(rows, v, rig.n_beams)
    d = Despiker(rig.ids, sigma, 5.0)
    out = d.apply(dirty)
    flagged = set(np.flatnonzero(~out.valid).tolist())
    # a beam's first two samples wait for a third on their line: they are left out, uncounted
    start = {int(i) for b in rig.ids for i in np.flatnonzero(s.beam == b)[:2]}
    assert flagged == set(spikes.tolist()) | start
    assert d.n_rejected == len(spikes)
    # the same in blocks
    d2 = Despiker(rig.ids, sigma, 5.0)
    parts = [d2.apply(dirty.slice(a, b)) for a, b in [(0, 7), (7, 5000), (5000, len(s))]]
    assert np.array_equal(np.concatenate([p.valid for p in parts]), out.valid)


def test_a_real_jump_is_accepted_once_three_samples_agree() -> None:
    t = np.arange(40) / 250.0
    v = np.where(np.arange(40) < 20, 0.0, 100.0)  # a step the model does not expect
    s = BeamSamples(t, np.ones(40, dtype=np.int64), v, np.ones(40, dtype=bool))
    d = Despiker([1], 1.0, 5.0)
    out = d.apply(s)
    assert not out.valid[:2].any() and out.valid[2:20].all()
    assert not out.valid[20] and not out.valid[21] and out.valid[22:].all()
    assert d.n_rejected == 2


def test_two_agreeing_spikes_are_not_taken_for_motion() -> None:
    t = np.arange(30) / 250.0
    v = np.zeros(30)
    v[10], v[11] = 100.0, 101.0  # a burst whose two values happen to agree
    s = BeamSamples(t, np.ones(30, dtype=np.int64), v, np.ones(30, dtype=bool))
    out = Despiker([1], 1.0, 5.0).apply(s)
    assert not out.valid[10] and not out.valid[11] and out.valid[12:].all()
