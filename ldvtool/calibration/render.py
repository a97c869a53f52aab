"""Synthetic calibration datasets: chessboard images with laser spots, from a known camera and rig.

The physics, per pixel: the pixel's ray (through the camera's distortion, exactly inverted)
meets the board plane at a board point; its albedo is the printed pattern's (black squares,
white squares, a white margin; a grey textured background off the board); the irradiance is a
smooth ambient field plus, on the board, each beam's Gaussian profile
``P exp(-2 r^2 / w^2)`` (r the distance from the beam axis, w the 1/e^2 radius) times a speckle
field. Radiance = albedo x irradiance at each pixel centre, with the printed pattern's edges
averaged over the pixel's footprint on the board (analytic anti-aliasing), blurred by the optics,
then shot and read noise, clipping at full scale (the spot's core saturates) and 8-bit
quantisation. The truth (camera, beams, board poses, spot pixels and 3-D points) is exact:
spot pixels are the projection of the beam-board intersection through the camera model.

Layout written by :func:`write_dataset` (the one ``ldvtool calibrate`` reads)::

    DATASET/
      camera.yaml            (optional) the true intrinsics, ldvtool's form
      intrinsics/view_NNN.png  chessboard-only views (when asked for)
      beam_<id>/img_NNN.png  the board with beam <id>'s spot on it
      truth/rig.yaml         the true beams and camera, a calibration file
      truth/images.yaml      per image: board pose, spot pixel, spot point (mm)
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ldvtool._arrays import FloatArray
from ldvtool.calibration.board import Board, box_inside, printed_pattern, sample_footprint
from ldvtool.calibration.camera import CameraModel, project_points
from ldvtool.core.model import Beam, Rig
from ldvtool.errors import InputFileError, OptionError
from ldvtool.io.atomic import check_output_folder, staged_folder


@dataclass(frozen=True)
class RenderSettings:
    """How the images look.

    Attributes
    ----------
    white, black, margin_white, background:
        Albedos of white squares, black squares, the board's margin and the scene behind it.
    gain_dn:
        Digital numbers for albedo 1 under unit ambient irradiance.
    ambient_variation:
        Peak relative variation of the ambient irradiance across the image.
    spot_radius_mm:
        The beam's 1/e^2 intensity radius at the board, mm.
    spot_power:
        Peak laser irradiance relative to the ambient one (a few times saturation).
    speckle:
        Relative standard deviation of the speckle on the spot.
    blur_px:
        Standard deviation of the optical blur, px.
    read_noise_dn:
        Read noise, DN (1-sigma).
    shot_noise_dn_per_dn:
        Shot-noise variance per DN of signal.
    margin_squares:
        White margin around the printed squares, in squares.
    """

    white: float = 0.85
    black: float = 0.06
    margin_white: float = 0.85
    background: float = 0.35
    gain_dn: float = 230.0
    ambient_variation: float = 0.15
    spot_radius_mm: float = 3.0
    spot_power: float = 12.0
    speckle: float = 0.15
    blur_px: float = 0.7
    read_noise_dn: float = 1.5
    shot_noise_dn_per_dn: float = 0.05
    margin_squares: float = 0.6


def default_camera(image_size: tuple[int, int]) -> CameraModel:
    """A plausible machine-vision camera for ``image_size`` (w, h): ~49 deg horizontal field,
    moderate barrel distortion, principal point slightly off centre."""
    w, h = image_size
    f = 1.1 * w
    K = np.array([[f, 0, 0.5 * w + 0.004 * w], [0, f * 1.0005, 0.5 * h - 0.003 * h], [0, 0, 1]])
    dist = np.array([-0.12, 0.09, 0.0006, -0.0004, -0.02])
    return CameraModel(K, dist, (w, h), source="ldvtool simulate calibration (truth)")


class _Maps:
    """Undistorted rays of every pixel centre (computed once per camera)."""

    def __init__(self, camera: CameraModel) -> None:
        import cv2

        w, h = camera.image_size
        X, Y = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        pts = np.stack([X, Y], axis=-1).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-13)
        u = cv2.undistortPoints(pts, camera.matrix, camera.distortion, criteria=crit)
        u = np.asarray(u, dtype=np.float64).reshape(h, w, 2)
        self.x = u[..., 0]
        self.y = u[..., 1]
        # the background texture's two waves, sin(23 x + 9 y + p0) and sin(5 y + p1)
        a = 23 * self.x + 9 * self.y
        self.sin_a, self.cos_a = np.sin(a), np.cos(a)
        self.sin_b, self.cos_b = np.sin(5 * self.y), np.cos(5 * self.y)


_MAPS_CACHE: dict[tuple[Any, ...], _Maps] = {}


def _maps_for(camera: CameraModel) -> _Maps:
    key = (camera.image_size, camera.matrix.tobytes(), camera.distortion.tobytes())
    if key not in _MAPS_CACHE:
        _MAPS_CACHE.clear()
        _MAPS_CACHE[key] = _Maps(camera)
    return _MAPS_CACHE[key]


def _rotation(rx: float, ry: float, rz: float) -> FloatArray:
    cx, sx, cy, sy, cz, sz = (
        math.cos(rx),
        math.sin(rx),
        math.cos(ry),
        math.sin(ry),
        math.cos(rz),
        math.sin(rz),
    )
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return np.asarray(Rx @ Ry @ Rz, dtype=np.float64)


@dataclass(frozen=True)
class View:
    """One image to render.

    Attributes
    ----------
    R_cam_board, t_cam_board_mm:
        (3, 3), (3,) the board pose (board to camera), mm.
    beams:
        Beams whose spots appear (their spot where they meet the board).
    seed:
        Seed of the image's noise.
    """

    R_cam_board: FloatArray
    t_cam_board_mm: FloatArray
    beams: tuple[Beam, ...] = ()
    seed: int = 0


def _plane_depth(
    x: FloatArray, y: FloatArray, n: FloatArray, t: FloatArray
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Depth ``s`` (mm) at which the rays ``(x, y, 1)`` meet the plane ``n . p = n . t``, and
    where that is in front of the camera (elsewhere ``s`` is 0)."""
    denom = n[0] * x + n[1] * y + n[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = float(n @ t) / denom
    front = (s > 0) & np.isfinite(s)
    return np.where(front, s, 0.0), front


#: Stride (px) of the coarse grid that finds the board's window in the image.
_WINDOW_STRIDE = 8


def _board_window(
    maps: _Maps, R: FloatArray, t: FloatArray, board: Board, st: RenderSettings
) -> tuple[slice, slice]:
    """The image window (rows, cols) that holds the board with its margin, padded.

    Found on a coarse grid of rays (every ``_WINDOW_STRIDE`` px), so that the pattern is only
    computed where it can appear; the whole image when the board is too small to be seen there.
    """
    k = _WINDOW_STRIDE
    x, y = maps.x[::k, ::k], maps.y[::k, ::k]
    s, front = _plane_depth(x, y, R[:, 2], t)
    P = np.stack([s * x - t[0], s * y - t[1], s - t[2]], axis=-1)
    bu, bv = P @ R[:, 0], P @ R[:, 1]
    sq = board.square_mm
    pad = (st.margin_squares + 1.0) * sq
    hit = front & (bu > -pad) & (bu < board.cols * sq + pad)
    hit &= (bv > -pad) & (bv < board.rows * sq + pad)
    h, w = maps.x.shape
    if not hit.any():
        return slice(0, h), slice(0, w)
    rows = np.flatnonzero(hit.any(axis=1))
    cols = np.flatnonzero(hit.any(axis=0))
    r0, r1 = max(0, (rows[0] - 2) * k), min(h, (rows[-1] + 3) * k)
    c0, c1 = max(0, (cols[0] - 2) * k), min(w, (cols[-1] + 3) * k)
    return slice(r0, r1), slice(c0, c1)


def _board_albedo(
    bu: FloatArray,
    bv: FloatArray,
    gu: FloatArray,
    gv: FloatArray,
    front: NDArray[np.bool_],
    board: Board,
    st: RenderSettings,
) -> tuple[FloatArray, FloatArray]:
    """The board's albedo at samples of board coordinates ``(bu, bv)`` (mm) whose footprints
    are ``(gu, gv)`` (mm, :func:`sample_footprint`), and the fraction of each sample on the
    board (0 where ``front`` is False): the checker, the white margin, edges box-averaged."""
    sq = board.square_mm
    checker, in_squares = printed_pattern(bu, bv, gu, gv, board)  # +1 on black squares
    half_amp = 0.5 * (st.white - st.black)
    pattern = 0.5 * (st.white + st.black) - half_amp * checker
    m = st.margin_squares * sq
    on_board = box_inside(bu, gu, -sq - m, board.cols * sq + m) * box_inside(
        bv, gv, -sq - m, board.rows * sq + m
    )
    on_board = np.where(front, on_board, 0.0)
    return in_squares * pattern + (1.0 - in_squares) * st.margin_white, on_board


#: Sub-samples per pixel side over which the laser spot's light is integrated.
SPOT_SUBSAMPLES = 4


def _spot_light(
    camera: CameraModel,
    board: Board,
    st: RenderSettings,
    R: FloatArray,
    t: FloatArray,
    box: tuple[int, int, int, int],
    beam: Beam,
    hit: FloatArray,
    background: FloatArray,
    rng: np.random.Generator,
) -> FloatArray:
    """Albedo x the beam's irradiance (relative to the ambient one) x speckle, blurred by the
    optics and integrated over each pixel of the window ``box`` (rows r0:r1, cols c0:c1), on
    :data:`SPOT_SUBSAMPLES`^2 sub-samples per pixel. A pixel integrates the blurred product,
    which differs from its mean albedo times the irradiance at its centre, blurred on the pixel
    grid, where a spot of a few pixels meets an edge of the print (the spot's light on the
    white side is many times what saturates, so its blurred tail sets the black side's
    pixels)."""
    import cv2

    r0, r1, c0, c1 = box
    k = SPOT_SUBSAMPLES
    off = (np.arange(k) + 0.5) / k - 0.5
    gx = (np.arange(c0, c1)[:, None] + off[None, :]).ravel()
    gy = (np.arange(r0, r1)[:, None] + off[None, :]).ravel()
    GX, GY = np.meshgrid(gx, gy)
    pts = np.stack([GX, GY], axis=-1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-13)
    xy = np.asarray(
        cv2.undistortPoints(pts, camera.matrix, camera.distortion, criteria=crit), dtype=np.float64
    ).reshape((*GX.shape, 2))
    s, front = _plane_depth(xy[..., 0], xy[..., 1], R[:, 2], t)
    P = np.stack([s * xy[..., 0], s * xy[..., 1], s], axis=-1)
    Q = (P - t) @ R  # board coordinates, mm
    gu, gv = sample_footprint(Q[..., 0], Q[..., 1])
    pattern, on_board = _board_albedo(Q[..., 0], Q[..., 1], gu, gv, front, board, st)
    bg = np.repeat(np.repeat(background, k, axis=0), k, axis=1)
    albedo = on_board * pattern + (1.0 - on_board) * bg
    D = P - hit
    along = D @ beam.direction
    r2 = np.sum(D * D, axis=-1) - along**2
    light = on_board * albedo * st.spot_power * np.exp(-2.0 * r2 / st.spot_radius_mm**2)
    if st.speckle > 0:
        speck = rng.gamma(1.0 / st.speckle**2, st.speckle**2, (r1 - r0, c1 - c0))
        speck = np.asarray(cv2.GaussianBlur(speck, (0, 0), 0.5), dtype=np.float64)
        light = light * np.repeat(np.repeat(speck, k, axis=0), k, axis=1)
    if st.blur_px > 0:
        light = cv2.GaussianBlur(light, (0, 0), k * st.blur_px, borderType=cv2.BORDER_CONSTANT)
    return np.asarray(light.reshape(r1 - r0, k, c1 - c0, k).mean(axis=(1, 3)), dtype=np.float64)


def render_view(
    camera: CameraModel, board: Board, view: View, settings: RenderSettings | None = None
) -> tuple[NDArray[np.uint8], list[dict[str, Any]]]:
    """Render one 8-bit image (H, W) and the truth of its spots.

    Returns
    -------
    image, spots:
        The image, and per beam ``{beam, point_mm (3,), pixel (2,)}``: the exact beam-board
        intersection (mm, camera frame) and its projection (px).
    """
    import cv2

    st = settings or RenderSettings()
    rng = np.random.default_rng(view.seed)
    maps = _maps_for(camera)
    R = np.asarray(view.R_cam_board, dtype=np.float64)
    t = np.asarray(view.t_cam_board_mm, dtype=np.float64)
    n = R[:, 2]
    roi = _board_window(maps, R, t, board, st)
    # board coordinates (mm) of each pixel centre in the board's window: R^T (s r - t)
    s, front = _plane_depth(maps.x[roi], maps.y[roi], n, t)
    X = s * maps.x[roi] - t[0]
    Y = s * maps.y[roi] - t[1]
    Z = s - t[2]
    bu = R[0, 0] * X + R[1, 0] * Y + R[2, 0] * Z
    bv = R[0, 1] * X + R[1, 1] * Y + R[2, 1] * Z
    del X, Y, Z
    gu, gv = sample_footprint(bu, bv)
    gu = np.where(front, gu, np.inf)
    gv = np.where(front, gv, np.inf)
    pattern, on_board = _board_albedo(bu, bv, gu, gv, front, board, st)
    del bu, bv, gu, gv
    # a textured background behind the board
    ph = rng.uniform(0, 2 * np.pi, 2)
    # (sin(a + p) = sin a cos p + cos a sin p, with sin a and cos a computed once per camera)
    bg = st.background * (
        1
        + 0.25 * (maps.sin_a * math.cos(ph[0]) + maps.cos_a * math.sin(ph[0]))
        + 0.1 * (maps.sin_b * math.cos(ph[1]) + maps.cos_b * math.sin(ph[1]))
    )
    albedo = bg.copy() if view.beams else bg  # the spots' pixels need the background too
    albedo[roi] = on_board * pattern + (1.0 - on_board) * bg[roi]
    a = rng.normal(0, st.ambient_variation / 2, 2)
    irr = 1.0 + a[0] * maps.x / 0.5 + a[1] * maps.y / 0.5
    spots = []
    h, w = maps.x.shape
    spot_light = np.zeros_like(irr)  # albedo x laser irradiance, blurred, per pixel
    for beam in view.beams:
        lz = beam.direction
        denom_b = float(n @ lz)
        if abs(denom_b) < 1e-9:
            continue
        k = float(n @ (t - beam.point_mm)) / denom_b
        hit = beam.point_mm + k * lz
        px = project_points(hit, camera)[0]
        spots.append({"beam": beam.id, "point_mm": hit, "pixel": px})
        # only a window around the spot needs the beam profile
        reach_mm = 3.0 * st.spot_radius_mm
        mm_per_px = hit[2] / camera.matrix[0, 0]
        reach = int(reach_mm / mm_per_px / max(abs(n[2]), 0.2) + 4)
        cx, cy = px
        r0, r1 = max(0, int(cy) - reach), min(h, int(cy) + reach + 1)
        c0, c1 = max(0, int(cx) - reach), min(w, int(cx) + reach + 1)
        if r0 >= r1 or c0 >= c1:
            continue
        win = (slice(r0, r1), slice(c0, c1))
        box = (r0, r1, c0, c1)
        spot_light[win] += _spot_light(camera, board, st, R, t, box, beam, hit, bg[win], rng)
    img = st.gain_dn * albedo * irr
    if st.blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), st.blur_px)
    img += st.gain_dn * spot_light
    var = st.read_noise_dn**2 + st.shot_noise_dn_per_dn * np.maximum(img, 0)
    img = img + rng.normal(0, 1, img.shape) * np.sqrt(var)
    out = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return out, spots


