"""calibrate's covariances against the spread of repeated fits: line, board pose, rendered runs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ldvtool.calibration.board import Board, board_pose
from ldvtool.calibration.camera import project_points
from ldvtool.calibration.geometry import fit_line_tls, line_covariance_propagated
from ldvtool.calibration.render import default_camera, random_orientation
from ldvtool.core.calibration_error import line_covariance_from_stored
from ldvtool.core.model import Beam
from ldvtool.core.se3 import perpendicular_basis


def _line_errors(point: np.ndarray, direction: np.ndarray, cov6: np.ndarray, truth: Beam):
    """(4,) errors over their 1-sigma in the four line parameters at the truth's point."""
    z = truth.point_mm[2]
    at = Beam(0, point + (z - point[2]) / direction[2] * direction, direction)
    C = line_covariance_from_stored(at, cov6)
    e1, e2 = perpendicular_basis(at.direction)
    dd = truth.direction - at.direction
    dp = truth.point_mm - at.point_mm
    return np.array([dd @ e1, dd @ e2, dp @ e1, dp @ e2]) / np.sqrt(np.diag(C))


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_propagated_line_covariance_matches_the_spread_of_fits(seed: int) -> None:
    rng = np.random.default_rng(seed)
    truth = Beam(
        1,
        np.array([rng.uniform(-200, 200), rng.uniform(-200, 200), 1500.0]),
        np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), 1.0]),
    )
    K = int(rng.integers(5, 10))
    depths = np.linspace(1250, 1750, K)
    P0 = np.array(
        [truth.point_mm + (z - 1500.0) / truth.direction[2] * truth.direction for z in depths]
    )
    # anisotropic, depth-dependent point errors (a spot's ray, a board's normal)
    covs = []
    for z in depths:
        A = rng.normal(0, 1, (3, 3)) * np.array([0.05, 0.1, 0.3]) * (z / 1500.0)
        covs.append(A @ A.T + 1e-4 * np.eye(3))
    covs = np.array(covs)
    L = np.linalg.cholesky(covs)
    z2, factors = [], []
    for _ in range(300):
        P = P0 + np.einsum("kij,kj->ki", L, rng.normal(0, 1, (K, 3)))
        fit = fit_line_tls(P)
        cov, factor = line_covariance_propagated(P, covs, fit.point_mm, fit.direction)
        factors.append(factor)
        if factor == 1.0:
            z2.append(_line_errors(fit.point_mm, fit.direction, cov, truth) ** 2)
    rms = np.sqrt(np.mean(z2, axis=0))
    assert np.all((rms > 0.85) & (rms < 1.15)), rms
    # the scatter is consistent with the covariances: inflated in about 5 % of fits only
    assert np.mean(np.array(factors) > 1.0) < 0.12


def test_scatter_beyond_the_points_covariances_inflates_the_line_covariance() -> None:
    rng = np.random.default_rng(4)
    K = 8
    P0 = np.column_stack([np.zeros(K), np.zeros(K), np.linspace(1250, 1750, K)])
    covs = np.repeat((0.05**2 * np.eye(3))[None], K, axis=0)
    inflated = []
    for _ in range(50):
        P = P0 + rng.normal(0, 0.2, (K, 3))  # four times the stated 0.05 mm
        fit = fit_line_tls(P)
        cov, factor = line_covariance_propagated(P, covs, fit.point_mm, fit.direction)
        # (stated tenfold, the scatter is within the covariances: nothing inflated)
        wide, one = line_covariance_propagated(P, 100 * covs, fit.point_mm, fit.direction)
        assert one == 1.0
        stated = wide / 100
        inflated.append(factor)
        # the direction's variance grows by the factor (about 16, the ratio of the variances)
        assert cov[3, 3] == pytest.approx(factor * stated[3, 3], rel=0.05)
    assert min(inflated) > 4.0


def test_board_pose_covariance_matches_the_spread_of_poses() -> None:
    board = Board(9, 6, 30.0)
    camera = default_camera((640, 512))
    rng = np.random.default_rng(5)
    R = random_orientation(rng, 25.0, 10.0)
    centre = np.array([4 * 30.0, 2.5 * 30.0, 0.0])
    t = np.array([30.0, -20.0, 1400.0]) - R @ centre
    obj = board.object_points()
    clean = project_points(obj @ R.T + t, camera)
    first = board_pose(clean + rng.normal(0, 0.08, clean.shape), board, camera)
    poses, covs = [], []
    for _ in range(300):
        pose = board_pose(clean + rng.normal(0, 0.08, clean.shape), board, camera)
        assert pose.covariance is not None
        poses.append(np.concatenate([pose.rvec - first.rvec, pose.t_cam_board_mm]))
        covs.append(pose.covariance)
    X = np.array(poses)
    spread = np.cov(X.T)
    stated = np.mean(covs, axis=0)
    ratio = np.diag(spread) / np.diag(stated)
    assert np.all((ratio > 0.75) & (ratio < 1.33)), ratio


@pytest.mark.slow
def test_rendered_calibrations_have_honest_covariances(tmp_path) -> None:
    """A cheap version of benchmarks/bench_calibration_covariance.py: two rendered datasets of
    three beams of the example rig, four poses per beam: the squared errors over the stored
    covariance average to about one."""
    from ldvtool.calibration.pipeline import calibrate_dataset
    from ldvtool.calibration.render import DatasetSpec, write_dataset
    from ldvtool.io.calibration import load_rig
    from ldvtool.io.examples import example_rig_path

    full = load_rig(example_rig_path())
    rig = full.with_beams(full.beams[:3])
    board = Board(9, 6, 30.0)
    camera = default_camera((640, 512))
    z2 = []
    for seed in (11, 12):
        folder = tmp_path / f"ds{seed}"
        spec = DatasetSpec(
            rig, camera, board, poses_per_beam=4, intrinsic_views=0, camera_file=True, seed=seed
        )
        write_dataset(folder, spec, workers=1)
        run = calibrate_dataset(folder, board, workers=1)
        run.raise_for_errors()
        for bid, bc in run.beams.items():
            b = rig.beams[rig.index_of(bid)]
            at = Beam(bid, b.point_at_z(1500.0), b.direction)
            z2.append(_line_errors(bc.fit.point_mm, bc.fit.direction, bc.fit.covariance, at) ** 2)
    mean = float(np.mean(z2))
    assert 0.4 < mean < 1.6, (mean, math.sqrt(mean))
