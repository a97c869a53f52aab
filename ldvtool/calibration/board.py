"""The chessboard: its geometry, its detection in an image and its pose (planar PnP).

Board coordinates (mm): the first inner corner OpenCV reports is the origin, x along a row of
corners, y down the columns, z = 0 on the board, the board's normal along +z (away from the
camera when the board faces it). ``--board COLSxROWS`` counts inner corners, as OpenCV's pattern
size does: COLS corners per row, ROWS rows. The printed board has (COLS + 1) x (ROWS + 1)
squares.

The pose ``(R_cam_board, t_cam_board_mm)`` maps board coordinates to camera coordinates
(OpenCV's rvec/tvec). Planar PnP has a two-fold ambiguity (two tilts of the board explain the
corners almost equally well when perspective is weak); :func:`board_pose` keeps both IPPE
solutions and flags the pose as ambiguous when the second explains the corners nearly as well.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ldvtool._arrays import FloatArray
from ldvtool.calibration.camera import CameraModel, project_points
from ldvtool.errors import OptionError

#: Images larger than this (px, longest side) are searched at a reduced scale first.
DETECT_MAX_SIDE_PX = 800
#: The pose is ambiguous when the other IPPE solution's RMS error is below this multiple ...
AMBIGUITY_RATIO = 1.5
#: ... of the best one's (or within this many px of it).
AMBIGUITY_MARGIN_PX = 0.05
#: Corners whose reprojection error exceeds this multiple of the median (and 0.5 px) are dropped
#: from the pose (a laser spot on a corner moves it).
CORNER_OUTLIER_RATIO = 4.0


@dataclass(frozen=True)
class Board:
    """A chessboard target.

    Its frame, the board frame: the origin at the first inner corner OpenCV reports, x along a
    row of corners, y from row to row, z = 0 on the printed face, in mm
    (:meth:`object_points`); a pose ``(R_cam_board, t_cam_board_mm)`` maps it into the camera's
    frame.

    Attributes
    ----------
    cols, rows:
        Inner corners per row and number of rows (OpenCV's pattern size ``(cols, rows)``).
    square_mm:
        Side of a square, mm.
    """

    cols: int
    rows: int
    square_mm: float

    @property
    def pattern_size(self) -> tuple[int, int]:
        return (self.cols, self.rows)

    @property
    def n_corners(self) -> int:
        return self.cols * self.rows

    def object_points(self) -> FloatArray:
        """(cols * rows, 3) the inner corners in board coordinates, mm, in OpenCV's order."""
        yy, xx = np.mgrid[0 : self.rows, 0 : self.cols]
        pts = np.zeros((self.n_corners, 3))
        pts[:, 0] = xx.ravel() * self.square_mm
        pts[:, 1] = yy.ravel() * self.square_mm
        return pts

    def outline_mm(self, margin_squares: float = 1.0) -> FloatArray:
        """(4, 3) corners of the printed squares' area (one square beyond the inner corners)."""
        s = self.square_mm * margin_squares
        x1 = (self.cols - 1) * self.square_mm + s
        y1 = (self.rows - 1) * self.square_mm + s
        return np.array([[-s, -s, 0], [x1, -s, 0], [x1, y1, 0], [-s, y1, 0]], dtype=np.float64)

    def __str__(self) -> str:
        return f"{self.cols}x{self.rows}"


# --- the printed pattern as a camera sees it ------------------------------------------------


def sample_footprint(u_mm: FloatArray, v_mm: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Board mm of u and of v spanned by one sample of a grid (H, W) of board coordinates.

    The norm of each coordinate's gradient over the grid; ``inf`` where it is not defined (a
    single row or column, or a zero gradient), which makes the sample take the local value.
    """
    if min(u_mm.shape) < 2:
        inf = np.full(u_mm.shape, np.inf)
        return inf, inf.copy()
    gu = np.hypot(*np.gradient(u_mm))
    gv = np.hypot(*np.gradient(v_mm))
    return np.where(gu > 0, gu, np.inf), np.where(gv > 0, gv, np.inf)


def box_stripes(u: FloatArray, g: FloatArray, period: float) -> FloatArray:
    """``(-1)^floor(u / period)`` averaged over a box of width ``g`` (same units) centred on u.

    Exact across the nearest boundary while the box is narrower than a stripe.
    """
    k = np.floor(u / period)
    sign = 1.0 - 2.0 * (k.astype(np.int64) & 1)
    d = np.minimum(u - k * period, (k + 1) * period - u)  # distance to the nearest boundary
    return np.asarray(sign * np.minimum(1.0, 2.0 * d / g))


def box_inside(u: FloatArray, g: FloatArray, lo: float, hi: float) -> FloatArray:
    """Fraction of a box of width ``g`` centred on ``u`` that lies inside ``[lo, hi]``."""
    return np.asarray(np.clip(0.5 + np.minimum(u - lo, hi - u) / g, 0.0, 1.0))


def printed_pattern(
    u_mm: FloatArray, v_mm: FloatArray, gu_mm: FloatArray, gv_mm: FloatArray, board: Board
) -> tuple[FloatArray, FloatArray]:
    """The checker averaged over each sample's footprint (see :func:`sample_footprint`).

    Returns ``(checker, in_squares)``, both shaped like ``u_mm``: the checker in [-1, 1], +1 on
    squares whose index parity is even (such as the one between the first four inner corners),
    and the fraction of the sample on the printed squares (the rest is margin). Each
    coordinate's stripes are box-averaged separately, which is exact along edges and symmetric
    about the corners, so that edges and corners stay where the print puts them.
    """
    sq = board.square_mm
    checker = box_stripes(u_mm, gu_mm, sq) * box_stripes(v_mm, gv_mm, sq)
    in_squares = box_inside(u_mm, gu_mm, -sq, board.cols * sq) * box_inside(
        v_mm, gv_mm, -sq, board.rows * sq
    )
    return checker, in_squares


def parse_board(text: str, square_mm: float) -> Board:
    """``"9x6"`` and the square size (mm) to a :class:`Board`; :class:`OptionError` if invalid."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX*,]\s*(\d+)\s*", text or "")
    if not m:
        raise OptionError(f"--board must be COLSxROWS inner corners, e.g. 9x6; got {text!r}")
    cols, rows = int(m.group(1)), int(m.group(2))
    if cols < 3 or rows < 3:
        raise OptionError(f"--board {text}: at least 3 x 3 inner corners are needed")
    if not (math.isfinite(square_mm) and square_mm > 0):
        raise OptionError(f"--square must be a positive number of mm, got {square_mm}")
    return Board(cols, rows, float(square_mm))


