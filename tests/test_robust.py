"""Huber IRLS for over-determined rigs, and the interp estimator's robust option."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from conftest import random_twist, well_conditioned_rig

from ldvtool.core.estimators import make_estimator
from ldvtool.core.model import beam_velocities
from ldvtool.core.motion import make_motion
from ldvtool.core.pipeline import concatenate_series, solve_samples
from ldvtool.core.robust import huber_solve_rows
from ldvtool.core.samples import BeamSamples
from ldvtool.core.simulate import AcquisitionConfig, simulate
from ldvtool.core.solver import predicted_sigma, solve
from ldvtool.core.timing import default_max_gap_s


@pytest.mark.parametrize("seed", range(5))
def test_huber_ignores_one_spike_per_instant(seed: int) -> None:
    rng = np.random.default_rng(seed)
    rig = well_conditioned_rig(rng, n_viewpoints=4, beams_per_viewpoint=3)  # 12 beams
    A = rig.matrix()
    K = 200
    X = np.array([random_twist(rng) for _ in range(K)])
    B = beam_velocities(A, X) + rng.normal(0, 1.0, (K, rig.n_beams))
    clean = B.copy()
    hit = rng.integers(0, rig.n_beams, K)
    B[np.arange(K), hit] += rng.choice([-1, 1], K) * rng.uniform(100, 1000, K)
    avail = np.ones_like(B, dtype=bool)
    Xh, ok, n_out = huber_solve_rows(B, avail, A, 1.0)
    assert ok.all()
    err_robust = np.sqrt(np.mean((Xh - X) ** 2, axis=0))
    err_clean = np.sqrt(np.mean((solve(A, clean) - X) ** 2, axis=0))
    err_plain = np.sqrt(np.mean((solve(A, B) - X) ** 2, axis=0))
    assert np.all(err_robust < 1.3 * err_clean)
    assert np.all(err_plain > 5 * err_robust)
    assert np.array_equal(n_out, np.ones(K))


def test_huber_on_clean_data_matches_least_squares_and_handles_missing_beams() -> None:
    rng = np.random.default_rng(1)
    rig = well_conditioned_rig(rng, n_viewpoints=3, beams_per_viewpoint=3)
    A = rig.matrix()
    X = np.array([random_twist(rng) for _ in range(50)])
    B = beam_velocities(A, X)  # noise-free
    avail = np.ones_like(B, dtype=bool)
    avail[::3, 0] = False
    avail[1, :4] = False  # only 5 beams left: cannot be solved
    Xh, ok, n_out = huber_solve_rows(np.where(avail, B, np.nan), avail, A)
    assert not ok[1] and np.all(np.isnan(Xh[1]))
    keep = np.flatnonzero(ok)
    np.testing.assert_allclose(Xh[keep], X[keep], rtol=1e-7, atol=1e-6)
    assert n_out.sum() == 0


def _identifiability(rig) -> np.ndarray:
    """For each beam, the largest correlation of its least-squares residual with another
    beam's: a bias of a beam whose value is near 1 cannot be told from a bias of that other."""
    A = rig.matrix()
    R = np.eye(rig.n_beams) - A @ np.linalg.pinv(A)
    d = np.sqrt(np.diag(R))
    C = np.abs(R) / np.outer(d, d)
    np.fill_diagonal(C, 0.0)
    return C.max(axis=0)


def _simultaneous(rig, seed: int, rate_hz: float = 500.0, duration_s: float = 2.0):
    motion = make_motion("random", seed=seed, origin_mm=rig.origin_mm)
    cfg = AcquisitionConfig(mode="simultaneous", sample_rate_hz=rate_hz, noise_mm_s=1.0)
    sim = simulate(rig, motion, duration_s, cfg, seed=seed)
    return sim, default_max_gap_s(rig.n_beams, "simultaneous", rate_hz)


