"""From a dataset folder to calibrated beams: intrinsics, per-image spots, per-beam lines.

:func:`calibrate_dataset` does the work and returns a :class:`CalibrationRun`; nothing is
written here. The command (``ldvtool calibrate``) prints the run and saves the rig only when
:meth:`CalibrationRun.raise_for_errors` passes.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ldvtool._arrays import FloatArray
from ldvtool._json import json_safe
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
    folder_files,
    run_jobs,
    scan_dataset,
)
from ldvtool.calibration.geometry import (
    LineFit,
    angle_between_deg,
    fit_line_paper,
    fit_line_robust,
    line_covariance_propagated,
    with_covariance,
)
from ldvtool.core.model import Beam, Rig
from ldvtool.errors import InputFileError, LdvError, OptionError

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
        out: dict[str, Any] = {"fit": json_safe(stats)}
        if np.all(np.isfinite(fit.covariance)):
            out["covariance"] = fit.covariance.tolist()
        return out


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

    @property
    def frame_rotation_sigma_deg(self) -> float | None:
        """The camera frame's rotation 1-sigma (deg) implied by the principal point's, when the
        intrinsics were calibrated here and it is known (else None)."""
        if self.intrinsics is None:
            return None
        rot = frame_rotation_sigma_deg(self.intrinsics.std_devs, self.camera.matrix)
        return rot if math.isfinite(rot) else None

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
                "frame_rotation_sigma_deg": self.frame_rotation_sigma_deg,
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


def propagated_fit(fit: LineFit, P: FloatArray, covs: FloatArray) -> LineFit:
    """``fit`` of the (K, 3) points ``P`` (mm) with the covariance propagated from their (K, 3, 3)
    covariances ``covs`` (mm^2) (:func:`line_covariance_propagated`; to first order the paper's
    fit has the same for lines near the camera's axis): the fit calibrate stores, also used by
    ``capture`` to tell when a beam is done."""
    keep = fit.inliers
    cov, _ = line_covariance_propagated(P[keep], covs[keep], fit.point_mm, fit.direction)
    return with_covariance(fit, cov) if np.all(np.isfinite(cov)) else fit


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


#: The smallest pixel pitch of a camera sensor, mm: a focal length of fx px is at least fx times
#: this in mm ...
MIN_PIXEL_PITCH_MM = 1e-3
#: ... and a lens that is not a macro lens focuses no nearer than about this many focal lengths
#: (1:9 magnification; a macro lens reaches 1:1 at two focal lengths).
MIN_FOCUS_FOCAL_LENGTHS = 10.0
#: Board poses after which their distance is checked (again at the end, over all of them).
DISTANCE_CHECK_AFTER = 5


class BoardDistance:
    """Watches the beam images' board poses and refuses (:class:`OptionError`) a square size
    that puts the board implausibly near the camera: a median distance of the board's centre
    under :data:`MIN_FOCUS_FOCAL_LENGTHS` focal lengths, the focal length taken as short as a
    camera with this fx can have (fx times :data:`MIN_PIXEL_PITCH_MM`). Distances scale with
    ``--square``, so a square given in metres instead of mm puts the board 1000 times too near:
    a board meant at 1.5 m lands at 1.5 mm, where no lens but a macro one focuses."""

    def __init__(self, board: Board, camera: CameraModel) -> None:
        self.board = board
        self.centre_mm = board.object_points().mean(axis=0)
        self.limit_mm = MIN_FOCUS_FOCAL_LENGTHS * float(camera.matrix[0, 0]) * MIN_PIXEL_PITCH_MM
        self.fx_px = float(camera.matrix[0, 0])
        self.distances_mm: list[float] = []

    def __call__(self, res: ImageResult) -> None:
        if res.pose is None:
            return
        c = res.pose.R_cam_board @ self.centre_mm + res.pose.t_cam_board_mm
        self.distances_mm.append(float(np.linalg.norm(c)))
        if len(self.distances_mm) == DISTANCE_CHECK_AFTER:
            self.check()

    def check(self) -> None:
        """Raise when the median distance so far is under the limit."""
        if not self.distances_mm:
            return
        d = float(np.median(self.distances_mm))
        if d >= self.limit_mm:
            return
        raise OptionError(
            f"--square {self.board.square_mm:g} mm puts the board {d:.1f} mm from the camera "
            f"(median of {len(self.distances_mm)} images), nearer than "
            f"{MIN_FOCUS_FOCAL_LENGTHS:g} focal lengths ({self.limit_mm:.1f} mm: fx "
            f"{self.fx_px:.1f} px times a pixel pitch of at least {MIN_PIXEL_PITCH_MM * 1e3:g} "
            "µm), where no camera lens but a macro one focuses: did you give metres? --square "
            "is in mm"
        )


def sensing_problems(rig: Rig, report: Any) -> str:
    """What keeps ``rig`` (with its :class:`~ldvtool.core.conditions.RigReport`) from sensing
    6 DOF: each failed condition of Sec. 2.2.1 with the beams concerned."""
    parts = []
    if not report.six_beams:
        ids = ", ".join(map(str, rig.ids))
        same = "".join(f"; beams {a} and {b} lie on one line" for a, b in report.overlapping)
        parts.append(
            f"six_beams fails: {report.n_distinct_beams} distinct beams ({ids}), at least 6 "
            f"needed{same}"
        )
    if not report.three_viewpoints:
        groups = "; ".join(
            f"beams {', '.join(map(str, m.beam_ids))}"
            for m in (*report.viewpoints, *report.crossings)
            if len(m.beam_ids) > 1
        )
        parts.append(
            f"three_viewpoints fails: the beams pass through {report.fewest_points} common "
            f"point(s), at least 3 needed" + (f" ({groups} meet)" if groups else "")
        )
    elif not report.non_collinear:
        parts.append(
            "non_collinear fails: the viewpoints of beams "
            + "; ".join(", ".join(map(str, v.beam_ids)) for v in report.viewpoints)
            + " lie on one line"
        )
    return "; ".join(parts) or "the beams are degenerate"


def rig_to_write(
    run: CalibrationRun, base: Rig | None, output: str | Path, *, partial: bool = False
) -> tuple[Rig, Any, list[str]]:
    """The rig a calibration writes to ``output``, its sensing report and the warnings.

    Without ``partial`` a beam that could not be fitted, or a rig that cannot sense 6 DOF
    (:func:`sensing_problems` says why), raises and nothing is to be written; with it, the
    fitted beams are written and each problem is a warning instead.

    Raises
    ------
    DatasetError
        As above (also with ``partial``, when no beam could be fitted).
    """
    from ldvtool.core.conditions import analyse_rig

    warnings = []
    if run.errors and (not partial or not run.beams):
        run.raise_for_errors()
    for err in run.errors:
        bid = getattr(err, "beam", None)
        detail = str(getattr(err, "detail", err))
        warnings.append(detail.replace(f"beam {bid}: ", f"beam {bid} is left out: ", 1))
    rig = run.rig(base)
    report = analyse_rig(rig)
    if not report.can_sense_6dof:
        why = (
            f"the calibrated beams cannot sense 6 DOF (rank(A) = {report.rank}): "
            + sensing_problems(rig, report)
        )
        if not partial:
            raise DatasetError(
                run.layout.root,
                f"{why}; nothing written to {output} (--partial writes it with a warning)",
            )
        warnings.append(why)
    return rig, report, warnings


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
    return calibrate_camera(
        layout.intrinsics_images,
        layout.root,
        layout.root / "intrinsics",
        board,
        workers=workers,
        progress=progress,
    )


def calibrate_camera(
    images: list[Path],
    root: Path,
    folder: Path,
    board: Board,
    *,
    workers: int | None,
    progress: Callable[[int, int], None] | None,
) -> tuple[CameraModel, IntrinsicsResult, list[ImageResult]]:
    """The intrinsics from chessboard ``images`` (of ``folder``, in dataset ``root``): the
    model, the calibration and every image's result."""
    jobs = [(analyse_intrinsics_image, (str(p), board)) for p in images]
    watch = BoardMisses(root, board)
    results = run_jobs(jobs, workers=workers, progress=progress, watch=watch)
    good = [r for r in results if r.ok and r.corners_px is not None]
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


def camera_images(root: str | Path) -> tuple[list[Path], str]:
    """The images to calibrate a camera alone from, and what they are: ``intrinsics/`` of a
    dataset, else every beam image of it, else the image files of a plain folder."""
    r = Path(root)
    if not r.is_dir():
        raise InputFileError(
            r, "no such folder" if not r.exists() else "is a file; expected a folder"
        )
    if (r / "intrinsics").is_dir():
        return folder_files(r / "intrinsics"), f"{r / 'intrinsics'}/"
    beams = sorted(d for d in r.glob("beam_*") if d.is_dir())
    if beams:
        layout = scan_dataset(r)
        files = [p for fs in layout.beams.values() for p in fs]
        return files, f"the beam images of {r} (no intrinsics/ folder)"
    files = [p for p in folder_files(r) if p.suffix.lower() in IMAGE_EXTENSIONS]
    if not files:
        raise InputFileError(r, "no image files: expected chessboard images, or a dataset")
    return files, f"{r}/"


def dataset_inputs(root: str | Path, *, camera_only: bool = False) -> dict[str, Path]:
    """Every file dataset ``root`` provides (its camera file, the images of ``intrinsics/`` and
    ``beam_*/``; with ``camera_only``, those of :func:`camera_images`), named for
    :func:`~ldvtool.io.atomic.check_outputs`: no output may replace one, even with ``--force``.
    Empty when ``root`` is not a dataset (the run then refuses it with its own message)."""
    r = Path(root)
    try:
        if camera_only:
            files = camera_images(r)[0]
        else:
            layout = scan_dataset(r)
            files = [p for fs in layout.beams.values() for p in fs] + layout.intrinsics_images
            files += [layout.camera_file] if layout.camera_file is not None else []
    except InputFileError:
        return {}
    return {f"the dataset's {p.relative_to(r)}": p for p in files}


def calibrate_camera_only(
    root: str | Path,
    board: Board,
    *,
    workers: int | None = None,
    progress: Callable[[str, int, int], None] | None = None,
) -> CalibrationRun:
    """Calibrate the camera alone (``ldvtool calibrate --camera-only``), from the images
    :func:`camera_images` picks; a run without beams."""
    files, what = camera_images(root)
    r = Path(root)
    camera, intr, results = calibrate_camera(
        files,
        r,
        files[0].parent,
        board,
        workers=workers,
        progress=None
        if progress is None
        else lambda done, total: progress("intrinsics", done, total),
    )
    camera = replace(camera, source=f"{camera.source} in {what}")
    return CalibrationRun(Layout(r, None, files, {}), board, camera, intr, results, [])


def calibrate_dataset(
    root: str | Path,
    board: Board,
    *,
    intrinsics_file: str | Path | None = None,
    fit: str = "robust",
    workers: int | None = None,
    progress: Callable[[str, int, int], None] | None = None,
    spot_override: Callable[[ImageResult], None] | None = None,
    on_camera: Callable[[CameraModel, IntrinsicsResult | None], None] | None = None,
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
    on_camera:
        Called with the intrinsics (and their calibration, if done here) as soon as they are
        known, before the beams' images are looked at (to save them whatever happens next).

    Raises
    ------
    InputFileError
        The dataset or the intrinsics cannot be read. Problems of single images and beams that
        cannot be fitted are in the returned run's ``errors`` instead.
    OptionError
        The board's distance from the camera shows a ``board.square_mm`` in the wrong unit
        (:class:`BoardDistance`).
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
    if on_camera is not None:
        on_camera(camera, intr)
    # a wrong --board stops the work once images of two beams have shown no such board, a
    # wrong --square once a few poses have been found
    misses = BoardMisses(layout.root, board, min_folders=min(2, len(layout.beams)))
    near = BoardDistance(board, camera)

    def watch(res: ImageResult) -> None:
        misses(res)
        near(res)

    results = run_jobs(jobs, workers=workers, progress=stage("beams"), watch=watch)
    near.check()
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
        covs = [r.point_covariance_mm2 for r in usable]
        if all(c is not None for c in covs):
            robust = propagated_fit(robust, P, np.array(covs))
            paper = None if paper is None else propagated_fit(paper, P, np.array(covs))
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
