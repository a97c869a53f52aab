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
        (
            b"image_size: [640, 480]\nmatrx: [[500, 0, 320], [0, 500, 240], [0, 0, 1]]\n",
            r": matrx: unknown key \(did you mean `matrix`\?\)$",
        ),
        (
            b"camra:\n  image_size: [640, 480]\n",
            r": camra: unknown key \(did you mean `camera`\?\)$",
        ),
        (
            b"image_width: 640\nimage_height: 480\ncamera_matrx: {rows: 3}\n",
            r": camera_matrx: unknown key \(did you mean `camera_matrix`\?\)$",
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


# -- OpenCV FileStorage, read without cv2.FileStorage -----------------------------------------
def _filestorage(path: Path, entries: dict[str, object]) -> None:
    """Write ``entries`` with OpenCV's own writer (YAML, or XML for a .xml name)."""
    import cv2

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    try:
        for key, value in entries.items():
            fs.write(key, value)
    finally:
        fs.release()


@pytest.mark.parametrize("ext", [".yaml", ".yml", ".xml"])
def test_filestorage_files_read_as_opencv_reads_them(tmp_path: Path, ext: str) -> None:
    import cv2

    cam = _cam()
    variants = {
        "column": {"distortion_coefficients": cam.distortion.reshape(-1, 1)},
        "row": {"distortion_coefficients": cam.distortion.reshape(1, -1)},
        "float32": {
            "camera_matrix": cam.matrix.astype(np.float32),
            "distortion_coefficients": cam.distortion.astype(np.float32),
        },
        "eight": {"distortion_coefficients": np.arange(8, dtype=float) / 100},
        "none": {},
        "extras": {
            "calibration_time": "Thu Dec 17 2026",
            "nr_of_frames": 13,
            "avg_reprojection_error": 0.25,
            "per_view_reprojection_errors": np.full((13, 1), 0.2, np.float32),
            "image_points": np.zeros((2, 54), np.float32).reshape(2, 27, 2),
        },
    }
    for name, extra in variants.items():
        entries: dict[str, object] = {
            "image_width": 640,
            "image_height": 480,
            "camera_matrix": cam.matrix,
            "distortion_coefficients": cam.distortion,
        }
        entries.update(extra)
        if name == "none":
            del entries["distortion_coefficients"]
        path = tmp_path / f"{name}{ext}"
        _filestorage(path, entries)
        got = load_intrinsics(path)
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)  # a file OpenCV wrote: safe
        K, D = fs.getNode("camera_matrix").mat(), fs.getNode("distortion_coefficients").mat()
        fs.release()
        np.testing.assert_array_equal(got.matrix, K)
        np.testing.assert_array_equal(got.distortion, np.zeros(5) if D is None else D.ravel())
        assert got.image_size == (640, 480), name
        assert got.rms_px == 0.25 if name == "extras" else np.isnan(got.rms_px)
    # what ldvtool writes reads back exactly
    path = tmp_path / f"ours{ext}"
    write_opencv_intrinsics(path, cam)
    got = load_intrinsics(path)
    np.testing.assert_array_equal(got.matrix, cam.matrix)
    np.testing.assert_array_equal(got.distortion, cam.distortion)


def test_opencvs_own_sample_files_are_read() -> None:
    import cv2

    path = OPENCV_SAMPLES / "left_intrinsics.yml"
    if not path.is_file():
        pytest.skip(f"{path} is absent (apt-get install opencv-doc)")
    got = load_intrinsics(path)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    np.testing.assert_array_equal(got.matrix, fs.getNode("camera_matrix").mat())
    np.testing.assert_array_equal(
        got.distortion, fs.getNode("distortion_coefficients").mat().ravel()
    )
    assert (
        got.image_size == (640, 480) and got.rms_px == fs.getNode("avg_reprojection_error").real()
    )
    fs.release()


