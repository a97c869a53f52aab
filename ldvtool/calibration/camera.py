"""Camera intrinsics: the OpenCV pinhole model, its calibration from chessboard views, its files.

The model is OpenCV's: ``matrix`` K (3, 3) in pixels, ``distortion`` (4, 5, 8, 12 or 14
coefficients: k1, k2, p1, p2[, k3[, k4, k5, k6[, s1..s4[, tx, ty]]]]), ``image_size``
(width, height) in pixels. Pixel centres are at integer coordinates, OpenCV's convention.

Intrinsics files read by :func:`load_intrinsics`:

- ldvtool's form: a calibration file with a ``camera`` section, or a YAML mapping with
  ``image_size``, ``matrix`` and ``distortion`` at the top level;
- OpenCV FileStorage YAML or XML (``camera_matrix``, ``distortion_coefficients``,
  ``image_width``, ``image_height``), as written by OpenCV's calibration sample;
- ROS ``camera_info`` YAML (``image_width``, ``image_height``, ``camera_matrix: {data}``,
  ``distortion_model: plumb_bob | rational_polynomial``, ``distortion_coefficients: {data}``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ldvtool.errors import InputFileError
from ldvtool.io.files import read_input_bytes

FloatArray = NDArray[np.float64]

#: Views whose RMS reprojection error exceeds this multiple of the median are rejected ...
OUTLIER_VIEW_RATIO = 3.0
#: ... provided it is also above this (px): below it every view is good enough.
OUTLIER_VIEW_FLOOR_PX = 0.5
#: Fewest views for a camera calibration.
MIN_INTRINSIC_VIEWS = 3

_N_DIST = (4, 5, 8, 12, 14)


@dataclass(frozen=True)
class CameraModel:
    """A calibrated camera.

    Attributes
    ----------
    matrix:
        (3, 3) intrinsic matrix K, pixels.
    distortion:
        (D,) OpenCV distortion coefficients, D in (4, 5, 8, 12, 14).
    image_size:
        (width, height) in pixels.
    source:
        Where the intrinsics came from (a file, or ``calibrated from N views``).
    rms_px:
        RMS reprojection error of the calibration, px (NaN when read from a file without it).
    """

    matrix: FloatArray
    distortion: FloatArray
    image_size: tuple[int, int]
    source: str = ""
    rms_px: float = math.nan

    def __post_init__(self) -> None:
        K = np.asarray(self.matrix, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"camera matrix must have shape (3, 3), got {K.shape}")
        d = np.asarray(self.distortion, dtype=np.float64).ravel()
        if d.size == 0:
            d = np.zeros(5)
        if d.size not in _N_DIST:
            raise ValueError(f"expected 4, 5, 8, 12 or 14 distortion coefficients, got {d.size}")
        object.__setattr__(self, "matrix", K)
        object.__setattr__(self, "distortion", d)
        w, h = self.image_size
        object.__setattr__(self, "image_size", (int(w), int(h)))

    def section(self) -> dict[str, Any]:
        """The ``camera`` section of the calibration file."""
        out: dict[str, Any] = {
            "image_size": [int(self.image_size[0]), int(self.image_size[1])],
            "matrix": [[float(x) for x in row] for row in self.matrix],
            "distortion": [float(x) for x in self.distortion],
        }
        if self.source:
            out["source"] = self.source
        if math.isfinite(self.rms_px):
            out["rms_reprojection_px"] = float(self.rms_px)
        return out


def undistort_pixels(pixels: ArrayLike, camera: CameraModel) -> FloatArray:
    """Normalised, undistorted image coordinates (N, 2) of (N, 2) pixels.

    ``[x, y, 1]`` is then the camera ray ``K^-1 p`` of Eq. 15 for the undistorted pixel p. The
    iteration runs to convergence (OpenCV's default stops after 5 iterations).
    """
    import cv2

    p = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    out = cv2.undistortPoints(p, camera.matrix, camera.distortion, criteria=criteria)
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


def pixel_rays(pixels: ArrayLike, camera: CameraModel) -> FloatArray:
    """Camera rays (N, 3) ``[x, y, 1]`` through (N, 2) distorted pixels."""
    xy = undistort_pixels(pixels, camera)
    return np.column_stack([xy, np.ones(len(xy))])


def project_points(
    points_mm: ArrayLike,
    camera: CameraModel,
    rvec: ArrayLike | None = None,
    tvec: ArrayLike | None = None,
) -> FloatArray:
    """Pixels (N, 2) of (N, 3) points (mm), optionally first moved by (rvec, tvec)."""
    import cv2

    P = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    r = np.zeros(3) if rvec is None else np.asarray(rvec, dtype=np.float64).reshape(3)
    t = np.zeros(3) if tvec is None else np.asarray(tvec, dtype=np.float64).reshape(3)
    px, _ = cv2.projectPoints(P.reshape(-1, 1, 3), r, t, camera.matrix, camera.distortion)
    return np.asarray(px, dtype=np.float64).reshape(-1, 2)


@dataclass
class IntrinsicsResult:
    """A camera calibration from chessboard views.

    Attributes
    ----------
    camera:
        The calibrated model.
    view_names:
        Names of all views offered.
    used:
        (V,) True for views kept in the final calibration.
    view_rms_px:
        (V,) RMS reprojection error of each view in the final model, px (views rejected are
        evaluated with the final model too).
    rejected:
        ``{view name: reason}`` for views left out.
    std_devs:
        Standard deviations of the intrinsics ``{fx, fy, cx, cy, k1, ...}``, px or unitless.
    """

    camera: CameraModel
    view_names: list[str]
    used: NDArray[np.bool_]
    view_rms_px: FloatArray
    rejected: dict[str, str] = field(default_factory=dict)
    std_devs: dict[str, float] = field(default_factory=dict)


_INTRINSIC_NAMES = "fx fy cx cy k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4 tau_x tau_y".split()

#: Above this 1-sigma (deg) the uncertainty of the whole camera frame is worth a warning.
FRAME_ROTATION_WARN_DEG = 0.02


def frame_rotation_sigma_deg(std_devs: dict[str, float], matrix: FloatArray) -> float:
    """1-sigma rotation (deg) of the whole camera frame implied by the principal point's.

    An error (dcx, dcy) of the principal point turns every ray, and so every beam and the
    computation origin, by about ``(dcy / fy, dcx / fx)`` rad about the camera centre: it leaves
    the beams' geometry relative to each other alone, but not their absolute directions.
    NaN when the standard deviations are unknown.
    """
    K = np.asarray(matrix, dtype=np.float64)
    sx, sy = std_devs.get("cx", math.nan), std_devs.get("cy", math.nan)
    return float(np.degrees(math.hypot(sx / K[0, 0], sy / K[1, 1])))


def calibrate_intrinsics(
    object_points_mm: ArrayLike,
    views_px: Sequence[ArrayLike],
    image_size: tuple[int, int],
    view_names: Sequence[str] | None = None,
    *,
    flags: int = 0,
    max_rounds: int = 3,
) -> IntrinsicsResult:
    """Calibrate the camera from chessboard views, rejecting outlier views.

    Parameters
    ----------
    object_points_mm:
        (M, 3) board corners in board coordinates, mm (z = 0).
    views_px:
        One (M, 2) array of detected corners per view, px.
    image_size:
        (width, height), px.
    view_names:
        A name per view (for the reasons of rejection).
    flags:
        OpenCV calibration flags (default: 5-coefficient model).
    max_rounds:
        Calibrate, reject views whose RMS error is more than ``OUTLIER_VIEW_RATIO`` times the
        median (and above ``OUTLIER_VIEW_FLOOR_PX``), recalibrate; at most this many times.

    Raises
    ------
    ValueError
        Fewer than ``MIN_INTRINSIC_VIEWS`` views, or OpenCV fails.
    """
    import cv2

    obj = np.asarray(object_points_mm, dtype=np.float32).reshape(-1, 3)
    views = [np.asarray(v, dtype=np.float32).reshape(-1, 2) for v in views_px]
    names = list(view_names) if view_names is not None else [f"view {k}" for k in range(len(views))]
    if len(views) < MIN_INTRINSIC_VIEWS:
        raise ValueError(
            f"{len(views)} chessboard views found; the camera calibration needs at least "
            f"{MIN_INTRINSIC_VIEWS}"
        )
    used = np.ones(len(views), dtype=bool)
    rejected: dict[str, str] = {}
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    for _round in range(max_rounds):
        idx = np.flatnonzero(used)
        res = cv2.calibrateCameraExtended(  # type: ignore[call-overload]
            [obj] * len(idx),
            [views[k] for k in idx],
            (int(image_size[0]), int(image_size[1])),
            None,
            None,
            flags=flags,
            criteria=criteria,
        )
        rms, K, dist, _rvecs, _tvecs, std_in, _std_ex, _per_view = res
        errs = _view_errors(obj, views, K, dist)
        med = float(np.median(errs[used]))
        limit = max(OUTLIER_VIEW_RATIO * med, OUTLIER_VIEW_FLOOR_PX)
        bad = [k for k in np.flatnonzero(used) if errs[k] > limit]
        if not bad or used.sum() - len(bad) < MIN_INTRINSIC_VIEWS:
            break
        for k in bad:
            used[k] = False
            rejected[names[k]] = (
                f"reprojection error {errs[k]:.2f} px is more than {OUTLIER_VIEW_RATIO:g} x the "
                f"median {med:.2f} px"
            )
    std = np.asarray(std_in, dtype=np.float64).ravel()
    nd = np.asarray(dist).size
    std_devs = {
        n: float(s) for n, s in zip(_INTRINSIC_NAMES[: 4 + nd], std[: 4 + nd], strict=False)
    }
    camera = CameraModel(
        np.asarray(K, dtype=np.float64),
        np.asarray(dist, dtype=np.float64).ravel(),
        (int(image_size[0]), int(image_size[1])),
        source=f"calibrated from {int(used.sum())} chessboard views",
        rms_px=float(rms),
    )
    return IntrinsicsResult(camera, names, used, errs, rejected, std_devs)


def _view_errors(obj: NDArray[Any], views: list[NDArray[Any]], K: Any, dist: Any) -> FloatArray:
    import cv2

    cam = CameraModel(np.asarray(K), np.asarray(dist).ravel(), (1, 1))
    errs = np.zeros(len(views))
    for k, v in enumerate(views):
        ok, rvec, tvec = cv2.solvePnP(obj, v, cam.matrix, cam.distortion, flags=cv2.SOLVEPNP_IPPE)
        if ok:
            rvec, tvec = cv2.solvePnPRefineLM(obj, v, cam.matrix, cam.distortion, rvec, tvec)
        else:
            errs[k] = math.inf
            continue
        px = project_points(obj, cam, rvec, tvec)
        errs[k] = float(np.sqrt(np.mean(np.sum((px - v) ** 2, axis=1))))
    return errs


# --- files ---------------------------------------------------------------------------------


def load_intrinsics(path: str | Path) -> CameraModel:
    """Read camera intrinsics from an ldvtool, OpenCV FileStorage or ROS camera_info file.

    Raises
    ------
    InputFileError
        The file is missing, unreadable, of an unknown kind, or incomplete (every problem says
        which key is wrong).
    """
    p = Path(path)
    raw = read_input_bytes(p, "an intrinsics file")
    head = raw[:200].lstrip()
    if head.startswith(b"%YAML") or head.startswith(b"<?xml") or head.startswith(b"<opencv"):
        return _read_filestorage(p)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise InputFileError(p, "not a text file: " + _KINDS) from None
    from ldvtool.io.calibration import load_yaml_text

    doc = load_yaml_text(text, p)  # a syntax error or a duplicate key: its line and column
    if not isinstance(doc, Mapping):
        raise InputFileError(p, "unknown intrinsics file: " + _KINDS)
    if isinstance(doc.get("camera"), Mapping):
        return _read_ldvtool(p, doc["camera"], "camera.")
    if "matrix" in doc:
        return _read_ldvtool(p, doc, "")
    if "camera_matrix" in doc and isinstance(doc["camera_matrix"], Mapping):
        return _read_ros(p, doc)
    raise InputFileError(p, "unknown intrinsics file: " + _KINDS)


_KINDS = (
    "expected ldvtool's form (image_size, matrix, distortion, or a calibration file with a "
    "camera section), OpenCV FileStorage YAML/XML (camera_matrix, distortion_coefficients, "
    "image_width, image_height) or ROS camera_info YAML"
)


def _matrix(value: Any, p: Path, place: str) -> FloatArray:
    try:
        K = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputFileError(p, f"{place}: expected a 3 x 3 matrix of numbers") from None
    if K.size == 9:
        K = K.reshape(3, 3)
    if K.shape != (3, 3):
        raise InputFileError(p, f"{place}: expected a 3 x 3 matrix of numbers")
    if not np.all(np.isfinite(K)):
        raise InputFileError(p, f"{place}: contains NaN or infinite numbers")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputFileError(p, f"{place}: focal lengths must be positive")
    return K


def _distortion(value: Any, p: Path, place: str) -> FloatArray:
    try:
        d = np.array(value if value is not None else [], dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise InputFileError(p, f"{place}: expected a list of numbers") from None
    if d.size == 0:
        return np.zeros(5)
    if d.size not in _N_DIST:
        raise InputFileError(p, f"{place}: expected 4, 5, 8, 12 or 14 coefficients, got {d.size}")
    bad = np.flatnonzero(~np.isfinite(d))
    if bad.size:
        raise InputFileError(
            p, f"{place}[{bad[0]}]: expected a finite number, got {d[bad[0]]} (NaN or infinite)"
        )
    return d


def _size(w: Any, h: Any, p: Path, place: str) -> tuple[int, int]:
    try:
        wi, hi = int(w), int(h)
    except (TypeError, ValueError):
        raise InputFileError(p, f"{place}: expected the image width and height in pixels") from None
    if wi <= 0 or hi <= 0:
        raise InputFileError(p, f"{place}: expected a positive image width and height")
    return wi, hi


def _read_ldvtool(p: Path, cam: Mapping[str, Any], prefix: str) -> CameraModel:
    for key in ("image_size", "matrix"):
        if key not in cam:
            raise InputFileError(p, f"{prefix}{key}: missing")
    size = cam["image_size"]
    if not isinstance(size, (list, tuple)) or len(size) != 2:
        raise InputFileError(p, f"{prefix}image_size: expected [width, height] in pixels")
    return CameraModel(
        _matrix(cam["matrix"], p, f"{prefix}matrix"),
        _distortion(cam.get("distortion"), p, f"{prefix}distortion"),
        _size(size[0], size[1], p, f"{prefix}image_size"),
        source=str(p),
        rms_px=float(cam.get("rms_reprojection_px", math.nan) or math.nan),
    )


def _read_ros(p: Path, doc: Mapping[str, Any]) -> CameraModel:
    model = str(doc.get("distortion_model", "plumb_bob"))
    if model not in ("plumb_bob", "rational_polynomial"):
        raise InputFileError(
            p,
            f"distortion_model: {model!r} is not supported (plumb_bob or rational_polynomial; "
            "fisheye/equidistant cameras are not)",
        )
    dist = doc.get("distortion_coefficients")
    dist_data = dist.get("data") if isinstance(dist, Mapping) else dist
    return CameraModel(
        _matrix(doc["camera_matrix"].get("data"), p, "camera_matrix.data"),
        _distortion(dist_data, p, "distortion_coefficients.data"),
        _size(doc.get("image_width"), doc.get("image_height"), p, "image_width/image_height"),
        source=str(p),
    )


def _read_filestorage(p: Path) -> CameraModel:
    import cv2

    try:
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    except cv2.error:
        raise InputFileError(p, "not a readable OpenCV FileStorage file (corrupt?)") from None
    try:
        if not fs.isOpened():
            raise InputFileError(p, "not a readable OpenCV FileStorage file")
        K = fs.getNode("camera_matrix").mat()
        if K is None:
            raise InputFileError(p, "camera_matrix: missing (an OpenCV FileStorage file needs it)")
        D = fs.getNode("distortion_coefficients").mat()
        w = fs.getNode("image_width").real()
        h = fs.getNode("image_height").real()
        if not w or not h:
            raise InputFileError(p, "image_width, image_height: missing")
        return CameraModel(
            _matrix(K, p, "camera_matrix"),
            _distortion(D, p, "distortion_coefficients"),
            _size(w, h, p, "image_width/image_height"),
            source=str(p),
            rms_px=float(fs.getNode("avg_reprojection_error").real() or math.nan),
        )
    finally:
        fs.release()


def write_opencv_intrinsics(path: str | Path, camera: CameraModel) -> None:
    """Write intrinsics as OpenCV FileStorage YAML (what OpenCV's calibration sample writes)."""
    import cv2

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    try:
        fs.write("image_width", int(camera.image_size[0]))
        fs.write("image_height", int(camera.image_size[1]))
        fs.write("camera_matrix", camera.matrix)
        fs.write("distortion_coefficients", camera.distortion.reshape(-1, 1))
    finally:
        fs.release()
