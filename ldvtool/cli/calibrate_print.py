"""What ``ldvtool calibrate`` shows: its progress, the camera, the images skipped, the beams'
fits."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from ldvtool.cli.common import Output
from ldvtool.cli.progress import progress_bars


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


def run_with_progress(
    out: Output,
    dataset: Path,
    board: Any,
    intrinsics: Path | None,
    fit: str,
    workers: int | None,
    on_camera: Any = None,
    camera_only: bool = False,
) -> Any:
    """The calibration run (:func:`~ldvtool.calibration.pipeline.calibrate_dataset`, or with
    ``camera_only`` :func:`~ldvtool.calibration.pipeline.calibrate_camera_only`), with progress
    bars of the camera views and the beam images."""
    from ldvtool.calibration.pipeline import calibrate_camera_only, calibrate_dataset

    with progress_bars(out) as bars:
        tasks: dict[str, Any] = {}

        def progress(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                label = "camera views" if stage == "intrinsics" else "beam images"
                tasks[stage] = bars.add_task(label, total=total)
            bars.update(tasks[stage], completed=done)

        report = None if bars is None else progress
        if camera_only:
            return calibrate_camera_only(dataset, board, workers=workers, progress=report)
        return calibrate_dataset(
            dataset,
            board,
            intrinsics_file=intrinsics,
            fit=fit,
            workers=workers,
            progress=report,
            on_camera=on_camera,
        )
