"""Guided collection of the calibration images (``ldvtool capture``): judging frames, the
stages and the log. The run itself (the session going through the stages, resuming, the
command's options) is :mod:`ldvtool.calibration.capture_session`.

The capture fills a dataset in ``calibrate``'s layout (:mod:`ldvtool.calibration.dataset`):
``intrinsics/view_NNN.png`` when the camera's intrinsics are not known yet, then
``beam_<id>/img_NNN.png`` for each beam, with ``camera.yaml`` when the intrinsics were given and
``capture.yaml``, the log. Each frame is judged; a frame is kept when it passes every check,
and every rejected frame is logged with its reason.

Every frame gets a *quick look*, cheap enough for a live view (:func:`quick_look`):

- **board**: OpenCV's classic detector (with its fast check) on the image reduced to at most
  :data:`QUICK_SIDE_PX` px, else the sector-based one there;
- **sharpness**: the width of the board's edges, :func:`edge_blur_px`: across the middle of
  every side between two neighbouring inner corners, the 10 %-90 % rise of the grey level at
  full resolution, as the standard deviation of a Gaussian blur (rise / 2.563), median over
  the edges; a frame above :data:`MAX_EDGE_BLUR_PX`, or above :data:`MAX_EDGE_BLUR_SQUARES`
  of a square's side, is *blurred*;
- for a beam, the board's approximate pose and the depth z at which the beam (the running
  line fit, else the rig's nominal line) meets it: within :data:`DEPTH_STEP_MM` of a kept
  spot's depth is *depth already covered*;
- for the intrinsics, the view's position, size and skew in the image (as ROS's
  camera_calibration measures them, :func:`view_params`): a view nearer than
  :data:`MIN_VIEW_DISTANCE` (sum of the four differences) to a kept one, whose corners cover
  fewer than :data:`MIN_NEW_CELLS` new cells of the image, is *not new*.

A frame that passes is written (atomically, into the hidden ``.capture/`` folder) and judged
as ``calibrate`` will judge it, by the same functions (:func:`analyse_beam_image`: board,
pose, the spot model of :mod:`ldvtool.calibration.spot`): the board found, exactly one spot,
a pose that is not ambiguous (a board seen *face-on* fits two tilts), the spot's centre at
least :data:`EDGE_CLEARANCE_SIGMAS` spot radii (the fitted Gaussian's sigma) from every edge
of the printed squares, and a depth not yet covered. A kept image is then renamed into its
folder. A beam is done when it has :data:`MIN_BEAM_IMAGES` images and its running line fit
(the same robust fit as ``calibrate``) meets ``calibrate``'s own targets: a span of
:data:`~ldvtool.calibration.pipeline.MIN_SPAN_MM` along the beam and a direction known to
:data:`~ldvtool.calibration.pipeline.MAX_DIRECTION_SIGMA_DEG` (1 sigma).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ldvtool._arrays import FloatArray
from ldvtool.calibration.board import Board, BoardPose, square_px
from ldvtool.calibration.camera import CameraModel, calibrate_intrinsics
from ldvtool.calibration.dataset import (
    ImageResult,
)
from ldvtool.calibration.geometry import LineFit, fit_line_robust
from ldvtool.calibration.pipeline import MAX_DIRECTION_SIGMA_DEG, MIN_SPAN_MM, propagated_fit
from ldvtool.errors import InputFileError

#: The quick look searches the board on the image reduced to at most this side, px (the
#: classic detector with its fast check, then the sector-based one).
QUICK_SIDE_PX = 640
#: A frame whose board edges are blurred by more than this (Gaussian sigma, px) is rejected ...
MAX_EDGE_BLUR_PX = 2.0
#: ... or by more than this fraction of a square's side (the measure saturates near a sixth of
#: it, where the edges of neighbouring squares blur into each other).
MAX_EDGE_BLUR_SQUARES = 1.0 / 7.0
#: A Gaussian-blurred step rises from 10 % to 90 % over this many sigmas.
RISE_10_90_SIGMAS = 2.563
#: An intrinsics view this near a kept one (sum of the differences of :func:`view_params`) is
#: not new (ROS camera_calibration's rule).
MIN_VIEW_DISTANCE = 0.2
#: The image is split into this many cells (columns, rows) for the corners' coverage ...
COVERAGE_GRID = (6, 5)
#: ... and a view like a kept one is new all the same when its corners cover this many cells
#: that no kept view's do.
MIN_NEW_CELLS = 2
#: A spot this near (mm, depth z) to a kept one covers no new depth.
DEPTH_STEP_MM = 40.0
#: The quick look's depth check uses this fraction of :data:`DEPTH_STEP_MM` (its depth is
#: predicted, the full judgement's measured).
QUICK_DEPTH_FRACTION = 0.75
#: The spot's centre must be this many spot sigmas from the printed squares' edges.
EDGE_CLEARANCE_SIGMAS = 2.0
#: A beam image's board must be tilted by at least this from the line of sight (deg): seen
#: face-on, its two planar-PnP tilts fit almost equally well.
MIN_TILT_DEG = 10.0
#: A beam is done with at least this many images (and calibrate's targets met).
MIN_BEAM_IMAGES = 5
#: Intrinsics views kept by default.
DEFAULT_INTRINSICS_VIEWS = 12
#: The log's name in the dataset, and the hidden folder where candidates are judged.
LOG_NAME = "capture.yaml"
STAGING_NAME = ".capture"
LOG_FORMAT = "ldvtool-capture"
#: The log is saved at least this often while frames are rejected, s.
SAVE_INTERVAL_S = 2.0

#: The kinds of rejection (``Verdict.kind``).
REJECTIONS = (
    "no board",
    "blurred",
    "not new",
    "depth covered",
    "face-on",
    "no spot",
    "two spots",
    "spot on an edge",
    "other",
)


# --- measures ----------------------------------------------------------------------------------


def _reduced(gray: NDArray[np.uint8], side: int) -> tuple[NDArray[np.uint8], int]:
    import cv2

    f = max(1, math.ceil(max(gray.shape[:2]) / side))
    if f == 1:
        return gray, 1
    return cv2.resize(gray, None, fx=1 / f, fy=1 / f, interpolation=cv2.INTER_AREA), f  # type: ignore[return-value]


def quick_corners(gray: NDArray[np.uint8], board: Board) -> FloatArray | None:
    """(cols * rows, 2) approximate corners (px, full image) from a reduced image, or None."""
    import cv2

    small, f = _reduced(gray, QUICK_SIDE_PX)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
    ok, c = cv2.findChessboardCorners(small, board.pattern_size, flags=flags)
    if not ok or c is None:
        ok, c = cv2.findChessboardCornersSB(
            small, board.pattern_size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE
        )
        if not ok or c is None:
            return None
    corners = np.asarray(c, dtype=np.float64).reshape(-1, 2)
    return (corners + 0.5) * f - 0.5


def edge_blur_px(gray: NDArray[np.uint8], corners_px: FloatArray, board: Board) -> float:
    """The board's edge blur (Gaussian sigma, px) from the 10 %-90 % rise across its edges.

    Parameters
    ----------
    gray:
        (H, W) 8-bit image.
    corners_px:
        (cols * rows, 2) the inner corners (approximate is enough: within a pixel or two).

    Returns
    -------
    The median over the edges between neighbouring corners (NaN when none can be measured).
    """
    import cv2

    grid = corners_px.reshape(board.rows, board.cols, 2)
    a = np.concatenate([grid[:, :-1].reshape(-1, 2), grid[:-1, :].reshape(-1, 2)])
    b = np.concatenate([grid[:, 1:].reshape(-1, 2), grid[1:, :].reshape(-1, 2)])
    if len(a) > 48:  # enough edges for a median
        pick = np.linspace(0, len(a) - 1, 48).astype(int)
        a, b = a[pick], b[pick]
    d = b - a
    side = np.linalg.norm(d, axis=1)
    ok = side > 4
    a, d, side = a[ok], d[ok], side[ok]
    if len(a) == 0:
        return math.nan
    along = d / side[:, None]
    normal = np.column_stack([-along[:, 1], along[:, 0]])
    mid = a + 0.5 * d
    step = 0.25
    s = np.arange(-0.35, 0.35 + 1e-9, step / float(np.median(side)))  # in sides
    offsets = (-0.15, 0.0, 0.15)  # three parallel profiles per edge, averaged
    E, S = len(a), len(s)
    px = np.zeros((len(offsets), E, S), dtype=np.float32)
    py = np.zeros_like(px)
    for k, o in enumerate(offsets):
        base = mid + o * d
        px[k] = base[:, None, 0] + s[None, :] * side[:, None] * normal[:, None, 0]
        py[k] = base[:, None, 1] + s[None, :] * side[:, None] * normal[:, None, 1]
    vals = cv2.remap(
        gray,
        px.reshape(-1, S),
        py.reshape(-1, S),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    prof = vals.astype(np.float64).reshape(len(offsets), E, S).mean(axis=0)
    n_end = max(2, S // 6)
    lo_side = prof[:, :n_end].mean(axis=1)
    hi_side = prof[:, -n_end:].mean(axis=1)
    contrast = hi_side - lo_side
    widths = []
    ds_px = s[1] - s[0]
    for e in range(E):
        c = contrast[e]
        if abs(c) < 20:  # no clear edge (a spot, a reflection)
            continue
        p = (prof[e] - lo_side[e]) / c
        centre = S // 2
        # the crossings nearest the middle, walking outwards
        i10 = next((i for i in range(centre, 0, -1) if p[i - 1] <= 0.1 < p[i]), None)
        i90 = next((i for i in range(centre, S - 1) if p[i] < 0.9 <= p[i + 1]), None)
        if i10 is None or i90 is None:
            continue
        x10 = i10 - 1 + (0.1 - p[i10 - 1]) / max(p[i10] - p[i10 - 1], 1e-9)
        x90 = i90 + (0.9 - p[i90]) / max(p[i90 + 1] - p[i90], 1e-9)
        widths.append((x90 - x10) * ds_px * side[e])
    if not widths:
        return math.nan
    return float(np.median(widths)) / RISE_10_90_SIGMAS


def view_params(corners_px: FloatArray, board: Board, image_size: tuple[int, int]) -> FloatArray:
    """(4,) a view's x, y, size and skew in [0, 1], as ROS's camera_calibration measures them:
    the board's centre across the image (less its size), the square root of its outline's area
    over the image's, and how far the angle at its top-right corner is from 90 degrees (2 x
    the difference in radians, at most 1)."""
    w, h = image_size
    c = corners_px.reshape(board.rows, board.cols, 2)
    ul, ur, dr, dl = c[0, 0], c[0, -1], c[-1, -1], c[-1, 0]
    quad = np.array([ul, ur, dr, dl])
    x, y = quad[:, 0], quad[:, 1]
    area = 0.5 * abs(float(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1))))
    border = math.sqrt(area)
    mx, my = float(corners_px[:, 0].mean()), float(corners_px[:, 1].mean())
    p_x = min(1.0, max(0.0, (mx - border / 2) / max(w - border, 1.0)))
    p_y = min(1.0, max(0.0, (my - border / 2) / max(h - border, 1.0)))
    p_size = math.sqrt(area / (w * h))
    u, v = ul - ur, dr - ur
    ang = math.acos(float(np.clip(u @ v / (np.linalg.norm(u) * np.linalg.norm(v)), -1, 1)))
    skew = min(1.0, 2.0 * abs(math.pi / 2 - ang))
    return np.array([p_x, p_y, p_size, skew])


def spot_edge_clearance(
    point_mm: FloatArray, pose: BoardPose, board: Board
) -> tuple[float, tuple[float, float]]:
    """The spot's distance (mm, on the board) from the nearest edge of the printed squares,
    and its board coordinates (u, v), mm."""
    u, v, _ = pose.R_cam_board.T @ (np.asarray(point_mm) - pose.t_cam_board_mm)
    sq = board.square_mm
    ku = np.clip(np.round(u / sq), -1, board.cols)
    kv = np.clip(np.round(v / sq), -1, board.rows)
    return float(min(abs(u - ku * sq), abs(v - kv * sq))), (float(u), float(v))


def board_tilt_deg(pose: BoardPose, board: Board) -> float:
    """Angle (deg) between the board's normal and the line of sight to its centre."""
    centre = pose.R_cam_board @ board.object_points().mean(axis=0) + pose.t_cam_board_mm
    c = float(abs(pose.normal_cam @ centre) / np.linalg.norm(centre))
    return math.degrees(math.acos(min(1.0, c)))


