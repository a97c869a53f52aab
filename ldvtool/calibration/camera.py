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

import codecs
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ldvtool._arrays import FloatArray
from ldvtool.errors import InputFileError
from ldvtool.io.calibration import CAMERA_KEYS
from ldvtool.io.files import decode_text, read_input_bytes

#: Views whose RMS reprojection error exceeds this multiple of the median are rejected ...
OUTLIER_VIEW_RATIO = 3.0
#: ... provided it is also above this (px): below it every view is good enough.
OUTLIER_VIEW_FLOOR_PX = 0.5
#: Fewest views for a camera calibration.
MIN_INTRINSIC_VIEWS = 3

_N_DIST = (4, 5, 8, 12, 14)

#: The keys of an OpenCV FileStorage intrinsics file: those read, then the rest of what
#: OpenCV's calibration samples write.
FILESTORAGE_KEYS = tuple(
    (
        "camera_matrix distortion_coefficients image_width image_height "
        "avg_reprojection_error calibration_time calibration_Time nr_of_frames nframes "
        "board_width board_height square_size marker_size aspectRatio fix_aspect_ratio "
        "flags flagValue fisheye_model per_view_reprojection_errors extrinsic_parameters "
        "image_points grid_points"
    ).split()
)
#: The keys of a ROS ``camera_info`` YAML file, and of its matrices (``camera_matrix: {rows,
#: cols, data}``).
ROS_KEYS = tuple(
    """image_width image_height camera_name camera_matrix distortion_model distortion_coefficients
    rectification_matrix projection_matrix""".split()
)
ROS_MATRIX_KEYS = ("rows", "cols", "data")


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
    head = raw[:200].removeprefix(codecs.BOM_UTF8).lstrip()
    if head.startswith(b"<?xml") or head.startswith(b"<opencv"):
        return _read_filestorage(p, _filestorage_xml(p, raw))
    text = decode_text(p, raw)
    if head.startswith(b"%YAML"):
        return _read_filestorage(p, _filestorage_yaml(p, text))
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
    # a misspelt key of one of the forms (matrx:) is named, rather than the form not told
    check_intrinsics_keys(p, doc, _ALL_KEYS, typos_only=True)
    raise InputFileError(p, "unknown intrinsics file: " + _KINDS)


#: The top-level keys of every form of intrinsics file that :func:`load_intrinsics` reads.
_ALL_KEYS = tuple(dict.fromkeys(("camera", *CAMERA_KEYS, *FILESTORAGE_KEYS, *ROS_KEYS)))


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
    except (TypeError, ValueError, OverflowError):
        raise InputFileError(p, f"{place}: expected the image width and height in pixels") from None
    if wi <= 0 or hi <= 0:
        raise InputFileError(p, f"{place}: expected a positive image width and height")
    return wi, hi


def check_intrinsics_keys(
    p: Path,
    keys: Iterable[Any],
    known: Sequence[str],
    prefix: str = "",
    *,
    typos_only: bool = False,
) -> None:
    """Refuse the keys of an intrinsics mapping that are not in ``known``, all at once, each with
    its place and the nearest known key (``camera.matrx: unknown key (did you mean
    `matrix`?)``); ``typos_only`` refuses only the keys close to a known one (OpenCV
    FileStorage files carry whatever their writer adds).

    Raises
    ------
    InputFileError
        Naming every key refused.
    """
    from ldvtool.io.keys import is_typo, key_name, unknown_key_message, unknown_keys

    bad = [k for k in unknown_keys(keys, known) if not typos_only or is_typo(k, known)]
    if not bad:
        return
    parts = [f"{prefix}{key_name(k)}: {unknown_key_message(k, known)}" for k in bad]
    raise InputFileError(
        p, parts[0] if len(parts) == 1 else f"{len(parts)} problems: " + "; ".join(parts)
    )