@dataclass(frozen=True)
class Detection:
    """Chessboard corners found in an image.

    Attributes
    ----------
    corners_px:
        (cols * rows, 2) corner pixels in OpenCV's order.
    method:
        ``"sector"`` (findChessboardCornersSB) or ``"classic"`` (findChessboardCorners plus
        cornerSubPix).
    """

    corners_px: FloatArray
    method: str


def reduced_for_detection(gray: NDArray[np.uint8]) -> tuple[NDArray[np.uint8], int]:
    """The grey image (H, W) reduced by the smallest integer factor f that brings its longest
    side to :data:`DETECT_MAX_SIDE_PX` at most (area averaging), and f (1: the image itself).

    A corner found at ``p`` in the reduced image is at ``(p + 0.5) f - 0.5`` in the original.
    """
    import cv2

    f = max(1, math.ceil(max(gray.shape[:2]) / DETECT_MAX_SIDE_PX))
    if f == 1:
        return gray, 1
    small = cv2.resize(gray, None, fx=1.0 / f, fy=1.0 / f, interpolation=cv2.INTER_AREA)
    return small, f  # type: ignore[return-value]


def detect_corners(gray: NDArray[np.uint8], board: Board) -> Detection | None:
    """Find the board's inner corners in an 8-bit grey image (H, W); None when not found.

    The sector-based detector (``findChessboardCornersSB``) runs first, on a reduced copy of a
    large image, its corners refined by ``cornerSubPix`` at full resolution; the classic
    detector with ``cornerSubPix`` refinement is the fallback.
    """
    import cv2

    small, f = reduced_for_detection(gray)
    pattern = board.pattern_size
    ok, c = cv2.findChessboardCornersSB(small, pattern, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
    if ok:
        corners = np.asarray(c, dtype=np.float64).reshape(-1, 2)
        if f > 1:
            corners = (corners + 0.5) * f - 0.5
        # cornerSubPix in every case: the sector detector's own corners are biased by a few
        # hundredths of a pixel (measured on rendered boards)
        return Detection(_subpix(gray, corners, board), "sector")
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    ok, c = cv2.findChessboardCorners(small, pattern, flags=flags)
    if not ok or c is None:
        return None
    corners = np.asarray(c, dtype=np.float64).reshape(-1, 2)
    if f > 1:
        corners = (corners + 0.5) * f - 0.5
    return Detection(_subpix(gray, corners, board), "classic")


def square_px(corners: FloatArray, board: Board) -> float:
    """Median side of a square (px) between detected corners (cols * rows, 2)."""
    grid = corners.reshape(board.rows, board.cols, 2)
    dx = np.linalg.norm(np.diff(grid, axis=1), axis=2)
    dy = np.linalg.norm(np.diff(grid, axis=0), axis=2)
    return float(np.median(np.concatenate([dx.ravel(), dy.ravel()])))


def _sector_on_crop(gray: NDArray[np.uint8], board: Board, approx: FloatArray) -> FloatArray | None:
    import cv2

    sq = square_px(approx, board)
    pad = int(2.0 * sq) + 8
    h, w = gray.shape[:2]
    x0 = max(0, int(approx[:, 0].min()) - pad)
    y0 = max(0, int(approx[:, 1].min()) - pad)
    x1 = min(w, int(approx[:, 0].max()) + pad + 1)
    y1 = min(h, int(approx[:, 1].max()) + pad + 1)
    if x1 - x0 < 16 or y1 - y0 < 16:
        return None
    crop = np.ascontiguousarray(gray[y0:y1, x0:x1])
    ok, c = cv2.findChessboardCornersSB(
        crop, board.pattern_size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE
    )
    if not ok:
        return None
    corners = np.asarray(c, dtype=np.float64).reshape(-1, 2) + np.array([x0, y0])
    return in_order_of(corners, approx, board)


def in_order_of(corners: FloatArray, approx: FloatArray, board: Board) -> FloatArray | None:
    """``corners`` (cols * rows, 2) in the order of ``approx`` (the same board, for example in
    the previous frame), reversed if the detector started from the opposite corner; None when
    neither order is within half a square of ``approx``."""
    sq = square_px(approx, board)
    for c in (corners, corners[::-1]):
        if np.median(np.linalg.norm(c - approx, axis=1)) <= 0.5 * sq:
            return np.asarray(c)
    return None


def detect_corners_near(
    gray: NDArray[np.uint8], board: Board, approx_px: FloatArray
) -> Detection | None:
    """The board's corners near ``approx_px`` (cols * rows, 2), for example where they were in
    the previous frame of a sequence: the sector-based detector on a crop around them (a few
    times faster than on the whole image), ``cornerSubPix``, in the order of ``approx_px``;
    None when the board is not found there."""
    corners = _sector_on_crop(gray, board, np.asarray(approx_px, dtype=np.float64))
    if corners is None:
        return None
    return Detection(_subpix(gray, corners, board), "sector")


def _subpix(gray: NDArray[np.uint8], corners: FloatArray, board: Board) -> FloatArray:
    import cv2

    sq = square_px(corners, board)
    half = int(max(2, min(11, round(sq / 4))))
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-3)
    c = corners.astype(np.float32).reshape(-1, 1, 2)
    out = cv2.cornerSubPix(gray, c, (half, half), (-1, -1), criteria)
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