def mm_per_px(res: ImageResult, board: Board) -> float:
    assert res.corners_px is not None
    return board.square_mm / square_px(res.corners_px, board)


# --- what a frame gave ----------------------------------------------------------------------


@dataclass
class Look:
    """The quick look at a frame.

    Attributes
    ----------
    corners_px:
        (cols * rows, 2) approximate corners, px, or None (no board).
    blur_px:
        Edge blur, Gaussian sigma, px (NaN without a board).
    pose:
        The board's approximate pose (beam stages).
    depth_mm:
        The depth z (mm) at which the beam is predicted to meet the board (beam stages).
    params:
        (4,) :func:`view_params` (intrinsics).
    """

    corners_px: FloatArray | None = None
    blur_px: float = math.nan
    pose: BoardPose | None = None
    depth_mm: float = math.nan
    params: FloatArray | None = None


@dataclass
class Verdict:
    """What became of one frame.

    Attributes
    ----------
    frame, t_s:
        The frame's index and time (s).
    stage:
        ``intrinsics`` or ``beam <id>``.
    kept:
        The file it was kept as (relative to the dataset), or None.
    kind, reason:
        The kind of rejection (:data:`REJECTIONS`) and the reason in words; None when kept.
    full:
        True when the frame was judged in full (written and analysed as calibrate does).
    look:
        The quick look.
    result:
        The full analysis, when there was one.
    """

    frame: int
    t_s: float
    stage: str
    kept: str | None = None
    kind: str | None = None
    reason: str | None = None
    full: bool = False
    look: Look = field(default_factory=Look)
    result: ImageResult | None = None


