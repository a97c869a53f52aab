"""``ldvtool calibrate``: camera intrinsics and every beam's line from chessboard images."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from ldvtool.cli.calibrate_print import print_run, run_with_progress
from ldvtool.cli.common import Output, fmt_vec
from ldvtool.cli.options import LineFit, file_option, output_option, workers_option
from ldvtool.cli.output_options import output_options
from ldvtool.cli.rig_report import warn_near_degenerate
from ldvtool.cli.viz_options import RerunRequest, rerun_options


@output_options
@rerun_options
def calibrate(
    dataset: Annotated[
        Path,
        typer.Argument(
            help="Dataset folder: beam_ID/ image folders, and camera.yaml or intrinsics/ (with "
            "--camera-only, also a plain folder of chessboard images).",
            metavar="DATASET",
            show_default=False,
        ),
    ],
    *,
    board: Annotated[
        str,
        typer.Option(
            "--board",
            help="Chessboard inner corners (OpenCV's pattern size), e.g. 9x6.",
            metavar="COLSxROWS",
        ),
    ],
    square: Annotated[
        float, typer.Option("--square", help="Side of a chessboard square, mm.", show_default=False)
    ],
    output: Annotated[
        Path,
        output_option(
            "Calibration file to write (rig.yaml). If it exists (--force), its beams and camera "
            "are replaced and every other section is kept. With --camera-only: the intrinsics "
            "file.",
            show_default=False,
        ),
    ],
    intrinsics: Annotated[
        Path | None,
        file_option(
            "--intrinsics",
            "Camera intrinsics file (ldvtool, OpenCV FileStorage YAML/XML or ROS camera_info); "
            "default: DATASET/camera.yaml, else a calibration from DATASET/intrinsics/.",
        ),
    ] = None,
    camera_out: Annotated[
        Path | None,
        file_option(
            "--camera-out",
            "Also write the intrinsics here (OpenCV FileStorage YAML, or XML for .xml) as soon "
            "as they are known: kept even when the beams then fail.",
        ),
    ] = None,
    camera_only: Annotated[
        bool,
        typer.Option(
            "--camera-only",
            help="Calibrate the intrinsics alone and write them to -o (OpenCV FileStorage), from "
            "DATASET/intrinsics/, else every beam image, else DATASET's own images.",
        ),
    ] = False,
    partial: Annotated[
        bool,
        typer.Option(
            "--partial",
            help="Write the rig, with a warning, even when it cannot sense 6 DOF or some beams "
            "could not be fitted (they are left out).",
        ),
    ] = False,
    report: Annotated[
        Path | None,
        file_option("--report", "Write a figure (PNG or PDF): residuals, beams, board poses."),
    ] = None,
    fit: Annotated[
        LineFit,
        typer.Option(
            "--fit",
            help="Line fit stored in the file: robust (total least squares with outlier "
            "rejection) or paper (Sec. 3.3).",
        ),
    ] = "robust",
    workers: Annotated[
        int | None, workers_option("Processes for image detection (default: all CPUs).")
    ] = None,
    view: RerunRequest,
    out: Output,
) -> None:
    """Calibrate the camera and every beam's line (o_i, l_i) from chessboard images (Sec. 3.3).

    Each image of DATASET/beam_ID/ shows the chessboard with beam ID's laser spot on it. The
    board's pose comes from its corners (planar PnP), the spot's sub-pixel centre from a model of
    the board's pattern under it, the spot's 3-D point from the camera ray meeting the board plane
    (Eq. 15); each beam's line is then fitted to its points by total least squares with outlier
    rejection (and, for comparison, by the paper's fit). Units: mm, camera frame. Images that
    cannot be used are listed and skipped; nothing is written unless every beam is fitted and
    the rig can sense 6 DOF (or with --partial).
    """
    from ldvtool.calibration.board import parse_board
    from ldvtool.calibration.camera import write_opencv_intrinsics
    from ldvtool.calibration.pipeline import dataset_inputs, rig_to_write
    from ldvtool.cli.common import load_calibration_file
    from ldvtool.cli.viz_options import log_calibration, rerun_target
    from ldvtool.io.atomic import check_outputs
    from ldvtool.io.calibration import check_calibration_output, save_calibration

    b = parse_board(board, square)
    if camera_only:
        viz_given = view.given or None
        _camera_only(out, dataset, b, output, workers, intrinsics, camera_out, report, viz_given)
        return
    # the outputs are checked before the long work: a bad name fails at once
    check_calibration_output(output, "--output")
    _check_camera_name(camera_out, "--camera-out")
    if report is not None:
        from ldvtool.plots.figures import figure_path

        figure_path(report, "--report")
    outputs = {"--output": output, "--report": report, "--camera-out": camera_out}
    inputs = {"--intrinsics": intrinsics, **dataset_inputs(dataset)}
    check_outputs(outputs, force=out.force, inputs=inputs)
    viz = rerun_target(view, force=out.force, inputs=inputs)
    # an existing file (--force) is read first: a broken one is refused, not overwritten
    base = load_calibration_file(output, min_beams=1) if output.exists() else None

    def save_camera(camera: Any, intr: Any) -> None:
        write_opencv_intrinsics(camera_out, camera, intr)  # type: ignore[arg-type]
        out.print(f"wrote {camera_out}: camera {camera.image_size[0]}x{camera.image_size[1]}")

    run = run_with_progress(
        out, dataset, b, intrinsics, fit, workers, save_camera if camera_out else None
    )
    print_run(out, run)
    for w in run.warnings:
        out.warn(w)
    rig, rep, notes = rig_to_write(run, base.rig if base else None, output, partial=partial)
    log_calibration(viz, run, base.rig if base else None)
    for w in notes:
        out.warn(w)
    run.warnings.extend(notes)
    if base is not None:
        dropped = sorted(set(base.rig.ids) - set(rig.ids))
        if dropped:
            out.warn(
                f"{output}: beams {', '.join(map(str, dropped))} were in the old file but not in "
                "the dataset; they are dropped"
            )
    if rep.can_sense_6dof:
        warn_near_degenerate(out, rep)
    details = {
        "calibrate": {
            "dataset": str(dataset),
            "board": str(b),
            "square_mm": b.square_mm,
            "fit": fit,
            "images_used": sum(bc.fit.n_used for bc in run.beams.values()),
            "images_skipped": len(run.problems()),
            # the camera frame's rotation 1-sigma, for the calibration error model
            "frame_rotation_sigma_deg": run.frame_rotation_sigma_deg,
        }
    }
    if report is not None:
        from ldvtool.plots.calibration import plot_calibration_report

        plot_calibration_report(run, rig, report)
    save_calibration(
        output,
        rig,
        base.document if base is not None else None,
        details=details,
        replace={"camera": run.camera.section()},
    )
    kappa = rep.condition_number
    out.print(
        f"wrote {output}: {rig.n_beams} beams, camera {run.camera.image_size[0]}x"
        f"{run.camera.image_size[1]}; kappa(A(c)) = {kappa:.1f} at "
        f"c = {fmt_vec(rig.origin_mm, 1)} mm" + ("" if report is None else f"; report {report}")
    )
    out.emit_json(run.to_dict(rig, rep))


def _camera_only(
    out: Output, dataset: Path, board: Any, output: Path, workers: int | None, *unused: object
) -> None:
    """``--camera-only``: the intrinsics alone, written to ``output``."""
    from ldvtool.calibration.camera import write_opencv_intrinsics
    from ldvtool.calibration.pipeline import dataset_inputs
    from ldvtool.errors import OptionError
    from ldvtool.io.atomic import check_outputs

    for value, name in zip(
        unused, ("--intrinsics", "--camera-out", "--report", "--rerun"), strict=True
    ):
        if value is not None:
            raise OptionError(f"{name} is not used with --camera-only (it writes -o alone)")
    _check_camera_name(output, "--output")
    dataset_files = dataset_inputs(dataset, camera_only=True)
    check_outputs({"--output": output}, force=out.force, inputs=dataset_files)
    run = run_with_progress(out, dataset, board, None, "robust", workers, camera_only=True)
    print_run(out, run)
    write_opencv_intrinsics(output, run.camera, run.intrinsics)
    w, h = run.camera.image_size
    out.print(f"wrote {output}: camera {w}x{h} (OpenCV FileStorage)")
    out.emit_json({**run.to_dict(), "output": str(output)})


def _check_camera_name(path: Path | None, option: str) -> None:
    if path is not None and path.suffix.lower() not in (".yaml", ".yml", ".xml"):
        from ldvtool.errors import OptionError

        raise OptionError(f"{path}: {option} is an intrinsics file, written as .yaml or .xml")
