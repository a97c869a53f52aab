"""``ldvtool calibrate``: camera intrinsics and every beam's line from chessboard images."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any

import typer

from ldvtool.cli.common import (
    JsonOption,
    Output,
    QuietOption,
    fmt_vec,
    progress_bars,
)
from ldvtool.cli.options import file_option, output_option, workers_option
from ldvtool.cli.rig_report import warn_near_degenerate


def _angle(a: Any, b: Any) -> float:
    from ldvtool.calibration.geometry import angle_between_deg

    return angle_between_deg(a, b)


def print_run(out: Output, run: Any) -> None:
    """Rich tables: the camera, skipped images, and per beam the two fits' statistics."""
    from rich.table import Table

    from ldvtool.calibration.camera import FRAME_ROTATION_WARN_DEG, frame_rotation_sigma_deg

    cam = run.camera
    K = cam.matrix
    out.print(
        f"camera: {cam.image_size[0]}x{cam.image_size[1]} px, fx {K[0, 0]:.1f} fy {K[1, 1]:.1f} "
        f"cx {K[0, 2]:.1f} cy {K[1, 2]:.1f} px, "
        f"k1 {cam.distortion[0]:.4f} k2 {cam.distortion[1]:.4f}"
        f"  ({cam.source})"
    )
    if run.intrinsics is not None:
        intr = run.intrinsics
        sd = intr.std_devs
        out.print(
            f"intrinsics: {int(intr.used.sum())} of {len(intr.used)} views used, RMS reprojection "
            f"error {cam.rms_px:.3f} px; 1-sigma fx {sd.get('fx', math.nan):.2f} px, "
            f"cx {sd.get('cx', math.nan):.2f} px, cy {sd.get('cy', math.nan):.2f} px"
        )
        for name, why in intr.rejected.items():
            out.warn(f"{name}: view rejected: {why}")
        rot = frame_rotation_sigma_deg(sd, K)
        if math.isfinite(rot) and rot > FRAME_ROTATION_WARN_DEG:
            out.warn(
                f"the principal point is known to {sd.get('cx', math.nan):.2f} / "
                f"{sd.get('cy', math.nan):.2f} px (1-sigma), so the whole camera frame, and every "
                f"beam with it, is uncertain by {rot:.3f} deg; the beams' geometry relative to "
                "each other is not affected. For better absolute directions take more, and more "
                "tilted, intrinsics views, or give a calibrated camera.yaml"
            )
    problems = run.problems()
    if problems:
        t = Table(title=f"Images skipped ({len(problems)})", title_justify="left")
        t.add_column("image")
        t.add_column("problem")
        for name, why in problems:
            t.add_row(name, why)
        out.print(t)
    if not run.beams:
        return
    t = Table(title="Beams (stored fit; last column: angle to the other fit)", title_justify="left")
    for col in (
        "beam",
        "spots used/all",
        "RMS mm",
        "max mm",
        "span mm",
        "z mm",
        "sigma dir deg",
        "sigma pos mm",
        "other fit deg",
    ):
        t.add_column(col, justify="left" if col == "z mm" else "right", overflow="fold")
    for bid, bc in run.beams.items():
        f = bc.fit
        z_mid = float(sum(f.z_range_mm) / 2)
        other = bc.paper if bc.chosen == "robust" else bc.robust
        t.add_row(
            str(bid),
            f"{f.n_used}/{len(bc.images)}",
            f"{f.rms_mm:.3f}",
            f"{f.max_mm:.3f}",
            f"{f.span_mm:.0f}",
            f"{f.z_range_mm[0]:.0f}-{f.z_range_mm[1]:.0f}",
            f"{f.direction_sigma_deg:.4f}",
            f"{f.position_sigma_mm(z_mid):.3f}",
            "-" if other is None else f"{_angle(other.direction, f.direction):.4f}",
        )
    out.print(t)