def problem_kind(problem: str) -> str:
    if problem.startswith("chessboard"):
        return "no board"
    if "laser spots found" in problem:
        return "two spots"
    if problem.startswith("no laser spot"):
        return "no spot"
    return "other"


# --- stages ------------------------------------------------------------------------------------


@dataclass
class IntrinsicsStage:
    """The camera's intrinsics: chessboard views until ``target`` are kept.

    Attributes
    ----------
    target:
        Views to keep.
    files, corners, params:
        The kept views: file (relative), (cols * rows, 2) corners, :func:`view_params`.
    rms_px:
        The running calibration's RMS reprojection error, px (NaN under 3 views).
    camera:
        The running calibration (None under 3 views).
    """

    target: int
    files: list[str] = field(default_factory=list)
    corners: list[FloatArray] = field(default_factory=list)
    params: list[FloatArray] = field(default_factory=list)
    rms_px: float = math.nan
    camera: CameraModel | None = None
    image_size: tuple[int, int] | None = None

    name = "intrinsics"

    @property
    def done(self) -> bool:
        return len(self.files) >= self.target

    def coverage(self) -> NDArray[np.bool_]:
        """(rows, cols) of :data:`COVERAGE_GRID`: True for the image cells that hold a corner of
        a kept view."""
        nx, ny = COVERAGE_GRID
        cells = np.zeros((ny, nx), dtype=bool)
        if self.image_size is None:
            return cells
        w, h = self.image_size
        for c in self.corners:
            ix = np.clip((c[:, 0] / w * nx).astype(int), 0, nx - 1)
            iy = np.clip((c[:, 1] / h * ny).astype(int), 0, ny - 1)
            cells[iy, ix] = True
        return cells

    def new_cells(self, corners_px: FloatArray) -> int:
        """Cells of :data:`COVERAGE_GRID` that the corners (N, 2) px would cover anew."""
        if self.image_size is None:
            return 0
        nx, ny = COVERAGE_GRID
        w, h = self.image_size
        ix = np.clip((corners_px[:, 0] / w * nx).astype(int), 0, nx - 1)
        iy = np.clip((corners_px[:, 1] / h * ny).astype(int), 0, ny - 1)
        mine = np.zeros((ny, nx), dtype=bool)
        mine[iy, ix] = True
        return int((mine & ~self.coverage()).sum())

    def not_new(self, corners_px: FloatArray, params: FloatArray) -> str | None:
        """Why a view adds nothing (None when it does): it is within :data:`MIN_VIEW_DISTANCE`
        of a kept view and covers fewer than :data:`MIN_NEW_CELLS` new cells of the image."""
        dist, like = self.nearest(params)
        if dist >= MIN_VIEW_DISTANCE:
            return None
        cells = self.new_cells(corners_px)
        if cells >= MIN_NEW_CELLS:
            return None
        return (
            f"not new: the view is like {like} (distance {dist:.2f}, at least "
            f"{MIN_VIEW_DISTANCE:g}) and covers {cells} new cell(s) of the image (at least "
            f"{MIN_NEW_CELLS}): move or tilt the board"
        )

    def nearest(self, params: FloatArray) -> tuple[float, str | None]:
        if not self.params:
            return math.inf, None
        d = [float(np.abs(params - p).sum()) for p in self.params]
        k = int(np.argmin(d))
        return d[k], self.files[k]

    def add(self, file: str, corners: FloatArray, params: FloatArray, board: Board) -> None:
        self.files.append(file)
        self.corners.append(corners)
        self.params.append(params)
        if len(self.files) >= 3 and self.image_size is not None:
            try:
                intr = calibrate_intrinsics(board.object_points(), self.corners, self.image_size)
            except Exception:  # a degenerate set of views so far: more views will do
                return
            self.camera, self.rms_px = intr.camera, intr.camera.rms_px

    def status(self) -> str:
        cov = self.coverage()
        rms = "" if math.isnan(self.rms_px) else f", reprojection RMS {self.rms_px:.3f} px"
        return (
            f"{len(self.files)}/{self.target} views, image coverage {cov.mean():.0%}"
            f" ({int(cov.sum())}/{cov.size} cells){rms}"
        )

    def advice(self, look: Look | None = None) -> str:
        if self.done:
            return "the camera views are complete"
        cov = self.coverage()
        if self.params:
            P = np.array(self.params)
            if P[:, 3].max() < 0.3:
                return "tilt the board more (30 degrees or more) for the next views"
            if P[:, 2].max() < 0.4:
                return "bring the board closer: let it fill half the image"
        if cov.any() and not cov.all():
            ny, nx = cov.shape
            iy, ix = np.argwhere(~cov)[0]
            v = "top" if iy < ny / 3 else ("bottom" if iy >= 2 * ny / 3 else "middle")
            hz = "left" if ix < nx / 3 else ("right" if ix >= 2 * nx / 3 else "centre")
            return f"move the board towards the {v} {hz} of the image, tilted another way"
        return "show the board in a new place or tilt of the image"


