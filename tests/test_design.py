"""Rig planning studies: the Fig. 2(a) layout, kappa against d, random scan patterns."""

from __future__ import annotations

import numpy as np
import pytest

from ldvtool.core import design
from ldvtool.core.conditions import analyse_rig
from ldvtool.core.model import Rig
from ldvtool.core.origin import global_method, kappa_at
from ldvtool.core.solver import condition_number, predicted_sigma


@pytest.mark.parametrize("pattern", design.PATTERNS)
@pytest.mark.parametrize("n_vp,bpv", [(3, 2), (4, 2), (3, 3), (5, 1)])
def test_layout_viewpoints_and_target_points(pattern: str, n_vp: int, bpv: int) -> None:
    d = 650.0
    layout = design.Layout(
        n_viewpoints=n_vp,
        beams_per_viewpoint=bpv,
        target_distance_mm=1200.0,
        pattern=pattern,
        target_centre_mm=(30.0, -20.0),
        seed=5,
    )
    rig = design.separation_rig(d, layout)
    assert rig.n_beams == n_vp * bpv
    vps = design.viewpoints_mm(d, n_vp)
    np.testing.assert_allclose(vps[0], 0.0)
    np.testing.assert_allclose(np.linalg.norm(vps[1:], axis=1), d)
    np.testing.assert_allclose(vps[:, 2], 0.0)
    if n_vp == 3:
        np.testing.assert_allclose(vps[1:], [[d, 0, 0], [0, d, 0]], atol=1e-9)
    pts, vp_of = design.target_points_mm(layout)
    for k, beam in enumerate(rig.beams):
        # every beam leaves its viewpoint and hits its fixed target point
        np.testing.assert_allclose(beam.point_mm, vps[vp_of[k]], atol=1e-9)
        np.testing.assert_allclose(beam.point_at_z(1200.0), pts[k], atol=1e-6)
    radius = np.linalg.norm(pts[:, :2] - [30.0, -20.0], axis=1)
    assert np.all(radius <= layout.pattern_radius_mm + 1e-9)
    assert np.bincount(vp_of, minlength=n_vp).tolist() == [bpv] * n_vp
    report = analyse_rig(rig)
    assert len(report.viewpoints) == n_vp


def test_interleaved_pattern_gives_each_viewpoint_opposite_points() -> None:
    pts, vp_of = design.target_points_mm(design.Layout())
    for v in range(3):
        a, b = pts[vp_of == v]
        np.testing.assert_allclose(a[:2], -b[:2], atol=1e-9)


def test_separation_study_kappa_and_sigma_match_single_rig_computations() -> None:
    d_values = [0.0, 300.0, 650.0, 1000.0]
    study = design.separation_study(d_values, n_samples=400, n_starts=3)
    assert not np.isfinite(study.kappa[0]) and not np.isfinite(study.kappa_frame_origin[0])
    for j, d in enumerate(d_values[1:], start=1):
        rig = design.separation_rig(d)
        assert study.kappa_frame_origin[j] == pytest.approx(condition_number(rig.matrix()))
        assert study.kappa[j] == pytest.approx(float(kappa_at(rig, study.origin_mm[j])))
        np.testing.assert_allclose(
            study.sigma[j], predicted_sigma(rig.matrix(study.origin_mm[j])), rtol=1e-8
        )
        # the optimised origin is far better than the frame origin, as in Sec. 2.2.3
        assert study.kappa[j] < study.kappa_frame_origin[j] / 5
    # the paper's finding (Fig. 2(b)): kappa falls as the viewpoints move apart
    assert np.all(np.diff(study.kappa[1:]) < 0)


def test_more_beams_per_viewpoint_do_not_raise_kappa() -> None:
    k = []
    for bpv in (2, 4):
        rig = design.separation_rig(600.0, design.Layout(beams_per_viewpoint=bpv))
        k.append(global_method(rig, n_samples=400, n_starts=3).kappa)
    assert k[1] < k[0]


