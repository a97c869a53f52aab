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


@pytest.fixture(scope="module")
def rotating(tmp_path_factory: pytest.TempPathFactory, rig_with_camera: Path) -> Path:
    """40 frames at 250 fps of the board turning about the optical axis, and the truth."""
    folder = tmp_path_factory.mktemp("rotating")
    res = runner.invoke(
        app,
        ["simulate", "frames", "-c", str(rig_with_camera), "-o", str(folder / "frames"), "-p",
         "rotate-z", "--duration", "0.16", "--fps", "250", "--truth", str(folder / "truth.csv"),
         "-q"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    return folder


def test_track_recovers_a_rotation_about_the_optical_axis(
    tmp_path: Path, rig_with_camera: Path, rotating: Path
) -> None:
    frames, truth = rotating / "frames", rotating / "truth.csv"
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
    assert out["pose_jumps"] == [] and "jumps" not in res.stderr  # one smooth motion


def test_missing_and_unreadable_frames_keep_the_others_in_time(
    tmp_path: Path, rig_with_camera: Path, rotating: Path
) -> None:
    """Frame numbers missing from the folder are frames lost, not a shift of the later ones;
    an unreadable file is reported as such; the TUM poses are continuous quaternions."""
    import shutil

    frames = tmp_path / "frames"
    shutil.copytree(rotating / "frames", frames)
    names = sorted(p.name for p in frames.glob("*.png"))
    for name in names[10:15]:
        (frames / name).unlink()
    (frames / names[25]).write_bytes(b"not a png")
    ref, pose = tmp_path / "ref.csv", tmp_path / "pose.tum"
    res = runner.invoke(
        app,
        ["track", str(frames), "-c", str(rig_with_camera), "--fps", "250", "--window", "0.04",
         "--polyorder", "2", "--max-gap-frames", "1", "-o", str(ref), "--pose-out", str(pose),
         "--json", "--workers", "1"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["frames"] == 40 and out["frames_with_board"] == 34
    assert out["frames_missing"] == [10, 11, 12, 13, 14] and out["frames_unreadable"] == [25]
    assert out["frames_without_board"] == []
    # named by file: the numbers no file has after the file before them
    assert (
        "5 frame(s) missing from the folder (no file with their number): 10-14 (after "
        "frame_09.png)" in res.stderr
    )
    assert "1 frame(s) that cannot be read: frame_25.png" in res.stderr
    est, _ = read_twist_table(ref)
    np.testing.assert_allclose(est.t_s, np.arange(40) / 250)
    assert not est.ok[10:15].any()  # five frames lost: more than --max-gap-frames
    assert est.ok[24:27].all()  # one lost frame is bridged, and gets a twist of its own
    tru, _ = read_twist_table(rotating / "truth.csv")
    err = np.degrees(est.twist[est.ok, 2] - tru.twist[est.ok, 2])
    assert np.sqrt(np.mean(err**2)) < 0.6  # the frames after the gap are at their own times
    text = pose.read_text()
    assert "metres" in text.splitlines()[0] and "mm" not in text
    tum = np.loadtxt(pose)
    assert len(tum) == 34
    q = tum[:, 4:]
    assert np.all(np.einsum("ij,ij->i", q[1:], q[:-1]) > 0)  # no sign flips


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
    # the decoder's own complaint is part of the one error line, not printed beside it
    import subprocess
    import sys

    run = subprocess.run(
        [sys.executable, "-m", "ldvtool", "track", str(video), "-c", str(rig_with_camera),
         "-o", str(ref)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert run.returncode == 1
    assert run.stderr.startswith(f"error: {video}: cannot open the video")
    assert run.stderr.count("\n") == 1, run.stderr
    for bad, message in (
        (["--t0", "nan"], "--t0 must be a finite number"),
        (["--workers", "0"], "--workers must be at least 1"),
        (["--pose-out", str(tmp_path / "nodir" / "p.tum")], "folder"),
        (["--pose-out", str(ref)], f"{ref}: is also --output"),
    ):
        res = runner.invoke(
            app, ["track", str(blank), "-c", str(rig_with_camera), "-o", str(ref), *bad]
        )
        assert res.exit_code == 1 and message in res.stderr, res.stderr
        assert res.stderr.count("error:") == 1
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
    # a --truth that cannot be written is refused before anything is rendered
    other = tmp_path / "other"
    res = runner.invoke(
        app,
        ["simulate", "frames", "-c", str(example_rig_path()), "-o", str(other), "--duration",
         "0.02", "--truth", str(tmp_path / "nodir" / "t.csv"), "-q"],
    )  # fmt: skip
    assert res.exit_code == 1 and "folder" in res.stderr and "does not exist" in res.stderr
    assert not other.exists()


def test_frames_size_other_than_the_rigs_camera_is_refused(
    tmp_path: Path, rig_with_camera: Path
) -> None:
    """A rig with a camera renders at the camera's size: an explicit --size that differs is one
    error line and nothing is written; the camera's own size is accepted."""
    frames = tmp_path / "frames"
    args = ["simulate", "frames", "-c", str(rig_with_camera), "-o", str(frames), "--duration",
            "0.02", "--fps", "100", "-q"]  # fmt: skip
    res = runner.invoke(app, [*args, "--size", "320x240"])
    assert res.exit_code == 1, res.output
    assert res.stderr.strip().splitlines() == [
        f"error: {rig_with_camera}: camera: is 640x480 px, not --size 320x240 (the frames are "
        "rendered with the calibration's camera; leave --size out)"
    ]
    assert not frames.exists()
    res = runner.invoke(app, [*args, "--size", "640x480"])
    assert res.exit_code == 0, res.output
    assert len(list(frames.glob("*.png"))) == 2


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


def test_wrong_board_size_and_wrong_intrinsics_stop_tracking(
    tmp_path: Path, rig_with_camera: Path, rotating: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from ldvtool.calibration import track as track_module

    monkeypatch.setattr(track_module, "GIVE_UP_FRAMES", 10)
    frames, ref = rotating / "frames", tmp_path / "ref.csv"
    base = ["track", str(frames), "-o", str(ref), "--fps", "250", "--workers", "1"]
    res = runner.invoke(app, [*base, "-c", str(rig_with_camera), "--board", "10x7"])
    assert res.exit_code == 1
    assert res.stderr.strip() == (
        f"error: {frames}: the 10x7 board was found in none of the first 10 frames; stopped "
        "there: check --board (it counts inner corners)"
    )
    other = tmp_path / "rig800.yaml"
    cal = load_calibration(example_rig_path())
    save_calibration(
        other, cal.rig, cal.document, replace={"camera": default_camera((800, 600)).section()}
    )
    res = runner.invoke(app, [*base, "-c", str(other)])
    assert res.exit_code == 1
    assert res.stderr.startswith(  # the frame named by its file
        f"error: {frames / 'frame_00.png'}: is 640x480 px, the intrinsics are for 800x600 px"
    )
    assert not ref.exists()
    res = runner.invoke(app, [*base, "-c", str(rig_with_camera), "--t0", "1e17"])
    assert res.exit_code == 1 and "--t0 1e+17 s is too large" in res.stderr


def test_a_video_with_fewer_frames_than_its_header_is_reported(
    tmp_path: Path, rig_with_camera: Path, rotating: Path
) -> None:
    import cv2

    video = tmp_path / "board.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 250, (640, 480))
    for name in sorted((rotating / "frames").glob("*.png")):
        writer.write(cv2.imread(str(name)))
    writer.release()
    data = video.read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[: len(data) * 2 // 3])  # the header still announces 40 frames
    ref = tmp_path / "ref.csv"
    res = runner.invoke(
        app,
        ["track", str(cut), "-c", str(rig_with_camera), "--fps", "250", "--window", "0.04",
         "--polyorder", "2", "-o", str(ref), "--workers", "1", "--json"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    n = json.loads(res.stdout)["frames"]
    assert 0 < n < 40
    assert f"the video's header announces 40 frames, {n} could be decoded" in res.stderr


def _unrelated_board_images(folder: Path, n: int, seed: int) -> None:
    """``n`` rendered views of the board at independent random poses (as a folder of
    unrelated calibration images would be), numbered like frames."""
    import cv2

    from ldvtool.calibration.board import Board
    from ldvtool.calibration.render import write_frames

    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    centre = np.array([4 * 30.0, 2.5 * 30.0, 0.0])
    for G in poses:
        G[:3, :3] = cv2.Rodrigues(rng.uniform(-0.35, 0.35, 3))[0]
        G[:3, 3] = rng.uniform([-120, -80, 900], [120, 80, 1300]) - G[:3, :3] @ centre
    write_frames(folder, default_camera((640, 480)), Board(9, 6, 30.0), poses, seed)


def test_unrelated_images_are_reported_as_pose_jumps(tmp_path: Path, rig_with_camera: Path) -> None:
    """A folder of unrelated board images is no motion: track warns, in one line naming the
    frames and the speed, that the pose jumps faster than a hand moves a board."""
    frames = tmp_path / "frames"
    _unrelated_board_images(frames, 16, seed=4)
    res = runner.invoke(
        app,
        ["track", str(frames), "-c", str(rig_with_camera), "--fps", "100", "--window", "0.1",
         "--polyorder", "2", "-o", str(tmp_path / "ref.csv"), "--workers", "1", "--json"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["frames_with_board"] == 16 and len(out["pose_jumps"]) >= 10
    (line,) = [ln for ln in res.stderr.splitlines() if "jumps" in ln]
    assert line.startswith("warning: the board's pose jumps between ")
    assert "faster than a hand moves a board (over 3000 mm/s or 20 rad/s)" in line
    assert "frame_00.png -> frame_01.png" in line and "mm/s and" in line


def test_pose_jumps_rule() -> None:
    """Speed of the board's centre and rotation rate between consecutive frames with a pose,
    against the bounds; frames without a pose are skipped over."""
    from ldvtool.calibration.track import pose_jumps

    t = np.arange(5) / 100.0
    G = np.tile(np.eye(4), (5, 1, 1))
    G[:, 0, 3] = [0.0, 10.0, 20.0, 80.0, 81.0]  # mm: 1000 mm/s, then 6000 mm/s
    G[2] = np.nan  # no pose: frames 1 and 3 are consecutive, 60 mm in 0.02 s
    jumps = pose_jumps(t, G, (0.0, 0.0, 0.0))
    assert [(j.before, j.after) for j in jumps] == [(1, 3)]
    assert jumps[0].speed_mm_s == pytest.approx(3500.0) and jumps[0].rate_rad_s == 0.0
    c, s_ = np.cos(0.3), np.sin(0.3)  # 0.3 rad in 0.01 s about the board's centre: 30 rad/s
    H = np.tile(np.eye(4), (2, 1, 1))
    H[1, :3, :3] = [[c, -s_, 0], [s_, c, 0], [0, 0, 1]]
    H[1, :3, 3] = [100.0, 0.0, 0.0] - H[1, :3, :3] @ [100.0, 0.0, 0.0]
    (jump,) = pose_jumps(t[:2], H, (100.0, 0.0, 0.0))
    assert jump.rate_rad_s == pytest.approx(30.0) and jump.speed_mm_s == pytest.approx(
        0.0, abs=1e-9
    )
    assert pose_jumps(t[:2], H, (100.0, 0.0, 0.0), max_rate_rad_s=31.0) == []


def test_simulate_frames_json_and_progress_lines(
    tmp_path: Path, rig_with_camera: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """simulate frames --json: the summary on stdout; off a terminal, plain progress lines on
    stderr (here one per frame: the interval is 0), none with --quiet."""
    from ldvtool.cli import progress

    monkeypatch.setattr(progress, "PROGRESS_INTERVAL_S", 0.0)
    folder, truth = tmp_path / "frames", tmp_path / "truth.csv"
    args = ["simulate", "frames", "-c", str(rig_with_camera), "--duration", "0.02", "--fps",
            "250", "--json"]  # fmt: skip
    res = runner.invoke(app, [*args, "-o", str(folder), "--truth", str(truth)])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out == {
        "frames": 5,
        "folder": str(folder),
        "fps": 250.0,
        "duration_s": 0.02,
        "size_px": [640, 480],
        "camera_file": str(folder / "camera.yaml"),
        "truth": str(truth),
        "pattern": "wx",
        "seed": 0,
    }
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("simulate frames: ")]
    assert lines and lines[-1].startswith("simulate frames: rendering 5/5 frames, ")
    assert lines[-1].endswith(" s")
    res = runner.invoke(app, [*args, "-o", str(tmp_path / "quiet"), "-q"])
    assert res.exit_code == 0 and "rendering" not in res.stderr


def test_progress_lines_every_interval_with_a_fake_clock(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from ldvtool.cli.progress import ProgressLines

    now = [0.0]
    lines = ProgressLines("calibrate", interval_s=5.0, clock=lambda: now[0])
    task = lines.add_task("beam images", total=100)
    for k in range(1, 101):
        now[0] = 0.3 * k  # 30 s in all
        lines.update(task, completed=k)
    lines.close()
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 6  # every 5 s (at 17, 34, 51, 68, 85 images), and the end
    assert err[0] == "calibrate: beam images 17/100, 5 s, about 25 s left"
    assert err[-1] == "calibrate: beam images 100/100, 30 s"
    quick = ProgressLines("track", interval_s=5.0, clock=lambda: 1.0)
    quick.update(quick.add_task("tracking", unit="frames"), completed=3)
    quick.close()
    assert capsys.readouterr().err == ""  # short work prints nothing