GOOD_FS = (
    "%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n"
    "camera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n"
    "   data: [ 800., 0., 320., 0., 801., 240., 0., 0., 1. ]\n"
    "distortion_coefficients: !!opencv-matrix\n   rows: 5\n   cols: 1\n   dt: d\n"
    "   data: [ -0.1, 0.02, 0.001, -0.001, 0. ]\n"
)
GOOD_XML = (
    '<?xml version="1.0"?>\n<opencv_storage>\n<image_width>640</image_width>\n'
    "<image_height>480</image_height>\n"
    '<camera_matrix type_id="opencv-matrix">\n  <rows>3</rows>\n  <cols>3</cols>\n'
    "  <dt>d</dt>\n  <data>\n    800. 0. 320. 0. 801. 240. 0. 0. 1.</data></camera_matrix>\n"
    "</opencv_storage>\n"
)


@pytest.mark.parametrize(
    ("form", "old", "new", "message"),
    [
        # OpenCV 5.1's parser aborts the process (malloc(): invalid size) on these two
        (
            "yaml",
            "   cols: 3\n   dt: d\n   data: [ 800.",
            "   cls: 3\n   dt: d\n   data: [ 800.",
            r"camera_matrix\.cols: missing$",
        ),
        (
            "yaml",
            "   cols: 3\n   dt: d\n   data: [ 800.",
            "   dt: d\n   cols: 3\n   daa: [ 800.",
            r"camera_matrix\.data: missing$",
        ),
        (
            "yaml",
            "rows: 3",
            "rows: three",
            r"camera_matrix\.rows: expected a positive whole number, got 'three'$",
        ),
        (
            "yaml",
            "dt: d\n   data: [ 800.",
            "dt: [d]\n   data: [ 800.",
            r"camera_matrix\.dt: expected an OpenCV element type",
        ),
        ("yaml", "801.", "x801", r"camera_matrix\.data\[4\]: expected a number, got 'x801'$"),
        (
            "yaml",
            "0., 1. ]",
            "1. ]",
            r"camera_matrix\.data: 8 numbers, but the matrix is 3 x 3 \(9\)$",
        ),
        (
            "yaml",
            "rows: 5",
            "rows: 4",
            r"distortion_coefficients\.data: 5 numbers, but the matrix is 4 x 1",
        ),
        (
            "yaml",
            "camera_matrix: !!opencv-matrix\n",
            "camera_matrix: 5\nx: !!opencv-matrix\n",
            r"camera_matrix: expected an OpenCV matrix",
        ),
        ("yaml", "image_height: 480\n", "", r"image_width, image_height: missing$"),
        (
            "yaml",
            "image_width: 640",
            "image_width: 1e999",
            r"image_width/image_height: expected the image",
        ),
        (
            "yaml",
            "image_width: 640",
            "image_width: [640",
            r"line 4, column 13: not valid YAML: expected ',' or ']'",
        ),
        (
            "yaml",
            "image_width: 640",
            "image_width: 6\x0140",
            r"line 3, column 15: not valid YAML: control character #x0001",
        ),
        (
            "yaml",
            "image_width: 640",
            "image_width: 6\udcff40",
            r"line 3: not UTF-8 text \(byte 0xff at column 15\)$",
        ),
        ("xml", "<cols>3</cols>\n", "", r"camera_matrix\.cols: missing$"),
        ("xml", "0. 0. 1.</data>", "0. 1.</data>", r"camera_matrix\.data: 8 numbers"),
        (
            "xml",
            "</camera_matrix>",
            "</camera_matrx>",
            r"line 10, column 48: not valid XML: mismatched tag$",
        ),
        (
            "xml",
            "opencv_storage>\n<image_width>",
            "storage>\n<image_width>",
            r"the root is <storage>, not",
        ),
        (
            "xml",
            '<?xml version="1.0"?>\n',
            '<?xml version="1.0"?>\n<!DOCTYPE x [<!ENTITY a "aaaa">]>\n',
            "DOCTYPE",
        ),
        (
            "xml",
            "<image_width>640</image_width>",
            "<image_width>640</image_width><image_width>1</image_width>",
            r"image_width: given twice$",
        ),
        (
            "xml",
            "<image_width>640",
            "<image_width>wide",
            r"image_width/image_height: expected the image width",
        ),
    ],
)
def test_damaged_filestorage_gives_one_line_naming_the_key(
    tmp_path: Path, form: str, old: str, new: str, message: str
) -> None:
    good = GOOD_FS if form == "yaml" else GOOD_XML
    assert old in good
    text = good.replace(old, new, 1)
    if "<storage>" in text:
        text = text.replace("</opencv_storage>", "</storage>")
    p = tmp_path / f"camera.{form}"
    p.write_bytes(text.encode("utf-8", "surrogateescape"))
    with pytest.raises(InputFileError, match=message) as info:
        load_intrinsics(p)
    assert str(info.value).startswith(f"{p}: ") and "\n" not in str(info.value)