# --- poses ---------------------------------------------------------------------------------


def _fits_in_image(
    camera: CameraModel,
    board: Board,
    R: FloatArray,
    t: FloatArray,
    margin_px: float,
    st: RenderSettings,
) -> bool:
    outline = board.outline_mm(1.0 + st.margin_squares)
    P = outline @ R.T + t
    if np.any(P[:, 2] <= 50):
        return False
    px = project_points(P, camera)
    w, h = camera.image_size
    return bool(
        np.all(px[:, 0] > margin_px)
        and np.all(px[:, 0] < w - 1 - margin_px)
        and np.all(px[:, 1] > margin_px)
        and np.all(px[:, 1] < h - 1 - margin_px)
    )


def random_orientation(
    rng: np.random.Generator, max_tilt_deg: float, max_spin_deg: float
) -> FloatArray:
    """A board orientation facing the camera, tilted up to ``max_tilt_deg`` about x and y."""
    rx, ry = np.radians(rng.uniform(-max_tilt_deg, max_tilt_deg, 2))
    rz = math.radians(rng.uniform(-max_spin_deg, max_spin_deg))
    return _rotation(rx, ry, rz)


def beam_poses(
    camera: CameraModel,
    board: Board,
    beam: Beam,
    depths_mm: Sequence[float] | NDArray[np.float64],
    rng: np.random.Generator,
    *,
    max_tilt_deg: float = 25.0,
    settings: RenderSettings | None = None,
    places: str = "anywhere",
) -> list[tuple[FloatArray, FloatArray]]:
    """Board poses (R, t) with ``beam``'s spot on the board, at the given depths (mm).

    The spot lands where ``places`` says (:data:`SPOT_PLACES`): ``anywhere`` on the printed
    squares (black, white, edges, corners), only inside ``squares`` (a quarter square or more
    from their edges), or on ``edges`` (within a tenth of a square of an edge between inner
    corners, a third of them at a corner). The board is tilted at random and entirely in
    view. Raises :class:`OptionError` when the beam cannot be seen at some depth.
    """
    if places not in SPOT_PLACES:
        raise OptionError(f"spot places must be one of {', '.join(SPOT_PLACES)}, got {places!r}")
    st = settings or RenderSettings()
    out = []
    sq = board.square_mm
    for z in depths_mm:
        hit = beam.point_at_z(float(z))
        for _attempt in range(400):
            R = random_orientation(rng, max_tilt_deg, 15.0)
            if float(R[:, 2] @ beam.direction) < 0.5:
                continue
            u, v = _spot_place(rng, board, places)
            t = hit - R @ np.array([u * sq, v * sq, 0.0])
            if _fits_in_image(camera, board, R, t, 8.0, st):
                out.append((R, t))
                break
        else:
            raise OptionError(
                f"beam {beam.id} at depth {z:.0f} mm is outside the camera's view (or the board "
                "cannot be placed around it): choose other depths or another rig"
            )
    return out


