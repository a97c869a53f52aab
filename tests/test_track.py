"""``ldvtool simulate frames`` and ``ldvtool track``: reference twists from chessboard frames."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from ldvtool.calibration.render import default_camera
from ldvtool.cli.main import app
from ldvtool.io.calibration import load_calibration, save_calibration
from ldvtool.io.examples import example_rig_path
from ldvtool.io.results import read_twist_table

runner = CliRunner()


@pytest.fixture(scope="module")
def rig_with_camera(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("rig") / "rig.yaml"
    cal = load_calibration(example_rig_path())
    save_calibration(
        path, cal.rig, cal.document, replace={"camera": default_camera((640, 480)).section()}
    )
    return path


def test_track_recovers_a_rotation_about_the_optical_axis(
    tmp_path: Path, rig_with_camera: Path
) -> None:
    frames, truth = tmp_path / "frames", tmp_path / "truth.csv"
    res = runner.invoke(
        app,
        ["simulate", "frames", "-c", str(rig_with_camera), "-o", str(frames), "-p", "rotate-z",
         "--duration", "0.16", "--fps", "250", "--truth", str(truth)],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert len(list(frames.glob("*.png"))) == 40
    ref = tmp_path / "ref.csv"
    res = runner.invoke(
        app,
        ["track", str(frames), "-c", str(rig_with_camera), "--board", "9x6", "--square", "30",
         "--fps", "250", "--window", "0.04", "--polyorder", "2", "-o", str(ref), "--json",
         "--workers", "1"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["frames"] == 40 and out["frames_with_board"] == 40
    est, meta = read_twist_table(ref)
    assert meta["window_s"] == 0.04 and meta["polyorder"] == 2  # for refine to smooth alike
    tru, _ = read_twist_table(truth)
    ok = est.ok
    assert ok.sum() >= 30
    assert not ok[:3].any() and not ok[-3:].any()  # no one-sided fits at the ends
    err = est.twist[ok] - tru.twist[ok]
    rms = np.sqrt(np.mean(err**2, axis=0))
    assert np.degrees(rms[2]) < 0.6 and np.degrees(np.abs(err[:, 2])).max() < 2.0  # of 90 deg/s
    assert np.all(rms[3:5] < 1.5)  # vx, vy mm/s


def test_track_bad_inputs(tmp_path: Path, rig_with_camera: Path) -> None:
    ref = tmp_path / "ref.csv"
    res = runner.invoke(
        app, ["track", str(tmp_path / "nope"), "-c", str(rig_with_camera), "-o", str(ref)]
    )
    assert res.exit_code == 1 and "no such file or folder" in res.stderr
    empty = tmp_path / "empty"
    empty.mkdir()
    res = runner.invoke(app, ["track", str(empty), "-c", str(rig_with_camera), "-o", str(ref)])
    assert res.exit_code == 1 and "no image files" in res.stderr
    blank = tmp_path / "blank"
    blank.mkdir()
    import cv2

    for k in range(5):
        cv2.imwrite(str(blank / f"f{k}.png"), np.full((480, 640), 128, np.uint8))
    res = runner.invoke(
        app, ["track", str(blank), "-c", str(rig_with_camera), "-o", str(ref), "--workers", "1"]
    )
    assert res.exit_code == 1 and "found in none of the 5 frames" in res.stderr
    res = runner.invoke(app, ["track", str(blank), "-c", str(example_rig_path()), "-o", str(ref)])
    assert res.exit_code == 1 and "no camera section" in res.stderr
    video = tmp_path / "broken.mp4"
    video.write_bytes(b"not a video")
    res = runner.invoke(app, ["track", str(video), "-c", str(rig_with_camera), "-o", str(ref)])
    assert res.exit_code == 1 and "cannot open the video" in res.stderr
    assert not ref.exists()


def test_frames_come_with_their_camera_for_track(tmp_path: Path) -> None:
    """A calibration without a camera: simulate frames renders with a default camera of --size
    and writes it beside the frames, and track runs with it as --intrinsics."""
    frames = tmp_path / "frames"
    res = runner.invoke(
        app,
        ["simulate", "frames", "-c", str(example_rig_path()), "-o", str(frames), "-p", "wz",
         "--duration", "0.12", "--fps", "100", "--size", "640x480", "-q"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    from ldvtool.calibration.camera import load_intrinsics

    cam = load_intrinsics(frames / "camera.yaml")
    assert cam.image_size == (640, 480)
    assert np.allclose(cam.matrix, default_camera((640, 480)).matrix)
    ref = tmp_path / "ref.csv"
    res = runner.invoke(
        app,
        ["track", str(frames), "-c", str(example_rig_path()), "--intrinsics",
         str(frames / "camera.yaml"), "--fps", "100", "--window", "0.06", "--polyorder", "2",
         "-o", str(ref), "--workers", "1", "-q"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    est, _ = read_twist_table(ref)
    assert len(est.t_s) == 12 and est.ok.sum() >= 4
    # a second render into the same folder is refused, and the frames stay
    res = runner.invoke(
        app, ["simulate", "frames", "-c", str(example_rig_path()), "-o", str(frames), "-q"]
    )
    assert res.exit_code == 1 and "not an empty folder" in res.stderr
    assert len(list(frames.glob("*.png"))) == 12


def test_frames_are_searched_near_the_previous_corners(
    tmp_path: Path, rig_with_camera: Path
) -> None:
    """The corners found on a crop around the previous frame's are the whole-image ones, in the
    previous frame's order; one worker and two give the same poses (to cornerSubPix's
    tolerance)."""
    from ldvtool.calibration.board import (
        Board,
        detect_corners,
        detect_corners_near,
        in_order_of,
    )
    from ldvtool.calibration.camera import load_intrinsics
    from ldvtool.calibration.track import track_board

    frames = tmp_path / "frames"
    res = runner.invoke(
        app,
        ["simulate", "frames", "-c", str(rig_with_camera), "-o", str(frames), "-p", "random",
         "--duration", "0.2", "--fps", "100", "--seed", "2", "-q"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    import cv2

    board = Board(9, 6, 30.0)
    paths = sorted(frames.glob("*.png"))
    a = cv2.imread(str(paths[0]), cv2.IMREAD_GRAYSCALE)
    b = cv2.imread(str(paths[1]), cv2.IMREAD_GRAYSCALE)
    prev = detect_corners(a, board).corners_px  # type: ignore[union-attr]
    whole = detect_corners(b, board).corners_px  # type: ignore[union-attr]
    near = detect_corners_near(b, board, prev[::-1])  # a previous frame in the other order
    assert near is not None
    assert np.abs(near.corners_px - whole[::-1]).max() < 0.02
    assert np.array_equal(in_order_of(whole, prev[::-1], board), whole[::-1])
    assert in_order_of(whole + 500.0, prev, board) is None
    cam = load_intrinsics(rig_with_camera)
    one = track_board(frames, board, cam, workers=1)
    two = track_board(frames, board, cam, workers=2)
    assert not one.problems and not two.problems
    # runs of frames start afresh in each worker: the same corners to cornerSubPix's tolerance
    assert np.allclose(one.poses[:, :3, :3], two.poses[:, :3, :3], atol=1e-4)
    assert np.allclose(one.poses[:, :3, 3], two.poses[:, :3, 3], atol=0.05)  # mm