def _read_ldvtool(p: Path, cam: Mapping[str, Any], prefix: str) -> CameraModel:
    check_intrinsics_keys(p, cam, CAMERA_KEYS, prefix)
    for key in ("image_size", "matrix"):
        if key not in cam:
            raise InputFileError(p, f"{prefix}{key}: missing")
    size = cam["image_size"]
    if not isinstance(size, (list, tuple)) or len(size) != 2:
        raise InputFileError(p, f"{prefix}image_size: expected [width, height] in pixels")
    rms = cam.get("rms_reprojection_px")
    rms_px = math.nan if rms is None else _number(rms)
    if rms_px is None or rms_px < 0:
        raise InputFileError(
            p, f"{prefix}rms_reprojection_px: expected a number of pixels, got {rms!r}"
        )
    return CameraModel(
        _matrix(cam["matrix"], p, f"{prefix}matrix"),
        _distortion(cam.get("distortion"), p, f"{prefix}distortion"),
        _size(size[0], size[1], p, f"{prefix}image_size"),
        source=str(p),
        rms_px=rms_px or math.nan,
    )


def _read_ros(p: Path, doc: Mapping[str, Any]) -> CameraModel:
    check_intrinsics_keys(p, doc, ROS_KEYS)
    for key in ("camera_matrix", "distortion_coefficients", "rectification_matrix"):
        if isinstance(doc.get(key), Mapping):
            check_intrinsics_keys(p, doc[key], ROS_MATRIX_KEYS, f"{key}.")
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


# OpenCV FileStorage is parsed here, not by cv2.FileStorage: OpenCV's parser can abort the
# process (a double free) on some damaged files, and a reader must refuse those with a message.


@dataclass(frozen=True)
class _CvMatrix:
    """A matrix of an OpenCV FileStorage file as stored: its kind (``matrix`` for
    ``!!opencv-matrix`` / ``type_id="opencv-matrix"``, ``nd-matrix``, ...) and its fields
    (``rows``, ``cols``, ``dt``, ``data``; ``sizes`` instead of rows and cols for an
    ``nd-matrix``)."""

    kind: str
    fields: Any


def _cv_tag(loader: Any, suffix: str, node: Any) -> _CvMatrix:
    """PyYAML constructor of OpenCV's ``!!opencv-...`` tags."""
    import yaml

    if isinstance(node, yaml.MappingNode):
        value: Any = loader.construct_mapping(node, deep=True)
    elif isinstance(node, yaml.SequenceNode):
        value = loader.construct_sequence(node, deep=True)
    else:
        value = loader.construct_scalar(node)
    return _CvMatrix(suffix, value)


def _filestorage_yaml(p: Path, text: str) -> Any:
    """The top-level mapping of OpenCV FileStorage YAML text (``%YAML:1.0``, not valid YAML,
    is left out; line numbers stay those of the file)."""
    from ldvtool.io.calibration import load_yaml_text

    text = re.sub(r"\A(\s*)%YAML[^\n]*", r"\1", text, count=1)
    return load_yaml_text(text, p, tags={"tag:yaml.org,2002:opencv-": _cv_tag})


def _filestorage_xml(p: Path, raw: bytes) -> dict[str, Any]:
    """The top-level entries of OpenCV FileStorage XML (``<opencv_storage>``): matrices
    (``type_id="opencv-..."``) as :class:`_CvMatrix`, other elements as their text (nested
    ones as the names of their children, which the intrinsics do not need)."""
    import xml.etree.ElementTree as ET
    from xml.parsers import expat

    if b"<!DOCTYPE" in raw or b"<!ENTITY" in raw:
        raise InputFileError(p, "not an OpenCV FileStorage file (XML with a DOCTYPE)")
    try:
        root = ET.fromstring(raw)
    except ET.ParseError as exc:
        line, column = exc.position
        what = expat.ErrorString(exc.code) or "not well-formed"
        raise InputFileError(
            p, f"line {line}, column {column + 1}: not valid XML: {what}"
        ) from None
    except (ValueError, LookupError) as exc:  # an encoding expat does not know
        raise InputFileError(p, f"not valid XML: {exc}") from None
    if root.tag != "opencv_storage":
        raise InputFileError(
            p, f"not an OpenCV FileStorage file: the root is <{root.tag}>, not <opencv_storage>"
        )
    out: dict[str, Any] = {}
    for node in root:
        if not isinstance(node.tag, str):  # a comment or a processing instruction
            continue
        if node.tag in out:
            raise InputFileError(p, f"{node.tag}: given twice")
        type_id = node.get("type_id", "")
        children = {c.tag: (c.text or "").strip() for c in node if isinstance(c.tag, str)}
        if type_id.startswith("opencv-"):
            fields: dict[str, Any] = dict(children)
            if "data" in fields:
                fields["data"] = fields["data"].split()
            if "sizes" in fields:
                fields["sizes"] = fields["sizes"].split()
            out[node.tag] = _CvMatrix(type_id.removeprefix("opencv-"), fields)
        elif children:
            out[node.tag] = children
        else:
            out[node.tag] = (node.text or "").strip()
    return out


