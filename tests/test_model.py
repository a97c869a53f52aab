"""The measurement model and the solver: exact recovery, Eq. 4 invariance, origin changes."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_random_rig, random_twist, well_conditioned_rig
from hypothesis import given, settings
from hypothesis import strategies as st

from ldvtool.core.model import Beam, Rig, beam_velocities, measurement_matrix, shift_twist
from ldvtool.core.solver import (
    condition_number,
    covariance,
    predicted_sigma,
    pseudo_inverse,
    solve,
    solve_weighted,
)
from ldvtool.errors import UnknownBeamError

seeds = st.integers(min_value=0, max_value=2**32 - 1)


def rigid_point_velocity(twist: np.ndarray, c: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Velocity (mm/s) of the body point at p for a twist expressed at c (Eq. 1)."""
    return twist[3:] + np.cross(twist[:3], p - c)


@settings(max_examples=40, deadline=None)
@given(seed=seeds, n_vp=st.integers(3, 5), per_vp=st.integers(2, 4))
def test_twist_recovered_exactly_from_physical_beam_readings(
    seed: int, n_vp: int, per_vp: int
) -> None:
    rng = np.random.default_rng(seed)
    rig = well_conditioned_rig(rng, n_viewpoints=n_vp, beams_per_viewpoint=per_vp)
    X = random_twist(rng)
    # simulate what each beam measures from first principles: velocity of the hit point on
    # a random surface point along the beam, projected on the beam (Eq. 2)
    b = np.empty(rig.n_beams)
    for k, beam in enumerate(rig.beams):
        hit = beam.point_mm + rng.uniform(500, 2500) * beam.direction
        b[k] = rigid_point_velocity(X, rig.origin_mm, hit) @ beam.direction
    A = rig.matrix()
    np.testing.assert_allclose(A @ X, b, rtol=1e-9, atol=1e-7)
    X_hat = solve(A, b)
    scale = condition_number(A) * 1e-13 * (1 + np.abs(X).max())
    np.testing.assert_allclose(X_hat, X, atol=max(scale, 1e-8))


