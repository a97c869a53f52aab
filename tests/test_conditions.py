"""The three sensing conditions, equivalent viewpoints and rank diagnosis (Sec. 2.2.1)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_random_rig
from hypothesis import given, settings
from hypothesis import strategies as st

from ldvtool.core.conditions import analyse_rig, numerical_rank, points_collinear
from ldvtool.core.model import Rig
from ldvtool.core.viewpoints import viewpoints
from ldvtool.io.calibration import load_rig
from ldvtool.io.examples import example_rig_path

seeds = st.integers(min_value=0, max_value=2**32 - 1)


def rig_from_viewpoints(
    rng: np.random.Generator, vps: np.ndarray, per_vp: int, move_along: bool = True
) -> Rig:
    origins, dirs = [], []
    for vp in vps:
        spots: list[np.ndarray] = []
        while len(spots) < per_vp:
            spot = np.array([*rng.uniform(-150, 150, 2), 1500.0])
            # distinct beams: spots of one viewpoint at least 30 mm apart (about 1 deg)
            if any(np.linalg.norm(spot - q) < 30.0 for q in spots):
                continue
            spots.append(spot)
            d = (spot - vp) / np.linalg.norm(spot - vp)
            # store a random point of the line, not the viewpoint itself
            s = rng.uniform(-500, 500) if move_along else 0.0
            origins.append(vp + s * d)
            dirs.append(d)
    return Rig.from_arrays(np.array(origins), np.array(dirs), origin_mm=rng.uniform(-100, 100, 3))


@settings(max_examples=30, deadline=None)
@given(seed=seeds, per_vp=st.integers(6, 8))
def test_one_viewpoint_has_rank_at_most_three(seed: int, per_vp: int) -> None:
    rng = np.random.default_rng(seed)
    rig = rig_from_viewpoints(rng, rng.uniform(-300, 300, (1, 3)), per_vp)
    rep = analyse_rig(rig)
    assert rep.rank <= 3
    assert len(rep.viewpoints) == 1
    assert rep.six_beams and not rep.three_viewpoints and not rep.non_collinear
    assert not rep.can_sense_6dof
    assert set(rep.failed_conditions()) == {"three_viewpoints", "non_collinear"}


@settings(max_examples=30, deadline=None)
@given(seed=seeds, per_vp=st.integers(3, 5))
def test_two_viewpoints_have_rank_at_most_five(seed: int, per_vp: int) -> None:
    rng = np.random.default_rng(seed)
    vps = rng.uniform(-600, 600, (2, 3))
    rig = rig_from_viewpoints(rng, vps, per_vp)
    rep = analyse_rig(rig)
    assert rep.rank <= 5
    assert len(rep.viewpoints) == 2
    assert not rep.three_viewpoints
    np.testing.assert_allclose(
        sorted(v.point_mm[0] for v in rep.viewpoints), sorted(vps[:, 0]), atol=1e-6
    )


@settings(max_examples=30, deadline=None)
@given(seed=seeds, per_vp=st.integers(2, 3), n_vp=st.integers(3, 5))
def test_collinear_viewpoints_have_rank_below_six(seed: int, per_vp: int, n_vp: int) -> None:
    rng = np.random.default_rng(seed)
    a, u = rng.uniform(-300, 300, 3), rng.normal(size=3)
    u /= np.linalg.norm(u)
    vps = a + np.outer(np.linspace(-400, 400, n_vp) + rng.uniform(-50, 50, n_vp), u)
    rep = analyse_rig(rig_from_viewpoints(rng, vps, per_vp))
    assert rep.rank < 6
    assert rep.three_viewpoints and not rep.non_collinear
    assert rep.failed_conditions() == ["non_collinear"]


@settings(max_examples=30, deadline=None)
@given(seed=seeds, per_vp=st.integers(2, 4), n_vp=st.integers(3, 5))
def test_general_rigs_pass_every_condition(seed: int, per_vp: int, n_vp: int) -> None:
    rng = np.random.default_rng(seed)
    vps = np.column_stack([rng.uniform(-700, 700, (n_vp, 2)), rng.uniform(-200, 200, n_vp)])
    if points_collinear(vps, 50.0):
        return
    rig = rig_from_viewpoints(rng, vps, per_vp)
    rep = analyse_rig(rig)
    assert rep.rank == 6 and rep.can_sense_6dof
    assert rep.failed_conditions() == []
    assert len(rep.viewpoints) == n_vp
    for vp in rep.viewpoints:
        assert len(vp.beam_ids) == per_vp
        assert vp.spread_mm < 1e-6
    assert np.isfinite(rep.condition_number)
    assert all(np.isfinite(s) and s > 0 for s in rep.sigma.values())


def test_too_few_distinct_beams_fails_the_first_condition() -> None:
    rng = np.random.default_rng(4)
    rig = make_random_rig(rng, n_viewpoints=3, beams_per_viewpoint=2)
    # replace beam 6 by a copy of beam 5's line, stored at another point of it
    b5 = rig.beams[4]
    dup = b5.moved_along(321.0)
    beams = [*rig.beams[:5], type(b5)(6, dup.point_mm, dup.direction)]
    rep = analyse_rig(rig.with_beams(beams))
    assert rep.n_beams == 6 and rep.n_distinct_beams == 5
    assert not rep.six_beams
    assert rep.overlapping == ((5, 6),)
    assert rep.rank == 5
    assert rep.viewpoint_of(6) == rep.viewpoint_of(5)


def test_viewpoint_tolerance_groups_nearly_intersecting_beams() -> None:
    rng = np.random.default_rng(9)
    vps = np.array([[0.0, 0, 0], [650, 0, 0], [0, 650, 0]])
    rig = rig_from_viewpoints(rng, vps, 2)
    # shift each line sideways by 0.3 mm: calibration noise
    jittered = []
    for b in rig.beams:
        n = np.cross(b.direction, rng.normal(size=3))
        jittered.append(type(b)(b.id, b.point_mm + 0.3 * n / np.linalg.norm(n), b.direction))
    noisy = rig.with_beams(jittered)
    assert len(viewpoints(noisy, tol_mm=2.0)) == 3
    assert len(viewpoints(noisy, tol_mm=0.01)) == 6


def test_example_rig_is_the_papers_layout() -> None:
    rig = load_rig(example_rig_path())
    rep = analyse_rig(rig)
    assert rep.can_sense_6dof and rep.failed_conditions() == []
    assert len(rep.viewpoints) == 3
    pts = [vp.point_mm for vp in rep.viewpoints]
    d = sorted([np.linalg.norm(pts[1] - pts[0]), np.linalg.norm(pts[2] - pts[0])])
    assert d == pytest.approx([651.0, 685.0], abs=0.5)
    for vp in rep.viewpoints:
        a, b = (rig.beams[rig.index_of(i)].direction for i in vp.beam_ids)
        assert np.degrees(np.arccos(a @ b)) == pytest.approx(4.31, abs=0.01)
    assert 100 < rep.condition_number < 1000


def test_numerical_rank_and_collinearity_helpers() -> None:
    assert numerical_rank(np.zeros((6, 6))) == 0
    assert numerical_rank(np.eye(6)) == 6
    assert points_collinear(np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2.0]]))
    assert not points_collinear(np.array([[0, 0, 0], [100, 0, 0], [0, 100, 0.0]]))
    with pytest.raises(ValueError):
        analyse_rig(make_random_rig(np.random.default_rng(0)), noise_mm_s=0.0)