def test_robust_interp_rejects_a_biased_beam_of_a_nine_beam_rig() -> None:
    rng = np.random.default_rng(3)
    rig = well_conditioned_rig(rng, beams_per_viewpoint=3)
    assert rig.n_beams == 9
    corr = _identifiability(rig)
    k = int(np.argmin(corr))
    assert corr[k] < 0.8  # the rig can tell this beam's bias from any other's
    biased = rig.ids[k]
    sim, gap = _simultaneous(rig, seed=3)
    s = sim.samples
    s = BeamSamples(s.t_s, s.beam, s.velocity_mm_s + 30.0 * (s.beam == biased), s.valid)
    sigma8 = predicted_sigma(rig.subset([i for i in rig.ids if i != biased]).matrix(), 1.0)

    plain = solve_samples(s, rig, gap)
    robust = solve_samples(s, rig, gap, robust_sigma_mm_s=1.0)
    assert plain.ok.all() and robust.ok.all()
    np.testing.assert_array_equal(plain.n_used, 9)
    np.testing.assert_array_equal(robust.n_used, 8)  # the biased beam is left out everywhere
    err_plain = plain.twist - sim.truth.twist
    err = robust.twist - sim.truth.twist
    K = len(err)
    assert np.any(np.abs(err_plain.mean(axis=0)) > 10 * sigma8 / np.sqrt(K))
    # within the noise of the eight good beams: spread as predicted, no bias
    np.testing.assert_array_less(np.sqrt(np.mean(err**2, axis=0)), 1.15 * sigma8)
    np.testing.assert_array_less(np.abs(err.mean(axis=0)), 4 * sigma8 / np.sqrt(K))

    # the streaming estimator gives the same numbers for any split of the input
    for chunk in (1, 50, 777):
        est = make_estimator(
            "interp", rig, mode="simultaneous", max_gap_s=gap, robust_sigma_mm_s=1.0
        )
        parts = [est.update(s.slice(a, a + chunk)) for a in range(0, len(s), chunk)]
        got = concatenate_series([*parts, est.finish()], rig.origin_mm)
        np.testing.assert_array_equal(got.twist, robust.twist)
        np.testing.assert_array_equal(got.n_used, robust.n_used)
    assert est.metadata()["robust_beam_noise_mm_s"] == [1.0] * 9


def test_robust_interp_leaves_rows_of_six_beams_and_the_default_unchanged() -> None:
    rng = np.random.default_rng(8)
    # a six-beam rig has no redundancy: the robust option changes nothing
    rig6 = well_conditioned_rig(rng)
    sim, gap = _simultaneous(rig6, seed=8, duration_s=1.0)
    s = sim.samples
    s = BeamSamples(s.t_s, s.beam, s.velocity_mm_s + 30.0 * (s.beam == rig6.ids[0]), s.valid)
    plain = solve_samples(s, rig6, gap)
    robust = solve_samples(s, rig6, gap, robust_sigma_mm_s=1.0)
    for a, b in ((plain.twist, robust.twist), (plain.ok, robust.ok), (plain.n_used, robust.n_used)):
        np.testing.assert_array_equal(a, b)

    # nine beams, one of each viewpoint silent for a while: those rows have six beams and are
    # solved as without the option; the others have nine
    rig9 = well_conditioned_rig(rng, beams_per_viewpoint=3)
    sim, gap = _simultaneous(rig9, seed=9, duration_s=1.0)
    s = sim.samples
    silent = (
        np.isin(s.beam, [rig9.ids[0], rig9.ids[3], rig9.ids[6]]) & (s.t_s > 0.3) & (s.t_s < 0.4)
    )
    s = BeamSamples(s.t_s, s.beam, s.velocity_mm_s, s.valid & ~silent)
    plain = solve_samples(s, rig9, gap)
    robust = solve_samples(s, rig9, gap, robust_sigma_mm_s=1.0)
    six = plain.n_used == 6
    assert six.sum() > 30 and plain.ok[six].all()
    np.testing.assert_array_equal(robust.twist[six], plain.twist[six])
    np.testing.assert_array_equal(robust.n_used[six], 6)
    assert np.all(robust.n_used[~six] >= 8)
    # the default is the paper's least squares, whatever the split: the compiled pass
    np.testing.assert_array_equal(plain.twist, solve_samples(s, rig9, gap, fast=False).twist)
    with pytest.raises(ValueError, match="robust_sigma_mm_s"):
        solve_samples(s, rig9, gap, robust_sigma_mm_s=0.0)