def probe_board_size(gray: NDArray[np.uint8], board: Board) -> tuple[int, int] | None:
    """The inner-corner count (cols, rows) of a chessboard in the image when it is not
    ``board``'s, or None. Used only to explain a failed detection: the sector-based detector
    is asked for any board of at least 3 x 3 corners and reports the size it found."""
    import cv2

    small, _ = reduced_for_detection(gray)
    flags = cv2.CALIB_CB_LARGER | cv2.CALIB_CB_NORMALIZE_IMAGE
    try:
        ok, _, meta = cv2.findChessboardCornersSBWithMeta(small, (3, 3), flags)
    except cv2.error:  # pragma: no cover
        return None
    if not ok or meta is None:
        return None
    a, b = sorted(np.asarray(meta).shape[:2], reverse=True)
    size = (a, b) if board.cols >= board.rows else (b, a)
    return None if size == board.pattern_size else (int(size[0]), int(size[1]))


@dataclass(frozen=True)
class BoardPose:
    """The board's pose in the camera frame.

    Attributes
    ----------
    R_cam_board:
        (3, 3) rotation, board to camera.
    t_cam_board_mm:
        (3,) the board origin in the camera frame, mm.
    rms_px:
        RMS reprojection error of the corners used, px.
    ambiguous:
        True when the other planar-PnP solution explains the corners nearly as well.
    alternative_rms_px:
        RMS error of the other IPPE solution, px.
    corners_used:
        (cols * rows,) False for corners left out as outliers (for example under the spot).
    covariance:
        (6, 6) covariance of ``(rvec, t_cam_board_mm)`` (rad, mm) from the corners used, their
        errors taken as independent with the variance of their residuals; None when unknown.
    """

    R_cam_board: FloatArray
    t_cam_board_mm: FloatArray
    rms_px: float
    ambiguous: bool
    alternative_rms_px: float
    corners_used: NDArray[np.bool_]
    covariance: FloatArray | None = None

    @property
    def rvec(self) -> FloatArray:
        import cv2

        r, _ = cv2.Rodrigues(self.R_cam_board)
        return np.asarray(r, dtype=np.float64).reshape(3)

    @property
    def normal_cam(self) -> FloatArray:
        """(3,) the board normal in the camera frame (``R [0 0 1]^T``)."""
        return np.asarray(self.R_cam_board[:, 2], dtype=np.float64)

    def to_dict(self) -> dict[str, object]:
        return {
            "rvec": self.rvec.tolist(),
            "t_cam_board_mm": self.t_cam_board_mm.tolist(),
            "rms_px": self.rms_px,
            "ambiguous": self.ambiguous,
            "alternative_rms_px": self.alternative_rms_px,
        }


