"""``ldvtool capture``: guided collection of the calibration images into calibrate's layout."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Literal

import typer

from ldvtool.cli.common import CalibrationOption, Output
from ldvtool.cli.options import (
    BoardOption,
    SquareOption,
    at_least,
    file_option,
    given_options,
    positive,
    seed_option,
    size_option,
)
from ldvtool.cli.output_options import print_options

RESUME_HELP = "Continue the capture in DATASET, keeping what it holds."
PREVIEW_HELP = "Show the frames with the detections in a window (where a display exists)."


@print_options
def capture(
    ctx: typer.Context,
    dataset: Annotated[
        Path,
        typer.Argument(
            help="Dataset folder to fill (new or empty; with --resume, a capture to continue).",
            metavar="DATASET",
            show_default=False,
            file_okay=False,
        ),
    ],
    calibration: CalibrationOption,
    camera: Annotated[
        str,
        typer.Option(
            "--camera",
            help="OpenCV device index or path or stream URL (0, /dev/video2, rtsp://...), a "
            "video file, a folder of numbered images, or simulate (rendered frames of -c's "
            "beams).",
            metavar="SPEC",
            show_default=False,
        ),
    ],
    board: BoardOption,
    square: SquareOption,
    beam: Annotated[
        list[int] | None,
        typer.Option(
            "--beam", help="A beam to capture (repeat; default: every beam of -c).", metavar="ID"
        ),
    ] = None,
    intrinsics: Annotated[
        Path | None,
        file_option(
            "--intrinsics",
            "Camera intrinsics (ldvtool, OpenCV or ROS file); default: -c's camera section, "
            "else the intrinsics stage runs first.",
        ),
    ] = None,
    intrinsics_views: Annotated[
        int,
        typer.Option(
            "--intrinsics-views",
            help="Chessboard views the intrinsics stage keeps.",
            callback=at_least(3),
        ),
    ] = 12,
    source: Annotated[
        Literal["manual", "nidaqmx"],
        typer.Option(
            "--source",
            help="nidaqmx: park the galvo at each beam's scan voltages (-c's AO channels); "
            "manual: you aim the beam and confirm.",
        ),
    ] = "manual",
    size: Annotated[str | None, size_option("Frame size to ask of the camera, px.")] = None,
    exposure: Annotated[
        float | None,
        typer.Option("--exposure", help="Exposure to ask of the camera (the backend's units)."),
    ] = None,
    gain: Annotated[
        float | None,
        typer.Option(
            "--gain", help="Gain to ask of the camera (the backend's units).", callback=positive()
        ),
    ] = None,
    resume: Annotated[bool, typer.Option("--resume", help=RESUME_HELP)] = False,
    preview: Annotated[bool, typer.Option("--preview", help=PREVIEW_HELP)] = False,
    seed: Annotated[int, seed_option("Seed of --camera simulate.")] = 0,
    *,
    out: Output,
) -> None:
    """Capture the calibration images, judged frame by frame, into calibrate's dataset layout.

    First the camera's intrinsics when neither -c nor --intrinsics has them (chessboard views
    in DATASET/intrinsics/), then, for each beam, the board with that beam's spot at new depths
    (DATASET/beam_ID/) until calibrate's span and direction targets are met. A frame is kept
    when it shows the board sharp, exactly one spot away from the squares' edges, a pose that
    is not ambiguous and a depth not yet covered; DATASET/capture.yaml logs the images, the
    camera and galvo settings and the reason of every rejected frame. With a video file or a
    folder, or without a terminal, it runs unattended. Then: ldvtool calibrate DATASET.
    """
    from ldvtool.calibration.board import parse_board
    from ldvtool.calibration.capture_session import CaptureOptions, capture_dataset
    from ldvtool.cli.capture_view import TerminalView, display_available
    from ldvtool.cli.common import load_calibration_file
    from ldvtool.cli.parsing import parse_image_size

    b = parse_board(board, square)
    cal = load_calibration_file(calibration, min_beams=1)
    if preview and not display_available():
        out.warn("--preview: no display (DISPLAY is not set): the capture runs without a window")
        preview = False
    given = given_options(ctx, ("intrinsics_views", "seed"))
    options = CaptureOptions(
        camera=camera,
        source=source,
        beams=list(beam or []),
        intrinsics_file=intrinsics,
        intrinsics_views=intrinsics_views if "--intrinsics-views" in given else None,
        size=parse_image_size(size) if size is not None else None,
        exposure=exposure,
        gain=gain,
        resume=resume,
        interactive=sys.stdin.isatty() and sys.stderr.isatty(),
        seed=seed if "--seed" in given else None,
    )
    view = TerminalView(out, live=options.interactive, preview=preview)
    with view.running():
        summary = capture_dataset(dataset, cal, b, options, view)
    _report(out, summary, f"--board {b} --square {b.square_mm:g}")
    out.emit_json(summary.to_dict())


def _report(out: Output, summary: object, board: str) -> None:
    from ldvtool.calibration.capture_session import CaptureSummary

    assert isinstance(summary, CaptureSummary)
    rejected = ", ".join(
        f"{n} {k}" for k, n in sorted(summary.rejected.items(), key=lambda x: -x[1])
    )
    out.print(
        f"{summary.frames} frames judged in {summary.elapsed_s:.0f} s, {summary.kept} kept"
        + (f", rejected: {rejected}" if rejected else "")
        + (f"; {summary.skipped} skipped while judging" if summary.skipped else "")
    )
    for b in summary.beams:
        out.print(f"beam {b.id}: {b.status()}" + ("" if b.done else " (not done)"))
    todo = summary.incomplete()
    if todo:
        why = {
            "quit": "stopped",
            "camera ended": "the camera's frames ran out",
            "incomplete": "beams skipped",
        }.get(summary.ended, summary.ended)
        out.warn(
            f"{summary.dataset}: not complete ({why}): still to do "
            + "; ".join(todo)
            + "; ldvtool capture --resume continues it"
        )
    else:
        out.print(
            f"wrote {summary.dataset}: complete; next: ldvtool calibrate {summary.dataset} "
            f"{board} -o rig.yaml"
        )