def test_replay_robust_leaves_out_a_biased_beam_through_the_cli(tmp_path) -> None:
    """``simulate recording`` on a 9-beam rig, one beam biased by 30 mm/s in the file, then
    ``replay --truth``: the plain run's mean error shows the bias, the ``--robust`` run's is
    within the noise of the eight good beams; kalman refuses the option."""
    import json

    from typer.testing import CliRunner

    from ldvtool.cli.main import app
    from ldvtool.io.calibration import load_rig, save_calibration

    runner = CliRunner()
    cal = tmp_path / "rig9.yaml"
    acq = {"mode": "simultaneous", "sample_rate_hz": 500.0}
    save_calibration(
        cal,
        well_conditioned_rig(np.random.default_rng(3), beams_per_viewpoint=3),
        replace={"acquisition": acq},
    )
    rig = load_rig(cal)
    corr = _identifiability(rig)
    k = int(np.argmin(corr))
    assert rig.n_beams == 9 and corr[k] < 0.8  # this beam's bias is told from any other's
    rec, truth = tmp_path / "rec.csv", tmp_path / "truth.csv"
    args = ["-c", str(cal), "-o", str(rec), "--truth", str(truth), "--pattern", "random"]
    res = runner.invoke(
        app, ["simulate", "recording", *args, "--duration", "2", "--noise", "1", "--seed", "3"]
    )
    assert res.exit_code == 0, res.output
    lines = rec.read_text().splitlines(keepends=True)
    head = next(i for i, line in enumerate(lines) if not line.startswith("#"))
    cols = lines[head].strip().split(",")
    ib, iv = cols.index("beam"), cols.index("velocity_mm_s")
    for i in range(head + 1, len(lines)):
        f = lines[i].rstrip("\n").split(",")
        if int(f[ib]) == rig.ids[k]:
            f[iv] = repr(float(f[iv]) + 30.0)
            lines[i] = ",".join(f) + "\n"
    rec.write_text("".join(lines))

    def replay(out: str, *extra: str) -> Any:
        args = ["replay", str(rec), "-c", str(cal), "-o", str(tmp_path / out), *extra]
        return runner.invoke(app, args)

    def mean_errors(*extra: str) -> np.ndarray:
        res = replay(f"twist{len(extra)}.csv", "--truth", str(truth), "--json", *extra)
        assert res.exit_code == 0, res.output
        errs = json.loads(res.stdout)["metrics"]["errors"]
        return np.array(
            [
                errs[n]["mean_rad_s" if j < 3 else "mean_mm_s"]
                for j, n in enumerate(("wx", "wy", "wz", "vx", "vy", "vz"))
            ]
        )

    sigma8 = predicted_sigma(rig.subset([i for i in rig.ids if i != rig.ids[k]]).matrix(), 1.0)
    K = 1000  # instants
    assert np.any(np.abs(mean_errors()) > 10 * sigma8 / np.sqrt(K))
    np.testing.assert_array_less(np.abs(mean_errors("--robust")), 4 * sigma8 / np.sqrt(K))

    live = ["measure", "--estimator", "kalman", "--robust", "--duration", "1"]
    for res in (replay("k.csv", "--estimator", "kalman", "--robust"), runner.invoke(app, live)):
        assert res.exit_code == 1
        assert res.output.strip().splitlines() == [
            "error: --robust applies to --estimator interp, not kalman"
        ]