def test_random_pattern_rigs_follow_the_stated_geometry(rng: np.random.Generator) -> None:
    o, lv = design.random_pattern_rigs(rng, 50, 7, d_mm=500.0, target_distance_mm=1400.0)
    assert o.shape == lv.shape == (50, 7, 3)
    np.testing.assert_allclose(np.linalg.norm(lv, axis=-1), 1.0)
    vps = design.viewpoints_mm(500.0, 3)
    np.testing.assert_allclose(o, np.broadcast_to(vps[np.arange(7) % 3], o.shape))
    s = (1400.0 - o[..., 2]) / lv[..., 2]
    hits = o + s[..., None] * lv
    assert np.all(np.linalg.norm(hits[..., :2], axis=-1) <= 100.0 + 1e-9)


def test_pattern_study_batched_results_match_per_rig_results() -> None:
    study = design.pattern_study(n_patterns=40, n_points=(6, 8), seed=3, refine_iterations=10)
    rng = np.random.default_rng(3)
    for j, n in enumerate((6, 8)):
        o, lv = design.random_pattern_rigs(rng, 40, n)
        for k in range(3):
            best = global_method(Rig.from_arrays(o[k], lv[k]), n_samples=200, n_starts=2).kappa
            # kappa is taken near the pattern's optimum, and never below it
            assert best * (1 - 1e-9) <= study.kappa[j, k] <= 1.2 * best
    fr = study.fractions_below
    for j in range(2):
        for t, thr in enumerate(study.thresholds):
            assert fr[j, t] == pytest.approx(np.mean(study.kappa[j] < thr))
    assert fr.shape == (2, 2) and np.all(fr[:, 0] <= fr[:, 1])


def test_pattern_study_refinement_lowers_kappa_and_sigma_is_consistent() -> None:
    kw = {"n_patterns": 300, "n_points": (6,), "seed": 11}
    raw = design.pattern_study(refine_iterations=0, **kw)  # type: ignore[arg-type]
    ref = design.pattern_study(refine_iterations=20, **kw)  # type: ignore[arg-type]
    assert np.all(ref.kappa <= raw.kappa * (1 + 1e-12))
    assert np.median(ref.kappa) < np.median(raw.kappa)
    # rotational sigmas do not depend on the origin: refining must not change them
    np.testing.assert_allclose(ref.sigma[..., :3], raw.sigma[..., :3], rtol=1e-6)
    # kappa at the variance-optimal origin equals kappa recomputed from the rig there
    rng = np.random.default_rng(11)
    o, lv = design.random_pattern_rigs(rng, 300, 6)
    from ldvtool.core.origin import variance_optimal_origin

    for k in range(5):
        var = variance_optimal_origin(Rig.from_arrays(o[k], lv[k]))
        assert raw.kappa[0, k] == pytest.approx(var.kappa, rel=1e-6)


def test_more_points_per_pattern_lower_kappa() -> None:
    """The paper's Sec. 2.2.2 remark, on 1000 seeded patterns per count."""
    study = design.pattern_study(n_patterns=1000, n_points=(6, 12), refine_iterations=0)
    med = np.median(study.kappa, axis=1)
    assert med[1] < med[0]
    assert study.fractions_below[1, 1] > study.fractions_below[0, 1]


@pytest.mark.parametrize(
    "kwargs",
    [
        {"n_viewpoints": 1},
        {"beams_per_viewpoint": 0},
        {"target_distance_mm": 0.0},
        {"pattern_radius_mm": -5.0},
        {"pattern": "spiral"},
        {"target_centre_mm": (np.nan, 0.0)},
    ],
)
def test_layout_rejects_bad_values(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        design.Layout(**kwargs)  # type: ignore[arg-type]


def test_pattern_study_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="6 points"):
        design.pattern_study(n_patterns=10, n_points=(5,))
    with pytest.raises(ValueError, match="separation"):
        design.pattern_study(n_patterns=10, d_mm=0.0)
    with pytest.raises(ValueError, match="separations"):
        design.separation_study([-1.0])
