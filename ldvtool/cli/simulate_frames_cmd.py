"""``ldvtool simulate frames``: the calibration camera's view of a chessboard in motion.

The motion is :func:`ldvtool.core.motion.make_motion` (as for ``simulate recording``), the
board's poses :func:`ldvtool.core.simulate.board_poses`, the images
:func:`ldvtool.calibration.render.write_frames`; ``ldvtool track`` reads them back.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ldvtool.cli.common import Output
from ldvtool.cli.options import (
    BoardOption,
    FpsOption,
    Motion,
    SquareOption,
    duration_option,
    example_rig_option,
    file_option,
    given_options,
    output_option,
    pattern_option,
    positive,
    seed_option,
    size_option,
)
from ldvtool.cli.output_options import output_options
from ldvtool.cli.parsing import parse_image_size
from ldvtool.cli.progress import progress_callback


@output_options
def frames(
    ctx: typer.Context,
    output: Annotated[
        Path, output_option("Folder for the frames (created; must be empty).", folder=True)
    ],
    calibration: Annotated[
        Path | None, example_rig_option("Calibration file (its origin and camera section)")
    ] = None,
    pattern: Annotated[Motion, pattern_option("Motion, as for simulate recording.")] = "wx",
    duration: Annotated[float, duration_option("Length, s.", unit="")] = 1.0,
    fps: FpsOption = 500.0,
    board: BoardOption = "9x6",
    square: SquareOption = 30.0,
    size: Annotated[
        str, size_option("Image size, px (with a camera in the rig: its size).")
    ] = "640x480",
    truth: Annotated[
        Path | None, file_option("--truth", "Also write the true twist at every frame.")
    ] = None,
    scale: Annotated[
        float, typer.Option("--scale", help="Motion amplitude factor.", callback=positive())
    ] = 1.0,
    seed: Annotated[int, seed_option("Seed of motion and image noise.")] = 0,
    *,
    out: Output,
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
    from ldvtool.cli.common import load_calibration_file
    from ldvtool.core.motion import make_motion
    from ldvtool.core.samples import TwistSeries
    from ldvtool.core.simulate import board_poses
    from ldvtool.errors import OptionError
    from ldvtool.io.atomic import check_outputs
    from ldvtool.io.examples import example_rig_path
    from ldvtool.io.results import write_twist_table
    from ldvtool.io.tables import file_kind

    b = parse_board(board, square)
    if truth is not None:
        file_kind(truth)
        if not truth.resolve().is_relative_to(output.resolve()):  # else written after the frames
            check_outputs([truth], force=out.force, inputs={"the calibration": calibration})
    cal_path = calibration if calibration is not None else example_rig_path()
    cal = load_calibration_file(cal_path)
    if cal.camera is not None:
        camera = load_intrinsics(cal_path)
        w, h = camera.image_size
        if given_options(ctx, ("size",)) and parse_image_size(size) != (w, h):
            sw, sh = parse_image_size(size)
            raise OptionError(
                f"{cal_path}: camera: is {w}x{h} px, not --size {sw}x{sh} (the frames are "
                "rendered with the calibration's camera; leave --size out)"
            )
    else:
        camera = default_camera(parse_image_size(size))
    c = cal.rig.origin_mm
    try:
        motion = make_motion(pattern, seed=seed, origin_mm=c, scale=scale)
    except ValueError as exc:
        raise OptionError(f"--pattern: {exc}") from None
    t = np.arange(0.0, duration, 1.0 / fps)
    grid_mm = ((b.cols - 1) * b.square_mm, (b.rows - 1) * b.square_mm)
    poses = board_poses(motion, t, c, grid_mm)
    with progress_callback(out, "rendering", "frames") as progress:
        write_frames(output, camera, b, poses, seed, progress=progress)
    if truth is not None:
        write_twist_table(truth, TwistSeries(t, motion.twist(t), c), {"fps": fps}, extras=False)
    w, h = camera.image_size
    camera_file = output / "camera.yaml"
    out.print(
        f"wrote {len(t)} frames of {w}x{h} to {output}, the camera's intrinsics to {camera_file}"
    )
    out.emit_json(
        {
            "frames": len(t),
            "folder": str(output),
            "fps": fps,
            "duration_s": duration,
            "size_px": [w, h],
            "camera_file": str(camera_file),
            "truth": None if truth is None else str(truth),
            "pattern": pattern,
            "seed": seed,
        }
    )
