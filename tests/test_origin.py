"""The computation origin: kappa(c), the optimisers, the closed-form variance optimum."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_random_rig, well_conditioned_rig

from ldvtool.core import origin as orig
from ldvtool.core.model import Rig
from ldvtool.core.solver import condition_number, covariance


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def orthogonal_rig(rng: np.random.Generator) -> tuple[Rig, np.ndarray, float]:
    """A rig whose kappa has a known global minimum: kappa(c0) = r at c0, larger elsewhere.

    Beams along the axes e_x, e_y, e_z through c0 +- r e_y, c0 +- r e_z, c0 +- r e_x give
    A(c0)^T A(c0) = diag(2 r^2 I, 2 I); moving the origin by d adds 2 |d|^2 to the largest
    eigenvalue (a vector perpendicular to d) and leaves 2 as an upper bound of the smallest,
    so for r > 1 the unique minimum is kappa = r at c0. Rotated, translated, beams shuffled,
    directions flipped and stored points slid along the lines at random.
    """
    r = float(rng.uniform(2.0, 400.0))
    c0 = rng.uniform([-300, -300, 500], [300, 300, 2000])
    R = random_rotation(rng)
    e = np.eye(3)
    base_dirs = [e[0], e[1], e[2], e[0], e[1], e[2]]
    base_pts = [r * e[1], r * e[2], r * e[0], -r * e[1], -r * e[2], -r * e[0]]
    order = rng.permutation(6)
    origins, directions = [], []
    for k in order:
        d = R @ base_dirs[k] * rng.choice([-1.0, 1.0])
        p = c0 + R @ base_pts[k] + rng.uniform(-2000, 2000) * d
        origins.append(p)
        directions.append(d)
    return Rig.from_arrays(np.array(origins), np.array(directions)), c0, r


def test_batched_matrices_and_kappa_match_the_model(rng: np.random.Generator) -> None:
    for _ in range(10):
        rig = make_random_rig(rng)
        cs = rng.uniform(-2000, 2000, (7, 3))
        m = orig.line_moments(rig.points_mm, rig.directions)
        A = orig.matrices_at(m, rig.directions, cs)
        for k, c in enumerate(cs):
            np.testing.assert_allclose(A[k], rig.matrix(c), atol=1e-9)
        kap = orig.kappa_at(rig, cs)
        assert isinstance(kap, np.ndarray)
        np.testing.assert_allclose(kap, [condition_number(rig.matrix(c)) for c in cs], rtol=1e-9)


def test_log_kappa_gradient_matches_finite_differences(rng: np.random.Generator) -> None:
    for _ in range(10):
        rig = well_conditioned_rig(rng)
        m = orig.line_moments(rig.points_mm, rig.directions)
        c = rng.uniform([-500, -500, 0], [500, 500, 3000])
        _, g = orig.log_kappa_and_gradient(m, rig.directions, c)
        h = 1e-3
        num = [
            (
                np.log(orig.kappa_at(rig, c + h * e))  # type: ignore[arg-type]
                - np.log(orig.kappa_at(rig, c - h * e))  # type: ignore[arg-type]
            )
            / (2 * h)
            for e in np.eye(3)
        ]
        np.testing.assert_allclose(g, num, rtol=1e-4, atol=1e-9)


def test_rotational_covariance_does_not_depend_on_the_origin(rng: np.random.Generator) -> None:
    for _ in range(10):
        rig = well_conditioned_rig(rng)
        S0 = covariance(rig.matrix(np.zeros(3)))
        for c in rng.uniform(-3000, 3000, (5, 3)):
            S = covariance(rig.matrix(c))
            np.testing.assert_allclose(S[:3, :3], S0[:3, :3], rtol=1e-7, atol=1e-14)
            # while the translational block does change
            assert not np.allclose(S[3:, 3:], S0[3:, 3:], rtol=1e-3)


def test_translational_trace_is_the_stated_quadratic(rng: np.random.Generator) -> None:
    eps = np.zeros((3, 3, 3))
    eps[0, 1, 2] = eps[1, 2, 0] = eps[2, 0, 1] = 1
    eps[0, 2, 1] = eps[2, 1, 0] = eps[1, 0, 2] = -1
    for _ in range(10):
        rig = well_conditioned_rig(rng)
        c0 = rig.origin_mm
        S = covariance(rig.matrix(c0))
        Sww, Svv, Svw = S[:3, :3], S[3:, 3:], S[3:, :3]
        Q = np.trace(Sww) * np.eye(3) - Sww
        g = np.einsum("kij,ij->k", eps, Svw)
        for d in rng.uniform(-1000, 1000, (5, 3)):
            direct = orig.translational_trace(rig, c0 + d)
            formula = np.trace(Svv) + 2 * d @ g + d @ Q @ d
            assert direct == pytest.approx(formula, rel=1e-7)


def test_variance_optimum_matches_numerical_minimisation(rng: np.random.Generator) -> None:
    from scipy.optimize import minimize

    def trace_v(c: np.ndarray, o: np.ndarray, lv: np.ndarray) -> float:
        A = np.hstack([np.cross(o - c, lv), lv])
        return float(np.trace(np.linalg.inv(A.T @ A)[3:, 3:]))

    for _ in range(6):
        rig = well_conditioned_rig(rng)
        opt = orig.variance_optimal_origin(rig)
        x = rig.origin_mm
        for _ in range(2):  # Powell's method, restarted once from its end
            res = minimize(
                trace_v,
                x,
                args=(rig.points_mm, rig.directions),
                method="Powell",
                options={"xtol": 1e-10, "ftol": 1e-15},
            )
            x = res.x
        assert opt.trace_mm2_s2 == pytest.approx(res.fun, rel=1e-9)
        assert opt.trace_mm2_s2 == pytest.approx(orig.translational_trace(rig, opt.origin_mm))
        # the trace is a strictly convex quadratic: nothing in a neighbourhood is lower
        for d in rng.normal(0, 5.0, (10, 3)):
            assert orig.translational_trace(rig, opt.origin_mm + d) > opt.trace_mm2_s2
        scale = np.linalg.norm(opt.origin_mm) + 100.0
        assert np.linalg.norm(res.x - opt.origin_mm) < 1e-6 * scale


def test_variance_optimum_is_independent_of_the_stored_origin_and_noise(
    rng: np.random.Generator,
) -> None:
    for _ in range(5):
        rig = well_conditioned_rig(rng)
        a = orig.variance_optimal_origin(rig)
        b = orig.variance_optimal_origin(rig.with_origin(rng.uniform(-5000, 5000, 3)), 3.0)
        np.testing.assert_allclose(a.origin_mm, b.origin_mm, rtol=1e-7, atol=1e-6)
        assert b.trace_mm2_s2 == pytest.approx(9.0 * a.trace_mm2_s2, rel=1e-7)


def test_optimisers_find_the_known_minimum(rng: np.random.Generator) -> None:
    for _ in range(6):
        rig, c0, r = orthogonal_rig(rng)
        assert float(orig.kappa_at(rig, c0)) == pytest.approx(r, rel=1e-9)
        res = orig.global_method(rig, n_samples=500, n_starts=4, seed=1)
        assert res.kappa == pytest.approx(r, rel=1e-6)
        assert np.linalg.norm(res.origin_mm - c0) < 1e-2
        assert res.spread is not None and res.spread.n_agree >= 2
        # with a tight stopping rule the paper's descent gets there too
        paper = orig.paper_method(rig, kappa_tol=1e-9, seed=1)
        assert paper.kappa == pytest.approx(r, rel=1e-3)
        # and the variance optimum of this rig is the same point (S_vw = 0)
        var = orig.variance_optimal_origin(rig)
        np.testing.assert_allclose(var.origin_mm, c0, atol=1e-6)


def test_optimum_moves_with_the_rig(rng: np.random.Generator) -> None:
    """Rotating and translating the whole rig moves c* the same way; kappa is unchanged."""
    for _ in range(2):
        rig = well_conditioned_rig(rng)
        res = orig.global_method(rig, n_samples=1000, n_starts=4, seed=2)
        R = random_rotation(rng)
        t = rng.uniform(-200, 200, 3)
        moved = Rig.from_arrays(rig.points_mm @ R.T + t, rig.directions @ R.T)
        box = orig.Box(R @ np.array([0.0, 0, 1500]) + t, np.full(3, 3000.0))
        res2 = orig.global_method(moved, box, n_samples=1000, n_starts=4, seed=3)
        assert res2.kappa == pytest.approx(res.kappa, rel=1e-6)
        assert float(orig.kappa_at(moved, R @ res.origin_mm + t)) == pytest.approx(
            res.kappa, rel=1e-9
        )


def test_global_method_beats_the_samples_and_the_paper_method(rng: np.random.Generator) -> None:
    for _ in range(2):
        rig = well_conditioned_rig(rng)
        g = orig.global_method(rig, n_samples=1000, n_starts=4, seed=4)
        p = orig.paper_method(rig, seed=4)
        assert g.kappa <= float(np.min(g.sample_kappa))
        assert g.kappa <= p.kappa * (1 + 1e-9)
        assert g.kappa <= orig.variance_optimal_origin(rig).kappa * (1 + 1e-9)
        assert p.kappa <= float(np.min(p.sample_kappa))
        assert len(p.sample_kappa) == orig.PAPER_SAMPLES
        assert g.spread is not None
        assert 1 <= g.spread.n_agree <= g.spread.n_starts
        # the paper method's stopping rule: every step but the last lowered kappa by at least
        # 10, the last one by less (kappa is smooth along these descents: they stop by the
        # rule, neither where no step along the gradient lowers kappa nor at the step limit)
        kap = np.asarray(orig.kappa_at(rig, p.path_mm))
        assert p.stop_reason == "kappa change below tolerance"
        assert len(p.path_mm) == p.iterations + 1 >= 2
        assert p.kappa == pytest.approx(kap[-1], rel=1e-12)
        assert np.all(np.diff(kap) < 0)
        assert np.all(-np.diff(kap)[:-1] >= orig.PAPER_KAPPA_TOL)
        assert kap[-2] - kap[-1] < orig.PAPER_KAPPA_TOL


def test_sampling_is_seeded_and_inside_the_box(rng: np.random.Generator) -> None:
    rig = well_conditioned_rig(rng)
    box = orig.Box(np.array([10.0, -20, 900]), np.array([200.0, 300, 400]))
    a = orig.paper_method(rig, box, n_samples=200, seed=7)
    b = orig.paper_method(rig, box, n_samples=200, seed=7)
    np.testing.assert_array_equal(a.samples_mm, b.samples_mm)
    np.testing.assert_array_equal(a.origin_mm, b.origin_mm)
    assert np.all(a.samples_mm >= box.lower_mm) and np.all(a.samples_mm <= box.upper_mm)
    c = orig.paper_method(rig, box, n_samples=200, seed=8)
    assert not np.array_equal(a.samples_mm, c.samples_mm)


@pytest.mark.parametrize(
    "size", [(0.0, 1000, 3000), (1000, -1, 3000), (1000, 1000, np.nan), (1000, 1000, np.inf)]
)
def test_box_of_zero_negative_or_non_finite_size_is_refused(size: tuple[float, ...]) -> None:
    with pytest.raises(ValueError, match="box size"):
        orig.Box(np.zeros(3), np.array(size))


def test_rank_deficient_rig_is_refused(rng: np.random.Generator) -> None:
    rig = make_random_rig(rng, n_viewpoints=2, beams_per_viewpoint=3)
    for method in (orig.global_method, orig.paper_method):
        with pytest.raises(ValueError, match="rank"):
            method(rig)


def test_batched_refinement_never_raises_kappa_and_reaches_known_minima(
    rng: np.random.Generator,
) -> None:
    rigs = [orthogonal_rig(rng) for _ in range(20)]
    o = np.array([r.points_mm for r, _, _ in rigs])
    lv = np.array([r.directions for r, _, _ in rigs])
    m = orig.line_moments(o, lv)
    start = np.array([c0 for _, c0, _ in rigs]) + rng.normal(0, 30.0, (20, 3))
    k_start = orig.kappa_of_stack(orig.matrices_at(m, lv, start))
    c, k = orig.refine_origins_stack(m, lv, start, iterations=200)
    assert np.all(k <= k_start * (1 + 1e-12))
    np.testing.assert_allclose(k, orig.kappa_of_stack(orig.matrices_at(m, lv, c)), rtol=1e-8)
    np.testing.assert_allclose(k, [r for _, _, r in rigs], rtol=1e-2)
