"""Huber IRLS for over-determined rigs."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import random_twist, well_conditioned_rig

from ldvtool.core.model import beam_velocities
from ldvtool.core.robust import huber_solve_rows
from ldvtool.core.solver import solve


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