def _number(value: Any) -> float | None:
    """A number of an intrinsics file, or its text (OpenCV writes ``.Nan`` and ``.Inf``);
    None for anything else."""
    if isinstance(value, bool):
        return None
    if isinstance(value, (int, float)):
        try:
            return float(value)
        except OverflowError:  # an integer beyond floats
            return None
    if isinstance(value, str):
        text = value.strip().lower().replace(".inf", "inf").replace(".nan", "nan")
        try:
            return float(text)
        except ValueError:
            return None
    return None


def _cv_count(value: Any, p: Path, place: str) -> int:
    n = _number(value)
    if n is None or not n.is_integer() or not 0 < n <= 1 << 24:
        raise InputFileError(p, f"{place}: expected a positive whole number, got {value!r}")
    return int(n)


#: ``dt`` of a matrix: an optional channel count and one element type (``d``, ``3f``).
_CV_DT = re.compile(r"([1-9][0-9]{0,2})?([a-zA-Z])")
#: OpenCV's element types by their ``dt`` letter.
_CV_TYPES = {"u": "u1", "c": "i1", "w": "u2", "s": "i2", "i": "i4", "f": "f4", "d": "f8", "h": "f2"}


def _cv_matrix(value: Any, p: Path, key: str) -> FloatArray:
    """The numbers of a FileStorage matrix, (rows, cols x channels); :class:`InputFileError`
    naming ``key`` and the field when it is not a well-formed OpenCV matrix."""
    fields = value.fields if isinstance(value, _CvMatrix) else value
    kind = value.kind if isinstance(value, _CvMatrix) else "matrix"
    if not isinstance(fields, Mapping) or kind not in ("matrix", "nd-matrix"):
        raise InputFileError(
            p, f"{key}: expected an OpenCV matrix (!!opencv-matrix with rows, cols, dt, data)"
        )
    if kind == "nd-matrix":
        sizes = fields.get("sizes")
        if not isinstance(sizes, list) or not sizes:
            raise InputFileError(p, f"{key}.sizes: expected a list of positive whole numbers")
        shape = [_cv_count(n, p, f"{key}.sizes[{k}]") for k, n in enumerate(sizes)]
    else:
        for name in ("rows", "cols", "data"):
            if name not in fields:
                raise InputFileError(p, f"{key}.{name}: missing")
        shape = [
            _cv_count(fields["rows"], p, f"{key}.rows"),
            _cv_count(fields["cols"], p, f"{key}.cols"),
        ]
    dt = fields.get("dt", "d")
    found = _CV_DT.fullmatch(dt) if isinstance(dt, str) else None
    if found is None or found.group(2) not in _CV_TYPES:
        raise InputFileError(
            p, f"{key}.dt: expected an OpenCV element type ({', '.join(_CV_TYPES)}), got {dt!r}"
        )
    channels = int(found.group(1) or 1)
    data = fields.get("data")
    items = data if isinstance(data, list) else [data]
    numbers = [_number(x) for x in items]
    for k, x in enumerate(numbers):
        if x is None:
            raise InputFileError(p, f"{key}.data[{k}]: expected a number, got {items[k]!r}")
    want = math.prod(shape) * channels
    if len(numbers) != want:
        dims = " x ".join(map(str, shape + ([channels] if channels > 1 else [])))
        raise InputFileError(
            p, f"{key}.data: {len(numbers)} numbers, but the matrix is {dims} ({want})"
        )
    values = np.array(numbers, dtype=np.float64)
    stored = np.dtype(_CV_TYPES[found.group(2)])
    if stored.kind in "iu":  # as OpenCV stores them: rounded, saturated
        info = np.iinfo(stored)
        values = np.clip(np.round(values), info.min, info.max)
    elif stored != np.float64:
        with np.errstate(over="ignore"):
            values = values.astype(stored).astype(np.float64)
    return values.reshape(shape[0], -1)