def test_camera_yaml_with_a_byte_order_mark_and_bad_rms_field(tmp_path: Path) -> None:
    import yaml

    cam = _cam()
    p = tmp_path / "camera.yaml"
    p.write_bytes(b"\xef\xbb\xbf" + yaml.safe_dump(cam.section()).encode())
    np.testing.assert_array_equal(load_intrinsics(p).matrix, cam.matrix)
    p.write_bytes(b"\xef\xbb\xbf" + GOOD_FS.encode())
    assert load_intrinsics(p).image_size == (640, 480)
    p.write_text(yaml.safe_dump({**cam.section(), "rms_reprojection_px": "low"}))
    with pytest.raises(InputFileError, match=r"rms_reprojection_px: expected a number of pixels"):
        load_intrinsics(p)


@pytest.mark.skipif(
    not (OPENCV_SAMPLES / "left01.jpg").is_file(), reason="OpenCV's sample images are absent"
)
def test_the_docs_print_what_the_command_prints_on_opencvs_samples(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """docs/calibrate.md shows ``calibrate left --camera-only`` on OpenCV's 13 sample views."""
    import re
    import shutil

    from typer.testing import CliRunner

    from ldvtool.cli.main import app

    page = (Path(__file__).parents[1] / "docs" / "calibrate.md").read_text(encoding="utf-8")
    block = page.split("## OpenCV's sample images", 1)[1].split("```console\n", 1)[1]
    block = block.split("```", 1)[0]
    lines = block.splitlines()
    command = next(ln for ln in lines if ln.startswith("$ ldvtool"))
    shown = [ln for ln in lines if not ln.startswith("$ ")]
    files = sorted(OPENCV_SAMPLES.glob("left[0-9][0-9].jpg"))
    assert len(files) == 13 and not (OPENCV_SAMPLES / "left10.jpg").exists()
    (tmp_path / "left").mkdir()
    for f in files:
        shutil.copy(f, tmp_path / "left" / f.name)
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(app, command.split()[2:])
    assert res.exit_code == 0, res.output
    printed = [
        ln
        for ln in res.output.splitlines()
        if re.match(r"(camera|intrinsics|warning): |wrote ", ln)
    ]
    assert printed == shown
    published = load_intrinsics(OPENCV_SAMPLES / "left_intrinsics.yml")
    assert f"fx {published.matrix[0, 0]:.1f}, cx {published.matrix[0, 2]:.1f}" in page


def test_filestorage_xml_is_written_for_a_command_line_with_options(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import sys

    cam = _cam()
    monkeypatch.setattr(sys, "argv", ["ldvtool", "calibrate", "data", "--camera-only"])
    write_opencv_intrinsics(tmp_path / "camera.xml", cam)
    got = load_intrinsics(tmp_path / "camera.xml")
    np.testing.assert_array_equal(got.matrix, cam.matrix)
    assert "- -camera-only" in (tmp_path / "camera.xml").read_text()