@dataclass
class BeamStage:
    """One beam: images at new depths until calibrate's targets are met.

    Attributes
    ----------
    id:
        The beam id.
    nominal_point_mm, nominal_direction:
        (3,), (3,) the rig's line (mm, camera frame), used until two spots are kept.
    files, points_mm, covariances_mm2:
        The kept images (relative), their spots' 3-D points (K, 3) mm and the points' (3, 3)
        covariances, mm^2 (None where unknown).
    fit:
        The running line fit, as calibrate fits it (None under two spots).
    """

    id: int
    nominal_point_mm: FloatArray
    nominal_direction: FloatArray
    files: list[str] = field(default_factory=list)
    points_mm: list[FloatArray] = field(default_factory=list)
    covariances_mm2: list[FloatArray | None] = field(default_factory=list)
    fit: LineFit | None = None
    skipped: bool = False
    aimed: dict[str, Any] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return f"beam {self.id}"

    def line(self) -> tuple[FloatArray, FloatArray]:
        if self.fit is not None:
            return self.fit.point_mm, self.fit.direction
        return self.nominal_point_mm, self.nominal_direction

    @property
    def depths_mm(self) -> list[float]:
        return [float(p[2]) for p in self.points_mm]

    @property
    def span_mm(self) -> float:
        return self.fit.span_mm if self.fit is not None else 0.0

    @property
    def sigma_deg(self) -> float:
        return self.fit.direction_sigma_deg if self.fit is not None else math.inf

    def used(self) -> int:
        """Spots on the line: the kept ones less those the robust fit rejects as outliers."""
        if self.fit is None:
            return len(self.files)
        return int(self.fit.n_used)

    @property
    def done(self) -> bool:
        return (
            self.used() >= MIN_BEAM_IMAGES
            and self.span_mm >= MIN_SPAN_MM
            and self.sigma_deg <= MAX_DIRECTION_SIGMA_DEG
        )

    def covering(self, depth_mm: float, within_mm: float) -> tuple[str, float] | None:
        """The kept image whose spot is within ``within_mm`` of ``depth_mm``, and its depth."""
        for f, z in zip(self.files, self.depths_mm, strict=True):
            if abs(z - depth_mm) < within_mm:
                return f, z
        return None

    def predicted_depth(self, pose: BoardPose) -> float:
        """Depth z (mm) where the current line meets the board plane of ``pose``."""
        o, d = self.line()
        n = pose.normal_cam
        den = float(n @ d)
        if abs(den) < 1e-6:
            return math.nan
        k = float(n @ (pose.t_cam_board_mm - o)) / den
        return float(o[2] + k * d[2])

    def add(
        self, file: str, point_mm: FloatArray, covariance_mm2: FloatArray | None = None
    ) -> None:
        """Keep a spot: ``point_mm`` (3,) and its (3, 3) covariance (mm^2) when known; the line
        is refitted as calibrate fits it (robust fit, covariance propagated from the points')."""
        self.files.append(file)
        self.points_mm.append(np.asarray(point_mm, dtype=np.float64))
        self.covariances_mm2.append(covariance_mm2)
        if len(self.points_mm) < 2:
            return
        P = np.array(self.points_mm)
        try:
            fit = fit_line_robust(P)
        except ValueError:
            self.fit = None
            return
        if all(c is not None for c in self.covariances_mm2):
            fit = propagated_fit(fit, P, np.array(self.covariances_mm2))
        self.fit = fit

    def status(self) -> str:
        sig = "-" if not math.isfinite(self.sigma_deg) else f"{self.sigma_deg:.3f}"
        off = len(self.files) - self.used()
        return (
            f"{self.used()}/{MIN_BEAM_IMAGES} images"
            + (f" ({off} more off the line)" if off else "")
            + f", span {self.span_mm:.0f}/{MIN_SPAN_MM:.0f} mm, sigma dir {sig}/"
            f"{MAX_DIRECTION_SIGMA_DEG:g} deg"
        )

    def next_depth_mm(self) -> float | None:
        """The depth z (mm) to show the board at next (None when done)."""
        if self.done:
            return None
        z = sorted(self.depths_mm)
        if not z:
            return None
        step = 1.5 * DEPTH_STEP_MM
        if self.span_mm < MIN_SPAN_MM or len(z) < 2:
            return z[-1] + step
        gaps = np.diff(z)
        k = int(np.argmax(gaps))
        if gaps[k] >= 2 * DEPTH_STEP_MM:
            return 0.5 * (z[k] + z[k + 1])
        return z[-1] + step

    def advice(self, look: Look | None = None) -> str:
        if self.done:
            return f"beam {self.id} is complete"
        if not self.files:
            return (
                f"hold the board across beam {self.id}, its spot inside a square, the board "
                "tilted by 20 degrees or more"
            )
        target = self.next_depth_mm()
        now = look.depth_mm if look is not None and math.isfinite(look.depth_mm) else None
        ref = now if now is not None else self.depths_mm[-1]
        if target is None:  # pragma: no cover - done handled above
            return ""
        dz = target - ref
        along = dz / max(abs(float(self.line()[1][2])), 1e-3)
        way = (
            "further along the beam (away from the camera)"
            if dz > 0
            else ("back along the beam (towards the camera)")
        )
        more = max(0, MIN_BEAM_IMAGES - self.used())
        extra = f"; {more} more image(s) needed" if more else ""
        return f"move the board ~{abs(along):.0f} mm {way}, to z ~{target:.0f} mm{extra}"


