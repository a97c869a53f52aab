"""``ldvtool track``: the reference twist from chessboard frames.

The work is :func:`ldvtool.calibration.track.track_reference`; this module checks the
options, writes the twist table (and the poses) and reports the frames without a board.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Annotated, Any

import typer

from ldvtool.cli.common import CalibrationOption, Output
from ldvtool.cli.options import (
    BoardOption,
    FpsOption,
    SquareOption,
    at_least,
    checked,
    file_option,
    finite,
    output_option,
    positive,
    workers_option,
)
from ldvtool.cli.output_options import output_options
from ldvtool.cli.progress import progress_callback


@output_options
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
    fps: FpsOption = 500.0,
    output: Annotated[
        Path, output_option("Reference twist table (.csv or .h5), at the rig's origin.")
    ] = Path("reference.csv"),
    pose_out: Annotated[
        Path | None, file_option("--pose-out", "The board poses: .tum (metres) or .csv (mm).")
    ] = None,
    intrinsics: Annotated[
        Path | None,
        file_option(
            "--intrinsics",
            "Camera intrinsics (ldvtool, OpenCV or ROS file); default: the calibration "
            "file's camera section.",
        ),
    ] = None,
    window: Annotated[
        float,
        typer.Option(
            "--window",
            help="Width of the local polynomial fit that differentiates the poses, s. The "
            "default cubic over 0.2 s passes the velocity within 1 % up to 2.4 Hz; longer "
            "windows average more of the tracking noise away but pass less of fast motion.",
            callback=positive("s"),
        ),
    ] = 0.2,
    polyorder: Annotated[
        int, typer.Option("--polyorder", help="Its degree.", callback=at_least(1))
    ] = 3,
    max_gap: Annotated[
        int,
        typer.Option(
            "--max-gap-frames",
            help="Lost frames bridged inside a fitting window (longer gaps: no twist there).",
            callback=checked(lambda n: n >= 0, ">= 0"),
        ),
    ] = 3,
    t0: Annotated[
        float, typer.Option("--t0", help="Time of the first frame, s.", callback=finite("s"))
    ] = 0.0,
    workers: Annotated[
        int | None,
        workers_option("Detection processes (default: one per core).", show_default=False),
    ] = None,
    *,
    out: Output,
) -> None:
    """Track the chessboard in every frame and differentiate its pose into the reference twist.

    For each frame the board pose (the same detector and planar PnP as calibrate, in the
    calibration camera's frame); then the twist at the calibration's origin by a local
    polynomial fit (Savitzky-Golay) of the pose's SE(3) logarithm over --window seconds. In a
    folder, frame times follow the numbers in the file names. Frames where the board is lost,
    frame numbers missing and unreadable images are reported, by file; the fit bridges gaps
    of up to --max-gap-frames lost frames (which get a twist too), longer ones leave rows with
    ok = 0. A pose that jumps between frames faster than a hand moves a board (3000 mm/s,
    20 rad/s) is warned of. The window and degree go into the table's metadata (window_s,
    polyorder), so that ldvtool refine smooths the beams alike.
    """
    import numpy as np

    from ldvtool.calibration.board import parse_board
    from ldvtool.calibration.camera import load_intrinsics
    from ldvtool.calibration.track import count_frames, track_reference
    from ldvtool.cli.common import load_calibration_file
    from ldvtool.core.samples import TwistSeries
    from ldvtool.errors import InputFileError, OptionError
    from ldvtool.io.atomic import check_outputs
    from ldvtool.io.provenance import provenance_entry
    from ldvtool.io.results import write_pose, write_twist_table
    from ldvtool.io.tables import file_kind

    b = parse_board(board, square)
    if math.ulp(abs(t0)) * fps > 1e-3:
        raise OptionError(
            f"--t0 {t0:g} s is too large: frame times near it are only resolved to "
            f"{math.ulp(abs(t0)):.3g} s, against a frame period of {1 / fps:.3g} s"
        )
    if window * fps < polyorder + 2:
        raise OptionError(
            f"--window {window} s holds {window * fps:.1f} frames at {fps:g} fps: at least "
            f"{polyorder + 2} are needed for a fit of degree {polyorder}"
        )
    file_kind(output)
    if pose_out is not None and pose_out.suffix.lower() not in (".tum", ".csv"):
        raise OptionError(f"--pose-out must end in .tum or .csv, got {pose_out}")
    inputs = {"the calibration": calibration, "--intrinsics": intrinsics}
    check_outputs({"--output": output, "--pose-out": pose_out}, force=out.force, inputs=inputs)
    cal = load_calibration_file(calibration)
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
    with progress_callback(out, "tracking", "frames") as progress:
        ref = track_reference(
            frames,
            b,
            camera,
            origin_mm=cal.rig.origin_mm,
            fps=fps,
            window_s=window,
            polyorder=polyorder,
            max_gap_frames=max_gap,
            t0_s=t0,
            workers=n_workers,
            progress=None if progress is None else lambda done: progress(done, total),
        )
    res, t, ok, n, found = ref.track, ref.t_s, ref.ok, len(ref.t_s), ref.n_found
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
    write_twist_table(output, TwistSeries(t, ref.twist, cal.rig.origin_mm, ok), meta)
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
            out.warn(f"{len(where)} frame(s) {what}: {res.describe(where)}")
    if res.ambiguous:
        out.warn(
            f"{len(res.ambiguous)} frame(s) with an ambiguous planar pose: "
            f"{res.describe(res.ambiguous, shown=3)}"
        )
    if ref.jumps:
        _warn_jumps(out, ref.jumps, res, found)
    rms = float(np.nanmedian(res.rms_px)) if found else math.nan
    out.emit_json(
        {
            "frames": n,
            "frames_with_board": found,
            "frames_without_board": res.frames_where("no board"),
            "frames_missing": res.frames_where("missing"),
            "frames_unreadable": res.frames_where("unreadable"),
            "twists": int(ok.sum()),
            "pose_jumps": [[j.before, j.after] for j in ref.jumps],
            "median_reprojection_px": rms,
            "output": str(output),
            "pose_out": None if pose_out is None else str(pose_out),
        }
    )


def _warn_jumps(out: Output, jumps: list[Any], res: Any, found: int) -> None:
    """One line: where the pose jumps faster than a hand moves a board, and how fast."""
    from ldvtool.calibration.track import MAX_BOARD_RATE_RAD_S, MAX_BOARD_SPEED_MM_S

    worst = max(
        jumps,
        key=lambda j: max(j.speed_mm_s / MAX_BOARD_SPEED_MM_S, j.rate_rad_s / MAX_BOARD_RATE_RAD_S),
    )
    pairs = ", ".join(f"{res.name(j.before)} -> {res.name(j.after)}" for j in jumps[:3])
    out.warn(
        f"the board's pose jumps between {len(jumps)} of {found - 1} pairs of consecutive "
        f"frames faster than a hand moves a board (over {MAX_BOARD_SPEED_MM_S:g} mm/s or "
        f"{MAX_BOARD_RATE_RAD_S:g} rad/s), up to {worst.speed_mm_s:.0f} mm/s and "
        f"{worst.rate_rad_s:.1f} rad/s: {pairs}{' ...' if len(jumps) > 3 else ''}; are the "
        "frames one sequence, in order, at this --fps? Twists across a jump are not the motion"
    )
