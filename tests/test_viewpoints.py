"""Equivalent viewpoints and crossings, on exact and calibrated rigs (Sec. 2.2.1, issue 17)."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from test_conditions import rig_from_viewpoints

from ldvtool.calibration.geometry import fit_line_tls, line_covariance
from ldvtool.core.conditions import analyse_rig, points_collinear
from ldvtool.core.model import Beam, Rig
from ldvtool.core.viewpoints import (
    DEFAULT_PARALLEL_TOL_DEG,
    DEFAULT_VIEWPOINT_TOL_MM,
    Meetings,
    find_meetings,
    meeting_limit,
    ratio_survival,
)
from ldvtool.io.calibration import load_rig
from ldvtool.io.examples import example_rig_path

EXAMPLE = Path(__file__).parent.parent / "calib_data" / "example_dataset"
SPOT_Z_MM = (1250.0, 1500.0, 1750.0)
#: scanners of the paper-like layout (x, y on z = 0), mm
SCANNERS = np.array([[0.0, 0.0, 0.0], [650.0, 0.0, 0.0], [0.0, 650.0, 0.0]])


def meet(rig: Rig) -> Meetings:
    """:func:`find_meetings` with the tolerances ``inspect`` uses by default."""
    return find_meetings(
        rig, tol_mm=DEFAULT_VIEWPOINT_TOL_MM, parallel_tol_deg=DEFAULT_PARALLEL_TOL_DEG
    )


def lines_to(sources: np.ndarray, spots: np.ndarray, origin: Sequence[float] = (0, 0, 0)) -> Rig:
    """Exact beams from each source (N, 3) to its spot (N, 3), mm."""
    rig = Rig.from_arrays(sources, spots - sources, origin_mm=origin)
    return rig.with_beams([b.canonical() for b in rig.beams])


def with_covariance(rig: Rig, sigma_mm: float = 0.12) -> Rig:
    """The same exact lines with what a calibration stores: spots at SPOT_Z_MM scattered
    +-sigma about the line (a fixed pattern, so the line stays the least-squares one), their
    covariance, depth range, count and RMS."""
    beams = []
    for b in rig.beams:
        e1 = np.cross(b.direction, [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        offsets = sigma_mm * np.sqrt(1.5) * np.array([1.0, -2.0, 1.0]) / np.sqrt(3.0)
        pts = np.array([b.point_at_z(z) for z in SPOT_Z_MM]) + np.outer(offsets, e1)
        cov = line_covariance(pts, b.point_at_z(0.0), b.direction)
        fit = {
            "z_range_mm": [min(SPOT_Z_MM), max(SPOT_Z_MM)],
            "points_used": len(SPOT_Z_MM),
            "rms_mm": float(np.sqrt(np.mean(offsets**2))),
        }
        beams.append(Beam(b.id, b.point_mm, b.direction, {"fit": fit, "covariance": cov.tolist()}))
    return rig.with_beams(beams)


def fitted(rig: Rig, rng: np.random.Generator, n_spots: int = 3, sigma_mm: float = 0.12) -> Rig:
    """A "calibrated" rig: each line fitted to ``n_spots`` noisy spots at depths 1250-1750 mm."""
    beams = []
    for b in rig.beams:
        z = np.linspace(1250.0, 1750.0, n_spots) + rng.uniform(-40.0, 40.0, n_spots)
        pts = np.array([b.point_at_z(zz) for zz in z]) + rng.normal(0.0, sigma_mm, (n_spots, 3))
        f = fit_line_tls(pts)
        fit = {"z_range_mm": f.z_range_mm.tolist(), "points_used": f.n_used, "rms_mm": f.rms_mm}
        extra = {"fit": fit, "covariance": f.covariance.tolist()}
        beams.append(Beam(b.id, f.point_mm, f.direction, extra))
    return rig.with_beams(beams)


def perturbed(truth: Rig, calibrated: Rig, rng: np.random.Generator) -> Rig:
    """The true lines moved by a draw from the calibrated lines' stored covariance (which they
    then carry, with the calibrated fit statistics)."""
    beams = []
    for t, c in zip(truth.beams, calibrated.beams, strict=True):
        C = np.asarray(c.extra["covariance"])
        w, V = np.linalg.eigh(C)
        x = V @ (np.sqrt(np.clip(w, 0.0, None)) * rng.normal(size=6))
        point, direction = t.point_at_z(0.0) + x[:3], t.direction + x[3:]
        beams.append(Beam(t.id, point, direction, dict(c.extra)).canonical())
    return truth.with_beams(beams)


def groups(meetings: Sequence[object]) -> list[tuple[int, ...]]:
    return [m.beam_ids for m in meetings]  # type: ignore[attr-defined]


def crossing_design() -> Rig:
    """Three scanners, three target points, every point hit by two beams of two scanners."""
    targets = np.array([[60.0, 40.0, 1500.0], [-70.0, 30.0, 1500.0], [10.0, -80.0, 1500.0]])
    pairs = [(0, 0), (0, 1), (1, 1), (1, 2), (2, 2), (2, 0)]  # (scanner, target)
    src = np.array([SCANNERS[s] for s, _ in pairs])
    return lines_to(src, np.array([targets[t] for _, t in pairs]))


def one_target_point(rng: np.random.Generator, n: int = 6) -> tuple[Rig, np.ndarray]:
    """``n`` beams from separate places near z = 0, all through one target point."""
    point = np.array([20.0, -30.0, 1500.0])
    sources = np.column_stack([rng.uniform(-700.0, 700.0, (n, 2)), rng.uniform(-50, 50, n)])
    return lines_to(sources, np.tile(point, (n, 1))), point


# ---- the acceptance limit ---------------------------------------------------------------------


@pytest.mark.parametrize("dof", [1, 2, 3, 5, 9])
@pytest.mark.parametrize("scale_dof", [2.0, 4.0, 12.0, 72.0, math.inf])
def test_meeting_limit_is_the_f_and_chi2_quantile(dof: int, scale_dof: float) -> None:
    from scipy.special import chdtri, fdtrc

    alpha = math.erfc(3.0 / math.sqrt(2.0))
    expected = chdtri(dof, alpha) / dof if math.isinf(scale_dof) else None
    limit = meeting_limit(dof, scale_dof)
    if expected is not None:
        assert limit == pytest.approx(expected, rel=1e-9)
    else:
        assert fdtrc(dof, scale_dof, limit) == pytest.approx(alpha, rel=1e-8)
        assert ratio_survival(2.3, dof, scale_dof) == pytest.approx(fdtrc(dof, scale_dof, 2.3))
    assert meeting_limit(1, math.inf) == pytest.approx(9.0)


# ---- exact rigs -------------------------------------------------------------------------------


def test_paper_rig_three_viewpoints_and_its_target_crossings() -> None:
    rep = analyse_rig(load_rig(example_rig_path()))
    assert groups(rep.viewpoints) == [(1, 2), (3, 4), (5, 6)]
    assert all(v.side == "rig" and v.point_mm[2] <= 1.0 for v in rep.viewpoints)
    # beams 2-3 and 4-5 pass within 0.7 mm of each other on the target: crossings
    assert groups(rep.crossings) == [(2, 3), (4, 5)]
    assert all(c.side == "target" and 1400 < c.point_mm[2] < 1600 for c in rep.crossings)
    assert rep.fewest_points == 3 and rep.ambiguous == () and rep.notes == ()
    assert rep.can_sense_6dof and rep.failed_conditions() == []


def test_crossing_design_exact() -> None:
    rig = crossing_design()
    rep = analyse_rig(rig)
    assert groups(rep.viewpoints) == [(1, 2), (3, 4), (5, 6)]
    np.testing.assert_allclose([v.point_mm for v in rep.viewpoints], SCANNERS, atol=1e-6)
    assert groups(rep.crossings) == [(1, 6), (2, 3), (4, 5)]
    assert all(abs(c.point_mm[2] - 1500.0) < 1e-6 for c in rep.crossings)
    assert rep.rank == 6 and rep.fewest_points == 3 and rep.failed_conditions() == []


@pytest.mark.parametrize("n", [6, 8])
def test_beams_through_one_target_point_exact(n: int) -> None:
    rig, point = one_target_point(np.random.default_rng(n), n)
    rep = analyse_rig(rig)
    assert rep.rank == 3 and not rep.can_sense_6dof
    # the shared point is named: with nothing known of the target it is one viewpoint
    assert groups(rep.viewpoints) == [tuple(range(1, n + 1))]
    np.testing.assert_allclose(rep.viewpoints[0].point_mm, point, atol=1e-6)
    assert rep.fewest_points == 1
    assert set(rep.failed_conditions()) == {"three_viewpoints", "non_collinear"}


def test_beams_through_one_target_point_calibrated() -> None:
    rig, point = one_target_point(np.random.default_rng(2))
    rep = analyse_rig(with_covariance(rig))
    assert rep.rank == 3
    # the spots say where the target is: the point is a crossing, and still counts
    assert groups(rep.crossings) == [(1, 2, 3, 4, 5, 6)]
    np.testing.assert_allclose(rep.crossings[0].point_mm, point, atol=1e-6)
    assert len(rep.viewpoints) == 6 and rep.fewest_points == 1
    assert set(rep.failed_conditions()) == {"three_viewpoints", "non_collinear"}
    assert any("only 1 common point (" in n for n in rep.notes)


def test_one_target_point_calibrated_from_noisy_spots() -> None:
    """Noisy lines through one target point have rank 6 numerically; the conditions still fail,
    so inspect warns that the rank is 6 only through small deviations."""
    rig, point = one_target_point(np.random.default_rng(3))
    rep = analyse_rig(fitted(rig, np.random.default_rng(4), n_spots=5))
    assert groups(rep.crossings) == [(1, 2, 3, 4, 5, 6)]
    np.testing.assert_allclose(rep.crossings[0].point_mm, point, atol=1.0)
    assert not rep.three_viewpoints and rep.condition_number > 1e4


def test_ambiguous_beam_is_named_not_guessed() -> None:
    # beam 2 runs along z through two scanners, 500 mm apart; beams 1 and 3 leave one each
    v1, v2 = np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, -500.0])
    src = np.array([v1, v2, v2, [650, 0, 0], [650, 0, 0], [0, 650, 0], [0, 650, 0.0]])
    spots = np.column_stack(
        [[90, 0, -80, 50, -40, 70, -60], [40, 0, 60, -60, -90, -20, 10], np.full(7, 1500.0)]
    )
    rig = lines_to(src, spots)
    for r in (rig, with_covariance(rig)):
        rep = analyse_rig(r)
        assert rep.ambiguous == (2,)
        assert len(rep.notes) == 1 and "beam 2" in rep.notes[0] and "ambiguous" in rep.notes[0]
        home = rep.viewpoints[rep.viewpoint_of(2)]
        assert home.beam_ids in ((1, 2), (2, 3))
        assert rep.crossings == ()


def test_bad_covariance_entries_fall_back_to_the_fixed_tolerance() -> None:
    rig = load_rig(example_rig_path())
    for bad in ([[1.0, 2.0]], "x", [[math.nan] * 6] * 6, (-np.eye(6)).tolist()):
        beams = [Beam(b.id, b.point_mm, b.direction, {"covariance": bad}) for b in rig.beams]
        m = meet(rig.with_beams(beams))
        assert not m.statistical
        assert groups(m.viewpoints) == [(1, 2), (3, 4), (5, 6)]


# ---- calibrated rigs --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def example_calibration() -> Rig:
    """The bundled example dataset, calibrated as the README does (the one real calibration of
    this file: about 10 s)."""
    from ldvtool.calibration.board import parse_board
    from ldvtool.calibration.pipeline import calibrate_dataset

    run = calibrate_dataset(EXAMPLE, parse_board("9x6", 30.0), workers=1)
    run.raise_for_errors()
    return run.rig()


def test_example_calibration_shows_the_three_scanners(example_calibration: Rig) -> None:
    rep = analyse_rig(example_calibration)
    assert groups(rep.viewpoints) == [(1, 2), (3, 4), (5, 6)]
    assert groups(rep.crossings) == [(4, 5)]
    assert rep.crossings[0].point_mm[2] == pytest.approx(1503.0, abs=5.0)
    truth = analyse_rig(load_rig(EXAMPLE / "truth" / "rig.yaml"))
    for vp, true_vp in zip(rep.viewpoints, truth.viewpoints, strict=True):
        # 1.5 m behind the spots: lines 4 deg apart, each known to ~0.7 mm there, meet within
        # about 0.7 / sin(4 deg) = 10 mm of the true scanner along them
        assert np.linalg.norm(vp.point_mm - true_vp.point_mm) < 20.0
    assert rep.ambiguous == () and rep.failed_conditions() == [] and rep.fewest_points == 3
    # the same lines without their covariance, within the fixed 2 mm: beams 4 and 5 meet
    # closer (0.03 mm) than 3 and 4 (0.15 mm), but beyond the first meeting of each; so do 2, 3
    bare = analyse_rig(
        example_calibration.with_beams(
            [Beam(b.id, b.point_mm, b.direction) for b in example_calibration.beams]
        )
    )
    assert groups(bare.viewpoints) == [(1, 2), (3, 4), (5, 6)]
    assert groups(bare.crossings) == [(2, 3), (4, 5)]


def test_example_rig_perturbed_by_its_covariance(example_calibration: Rig) -> None:
    """Many "calibrations" of the true rig: its lines moved by draws from the stored
    covariance. The 3-sigma rule rejects a true meeting 0.27 % of the time: with three
    scanners, about 1 rig in 120 splits one; none may join two scanners."""
    truth = load_rig(EXAMPLE / "truth" / "rig.yaml")
    rng = np.random.default_rng(2017)
    n, right = 150, 0
    for _ in range(n):
        rep = analyse_rig(perturbed(truth, example_calibration, rng))
        right += groups(rep.viewpoints) == [(1, 2), (3, 4), (5, 6)]
        for vp in rep.viewpoints:
            assert {(b + 1) // 2 for b in vp.beam_ids} == {(vp.beam_ids[0] + 1) // 2}
        assert set(groups(rep.crossings)) <= {(4, 5), (2, 3)}
    print(f"{right} of {n} rigs with the three scanners")
    assert right >= 0.97 * n


@pytest.mark.parametrize("n_spots", [3, 8])
def test_crossing_design_fitted_from_noisy_spots(n_spots: int) -> None:
    rig = crossing_design()
    rng = np.random.default_rng(100 + n_spots)
    n, right, crossings = 60, 0, 0
    for _ in range(n):
        rep = analyse_rig(fitted(rig, rng, n_spots))
        right += groups(rep.viewpoints) == [(1, 2), (3, 4), (5, 6)]
        crossings += len(rep.crossings)
        for vp in rep.viewpoints:
            assert {(b + 1) // 2 for b in vp.beam_ids} == {(vp.beam_ids[0] + 1) // 2}
        assert set(groups(rep.crossings)) <= {(1, 6), (2, 3), (4, 5)}
        assert all(c.side == "target" for c in rep.crossings)
    print(f"{right} of {n} rigs with the three scanners, {crossings} of {3 * n} crossings")
    assert right >= 0.95 * n
    assert crossings >= 0.9 * 3 * n  # the crossings are exact: found as often as viewpoints


def test_extrapolated_uncertainty_matches_monte_carlo(example_calibration: Rig) -> None:
    """Beams 3 and 4 meet 1.7 m behind their spots. Drawn from their stored covariance (taken
    as exact: no fit statistics), the pair must be rejected as often as a normal deviate
    exceeds 3 sigma, 0.27 % of the time (5.4 of 2000); a covariance extrapolated 1.5 times too
    wide or too narrow would give none or about 90."""
    truth = load_rig(EXAMPLE / "truth" / "rig.yaml")
    pair = truth.with_beams([truth.beams[2], truth.beams[3]])
    cal = example_calibration.with_beams(
        [
            Beam(b.id, b.point_mm, b.direction, {"covariance": b.extra["covariance"]})
            for b in example_calibration.beams[2:4]
        ]
    )
    rng = np.random.default_rng(7)
    rejected = 0
    for _ in range(2000):
        m = meet(perturbed(pair, cal, rng))
        assert m.statistical
        rejected += len(m.viewpoints) != 1
    print(f"{rejected} of 2000 draws rejected")
    assert 1 <= rejected <= 14


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_vp=st.integers(3, 5), per_vp=st.integers(2, 4))
def test_calibrated_scanners_are_found(seed: int, n_vp: int, per_vp: int) -> None:
    """Random rigs of n_vp scanners, their exact lines carrying a calibration's covariance and
    spots: the viewpoints are the scanners, and no beam is ambiguous."""
    rng = np.random.default_rng(seed)
    vps = np.column_stack([rng.uniform(-700, 700, (n_vp, 2)), rng.uniform(-200, 200, n_vp)])
    assume(not points_collinear(vps, 50.0))
    rig = rig_from_viewpoints(rng, vps, per_vp)
    rep = analyse_rig(with_covariance(rig.with_beams([b.canonical() for b in rig.beams])))
    scanners = [tuple(range(k * per_vp + 1, (k + 1) * per_vp + 1)) for k in range(n_vp)]
    assert groups(rep.viewpoints) == scanners
    np.testing.assert_allclose([v.point_mm for v in rep.viewpoints], vps, atol=1e-6)
    assert rep.ambiguous == () and rep.can_sense_6dof


# ---- inspect ----------------------------------------------------------------------------------


def _inspect(path: Path) -> tuple[dict[str, Any], str, str]:
    from typer.testing import CliRunner

    from ldvtool.cli.main import app

    res = CliRunner().invoke(app, ["inspect", "-c", str(path), "--json"])
    assert res.exit_code in (0, 1), res.output
    return json.loads(res.stdout), res.stderr, res.stdout


def test_inspect_lists_crossings_apart(example_calibration: Rig, tmp_path: Path) -> None:
    from ldvtool.io.calibration import save_calibration

    path = tmp_path / "rig.yaml"
    save_calibration(path, example_calibration)
    data, err, _ = _inspect(path)
    assert data["viewpoints"] == 3
    assert [v["beam_ids"] for v in data["viewpoint_list"]] == [[1, 2], [3, 4], [5, 6]]
    assert [c["beam_ids"] for c in data["crossing_list"]] == [[4, 5]]
    assert all(v["sigma_mm"] > 0 for v in data["viewpoint_list"])
    assert data["ambiguous_beams"] == [] and "warning" not in err
    data, _, _ = _inspect(example_rig_path())
    assert [c["beam_ids"] for c in data["crossing_list"]] == [[2, 3], [4, 5]]


def test_inspect_warns_of_ambiguous_beams_and_shared_points(tmp_path: Path) -> None:
    from ldvtool.io.calibration import save_calibration

    v1, v2 = np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, -500.0])
    src = np.array([v1, v2, v2, [650, 0, 0], [650, 0, 0], [0, 650, 0], [0, 650, 0.0]])
    spots = np.column_stack(
        [[90, 0, -80, 50, -40, 70, -60], [40, 0, 60, -60, -90, -20, 10], np.full(7, 1500.0)]
    )
    save_calibration(tmp_path / "amb.yaml", with_covariance(lines_to(src, spots)))
    data, err, _ = _inspect(tmp_path / "amb.yaml")
    assert data["ambiguous_beams"] == [2]
    assert any(ln.startswith("warning:") and "beam 2" in ln for ln in err.splitlines())
    rig, _ = one_target_point(np.random.default_rng(2))
    save_calibration(tmp_path / "one.yaml", with_covariance(rig))
    data, err, _ = _inspect(tmp_path / "one.yaml")
    assert data["rank"] == 3 and data["conditions"]["three_viewpoints"] is False
    assert [c["beam_ids"] for c in data["crossing_list"]] == [[1, 2, 3, 4, 5, 6]]
    assert "common point" in err