def calibrate(
    dataset: Annotated[
        Path,
        typer.Argument(
            help="Dataset folder: beam_ID/ image folders, and camera.yaml or intrinsics/.",
            metavar="DATASET",
            show_default=False,
        ),
    ],
    board: Annotated[
        str,
        typer.Option(
            "--board",
            help="Chessboard inner corners COLSxROWS (OpenCV's pattern size), e.g. 9x6.",
            show_default=False,
        ),
    ],
    square: Annotated[
        float, typer.Option("--square", help="Side of a chessboard square, mm.", show_default=False)
    ],
    output: Annotated[
        Path,
        output_option(
            "Calibration file to write (rig.yaml). If it exists, its beams and camera are "
            "replaced and every other section is kept.",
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
    report: Annotated[
        Path | None,
        file_option("--report", "Write a figure (PNG or PDF): residuals, beams, board poses."),
    ] = None,
    fit: Annotated[
        str,
        typer.Option(
            "--fit",
            help="Line fit stored in the file: robust (total least squares with outlier "
            "rejection) or paper (Sec. 3.3).",
        ),
    ] = "robust",
    workers: Annotated[
        int | None, workers_option("Processes for image detection (default: all CPUs).")
    ] = None,
    json_out: JsonOption = False,
    quiet: QuietOption = False,
) -> None:
    """Calibrate the camera and every beam's line (o_i, l_i) from chessboard images (Sec. 3.3).

    Each image of DATASET/beam_ID/ shows the chessboard with beam ID's laser spot on it. The
    board's pose comes from its corners (planar PnP), the spot's sub-pixel centre from a model of
    the board's pattern under it, the spot's 3-D point from the camera ray meeting the board plane
    (Eq. 15); each beam's line is then fitted to its points by total least squares with outlier
    rejection (and, for comparison, by the paper's fit). Units: mm, camera frame. Images that
    cannot be used are listed and skipped; nothing is written unless every beam is fitted.
    """
    from ldvtool.calibration.board import parse_board
    from ldvtool.core.conditions import analyse_rig
    from ldvtool.io.calibration import check_calibration_output, load_calibration, save_calibration

    b = parse_board(board, square)
    out = Output(json_out, quiet)

    # the outputs are checked before the long work: a bad name fails at once
    check_calibration_output(output, "--output")
    if report is not None:
        from ldvtool.plots.figures import figure_path

        figure_path(report, "--report")
    # an existing file is read first: a broken one is refused, not overwritten
    base = load_calibration(output, min_beams=1) if output.exists() else None
    run = _run_with_progress(out, dataset, b, intrinsics, fit, workers)
    print_run(out, run)
    for w in run.warnings:
        out.warn(w)
    run.raise_for_errors()
    rig = run.rig(base.rig if base is not None else None)
    if base is not None:
        dropped = sorted(set(base.rig.ids) - set(rig.ids))
        if dropped:
            out.warn(
                f"{output}: beams {', '.join(map(str, dropped))} were in the old file but not in "
                "the dataset; they are dropped"
            )
    rep = analyse_rig(rig)
    if not rep.can_sense_6dof:
        failed = ", ".join(rep.failed_conditions()) or "the beams are degenerate"
        out.warn(f"this rig cannot sense 6 DOF: rank(A) = {rep.rank} < 6 (failed: {failed})")
    else:
        warn_near_degenerate(out, rep)
    details = {
        "calibrate": {
            "dataset": str(dataset),
            "board": str(b),
            "square_mm": b.square_mm,
            "fit": fit,
            "images_used": sum(bc.fit.n_used for bc in run.beams.values()),
            "images_skipped": len(run.problems()),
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


def _run_with_progress(
    out: Output, dataset: Path, board: Any, intrinsics: Path | None, fit: str, workers: int | None
) -> Any:
    from ldvtool.calibration.pipeline import calibrate_dataset

    with progress_bars(out) as bars:
        tasks: dict[str, Any] = {}

        def progress(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                label = "camera views" if stage == "intrinsics" else "beam images"
                tasks[stage] = bars.add_task(label, total=total)
            bars.update(tasks[stage], completed=done)

        return calibrate_dataset(
            dataset,
            board,
            intrinsics_file=intrinsics,
            fit=fit,
            workers=workers,
            progress=None if bars is None else progress,
        )
