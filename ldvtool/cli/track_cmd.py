"""``ldvtool track``: the reference twist from chessboard frames (and ``simulate frames``)."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Annotated

import typer

from ldvtool.cli.common import (
    CalibrationOption,
    JsonOption,
    Output,
    QuietOption,
    handle_errors,
    parse_image_size,
    progress_callback,
)

BoardOption = Annotated[str, typer.Option("--board", help="Chessboard inner corners COLSxROWS.")]
SquareOption = Annotated[float, typer.Option("--square", help="Square side, mm.")]


@handle_errors
def track(
    frames: Annotated[
        Path,
        typer.Argument(
            help="A video file or a folder of numbered images from the calibration camera.",
            metavar="FRAMES",
            show_default=False,
        ),
    ],
    calibration: CalibrationOption,
    board: BoardOption = "9x6",
    square: SquareOption = 30.0,
    fps: Annotated[float, typer.Option("--fps", help="Frame rate, frames per second.")] = 500.0,
    output: Annotated[
        Path,
        typer.Option(
            "--output",
            "-o",
            help="Reference twist table (.csv or .h5), at the rig's origin.",
            dir_okay=False,
        ),
    ] = Path("reference.csv"),
    pose_out: Annotated[
        Path | None,
        typer.Option(
            "--pose-out", help="The board poses: .tum (metres) or .csv (mm).", dir_okay=False
        ),
    ] = None,
    intrinsics: Annotated[
        Path | None,
        typer.Option(
            "--intrinsics",
            help="Camera intrinsics (ldvtool, OpenCV or ROS file); default: the calibration "
            "file's camera section.",
            dir_okay=False,
        ),
    ] = None,
    window: Annotated[
        float,
        typer.Option(
            "--window",
            help="Width of the local polynomial fit that differentiates the poses, s. The "
            "default cubic over 0.2 s passes the velocity within 1 % up to 2.4 Hz; longer "
            "windows average more of the tracking noise away but pass less of fast motion.",
        ),
    ] = 0.2,
    polyorder: Annotated[int, typer.Option("--polyorder", help="Its degree.")] = 3,
    max_gap: Annotated[
        int,
        typer.Option(
            "--max-gap-frames",
            help="Lost frames bridged inside a fitting window (longer gaps: no twist there).",
        ),
    ] = 3,
    t0: Annotated[float, typer.Option("--t0", help="Time of the first frame, s.")] = 0.0,
    workers: Annotated[
        int | None,
        typer.Option(
            "--workers", help="Detection processes (default: one per core).", show_default=False
        ),
    ] = None,
    json_out: JsonOption = False,
    quiet: QuietOption = False,
) -> None:
    """Track the chessboard in every frame and differentiate its pose into the reference twist.

    For each frame the board pose (the same detector and planar PnP as calibrate, in the
    calibration camera's frame); then the twist at the calibration's origin by a local
    polynomial fit (Savitzky-Golay) of the pose's SE(3) logarithm over --window seconds. In a
    folder, frame times follow the numbers in the file names. Frames where the board is lost,
    frame numbers missing and unreadable images are reported; gaps of up to --max-gap-frames
    are bridged by the fit (their frames get a twist too), longer ones leave rows with ok = 0.
    The window and degree go into the table's metadata (window_s, polyorder), so that ldvtool
    refine smooths the beams alike.
    """
    import numpy as np

    from ldvtool.calibration.board import parse_board
    from ldvtool.calibration.camera import load_intrinsics
    from ldvtool.calibration.track import count_frames, track_board
    from ldvtool.core.reference import twist_from_poses
    from ldvtool.core.samples import TwistSeries
    from ldvtool.errors import InputFileError, OptionError
    from ldvtool.io.atomic import check_writable
    from ldvtool.io.calibration import load_calibration
    from ldvtool.io.provenance import provenance_entry
    from ldvtool.io.results import write_pose, write_twist_table
    from ldvtool.io.tables import file_kind

    out = Output(json_out, quiet)
    b = parse_board(board, square)
    if not (math.isfinite(fps) and fps > 0):
        raise OptionError(f"--fps must be a positive number, got {fps}")
    if not (math.isfinite(window) and window > 0):
        raise OptionError(f"--window must be a positive number of s, got {window}")
    if polyorder < 1:
        raise OptionError(f"--polyorder must be at least 1, got {polyorder}")
    if max_gap < 0:
        raise OptionError(f"--max-gap-frames must be >= 0, got {max_gap}")
    if not math.isfinite(t0):
        raise OptionError(f"--t0 must be a finite number of s, got {t0}")
    if math.ulp(abs(t0)) * fps > 1e-3:
        raise OptionError(
            f"--t0 {t0:g} s is too large: frame times near it are only resolved to "
            f"{math.ulp(abs(t0)):.3g} s, against a frame period of {1 / fps:.3g} s"
        )
    if workers is not None and workers < 1:
        raise OptionError(f"--workers must be at least 1, got {workers}")
    if window * fps < polyorder + 2:
        raise OptionError(
            f"--window {window} s holds {window * fps:.1f} frames at {fps:g} fps: at least "
            f"{polyorder + 2} are needed for a fit of degree {polyorder}"
        )
    file_kind(output)
    if pose_out is not None and pose_out.suffix.lower() not in (".tum", ".csv"):
        raise OptionError(f"--pose-out must end in .tum or .csv, got {pose_out}")
    if pose_out is not None and pose_out.resolve() == output.resolve():
        raise OptionError("--pose-out must differ from -o")
    check_writable(output, pose_out)
    cal = load_calibration(calibration)
    if intrinsics is not None:
        camera = load_intrinsics(intrinsics)
    elif cal.camera is not None:
        camera = load_intrinsics(calibration)
    else:
        raise InputFileError(
            calibration, "has no camera section: give --intrinsics (or run ldvtool calibrate)"
        )
    n_workers = workers if workers is not None else max(1, os.cpu_count() or 1)
    total = count_frames(frames) or None
    with progress_callback(out, "tracking") as progress:
        res = track_board(
            frames,
            b,
            camera,
            workers=n_workers,
            progress=None if progress is None else lambda done: progress(done, total),
        )
    n = len(res.poses)
    found = n - len(res.problems)
    if found == 0:
        first = res.problems[0][1] if res.problems else "no frames"
        raise InputFileError(frames, f"the {b} board was found in none of the {n} frames ({first})")
    t = t0 + np.arange(n) / fps
    twist, ok = twist_from_poses(
        t, res.poses, cal.rig.origin_mm, window, polyorder, max_gap_s=(max_gap + 1) / fps
    )
    if not ok.any():
        raise InputFileError(
            frames,
            f"too few consecutive frames with the board for a twist (found in {found} of {n} "
            f"frames; a --window of {window:g} s needs {polyorder + 2} or more around a frame, "
            f"with gaps of at most {max_gap} frames: check --board and --window)",
        )
    meta = {
        "source": str(frames),
        "fps": fps,
        "board": str(b),
        "square_mm": b.square_mm,
        "window_s": window,
        "polyorder": polyorder,
        "frames": n,
        "frames_without_pose": len(res.problems),
        "provenance": provenance_entry(),
    }
    write_twist_table(output, TwistSeries(t, twist, cal.rig.origin_mm, ok), meta)
    if pose_out is not None:
        good = np.all(np.isfinite(res.poses.reshape(n, -1)), axis=1)
        write_pose(
            pose_out,
            t[good],
            res.poses[good],
            {"frame": "the board's pose in the calibration camera's frame"},
        )
    out.print(
        f"tracked {frames}: board {b} in {found} of {n} frames at {fps:g} fps; "
        f"{int(ok.sum())} twists (window {window * 1e3:.3g} ms); wrote {output}"
    )
    if total is not None and not frames.is_dir() and n < total:
        out.warn(
            f"{frames}: the video's header announces {total} frames, {n} could be decoded: "
            "frames may be missing, and the times of those after them early (a folder of "
            "numbered images keeps lost frames in their place)"
        )
    for kind, what in (
        ("missing", "missing from the folder (no file with their number)"),
        ("unreadable", "that cannot be read"),
        ("no board", "without the board"),
    ):
        where = res.frames_where(kind)
        if where:
            out.warn(f"{len(where)} frame(s) {what}: {_frame_list(where)}")
    if res.ambiguous:
        out.warn(f"{len(res.ambiguous)} frame(s) with an ambiguous planar pose")
    rms = float(np.nanmedian(res.rms_px)) if found else math.nan
    out.emit_json(
        {
            "frames": n,
            "frames_with_board": found,
            "frames_without_board": res.frames_where("no board"),
            "frames_missing": res.frames_where("missing"),
            "frames_unreadable": res.frames_where("unreadable"),
            "twists": int(ok.sum()),
            "median_reprojection_px": rms,
            "output": str(output),
            "pose_out": None if pose_out is None else str(pose_out),
        }
    )


def _frame_list(frames: list[int], shown: int = 10) -> str:
    """``3, 7-12, 40 ...``: frame indices, runs collapsed, the first ``shown`` runs."""
    runs: list[list[int]] = []
    for k in frames:
        if runs and k == runs[-1][1] + 1:
            runs[-1][1] = k
        else:
            runs.append([k, k])
    text = ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in runs[:shown])
    return text + (" ..." if len(runs) > shown else "")


@handle_errors
def frames(
    output: Annotated[
        Path,
        typer.Option(
            "--output",
            "-o",
            help="Folder for the frames (created; must be empty).",
            file_okay=False,
        ),
    ],
    calibration: Annotated[
        Path | None,
        typer.Option(
            "--calibration",
            "-c",
            help="Calibration file (its origin and camera section); "
            "default: the bundled example rig.",
            dir_okay=False,
        ),
    ] = None,
    pattern: Annotated[
        str, typer.Option("--pattern", "-p", help="Motion, as for simulate recording.")
    ] = "wx",
    duration: Annotated[float, typer.Option("--duration", "-d", help="Length, s.")] = 1.0,
    fps: Annotated[float, typer.Option("--fps", help="Frame rate, frames per second.")] = 500.0,
    board: BoardOption = "9x6",
    square: SquareOption = 30.0,
    size: Annotated[
        str, typer.Option("--size", help="Image size WIDTHxHEIGHT when the rig has no camera.")
    ] = "640x480",
    truth: Annotated[
        Path | None,
        typer.Option("--truth", help="Also write the true twist at every frame.", dir_okay=False),
    ] = None,
    scale: Annotated[float, typer.Option("--scale", help="Motion amplitude factor.")] = 1.0,
    seed: Annotated[int, typer.Option("--seed", help="Seed of motion and image noise.", min=0)] = 0,
    quiet: QuietOption = False,
) -> None:
    """Render the calibration camera's view of a chessboard moving with a simulated motion.

    The board starts facing the camera, centred on the calibration's origin, and follows the
    motion (the same motions and seeds as simulate recording, so the twist of the frames and of a
    recording with the same --pattern and --seed agree). Frames are numbered PNG files, for
    ldvtool track, with the camera's intrinsics in camera.yaml beside them (the calibration
    file's camera, else a default one of --size).
    """
    import numpy as np

    from ldvtool.calibration.board import parse_board
    from ldvtool.calibration.camera import load_intrinsics
    from ldvtool.calibration.render import default_camera, write_frames
    from ldvtool.core.motion import make_motion
    from ldvtool.core.reference import poses_from_twist_truth
    from ldvtool.core.samples import TwistSeries
    from ldvtool.errors import OptionError
    from ldvtool.io.atomic import check_writable
    from ldvtool.io.calibration import load_calibration
    from ldvtool.io.examples import example_rig_path
    from ldvtool.io.results import write_twist_table
    from ldvtool.io.tables import file_kind

    out = Output(False, quiet)
    b = parse_board(board, square)
    for name, val in (("--duration", duration), ("--fps", fps), ("--scale", scale)):
        if not (math.isfinite(val) and val > 0):
            raise OptionError(f"{name} must be a positive number, got {val}")
    if truth is not None:
        file_kind(truth)
        if not truth.resolve().is_relative_to(output.resolve()):  # else written after the frames
            check_writable(truth)
    cal_path = calibration if calibration is not None else example_rig_path()
    cal = load_calibration(cal_path)
    if cal.camera is not None:
        camera = load_intrinsics(cal_path)
    else:
        camera = default_camera(parse_image_size(size))
    try:
        motion = make_motion(pattern, seed=seed, origin_mm=cal.rig.origin_mm, scale=scale)
    except ValueError as exc:
        raise OptionError(f"--pattern: {exc}") from None
    c = cal.rig.origin_mm
    start = np.eye(4)
    # board facing the camera (its normal along -z of the camera), centred on c, tilted by
    # 20 deg and 15 deg about the camera's x and y axes: a board seen square-on has a two-fold
    # ambiguous planar pose
    from ldvtool.core.se3 import so3_exp

    tilt = so3_exp(np.radians([20.0, 15.0, 0.0]))
    start[:3, :3] = tilt @ np.diag([1.0, -1.0, -1.0])
    half = np.array([(b.cols - 1) * b.square_mm / 2, (b.rows - 1) * b.square_mm / 2, 0.0])
    start[:3, 3] = c - start[:3, :3] @ half
    t = np.arange(0.0, duration, 1.0 / fps)
    poses = poses_from_twist_truth(motion.pose(t), c, start)
    with progress_callback(out, "rendering") as progress:
        write_frames(output, camera, b, poses, seed, progress=progress)
    if truth is not None:
        write_twist_table(truth, TwistSeries(t, motion.twist(t), c), {"fps": fps}, extras=False)
    w, h = camera.image_size
    out.print(
        f"wrote {len(t)} frames of {w}x{h} to {output}, the camera's intrinsics to "
        f"{output / 'camera.yaml'}"
    )
