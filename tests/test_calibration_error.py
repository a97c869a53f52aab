"""The calibration's line error model and its propagation to twists and poses."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import random_twist, well_conditioned_rig

from ldvtool.core.calibration_error import (
    CovarianceError,
    apply_parameters,
    calibration_covariance,
    drift_jacobian,
    error_model,
    expected_covariance,
    line_covariance_from_stored,
    perturbed_rig,
    second_moment,
    stored_covariance_problem,
)
from ldvtool.core.metrics import compare
from ldvtool.core.model import Beam, Rig
from ldvtool.core.motion import make_motion
from ldvtool.core.samples import TwistSeries
from ldvtool.core.solver import pseudo_inverse
from ldvtool.io.calibration import load_rig
from ldvtool.io.examples import example_rig_path


def _rigs():
    yield load_rig(example_rig_path())
    for seed in (1, 2):
        yield well_conditioned_rig(np.random.default_rng(seed))


def _random_cov(rng: np.random.Generator, n: int, deg: float = 0.1, mm: float = 1.0):
    out = []
    for _ in range(n):
        L = rng.normal(size=(4, 4)) * np.array([np.radians(deg)] * 2 + [mm] * 2)[:, None]
        out.append(L @ L.T / 4)
    return np.array(out)


def _with_covariances(rig: Rig, covs: np.ndarray) -> Rig:
    """The rig with each beam carrying the stored (6, 6) covariance of its (4, 4) one."""
    beams = []
    for b, C4 in zip(rig.beams, covs, strict=True):
        b0 = b.canonical()
        J = _stored_jacobian(b0)
        beams.append(Beam(b0.id, b0.point_mm, b0.direction, {"covariance": J @ C4 @ J.T}))
    return rig.with_beams(beams)


def _stored_jacobian(beam: Beam) -> np.ndarray:
    """(6, 4) numerical derivative of (point at z = 0, direction) by the four parameters."""
    rig = Rig((beam,), np.zeros(3))

    def stored(th: np.ndarray) -> np.ndarray:
        b = perturbed_rig(rig, th).beams[0].canonical()
        return np.concatenate([b.point_mm, b.direction])

    J = np.zeros((6, 4))
    for k, h in enumerate([1e-6, 1e-6, 1e-4, 1e-4]):
        s = np.zeros(4)
        s[k] = h
        J[:, k] = (stored(s) - stored(-s)) / (2 * h)
    return J


@pytest.mark.parametrize("moved_mm", [0.0, 800.0])
def test_stored_covariance_projects_back_to_the_line_parameters(moved_mm: float) -> None:
    rng = np.random.default_rng(3)
    for rig in _rigs():
        covs = _random_cov(rng, rig.n_beams)
        stored = _with_covariances(rig, covs)
        for b, C4 in zip(stored.beams, covs, strict=True):
            assert stored_covariance_problem(b.extra["covariance"].tolist()) is None
            moved = b.moved_along(moved_mm)
            got = line_covariance_from_stored(moved, b.extra["covariance"])
            # at a point t along the line, the shift is s + t a
            t = moved_mm
            J = np.eye(4)
            J[2, 0] = J[3, 1] = t
            np.testing.assert_allclose(got, J @ C4 @ J.T, rtol=1e-4, atol=1e-12)


def test_propagation_matches_finite_differences() -> None:
    rng = np.random.default_rng(4)
    for rig in _rigs():
        model = error_model(rig, frame_rotation_sigma_deg=0.05)
        T = model.tensor()
        A = rig.matrix()
        for _ in range(3):
            X = random_twist(rng, 1.0, 200.0)
            M = np.einsum("ape,e->ap", T, X)
            b = A @ X
            for p in range(model.n_params):
                h = 1e-6 if p % 4 < 2 or p >= 4 * rig.n_beams else 1e-4
                th = np.zeros(model.n_params)
                th[p] = h
                Xp = pseudo_inverse(apply_parameters(model, th).matrix()) @ b
                th[p] = -h
                Xm = pseudo_inverse(apply_parameters(model, th).matrix()) @ b
                fd = (Xp - Xm) / (2 * h)
                np.testing.assert_allclose(M[:, p], fd, rtol=1e-5, atol=1e-7 * np.abs(fd).max())


def test_structured_covariance_is_m_sigma_m_transpose() -> None:
    rng = np.random.default_rng(5)
    for rig in _rigs():
        covs = _random_cov(rng, rig.n_beams)
        model = error_model(_with_covariances(rig, covs), frame_rotation_sigma_deg=0.03)
        assert model.sources == ("covariance",) * rig.n_beams
        X = np.array([random_twist(rng) for _ in range(5)])
        M = np.einsum("ape,ke->kap", model.tensor(), X)
        want = M @ model.parameter_covariance() @ np.swapaxes(M, 1, 2)
        np.testing.assert_allclose(calibration_covariance(model, X), want, rtol=1e-9, atol=0)
        np.testing.assert_allclose(calibration_covariance(model, X[0]), want[0], rtol=1e-9)


def test_expected_covariance_is_the_mean_over_the_motion_scale() -> None:
    rng = np.random.default_rng(6)
    for rig in _rigs():
        model = error_model(rig, frame_rotation_sigma_deg=0.05)
        W, V = 0.4, 80.0
        exp = expected_covariance(model, second_moment(W, V))
        X = np.column_stack([rng.normal(0, W, (40_000, 3)), rng.normal(0, V, (40_000, 3))])
        mc = calibration_covariance(model, X).mean(axis=0)
        np.testing.assert_allclose(np.diag(exp.covariance), np.diag(mc), rtol=0.03)
        # the budget sums to the total variance
        total = exp.beam_variance.sum(axis=0) + exp.frame_variance
        np.testing.assert_allclose(total, np.diag(exp.covariance), rtol=1e-12)
        d = exp.to_dict()
        sums = [sum(v[k] for v in d["calibration_budget"].values()) for k in d["calibration_sigma"]]
        np.testing.assert_allclose(sums, 1.0, rtol=1e-12)


@pytest.mark.parametrize("worse", [1, 3, 5])
def test_a_beam_five_times_worse_tops_the_budget_of_the_dofs_it_affects(worse: int) -> None:
    for rig in _rigs():
        bid = rig.beams[worse % rig.n_beams].id
        base = expected_covariance(error_model(rig), second_moment(0.5, 50.0))
        bad = expected_covariance(error_model(rig, scale={bid: 5.0}), second_moment(0.5, 50.0))
        k = rig.index_of(bid)
        sh = bad.shares()
        # its own variance grows 25 times; wherever it held a tenth or more before, it is first
        np.testing.assert_allclose(bad.beam_variance[k], 25 * base.beam_variance[k], rtol=1e-12)
        for j in np.flatnonzero(base.shares()[k] > 0.1):
            assert np.argmax(sh[:, j]) == k, (bid, j, sh[:, j])
        assert any(b == bid for b, _ in bad.dominant())


def test_pose_drift_jacobian_matches_integrated_twists() -> None:
    rig = load_rig(example_rig_path())
    model = error_model(rig, frame_rotation_sigma_deg=0.05)
    motion = make_motion("random", seed=2, origin_mm=rig.origin_mm, scale=2.0)
    t = np.arange(0, 10, 1 / 500)
    X = motion.twist(t)
    L = drift_jacobian(model, t, X)
    truth = TwistSeries(t, X)
    rng = np.random.default_rng(7)
    C = model.parameter_covariance()
    A = rig.matrix()
    for _ in range(3):
        th = rng.multivariate_normal(np.zeros(len(C)), C) * 0.1
        Xc = (A @ X.T).T @ pseudo_inverse(apply_parameters(model, th).matrix()).T
        m = compare(TwistSeries(t, Xc), truth, drift_after_s=20.0)
        got = np.concatenate([np.radians(m.drift_rotation_deg), m.drift_translation_mm])
        np.testing.assert_allclose(got, L @ th, rtol=0.02, atol=0.01 * np.abs(L @ th).max())


def test_sources_and_the_default_warning() -> None:
    rig = load_rig(example_rig_path())
    beams = list(rig.beams)
    refined = {"direction_sigma_deg": 0.02, "position_sigma_mm": 0.4}
    beams[0] = Beam(beams[0].id, beams[0].point_mm, beams[0].direction, {"refined": refined})
    model = error_model(rig.with_beams(beams))
    assert model.sources[0] == "refined"
    assert model.sources[1:] == ("default",) * 5
    np.testing.assert_allclose(
        np.sqrt(np.diag(model.line_covariance[0])),
        [np.radians(0.02) / np.sqrt(2)] * 2 + [0.4 / np.sqrt(2)] * 2,
    )
    (w,) = model.warnings
    assert "beams 2, 3, 4, 5, 6" in w and "0.05 deg" in w


@pytest.mark.parametrize(
    ("value", "words"),
    [
        ([[1.0] * 5] * 6, "6 x 6"),
        ([[float("nan")] * 6] * 6, "NaN"),
        (np.diag([1, 1, 0, 1e-6, 1e-6, 0]) + np.eye(6, k=1) * 0.5, "not symmetric"),
        (np.diag([1, -1, 0, 1e-6, 1e-6, 0]), "negative variance"),
        (np.diag([0.2, 0.1, 0.0, 1e-7, 2e-7, 0.0]), None),
        ("text", "6 x 6"),
    ],
)
def test_bad_stored_covariance_is_named(value, words) -> None:
    problem = stored_covariance_problem(np.asarray(value).tolist() if words != "6 x 6" else value)
    if words is None:
        assert problem is None
        return
    assert problem is not None and words in problem
    rig = load_rig(example_rig_path())
    beams = list(rig.beams)
    beams[2] = Beam(beams[2].id, beams[2].point_mm, beams[2].direction, {"covariance": value})
    with pytest.raises(CovarianceError, match=r"beams\[2\]\.covariance: beam 3: "):
        error_model(rig.with_beams(beams))


def test_not_psd_is_refused() -> None:
    C = np.zeros((6, 6))
    C[:3, :3] = np.array([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    problem = stored_covariance_problem(C.tolist())
    assert problem is not None and "positive semi-definite" in problem


def test_blockwise_drift_and_row_variance_match_the_whole() -> None:
    from ldvtool.core.calibration_error import DriftAccumulator, calibration_variance

    rig = well_conditioned_rig(np.random.default_rng(8))
    model = error_model(rig, frame_rotation_sigma_deg=0.02)
    motion = make_motion("random", seed=5, origin_mm=rig.origin_mm, scale=1.5)
    t = np.arange(0, 6, 1 / 400)
    X = motion.twist(t)
    X[100:130] = np.nan  # a gap, bridged as the metrics bridge it
    acc = DriftAccumulator(model, at_s=4.0, step_s=None)  # each step its own: exact
    for lo in range(0, len(t), 777):
        acc.update(t[lo : lo + 777], X[lo : lo + 777])
    from ldvtool.core.metrics import fill_missing

    whole = drift_jacobian(model, t, fill_missing(t, X))
    np.testing.assert_allclose(acc.jacobian(), whole, rtol=1e-9, atol=1e-12 * np.abs(whole).max())
    at, sig = acc.sigma_at()
    k = int(np.searchsorted(t, 4.0, side="right"))
    L4 = drift_jacobian(model, t[:k], fill_missing(t[:k], X[:k]))
    want = np.sqrt(np.diag(L4 @ model.parameter_covariance() @ L4.T))
    assert at == pytest.approx(t[k - 1])
    np.testing.assert_allclose(sig, want, rtol=1e-9)
    ok = np.all(np.isfinite(X), axis=1)
    full = calibration_covariance(model, X[ok])
    np.testing.assert_allclose(
        calibration_variance(model, X[ok]), np.einsum("kaa->ka", full), rtol=1e-10
    )


def test_windowed_drift_is_the_per_row_drift() -> None:
    from ldvtool.core.calibration_error import DriftAccumulator

    rig = load_rig(example_rig_path())
    model = error_model(rig, frame_rotation_sigma_deg=0.02)
    motion = make_motion("random", seed=6, origin_mm=rig.origin_mm, scale=3.0)
    t = np.arange(0, 3, 1 / 20_000)  # 100 rows per 5 ms window
    X = motion.twist(t)
    acc = DriftAccumulator(model)
    for lo in range(0, len(t), 5000):
        acc.update(t[lo : lo + 5000], X[lo : lo + 5000])
    exact = drift_jacobian(model, t, X)
    np.testing.assert_allclose(acc.jacobian(), exact, rtol=0, atol=1e-3 * np.abs(exact).max())


def test_direction_and_position_parts_of_each_beam() -> None:
    from ldvtool.calibration.geometry import line_covariance

    rig = load_rig(example_rig_path())
    S = second_moment(0.5, 50.0)
    default = expected_covariance(error_model(rig), S)
    np.testing.assert_allclose(default.direction_part + default.position_part, 1.0, rtol=1e-12)
    # a chessboard fit: the spots 900-1700 mm along each beam know its middle best
    rng = np.random.default_rng(9)
    beams = []
    for b in rig.beams:
        z = np.linspace(900.0, 1700.0, 5)
        pts = b.point_mm + ((z - b.point_mm[2]) / b.direction[2])[:, None] * b.direction
        cov = line_covariance(pts + rng.normal(0, 0.25, pts.shape), b.point_mm, b.direction)
        beams.append(Beam(b.id, b.point_mm, b.direction, {"covariance": cov.tolist()}))
    fitted = expected_covariance(error_model(rig.with_beams(beams)), S)
    total = fitted.direction_part + fitted.position_part
    assert np.all(np.abs(total - 1.0) < 0.05), total
    assert np.all((fitted.direction_part > 0) & (fitted.position_part > 0))
    # a beam whose position alone is 5 times worse is said to be off by its position
    covs = np.array([np.diag([np.radians(0.01) ** 2] * 2 + [0.5**2] * 2)] * rig.n_beams)
    covs[2, 2:, 2:] *= 25
    worse = expected_covariance(error_model(_with_covariances(rig, covs)), S)
    assert worse.position_part[2] > 2 * worse.direction_part[2]
    assert set(worse.to_dict()["calibration_beam_parts"]) == {str(i) for i in rig.ids}