#: Where :func:`beam_poses` puts the spots.
SPOT_PLACES = ("anywhere", "squares", "edges")


def _spot_place(rng: np.random.Generator, board: Board, places: str) -> tuple[float, float]:
    """Board coordinates (in squares) of a spot placed as :func:`beam_poses` says."""
    if places == "anywhere":
        return rng.uniform(-0.5, board.cols - 0.5), rng.uniform(-0.5, board.rows - 0.5)
    if places == "squares":
        u = rng.integers(0, board.cols + 1) - 0.5 + rng.uniform(-0.25, 0.25)
        return float(u), float(rng.integers(0, board.rows + 1) - 0.5 + rng.uniform(-0.25, 0.25))
    on_line = [rng.integers(0, board.cols - 1) + rng.uniform(-0.1, 0.1)]
    on_line.append(rng.integers(0, board.rows - 1) + rng.uniform(-0.1, 0.1))
    across = [rng.uniform(0.0, board.cols - 1), rng.uniform(0.0, board.rows - 1)]
    kind = rng.integers(0, 3)  # 0: a vertical edge, 1: a horizontal one, 2: a corner
    u = on_line[0] if kind != 1 else across[0]
    v = on_line[1] if kind != 0 else across[1]
    return float(u), float(v)


def intrinsic_poses(
    camera: CameraModel,
    board: Board,
    n: int,
    rng: np.random.Generator,
    settings: RenderSettings | None = None,
) -> list[tuple[FloatArray, FloatArray]]:
    """``n`` board poses for the camera calibration: close, tilted, spread over the image."""
    st = settings or RenderSettings()
    w, h = camera.image_size
    f = camera.matrix[0, 0]
    size_mm = max(board.cols + 1, board.rows + 1) * board.square_mm
    # a depth at which the board spans about half the image width
    z_ref = f * size_mm / (0.5 * w)
    out: list[tuple[FloatArray, FloatArray]] = []
    attempts = 0
    while len(out) < n and attempts < 200 * max(n, 1):
        attempts += 1
        R = random_orientation(rng, 40.0, 30.0)
        z = z_ref * rng.uniform(0.8, 1.4)
        px = np.array([rng.uniform(0.1, 0.9) * w, rng.uniform(0.1, 0.9) * h])
        ray = np.linalg.solve(camera.matrix, np.array([px[0], px[1], 1.0]))
        centre_board = np.array(
            [(board.cols - 1) * board.square_mm / 2, (board.rows - 1) * board.square_mm / 2, 0]
        )
        t = ray * z - R @ centre_board
        if _fits_in_image(camera, board, R, t, 6.0, st):
            out.append((R, t))
    if len(out) < n:
        raise OptionError(
            "could not place the board for the camera-calibration views; use a smaller board"
        )
    return out