def board_pose(corners_px: ArrayLike, board: Board, camera: CameraModel) -> BoardPose:
    """Planar PnP (IPPE, then Levenberg-Marquardt refinement) of detected corners.

    Parameters
    ----------
    corners_px:
        (cols * rows, 2) detected corners, px.
    board:
        The board (object points in mm).
    camera:
        Intrinsics.

    Raises
    ------
    ValueError
        PnP fails.
    """
    import cv2

    obj = board.object_points()
    img = np.asarray(corners_px, dtype=np.float64).reshape(-1, 2)
    used = np.ones(len(obj), dtype=bool)
    for _round in range(2):
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(
            obj[used], img[used], camera.matrix, camera.distortion, flags=cv2.SOLVEPNP_IPPE
        )
        if n < 1:
            raise ValueError("planar PnP found no pose for the board")
        sols = []
        for k in range(n):
            r, t = cv2.solvePnPRefineLM(
                obj[used], img[used], camera.matrix, camera.distortion, rvecs[k], tvecs[k]
            )
            px = project_points(obj, camera, r, t)
            e = np.linalg.norm(px - img, axis=1)
            sols.append((float(np.sqrt(np.mean(e[used] ** 2))), r, t, e))
        sols.sort(key=lambda s: s[0])
        rms, r, t, e = sols[0]
        med = float(np.median(e[used]))
        bad = used & (e > max(CORNER_OUTLIER_RATIO * med, 0.5))
        if not bad.any() or (used & ~bad).sum() < max(4, len(obj) // 2):
            break
        used = used & ~bad
    R, _ = cv2.Rodrigues(np.asarray(r, dtype=np.float64))
    others = [s for s in sols[1:] if not _same_pose(s[1], s[2], r, t)]
    if not others:
        # planar PnP may return the same pose twice: start the other one from the board's
        # normal mirrored about the line of sight, where the two-fold ambiguity puts it
        start = _mirrored_pose(np.asarray(R), np.asarray(t, dtype=np.float64).reshape(3), board)
        if start is not None:
            r2, t2 = cv2.solvePnPRefineLM(
                obj[used], img[used], camera.matrix, camera.distortion, *start
            )
            if not _same_pose(r2, t2, r, t):
                e2 = np.linalg.norm(project_points(obj, camera, r2, t2) - img, axis=1)
                others = [(float(np.sqrt(np.mean(e2[used] ** 2))), r2, t2, e2)]
    alt = min((s[0] for s in others), default=math.inf)
    ambiguous = alt < max(AMBIGUITY_RATIO * rms, rms + AMBIGUITY_MARGIN_PX)
    return BoardPose(
        np.asarray(R, dtype=np.float64),
        np.asarray(t, dtype=np.float64).reshape(3),
        rms,
        bool(ambiguous),
        float(alt),
        used,
        _pose_covariance(obj[used], e[used], camera, r, t),
    )


def _pose_covariance(
    obj: FloatArray, errors_px: FloatArray, camera: CameraModel, rvec: Any, tvec: Any
) -> FloatArray | None:
    """(6, 6) covariance of (rvec, tvec) from (N, 3) corners whose reprojection errors are
    ``errors_px`` (N,): ``s^2 (J^T J)^-1``, ``s^2 = sum e^2 / (2 N - 6)``."""
    import cv2

    n = len(obj)
    if n < 4:
        return None
    _, jac = cv2.projectPoints(obj, rvec, tvec, camera.matrix, camera.distortion)
    J = np.asarray(jac, dtype=np.float64)[:, :6]
    s2 = float(errors_px @ errors_px) / max(1, 2 * n - 6)
    try:
        return np.asarray(s2 * np.linalg.inv(J.T @ J), dtype=np.float64)
    except np.linalg.LinAlgError:
        return None


def _same_pose(r1: Any, t1: Any, r2: Any, t2: Any) -> bool:
    """Two (rvec, tvec) poses within 0.01 deg and 1e-6 of the distance of each other."""
    import cv2

    R1, _ = cv2.Rodrigues(np.asarray(r1, dtype=np.float64))
    R2, _ = cv2.Rodrigues(np.asarray(r2, dtype=np.float64))
    c = float(np.clip((np.trace(R1.T @ R2) - 1.0) / 2.0, -1.0, 1.0))
    a, b = np.asarray(t1, dtype=np.float64).ravel(), np.asarray(t2, dtype=np.float64).ravel()
    near = np.linalg.norm(a - b) <= 1e-6 * max(float(np.linalg.norm(a)), 1.0)
    return bool(math.degrees(math.acos(c)) < 0.01 and near)


def _mirrored_pose(
    R: FloatArray, t: FloatArray, board: Board
) -> tuple[FloatArray, FloatArray] | None:
    """(rvec, tvec) of the board turned so that its normal is mirrored about the line of sight
    to its centre, the centre kept in place; None when the board faces the camera squarely."""
    import cv2

    centre = np.array([(board.cols - 1) / 2, (board.rows - 1) / 2, 0.0]) * board.square_mm
    c = R @ centre + t
    d = c / np.linalg.norm(c)
    n = R[:, 2]
    m = 2.0 * float(n @ d) * d - n
    axis = np.cross(n, m)
    sin_a = float(np.linalg.norm(axis))
    if sin_a < 1e-9:
        return None
    angle = math.atan2(sin_a, float(n @ m))
    turn, _ = cv2.Rodrigues(axis / sin_a * angle)
    R2 = turn @ R
    rvec, _ = cv2.Rodrigues(R2)
    return np.asarray(rvec, dtype=np.float64), np.asarray(c - R2 @ centre, dtype=np.float64)