@settings(max_examples=30, deadline=None)
@given(seed=seeds)
def test_moving_origin_along_line_changes_nothing(seed: int) -> None:
    rng = np.random.default_rng(seed)
    rig = make_random_rig(rng)
    moved = rig.with_beams([b.moved_along(rng.uniform(-3000, 3000)) for b in rig.beams])
    np.testing.assert_allclose(moved.matrix(), rig.matrix(), rtol=1e-9, atol=1e-6)
    canon = rig.with_beams([b.canonical() for b in rig.beams])
    np.testing.assert_allclose(canon.matrix(), rig.matrix(), rtol=1e-9, atol=1e-6)
    assert np.allclose(canon.points_mm[:, 2], 0.0, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(seed=seeds)
def test_changing_origin_reexpresses_the_same_motion(seed: int) -> None:
    rng = np.random.default_rng(seed)
    rig = well_conditioned_rig(rng)
    X_c = random_twist(rng)
    b = beam_velocities(rig.matrix(), X_c)  # physical readings do not depend on c
    c2 = rng.uniform(-1000, 1000, 3)
    X_c2 = solve(rig.matrix(c2), b)
    np.testing.assert_allclose(X_c2[:3], X_c[:3], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(X_c2, shift_twist(X_c, rig.origin_mm, c2), rtol=1e-6, atol=1e-5)
    # a body point's velocity is the same whichever origin the twist is expressed at
    p = rng.uniform(-500, 500, 3)
    np.testing.assert_allclose(
        rigid_point_velocity(X_c, rig.origin_mm, p), rigid_point_velocity(X_c2, c2, p), atol=1e-5
    )


@settings(max_examples=30, deadline=None)
@given(seed=seeds)
def test_rotational_covariance_independent_of_origin(seed: int) -> None:
    rng = np.random.default_rng(seed)
    rig = well_conditioned_rig(rng)
    cov1 = covariance(rig.matrix(), 0.7)
    cov2 = covariance(rig.matrix(rng.uniform(-2000, 2000, 3)), 0.7)
    np.testing.assert_allclose(cov2[:3, :3], cov1[:3, :3], rtol=1e-6, atol=1e-14)
    # ... while kappa and the translational block do change
    assert not np.allclose(cov2[3:, 3:], cov1[3:, 3:], rtol=1e-3)


def test_covariance_matches_monte_carlo_spread() -> None:
    rng = np.random.default_rng(7)
    rig = well_conditioned_rig(rng, beams_per_viewpoint=3)
    A = rig.matrix()
    sigma = rng.uniform(0.5, 2.0, rig.n_beams)
    X = random_twist(rng)
    n = 20000
    b = beam_velocities(A, X)[None, :] + rng.normal(0, 1, (n, rig.n_beams)) * sigma
    X_hat = solve_weighted(A, b, sigma**2)
    emp = np.cov((X_hat - X).T)
    pred = covariance(A, sigma)
    # 20000 draws: relative standard error of a variance ~ sqrt(2/n) = 1 %
    np.testing.assert_allclose(np.diag(emp), np.diag(pred), rtol=0.05)
    np.testing.assert_allclose(np.sqrt(np.diag(pred)), predicted_sigma(A, sigma))
    assert np.abs((X_hat - X).mean(axis=0) / np.sqrt(np.diag(pred))).max() < 0.05


def test_weighted_solve_downweights_a_noisy_beam() -> None:
    rng = np.random.default_rng(3)
    rig = well_conditioned_rig(rng, beams_per_viewpoint=3)
    A = rig.matrix()
    X = random_twist(rng)
    b = beam_velocities(A, X)
    b[0] += 50.0  # a gross error on beam 1
    var = np.ones(rig.n_beams)
    var[0] = 1e8
    err_w = np.abs(solve_weighted(A, b, var) - X).max()
    err_u = np.abs(solve(A, b) - X).max()
    assert err_w < 1e-2 * err_u


def test_solve_batch_matches_single() -> None:
    rng = np.random.default_rng(5)
    rig = well_conditioned_rig(rng)
    A = rig.matrix()
    Xs = np.array([random_twist(rng) for _ in range(10)])
    B = beam_velocities(A, Xs)
    assert B.shape == (10, rig.n_beams)
    np.testing.assert_allclose(solve(A, B), Xs, atol=1e-6)
    np.testing.assert_allclose(pseudo_inverse(A) @ A, np.eye(6), atol=1e-9)


def test_six_beams_pseudo_inverse_is_inverse() -> None:
    rng = np.random.default_rng(11)
    A = well_conditioned_rig(rng).matrix()
    np.testing.assert_allclose(pseudo_inverse(A), np.linalg.inv(A), rtol=1e-6, atol=1e-12)


def test_bad_shapes_and_values_raise_value_error() -> None:
    with pytest.raises(ValueError, match="shape"):
        measurement_matrix(np.zeros((3, 2)), np.ones((3, 3)))
    with pytest.raises(ValueError, match="non-zero"):
        Beam(1, [0, 0, 0], [0, 0, 0])
    with pytest.raises(ValueError, match="at least 6"):
        solve(np.ones((5, 6)), np.ones(5))
    with pytest.raises(ValueError, match="duplicate"):
        Rig.from_arrays(np.zeros((2, 3)), np.eye(3)[:2], ids=[1, 1])
    A = well_conditioned_rig(np.random.default_rng(1)).matrix()
    with pytest.raises(ValueError, match="positive"):
        solve_weighted(A, np.zeros(6), np.zeros(6))
    with pytest.raises(np.linalg.LinAlgError):
        solve(np.tile(A[:1], (6, 1)), np.zeros(6))


def test_condition_number_is_unit_dependent_but_sigmas_are_not() -> None:
    rng = np.random.default_rng(2)
    rig = well_conditioned_rig(rng)
    # the same rig in metres: rotational columns shrink by 1000
    rig_m = Rig.from_arrays(rig.points_mm / 1000, rig.directions, origin_mm=rig.origin_mm / 1000)
    k_mm = condition_number(rig.matrix())
    k_m = condition_number(rig_m.matrix())
    assert abs(k_mm - k_m) / k_mm > 0.1
    s_mm = predicted_sigma(rig.matrix(), 1.0)
    s_m = predicted_sigma(rig_m.matrix(), 1e-3)  # 1 mm/s = 1e-3 m/s
    np.testing.assert_allclose(s_m[:3], s_mm[:3], rtol=1e-6)
    np.testing.assert_allclose(s_m[3:] * 1000, s_mm[3:], rtol=1e-6)


@pytest.mark.parametrize("ids", [[1, 2, 3, 4, 5, 6], [7, 3, 12, 4, 40, 5], [-2, -1, 0, 1, 2, 3]])
def test_rows_of_maps_beam_ids_to_rows_of_A(ids: list[int]) -> None:
    rng = np.random.default_rng(4)
    base = well_conditioned_rig(rng)
    rig = Rig.from_arrays(base.points_mm, base.directions, ids)
    beam = np.array(ids)[rng.integers(0, 6, 500)]
    rows = rig.rows_of(beam)
    assert rows.dtype == np.int64 and rows.shape == (500,)
    np.testing.assert_array_equal(np.array(rig.ids)[rows], beam)
    assert rig.rows_of(np.array(ids).reshape(2, 3)).tolist() == [[0, 1, 2], [3, 4, 5]]
    assert rig.rows_of(np.zeros(0, dtype=np.int64)).shape == (0,)
    assert [rig.index_of(i) for i in ids] == list(range(6))
    assert rig.subset(ids[::-1]).ids == ids[::-1]
    for bad in (max(ids) + 1, min(ids) - 1, 8 if 8 not in ids else 41):
        with pytest.raises(UnknownBeamError, match=f"unknown beam id {bad}$") as err:
            rig.rows_of(np.append(beam, bad))
        assert err.value.beam_id == bad
        with pytest.raises(UnknownBeamError):
            rig.index_of(bad)