# --- datasets ------------------------------------------------------------------------------


@dataclass
class DatasetSpec:
    """What :func:`write_dataset` renders.

    Attributes
    ----------
    rig:
        The true beams (calibration frame = the camera's).
    camera:
        The true camera.
    board:
        The chessboard.
    poses_per_beam:
        Images per beam.
    depth_mm, depth_range_mm:
        Spot depths are spread evenly over ``depth_mm +- depth_range_mm / 2`` (jittered).
    intrinsic_views:
        Chessboard-only views in ``intrinsics/`` (0 for none).
    camera_file:
        Write ``camera.yaml`` with the true intrinsics.
    seed:
        Seed of everything random.
    settings:
        Appearance.
    spot_places:
        Where the spots land on the board (see :func:`beam_poses`).
    """

    rig: Rig
    camera: CameraModel
    board: Board
    poses_per_beam: int = 8
    depth_mm: float = 1500.0
    depth_range_mm: float = 500.0
    intrinsic_views: int = 12
    camera_file: bool = False
    seed: int = 0
    settings: RenderSettings = field(default_factory=RenderSettings)
    spot_places: str = "anywhere"


def _render_job(args: tuple[CameraModel, Board, View, RenderSettings, str]) -> list[dict[str, Any]]:
    import cv2

    camera, board, view, st, path = args
    img, spots = render_view(camera, board, view, st)
    ok, buf = cv2.imencode(".png", img)
    if not ok:  # pragma: no cover
        raise OSError(f"cannot encode {path}")
    Path(path).write_bytes(buf.tobytes())
    return spots


