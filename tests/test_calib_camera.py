"""Intrinsics: calibration from synthetic views, outlier views, file readers, OpenCV's samples."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from ldvtool.calibration.board import Board, board_pose
from ldvtool.calibration.camera import (
    CameraModel,
    calibrate_intrinsics,
    load_intrinsics,
    project_points,
    write_opencv_intrinsics,
)
from ldvtool.calibration.render import default_camera, intrinsic_poses
from ldvtool.errors import InputFileError

BOARD = Board(9, 6, 30.0)


def _views(rng, cam, n, noise_px):
    views = []
    for R, t in intrinsic_poses(cam, BOARD, n, rng):
        import cv2

        rvec, _ = cv2.Rodrigues(R)
        px = project_points(BOARD.object_points(), cam, rvec, t)
        views.append(px + rng.normal(0, noise_px, px.shape))
    return views


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_calibration_recovers_camera_and_rejects_a_bad_view(seed: int) -> None:
    rng = np.random.default_rng(seed)
    cam = default_camera((640, 512))
    views = _views(rng, cam, 12, 0.1)
    views[4] = views[4] + rng.normal(0, 3.0, views[4].shape)  # a view with bad corners
    res = calibrate_intrinsics(BOARD.object_points(), views, cam.image_size)
    assert "view 4" in res.rejected and "median" in res.rejected["view 4"]
    assert len(res.rejected) == 1 and res.used.sum() == 11
    K = res.camera.matrix
    # within 5 of the reported standard deviations (and those are small)
    for name, (i, j) in {"fx": (0, 0), "fy": (1, 1), "cx": (0, 2), "cy": (1, 2)}.items():
        assert abs(K[i, j] - cam.matrix[i, j]) < 5 * res.std_devs[name] + 1e-6, name
        assert res.std_devs[name] < 3.0
    # OpenCV's RMS is of the 2-D error: sqrt(2) x the per-axis noise
    assert res.camera.rms_px == pytest.approx(0.1 * np.sqrt(2), rel=0.15)
    assert abs(res.camera.distortion[0] - cam.distortion[0]) < 5 * res.std_devs["k1"]


def test_too_few_views_is_an_error() -> None:
    rng = np.random.default_rng(5)
    cam = default_camera((640, 512))
    with pytest.raises(ValueError, match="at least 3"):
        calibrate_intrinsics(BOARD.object_points(), _views(rng, cam, 2, 0.1), cam.image_size)


def test_board_pose_flags_the_two_fold_ambiguity() -> None:
    """A small, far, face-on board is ambiguous; a close, tilted one is not."""
    import cv2

    from ldvtool.calibration.board import AMBIGUITY_MARGIN_PX, AMBIGUITY_RATIO

    rng = np.random.default_rng(7)
    cam = default_camera((640, 512))
    centre = np.array([(BOARD.cols - 1) / 2, (BOARD.rows - 1) / 2, 0.0]) * BOARD.square_mm
    flags = {}
    for name, tilt, z in (("far", 0.0, 3000.0), ("near", 0.5, 700.0)):
        R, _ = cv2.Rodrigues(np.array([tilt, 0.3 * tilt, 0.0]))
        t = np.array([-120.0, -75.0, z])
        px = project_points(BOARD.object_points() @ R.T + t, cam)
        pose = board_pose(px + rng.normal(0, 0.1, px.shape), BOARD, cam)
        flags[name] = pose.ambiguous
        # either way the pose explains the corners to their noise, and places the board
        assert pose.rms_px < 0.2
        assert np.linalg.norm(pose.t_cam_board_mm - t) < 0.01 * z
        close_enough = max(AMBIGUITY_RATIO * pose.rms_px, pose.rms_px + AMBIGUITY_MARGIN_PX)
        n = pose.normal_cam
        if name == "far":
            # the other solution fits as well, and the true normal is one of the two: the one
            # found, or its mirror image about the line of sight to the board's centre
            assert pose.alternative_rms_px < close_enough
            sight = pose.R_cam_board @ centre + pose.t_cam_board_mm
            sight /= np.linalg.norm(sight)
            mirrored = 2.0 * (n @ sight) * sight - n
            assert max(n @ R[:, 2], mirrored @ R[:, 2]) == pytest.approx(1.0, abs=0.05)
        else:
            # the other solution fits clearly worse, and the normal found is the true one
            assert pose.alternative_rms_px >= close_enough
            assert np.allclose(n @ R[:, 2], 1.0, atol=0.05)
    assert flags == {"far": True, "near": False}


def _cam() -> CameraModel:
    K = np.array([[800.0, 0, 320], [0, 801.0, 240], [0, 0, 1]])
    return CameraModel(K, np.array([-0.1, 0.02, 0.001, -0.001, 0.0]), (640, 480))


def test_readers_agree(tmp_path: Path) -> None:
    cam = _cam()
    import yaml

    (tmp_path / "ldv.yaml").write_text(yaml.safe_dump(cam.section()))
    (tmp_path / "rig.yaml").write_text(yaml.safe_dump({"format": "x", "camera": cam.section()}))
    write_opencv_intrinsics(tmp_path / "ocv.yaml", cam)
    write_opencv_intrinsics(tmp_path / "ocv.xml", cam)
    ros = {
        "image_width": 640,
        "image_height": 480,
        "camera_name": "cam",
        "camera_matrix": {"rows": 3, "cols": 3, "data": cam.matrix.ravel().tolist()},
        "distortion_model": "plumb_bob",
        "distortion_coefficients": {"rows": 1, "cols": 5, "data": cam.distortion.tolist()},
    }
    (tmp_path / "ros.yaml").write_text(yaml.safe_dump(ros))
    for name in ("ldv.yaml", "rig.yaml", "ocv.yaml", "ocv.xml", "ros.yaml"):
        got = load_intrinsics(tmp_path / name)
        np.testing.assert_allclose(got.matrix, cam.matrix)
        np.testing.assert_allclose(got.distortion, cam.distortion)
        assert got.image_size == (640, 480), name
    ros["distortion_model"] = "equidistant"
    (tmp_path / "fish.yaml").write_text(yaml.safe_dump(ros))
    with pytest.raises(InputFileError, match="equidistant"):
        load_intrinsics(tmp_path / "fish.yaml")


@pytest.mark.parametrize(
    ("content", "match"),
    [
        (b"just: some\nyaml: file\n", "unknown intrinsics file"),
        (b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe", "not a text file"),
        (b"matrix: [[1, 2], [3, 4]]\nimage_size: [640, 480]\n", "3 x 3"),
        (b"%YAML:1.0\nfoo: 1\n", "camera_matrix: missing"),
        (b"- a list\n", "unknown intrinsics file"),
        (
            b"image_size: [640, 480]\nmatrix: [[500, 0, 320], [0, 500, 240], [0, 0, 1]]\n"
            b"distortion: [0, .nan, 0, 0, 0]\n",
            r": distortion\[1\]: expected a finite number, got nan \(NaN or infinite\)$",
        ),
        (
            b"image_size: [640, 480]\nmatrix: [[.inf, 0, 320], [0, 500, 240], [0, 0, 1]]\n",
            r": matrix: contains NaN or infinite numbers$",
        ),
        (
            b"image_size: [640, 480]\nmatrix: [[500, 0, 320], [0, 500, 240], [0, 0, 1]\n"
            b"distortion: [0, 0, 0, 0, 0]\n",
            r": line 3, column 1: not valid YAML: ",
        ),
        (
            b"image_size: [640, 480]\nmatrix: [[500, 0, 320], [0, 500, 240], [0, 0, 1]]\n"
            b"image_size: [320, 240]\n",
            r": line 3, column 1: duplicate key 'image_size' \(first at line 1\)$",
        ),
    ],
)
def test_bad_intrinsics_files(tmp_path: Path, content: bytes, match: str) -> None:
    p = tmp_path / "camera.yaml"
    p.write_bytes(content)
    with pytest.raises(InputFileError, match=match) as info:
        load_intrinsics(p)
    assert str(p) in str(info.value)


OPENCV_SAMPLES = Path(
    os.environ.get("LDVTOOL_OPENCV_SAMPLES", "/usr/share/doc/opencv-doc/examples/data")
)


@pytest.mark.skipif(
    not (OPENCV_SAMPLES / "left01.jpg").is_file(),
    reason="OpenCV's sample images are absent (apt-get install opencv-doc, or set "
    "LDVTOOL_OPENCV_SAMPLES to a folder with left01.jpg ... left14.jpg and left_intrinsics.yml)",
)
def test_opencv_sample_images_agree_with_opencvs_calibration() -> None:
    from ldvtool.calibration.dataset import analyse_intrinsics_image

    board = Board(9, 6, 25.0)
    files = sorted(OPENCV_SAMPLES.glob("left[0-9][0-9].jpg"))
    results = [analyse_intrinsics_image(str(f), board) for f in files]
    views = [r.corners_px for r in results if r.ok]
    assert len(views) == len(files) == 13
    res = calibrate_intrinsics(board.object_points(), views, (640, 480))
    published = load_intrinsics(OPENCV_SAMPLES / "left_intrinsics.yml")
    K, P = res.camera.matrix, published.matrix
    assert abs(K[0, 0] / P[0, 0] - 1) < 0.015 and abs(K[1, 1] / P[1, 1] - 1) < 0.015
    assert abs(K[0, 2] - P[0, 2]) < 4 and abs(K[1, 2] - P[1, 2]) < 4
    assert res.camera.rms_px < published.rms_px


def test_frame_rotation_sigma_from_the_principal_point() -> None:
    import math

    from ldvtool.calibration.camera import frame_rotation_sigma_deg

    K = np.array([[1000.0, 0, 640], [0, 1000.0, 512], [0, 0, 1]])
    # 1 px at f = 1000 px is 1 mrad
    assert frame_rotation_sigma_deg({"cx": 1.0, "cy": 0.0}, K) == pytest.approx(math.degrees(1e-3))
    both = frame_rotation_sigma_deg({"cx": 0.3, "cy": 0.4}, K)
    assert both == pytest.approx(math.degrees(5e-4))
    assert math.isnan(frame_rotation_sigma_deg({}, K))


@pytest.mark.parametrize("seed", [1, 2])
def test_a_tilted_board_is_not_flagged_ambiguous(seed: int) -> None:
    """Rendered beam images (boards tilted up to 25 deg at 1.3-1.7 m). Refining both
    planar-PnP solutions often lands on the same pose twice, which is no alternative: the other
    solution is then sought from the mirrored normal; it fits far worse, so no warning."""
    from ldvtool.calibration.board import detect_corners
    from ldvtool.calibration.render import View, beam_poses, render_view
    from ldvtool.io.calibration import load_rig
    from ldvtool.io.examples import example_rig_path

    rng = np.random.default_rng(seed)
    cam = default_camera((1280, 1024))
    for beam in load_rig(example_rig_path()).beams[:3]:
        for k, (R, t) in enumerate(beam_poses(cam, BOARD, beam, [1300.0, 1700.0], rng)):
            img, _ = render_view(cam, BOARD, View(R, t, (), seed=k))
            det = detect_corners(img, BOARD)
            assert det is not None
            pose = board_pose(det.corners_px, BOARD, cam)
            assert np.degrees(np.arccos(pose.normal_cam @ R[:, 2])) < 0.5
            assert not pose.ambiguous, (pose.rms_px, pose.alternative_rms_px)
            assert pose.alternative_rms_px > 3 * pose.rms_px