# --- the log --------------------------------------------------------------------------------


class CaptureLog:
    """``capture.yaml``: what was captured, how, and why every rejected frame was rejected.

    Rejections of one stage and kind in consecutive frames are one entry (first and last
    frame, count, the first and last reasons), so that a long live run stays readable.
    """

    def __init__(self, path: Path, doc: dict[str, Any]) -> None:
        self.path = path
        self.doc = doc
        self.last_save = 0.0

    def reject(self, v: Verdict) -> None:
        rej = self.doc.setdefault("rejected", [])
        last = rej[-1] if rej else None
        if (
            last is not None
            and last["stage"] == v.stage
            and last["kind"] == v.kind
            and last["frames"][1] == v.frame - 1
            and last.get("run") == len(self.doc["runs"])
        ):
            last["frames"][1] = v.frame
            last["count"] += 1
            last["last_reason"] = v.reason
            return
        rej.append(
            {
                "run": len(self.doc["runs"]),
                "stage": v.stage,
                "kind": v.kind,
                "frames": [v.frame, v.frame],
                "count": 1,
                "t_s": round(v.t_s, 3),
                "reason": v.reason,
            }
        )

    def save(self, force: bool = True) -> None:
        now = time.monotonic()
        if not force and now - self.last_save < SAVE_INTERVAL_S:
            return
        import yaml

        from ldvtool.io.atomic import write_text_atomic
        from ldvtool.io.provenance import utc_now

        self.doc["updated_utc"] = utc_now()
        text = "# ldvtool capture log: the images kept, the camera and galvo settings, and why\n"
        text += "# every rejected frame was rejected\n"
        text += yaml.safe_dump(plain(self.doc), sort_keys=False, width=100)
        write_text_atomic(self.path, text)
        self.last_save = now


def plain(value: Any) -> Any:
    if isinstance(value, dict):  # beam ids stay numbers
        return {k if isinstance(k, int) else str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def read_log(path: Path, board: Board) -> dict[str, Any]:
    """Read a capture's log for ``--resume``; :class:`InputFileError` when it is not one or
    was made with another board."""
    from ldvtool.io.calibration import load_yaml_text

    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputFileError(path, f"cannot read: {exc.strerror or exc}") from None
    doc = load_yaml_text(text, path)
    if not isinstance(doc, dict) or doc.get("format") != LOG_FORMAT:
        raise InputFileError(path, f"not a capture log (format: {LOG_FORMAT} expected)")
    b = doc.get("board")
    if not isinstance(b, dict):
        raise InputFileError(path, "board: missing")
    theirs = (b.get("cols"), b.get("rows"), b.get("square_mm"))
    if theirs != (board.cols, board.rows, board.square_mm):
        raise InputFileError(
            path.parent,
            f"holds images of a {b.get('cols')}x{b.get('rows')} board of {b.get('square_mm')} mm "
            f"squares (board: in {path.name}), not of --board {board} --square "
            f"{board.square_mm:g}: resume it with that board, or capture into a new folder",
        )
    return doc