def _pose_entry(R: FloatArray, t: FloatArray) -> dict[str, Any]:
    import cv2

    r, _ = cv2.Rodrigues(R)
    return {"rvec": np.asarray(r).ravel().tolist(), "t_cam_board_mm": np.asarray(t).tolist()}


def _write_camera_file(path: Path, camera: CameraModel) -> None:
    """The intrinsics in ldvtool's form (``camera.yaml``), for ``--intrinsics``."""
    import yaml

    section = {k: v for k, v in camera.section().items() if k != "source"}
    path.write_text(yaml.safe_dump(section, sort_keys=False), encoding="utf-8")


# what write_dataset writes: top-level entries, and the files of each of its folders
_DATASET_FILES = {"camera.yaml"}
_DATASET_FOLDERS = {
    "beam_": ("img_*.png",),
    "intrinsics": ("view_*.png",),
    "truth": ("rig.yaml", "images.yaml"),
}


def check_dataset_folder(
    out: str | Path,
    *,
    overwrite: bool = False,
    inputs: dict[str, str | Path | None] | None = None,
) -> None:
    """Refuse (:class:`InputFileError`) to write a dataset into ``out`` when that would lose
    data: ``out`` is not a folder, is the working folder or an ancestor, or holds one of
    ``inputs`` (always); it is not empty (unless ``overwrite``); it holds anything that
    :func:`write_dataset` does not write (always)."""
    out = Path(out)
    check_output_folder(out, inputs)
    if not out.is_dir() or not any(out.iterdir()):
        return
    if not overwrite:
        raise InputFileError(out, "folder exists and is not empty (use --force to replace it)")
    foreign = []
    for entry in sorted(out.iterdir()):
        key = "beam_" if entry.name.startswith("beam_") else entry.name
        if entry.is_symlink() or not (entry.is_dir() or key in _DATASET_FILES):
            foreign.append(entry.name)
        elif entry.is_dir() and key not in _DATASET_FOLDERS:
            foreign.append(f"{entry.name}/")
        elif entry.is_dir():
            foreign += [
                f"{entry.name}/{p.name}" + ("/" if p.is_dir() else "")
                for p in sorted(entry.iterdir())
                if p.is_symlink()
                or not p.is_file()
                or not any(p.match(pattern) for pattern in _DATASET_FOLDERS[key])
            ]
    if foreign:
        listed = ", ".join(foreign[:4]) + (", ..." if len(foreign) > 4 else "")
        raise InputFileError(
            out, f"not a calibration dataset (holds {listed}): refusing to replace it"
        )


