"""From a dataset folder to calibrated beams: intrinsics, per-image spots, per-beam lines.

:func:`calibrate_dataset` does the work and returns a :class:`CalibrationRun`; nothing is
written here. The command (``ldvtool calibrate``) prints the run and saves the rig only when
:meth:`CalibrationRun.raise_for_errors` passes.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ldvtool.calibration.board import Board
from ldvtool.calibration.camera import (
    CameraModel,
    IntrinsicsResult,
    calibrate_intrinsics,
    frame_rotation_sigma_deg,
    load_intrinsics,
)
from ldvtool.calibration.dataset import (
    IMAGE_EXTENSIONS,
    BoardMisses,
    ImageResult,
    Layout,
    analyse_beam_image,
    analyse_intrinsics_image,
    run_jobs,
    scan_dataset,
)
from ldvtool.calibration.geometry import LineFit, angle_between_deg, fit_line_paper, fit_line_robust
from ldvtool.core.model import Beam, Rig
from ldvtool.errors import InputFileError, LdvError, OptionError

FloatArray = NDArray[np.float64]

#: Warn when a beam's points cover less depth than this along the beam (mm) ...
MIN_SPAN_MM = 150.0
#: ... or when its direction is less certain than this (deg, 1 sigma).
MAX_DIRECTION_SIGMA_DEG = 0.05
#: Fewest usable images per beam.
MIN_IMAGES_PER_BEAM = 2
FITS = ("robust", "paper")


class DatasetError(InputFileError):
    """The dataset cannot be calibrated (every problem is in ``problems``)."""


@dataclass
class BeamCalibration:
    """One beam's line from its images.

    Attributes
    ----------
    id:
        Beam id.
    images:
        Names of the images whose spots are ``points_mm``, in order.
    points_mm:
        (K, 3) spot points, mm, camera frame.
    robust, paper:
        The two fits (:class:`LineFit`); ``paper`` is None when the points share one depth.
    chosen:
        The fit stored in the rig (``robust`` or ``paper``).
    """

    id: int
    images: list[str]
    points_mm: FloatArray
    robust: LineFit
    paper: LineFit | None
    chosen: str = "robust"

    @property
    def fit(self) -> LineFit:
        if self.chosen == "paper" and self.paper is not None:
            return self.paper
        return self.robust

    def fit_dict(self, fit: LineFit) -> dict[str, Any]:
        z_mid = float(np.mean(fit.z_range_mm))
        return {
            "method": fit.method,
            "origin_mm": fit.point_mm.tolist(),
            "direction": fit.direction.tolist(),
            "points_used": fit.n_used,
            "points_rejected": fit.n_rejected,
            "rejected_images": [
                n for n, keep in zip(self.images, fit.inliers, strict=True) if not keep
            ],
            "rms_mm": fit.rms_mm,
            "max_mm": fit.max_mm,
            "span_mm": fit.span_mm,
            "z_range_mm": fit.z_range_mm.tolist(),
            "direction_sigma_deg": fit.direction_sigma_deg,
            "position_sigma_mm": fit.position_sigma_mm(z_mid),
            "position_sigma_at_z_mm": z_mid,
        }

    def extra(self) -> dict[str, Any]:
        """Per-beam entries for ``rig.yaml``: ``fit`` statistics and ``covariance``."""
        fit = self.fit
        stats = self.fit_dict(fit)
        stats.pop("origin_mm")
        stats.pop("direction")
        stats["images"] = len(self.images)
        if self.paper is not None and self.chosen != "paper":
            stats["paper_fit"] = {
                "origin": self.paper.point_mm.tolist(),
                "direction": self.paper.direction.tolist(),
                "rms_mm": self.paper.rms_mm,
                "angle_to_robust_deg": angle_between_deg(
                    self.paper.direction, self.robust.direction
                ),
            }
        out: dict[str, Any] = {"fit": _finite(stats)}
        if np.all(np.isfinite(fit.covariance)):
            out["covariance"] = fit.covariance.tolist()
        return out


def _finite(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    return value


@dataclass
class CalibrationRun:
    """Everything a calibration found.

    Attributes
    ----------
    layout:
        The dataset.
    board:
        The chessboard.
    camera:
        The intrinsics used.
    intrinsics:
        The camera calibration, when it was done from ``intrinsics/`` images.
    intrinsic_images, beam_images:
        Per-image results.
    beams:
        ``{id: BeamCalibration}`` for every beam that could be fitted.
    errors:
        Problems that stop the calibration (a beam with too few usable images, ...).
    warnings:
        Things the user should look at (short depth span, ambiguous poses, ...).
    """

    layout: Layout
    board: Board
    camera: CameraModel
    intrinsics: IntrinsicsResult | None
    intrinsic_images: list[ImageResult]
    beam_images: list[ImageResult]
    beams: dict[int, BeamCalibration] = field(default_factory=dict)
    errors: list[LdvError] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def problems(self) -> list[tuple[str, str]]:
        """(image name, problem) for every skipped image."""
        return [
            (r.name, r.problem) for r in [*self.intrinsic_images, *self.beam_images] if r.problem
        ]

    def raise_for_errors(self) -> None:
        """Raise the error, or one short summary of several: how many beams failed, the most
        common reason their images were skipped and one example (each skipped image is in
        :meth:`problems`, which the command lists)."""
        if not self.errors:
            return
        if len(self.errors) == 1:
            raise self.errors[0]
        beams = [b for b in (getattr(e, "beam", None) for e in self.errors) if b is not None]
        skipped = [(r.name, r.problem) for r in self.beam_images if r.problem and r.beam in beams]
        if skipped:
            why = summarise_problems(skipped)  # type: ignore[arg-type]
        else:
            first = self.errors[0]
            why = str(getattr(first, "detail", first))
        raise DatasetError(
            self.layout.root,
            f"{len(self.errors)} beams cannot be calibrated"
            + (f" (beams {', '.join(map(str, beams))})" if beams else "")
            + f": {why}",
        )

    def to_dict(self, rig: Rig | None = None, report: Any = None) -> dict[str, Any]:
        """The run as the ``--json`` output of ``ldvtool calibrate`` shows it, with the rig
        written (``rig``) and its sensing report (``report``, a
        :class:`~ldvtool.core.conditions.RigReport`), when there are."""
        cam = self.camera
        out: dict[str, Any] = {
            "dataset": str(self.layout.root),
            "board": {
                "cols": self.board.cols,
                "rows": self.board.rows,
                "square_mm": self.board.square_mm,
            },
            "camera": cam.section(),
            "intrinsics": None,
            "beams": [],
            "images": [],
            "problems": [{"image": n, "problem": p} for n, p in self.problems()],
            "warnings": list(self.warnings),
            "can_sense_6dof": None if report is None else bool(report.can_sense_6dof),
            "condition_number": None if report is None else report.condition_number,
        }
        if self.intrinsics is not None:
            intr = self.intrinsics
            out["intrinsics"] = {
                "rms_px": cam.rms_px,
                "views_used": int(intr.used.sum()),
                "views": [
                    {"image": n, "used": bool(u), "rms_px": float(e)}
                    for n, u, e in zip(intr.view_names, intr.used, intr.view_rms_px, strict=True)
                ],
                "rejected": intr.rejected,
                "std_devs": intr.std_devs,
                "frame_rotation_sigma_deg": frame_rotation_sigma_deg(intr.std_devs, cam.matrix),
            }
        for bid, bc in self.beams.items():
            entry = {"id": bid, "stored_fit": bc.chosen, "robust": bc.fit_dict(bc.robust)}
            entry["paper"] = bc.fit_dict(bc.paper) if bc.paper is not None else None
            if bc.paper is not None:
                entry["angle_robust_paper_deg"] = angle_between_deg(
                    bc.robust.direction, bc.paper.direction
                )
            entry["covariance"] = bc.fit.covariance.tolist()
            out["beams"].append(entry)
        for r in self.beam_images:
            item: dict[str, Any] = {"image": r.name, "beam": r.beam, "problem": r.problem}
            if r.pose is not None:
                item["pose"] = r.pose.to_dict()
            if r.spot is not None:
                item["spot"] = r.spot
            if r.point_mm is not None:
                item["point_mm"] = r.point_mm.tolist()
                of = self.beams.get(r.beam) if r.beam is not None else None
                if of is not None and r.name in of.images:
                    k = of.images.index(r.name)
                    item["distance_mm"] = float(of.fit.distances_mm[k])
                    item["used"] = bool(of.fit.inliers[k])
            out["images"].append(item)
        if rig is not None:
            out["rig"] = [
                {"id": b.id, "origin": b.point_mm.tolist(), "direction": b.direction.tolist()}
                for b in rig.beams
            ]
        return out

    def rig(self, base: Rig | None = None) -> Rig:
        """The calibrated beams as a rig (origin and per-beam extras of ``base`` kept).

        Per-beam keys of ``base`` other than those describing the old line (``fit``,
        ``covariance``, ``refined``), such as ``scan`` and ``channel``, are kept for beams of the
        same id.
        """
        old = {b.id: b for b in base.beams} if base is not None else {}
        beams = []
        for bid, bc in self.beams.items():
            extra: dict[str, Any] = {}
            if bid in old:
                extra.update({k: v for k, v in old[bid].extra.items() if k not in LINE_KEYS})
            extra.update(bc.extra())
            beams.append(Beam(bid, bc.fit.point_mm, bc.fit.direction, extra))
        origin = base.origin_mm if base is not None else np.zeros(3)
        return Rig(tuple(beams), origin)


def summarise_problems(problems: list[tuple[str, str]]) -> str:
    """``N image(s) skipped, most often (K of N): REASON, e.g. NAME`` for (name, reason) pairs."""
    from collections import Counter

    reason, count = Counter(why for _, why in problems).most_common(1)[0]
    example = next(name for name, why in problems if why == reason)
    n = len(problems)
    if count == n:
        return f"{n} image(s) skipped: {reason}, e.g. {example}"
    return f"{n} image(s) skipped, most often ({count} of {n}): {reason}, e.g. {example}"


def _beam_error(folder: Path, beam: int, message: str) -> DatasetError:
    err = DatasetError(folder, f"beam {beam}: {message}")
    err.beam = beam  # type: ignore[attr-defined]
    return err


#: Per-beam keys of a calibration file that describe how its line was found.
LINE_KEYS = ("fit", "covariance", "refined")


def resolve_camera(
    layout: Layout,
    board: Board,
    intrinsics_file: str | Path | None,
    *,
    workers: int | None,
    progress: Callable[[int, int], None] | None,
) -> tuple[CameraModel, IntrinsicsResult | None, list[ImageResult]]:
    """Intrinsics from ``--intrinsics``, else ``camera.yaml``, else the ``intrinsics/`` images."""
    if intrinsics_file is not None:
        return load_intrinsics(intrinsics_file), None, []
    if layout.camera_file is not None:
        return load_intrinsics(layout.camera_file), None, []
    if not layout.intrinsics_images:
        raise InputFileError(
            layout.root,
            "no camera intrinsics: give --intrinsics FILE, or put camera.yaml or an intrinsics/ "
            "folder of chessboard images in the dataset",
        )
    jobs = [(analyse_intrinsics_image, (str(p), board)) for p in layout.intrinsics_images]
    watch = BoardMisses(layout.root, board)
    results = run_jobs(jobs, workers=workers, progress=progress, watch=watch)
    good = [r for r in results if r.ok and r.corners_px is not None]
    folder = layout.root / "intrinsics"
    if not good:
        found = [r.problem for r in results if r.problem]
        raise InputFileError(
            folder, f"no usable chessboard image ({found[0] if found else 'none'})"
        )
    sizes = {r.image_size for r in good}
    if len(sizes) > 1:
        raise InputFileError(
            folder, f"images of different sizes {sorted(map(str, sizes))}: one camera, one size"
        )
    size = good[0].image_size
    assert size is not None
    try:
        intr = calibrate_intrinsics(
            board.object_points(),
            [r.corners_px for r in good],  # type: ignore[misc]
            size,
            [r.name for r in good],
        )
    except ValueError as exc:
        raise InputFileError(folder, str(exc)) from None
    except Exception as exc:  # cv2.error: degenerate views
        import cv2

        if isinstance(exc, cv2.error):
            raise InputFileError(folder, f"the camera calibration failed: {exc.err}") from None
        raise
    return intr.camera, intr, results


def calibrate_dataset(
    root: str | Path,
    board: Board,
    *,
    intrinsics_file: str | Path | None = None,
    fit: str = "robust",
    workers: int | None = None,
    progress: Callable[[str, int, int], None] | None = None,
    spot_override: Callable[[ImageResult], None] | None = None,
) -> CalibrationRun:
    """Calibrate the camera (if needed) and every beam of a dataset.

    Parameters
    ----------
    root:
        The dataset folder (see :mod:`ldvtool.calibration.dataset`).
    board:
        The chessboard.
    intrinsics_file:
        Intrinsics to use instead of the dataset's.
    fit:
        The fit stored in the rig: ``robust`` (default) or ``paper``.
    workers:
        Processes for the per-image work.
    progress:
        Called as ``progress(stage, done, total)``, stage ``intrinsics`` or ``beams``.
    spot_override:
        Called on every beam image result before the fits (tests and benchmarks use it to
        corrupt detections on purpose).

    Raises
    ------
    InputFileError
        The dataset or the intrinsics cannot be read. Problems of single images and beams that
        cannot be fitted are in the returned run's ``errors`` instead.
    """
    if fit not in FITS:
        raise OptionError(f"--fit must be one of {', '.join(FITS)}, got {fit!r}")
    layout = scan_dataset(root)

    def stage(name: str) -> Callable[[int, int], None] | None:
        if progress is None:
            return None
        return lambda done, total: progress(name, done, total)

    camera, intr, intr_images = resolve_camera(
        layout, board, intrinsics_file, workers=workers, progress=stage("intrinsics")
    )
    jobs = [
        (analyse_beam_image, (str(p), bid, board, camera))
        for bid, files in layout.beams.items()
        for p in files
    ]
    # a wrong --board stops the work once images of two beams have shown no such board
    watch = BoardMisses(layout.root, board, min_folders=min(2, len(layout.beams)))
    results = run_jobs(jobs, workers=workers, progress=stage("beams"), watch=watch)
    if spot_override is not None:
        for r in results:
            spot_override(r)
    run = CalibrationRun(layout, board, camera, intr, intr_images, results)
    for r in results:
        for note in r.notes:
            run.warnings.append(f"{r.name}: {note}")
    for bid, files in layout.beams.items():
        mine = [r for r in results if r.beam == bid]
        usable = [r for r in mine if r.ok and r.point_mm is not None]
        folder = layout.root / f"beam_{bid}"
        if len(usable) < MIN_IMAGES_PER_BEAM:
            # files that are not images are skipped (and listed) but are not images of the beam
            n_images = sum(1 for f in files if f.suffix.lower() in IMAGE_EXTENSIONS)
            skipped = [(r.name, r.problem) for r in mine if r.problem]
            why = f" ({summarise_problems(skipped)})" if skipped else ""  # type: ignore[arg-type]
            run.errors.append(
                _beam_error(
                    folder,
                    bid,
                    f"{len(usable)} usable image(s) of {n_images}, at least "
                    f"{MIN_IMAGES_PER_BEAM} needed{why}",
                )
            )
            continue
        P = np.array([r.point_mm for r in usable])
        names = [r.name for r in usable]
        try:
            robust = fit_line_robust(P)
        except ValueError as exc:
            run.errors.append(_beam_error(folder, bid, str(exc)))
            continue
        try:
            paper: LineFit | None = fit_line_paper(P)
        except ValueError:
            paper = None
        if fit == "paper" and paper is None:
            run.errors.append(
                _beam_error(folder, bid, "the paper's fit needs spots at more than one depth")
            )
            continue
        bc = BeamCalibration(bid, names, P, robust, paper, fit)
        run.beams[bid] = bc
        chosen = bc.fit
        if chosen.span_mm < MIN_SPAN_MM:
            run.warnings.append(
                f"beam {bid}: the spots cover only {chosen.span_mm:.0f} mm along the beam "
                f"(at least "
                f"{MIN_SPAN_MM:.0f} mm recommended): move the board over a longer depth range"
            )
        elif (
            math.isfinite(chosen.direction_sigma_deg)
            and chosen.direction_sigma_deg > MAX_DIRECTION_SIGMA_DEG
        ):
            run.warnings.append(
                f"beam {bid}: direction uncertain by {chosen.direction_sigma_deg:.3f} deg "
                "(1 sigma): "
                "take more images over a longer depth range"
            )
        if robust.n_rejected:
            rej = [n for n, k in zip(names, robust.inliers, strict=True) if not k]
            run.warnings.append(
                f"beam {bid}: {robust.n_rejected} spot(s) rejected as outliers by the robust fit: "
                + ", ".join(rej)
            )
    return run