def _read_filestorage(p: Path, doc: Any) -> CameraModel:
    """Intrinsics from an OpenCV FileStorage file's top-level mapping ``doc``."""
    if not isinstance(doc, Mapping):
        raise InputFileError(p, "not an OpenCV FileStorage file: expected keys at the top level")
    check_intrinsics_keys(p, doc.keys(), FILESTORAGE_KEYS, typos_only=True)
    if "camera_matrix" not in doc:
        raise InputFileError(p, "camera_matrix: missing (an OpenCV FileStorage file needs it)")
    K = _cv_matrix(doc["camera_matrix"], p, "camera_matrix")
    D = doc.get("distortion_coefficients")
    if D is not None:
        D = _cv_matrix(D, p, "distortion_coefficients")
    if "image_width" not in doc or "image_height" not in doc:
        raise InputFileError(p, "image_width, image_height: missing")
    w, h = (_number(doc[k]) for k in ("image_width", "image_height"))
    rms = _number(doc.get("avg_reprojection_error"))
    return CameraModel(
        _matrix(K, p, "camera_matrix"),
        _distortion(D, p, "distortion_coefficients"),
        _size(w, h, p, "image_width/image_height"),
        source=str(p),
        rms_px=math.nan if rms is None or rms <= 0 else rms,
    )


def write_opencv_intrinsics(
    path: str | Path, camera: CameraModel, intrinsics: IntrinsicsResult | None = None
) -> None:
    """Write intrinsics as OpenCV FileStorage (what OpenCV's calibration sample writes), YAML or,
    for a ``.xml`` name, XML, atomically, with the provenance as a comment.

    :func:`load_intrinsics`, and so ``--intrinsics`` everywhere, reads it back, as does
    ``cv2.FileStorage``; with ``intrinsics`` the views' count and errors are written too.
    """
    import cv2

    from ldvtool.io.atomic import write_text_atomic
    from ldvtool.io.provenance import provenance_entry

    xml = Path(path).suffix.lower() == ".xml"
    mode = cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY
    mode |= cv2.FILE_STORAGE_FORMAT_XML if xml else cv2.FILE_STORAGE_FORMAT_YAML
    fs = cv2.FileStorage("", mode)
    prov = provenance_entry()
    for key in ("tool", "version", "written_utc", "command"):
        comment = f"{key}: {prov[key]}"
        # an XML comment may not hold "--" (options on the command line do): OpenCV refuses it
        fs.writeComment(comment.replace("--", "- -") if xml else comment)
    fs.write("calibration_time", prov["written_utc"])
    if intrinsics is not None:
        fs.write("nr_of_frames", int(intrinsics.used.sum()))
    fs.write("image_width", int(camera.image_size[0]))
    fs.write("image_height", int(camera.image_size[1]))
    fs.write("camera_matrix", camera.matrix)
    fs.write("distortion_coefficients", camera.distortion.reshape(-1, 1))
    if math.isfinite(camera.rms_px):
        fs.write("avg_reprojection_error", float(camera.rms_px))
    if intrinsics is not None:
        fs.write("per_view_reprojection_errors", intrinsics.view_rms_px[intrinsics.used])
    write_text_atomic(path, fs.releaseAndGetString())