def write_dataset(
    out_dir: str | Path,
    spec: DatasetSpec,
    *,
    workers: int | None = None,
    overwrite: bool = False,
    progress: Callable[[int, int], None] | None = None,
    command: str | None = None,
) -> dict[str, Any]:
    """Render a dataset into ``out_dir`` (built in a temporary folder, then moved into place).

    Returns a summary ``{images, beams, intrinsic_views, folder}``. Raises :class:`InputFileError`
    when ``out_dir`` exists and is not empty (unless ``overwrite``), :class:`OptionError` when
    the rig's beams cannot be seen at the asked depths.
    """
    import yaml

    from ldvtool.io.calibration import build_document, dump_document

    out = Path(out_dir)
    check_dataset_folder(out, overwrite=overwrite)
    parent = out.resolve().parent
    if not parent.is_dir():
        raise InputFileError(out, f"cannot write: folder {parent} does not exist")
    rng = np.random.default_rng(spec.seed)
    st = spec.settings
    jobs: list[tuple[str, View]] = []
    truth_images: list[dict[str, Any]] = []
    if spec.intrinsic_views > 0:
        for k, (R, t) in enumerate(
            intrinsic_poses(spec.camera, spec.board, spec.intrinsic_views, rng, st)
        ):
            rel = f"intrinsics/view_{k:03d}.png"
            jobs.append((rel, View(R, t, (), int(rng.integers(2**31)))))
            truth_images.append({"file": rel, **_pose_entry(R, t)})
    n = spec.poses_per_beam
    for beam in spec.rig.beams:
        base = np.linspace(-0.5, 0.5, n) if n > 1 else np.zeros(1)
        jitter = rng.uniform(-0.25, 0.25, n) / max(n - 1, 1)
        depths = spec.depth_mm + spec.depth_range_mm * (base + jitter)
        for k, (R, t) in enumerate(
            beam_poses(
                spec.camera, spec.board, beam, depths, rng, settings=st, places=spec.spot_places
            )
        ):
            rel = f"beam_{beam.id}/img_{k:03d}.png"
            jobs.append((rel, View(R, t, (beam,), int(rng.integers(2**31)))))
            truth_images.append({"file": rel, "beam": beam.id, **_pose_entry(R, t)})
    with staged_folder(out, lambda p: check_dataset_folder(p, overwrite=overwrite)) as tmp:
        for rel, _ in jobs:
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp / "truth").mkdir()
        args = [(spec.camera, spec.board, v, st, str(tmp / rel)) for rel, v in jobs]
        results = _run(args, workers, progress)
        for entry, spots in zip(truth_images, results, strict=True):
            if spots:
                entry["spot_pixel"] = np.asarray(spots[0]["pixel"]).tolist()
                entry["spot_point_mm"] = np.asarray(spots[0]["point_mm"]).tolist()
        cam_section = spec.camera.section()
        doc = build_document(spec.rig, None, command=command, replace={"camera": cam_section})
        (tmp / "truth" / "rig.yaml").write_text(dump_document(doc), encoding="utf-8")
        meta = {
            "board": {
                "cols": spec.board.cols,
                "rows": spec.board.rows,
                "square_mm": spec.board.square_mm,
            },
            "depth_mm": spec.depth_mm,
            "depth_range_mm": spec.depth_range_mm,
            "seed": spec.seed,
            "settings": {k: float(v) for k, v in vars(st).items()},
            "images": truth_images,
        }
        (tmp / "truth" / "images.yaml").write_text(
            yaml.safe_dump(meta, sort_keys=False, width=100), encoding="utf-8"
        )
        if spec.camera_file:
            _write_camera_file(tmp / "camera.yaml", spec.camera)
    return {
        "folder": str(out),
        "images": len(jobs),
        "beams": spec.rig.ids,
        "intrinsic_views": spec.intrinsic_views,
    }


def write_frames(
    out_dir: str | Path,
    camera: CameraModel,
    board: Board,
    poses: NDArray[np.float64],
    seed: int,
    *,
    workers: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[Path]:
    """Render one numbered PNG frame per board pose into ``out_dir``, with ``camera.yaml``.

    ``poses`` (K, 4, 4) are board-to-camera poses (mm); frame k's noise is seeded by ``seed``
    and k. The frames are built in a temporary folder beside ``out_dir`` and moved into place
    when all are written; ``camera.yaml`` holds the intrinsics (ldvtool's form) for
    ``ldvtool track --intrinsics``. Raises :class:`InputFileError` when ``out_dir`` exists and
    is not an empty folder.
    """

    out = Path(out_dir)
    check_output_folder(out)

    def check_empty(folder: Path) -> None:
        if not folder.is_dir() or any(folder.iterdir()):
            raise InputFileError(folder, "exists and is not an empty folder")

    if out.exists():
        check_empty(out)
    G = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    width = len(str(len(G)))
    names = [f"frame_{k:0{width}d}.png" for k in range(len(G))]
    with staged_folder(out, check_empty) as tmp:
        st = RenderSettings()
        views = [View(g[:3, :3], g[:3, 3], (), seed=seed * 100_003 + k) for k, g in enumerate(G)]
        args = [(camera, board, v, st, str(tmp / n)) for v, n in zip(views, names, strict=True)]
        _run(args, workers, progress)
        _write_camera_file(tmp / "camera.yaml", camera)
    return [out / n for n in names]


def _run(
    args: list[Any], workers: int | None, progress: Callable[[int, int], None] | None
) -> list[list[dict[str, Any]]]:
    from ldvtool.calibration.dataset import run_jobs

    return run_jobs([(_render_job, (a,)) for a in args], workers=workers, progress=progress)
