"""The laser spot's centre on the chessboard, to sub-pixel accuracy, wherever it lands.

A plain thresholded centroid is biased where the spot straddles an edge or a corner: the board
reflects the laser as it reflects the room light, so the half of the spot on a white square is
brighter than the half on a black one, and a saturated core clips the two differently. The board
pose tells where every square is, so the board's appearance under the spot is modelled instead:

1. Every pixel of the board is mapped to board coordinates (undistortion, Eq. 15's ray-plane
   intersection, the inverse pose). The checker pattern blurred by the optics is, near an edge
   or a corner, the product of two error functions (a separable pattern under a separable blur).
   The background is ``B(p) = a + b c(p)``, with c in [-1, 1] the blurred pattern, fitted
   robustly; the blur width is chosen from a few candidates by the same fit.
2. The residual ``I - B`` divided by the noise (estimated from the residual itself, separately
   on black and white squares) is smoothed; the spot is the significant positive blob. No blob
   is "no spot"; two separated blobs are "several spots".
3. Around the blob, the image is fitted by ``min(B(p) (1 + A g(p)), saturation)`` with g an
   elliptical Gaussian and (a, b) refitted locally: the spot's light scales with the albedo
   under it, and saturated pixels only say that the model reaches saturation there. The centre
   of g is the spot centre; its uncertainty comes from the fit's Jacobian.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ldvtool._arrays import FloatArray
from ldvtool.calibration.board import Board, BoardPose, printed_pattern, sample_footprint
from ldvtool.calibration.camera import CameraModel, pixel_rays, project_points

#: A blob is a spot when its smoothed significance exceeds this (noise sigmas).
DETECT_SIGMAS = 10.0
#: Two blobs closer than this many spot radii are one spot (speckle splits a spot).
MERGE_RADII = 4.0
#: The search covers the printed squares plus this much margin (squares).
SEARCH_MARGIN_SQUARES = 0.5
#: A second blob is a second spot when it is this strong relative to the first (or saturated).
OTHER_SPOT_RATIO = 0.4
#: The local fit uses at most this half-size of window (px).
MAX_HALF_WINDOW_PX = 40
#: Boards covering more pixels than this are searched on every other pixel.
COARSE_STRIDE_ABOVE_PX = 40000
#: A spot's significance is at least this multiple of the typical blob's (model errors).
STANDOUT_RATIO = 2.5
#: Candidate blur widths (px) of the background model.
BLUR_CANDIDATES_PX = (0.5, 0.8, 1.1, 1.5, 2.0)
#: The spot fit trusts the board's white margin this far beyond the printed squares (squares).
MARGIN_SQUARES = 0.25
#: The spot fit's black and white levels stay within this fraction of their difference of the
#: background model's (a broad faint spot would otherwise trade against them).
LEVEL_SLACK = 0.15
#: The spot fit's model errors, taken as noise: a misregistration of this many px of the
#: model image (pattern and spot) ...
MODEL_EDGE_PX = 0.02
#: ... and this relative error of the spot's light (speckle).
MODEL_SPECKLE = 0.1


class SpotError(ValueError):
    """No spot, several spots, or a spot that cannot be fitted; the message says which."""


@dataclass(frozen=True)
class Spot:
    """A laser spot found on the board.

    Attributes
    ----------
    pixel:
        (2,) the centre, px (distorted image coordinates, OpenCV convention).
    sigma_px:
        1-sigma uncertainty of the centre from the fit, px (RMS of the two axes).
    radius_px:
        1-sigma radius of the fitted Gaussian (geometric mean of the axes), px.
    peak_dn:
        Brightest pixel of the spot, DN.
    saturated_px:
        Number of saturated pixels in the spot.
    significance:
        Smoothed peak significance of the detection, noise sigmas.
    centroid_px:
        (2,) the plain thresholded centroid (pixels above half the spot's excess), px, for
        comparison only.
    blur_px:
        Blur width of the background model that fitted best, px.
    covariance_px2:
        (2, 2) covariance of the centre, px^2 (``sigma_px`` is the root of half its trace).
    """

    pixel: FloatArray
    sigma_px: float
    radius_px: float
    peak_dn: float
    saturated_px: int
    significance: float
    centroid_px: FloatArray
    blur_px: float
    covariance_px2: FloatArray | None = None

    def to_dict(self) -> dict[str, object]:
        return {
            "pixel": self.pixel.tolist(),
            "sigma_px": self.sigma_px,
            "radius_px": self.radius_px,
            "peak_dn": self.peak_dn,
            "saturated_px": self.saturated_px,
            "significance": self.significance,
            "centroid_px": self.centroid_px.tolist(),
        }


@dataclass(frozen=True)
class _Blob:
    peak: float  # smoothed significance, sigmas
    x: int  # px
    y: int
    area: int  # px above the detection level
    saturated: int  # saturated px in it


def _board_coords(
    px: FloatArray, camera: CameraModel, pose: BoardPose
) -> tuple[FloatArray, FloatArray]:
    """Board coordinates (mm) of (N, 2) pixels: undistort, meet the plane, undo the pose."""
    rays = pixel_rays(px, camera)
    n = pose.normal_cam
    t = pose.t_cam_board_mm
    s = float(n @ t) / (rays @ n)
    P = s[:, None] * rays - t
    B = P @ pose.R_cam_board  # R^T (X - t), row-wise
    return B[:, 0], B[:, 1]


def _pattern(
    u_mm: FloatArray, v_mm: FloatArray, board: Board, px_per_mm: float, blur_px: float
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """The blurred board c at board points, and a mask of points on the squares.

    c is in [-1, 1] on the squares (+1 on squares of even index parity) and +-1 (``margin``,
    white) on the margin once :func:`_with_margin` is applied; edges are blurred by a Gaussian
    of ``blur_px`` pixels, with ``px_per_mm`` the local scale.
    """
    from scipy.special import erf

    sq = board.square_mm
    # the nearest inner line (the outer boundaries are the margin's edges, blurred below)
    k_u = np.clip(np.round(u_mm / sq), 0, board.cols - 1)
    k_v = np.clip(np.round(v_mm / sq), 0, board.rows - 1)
    scale = px_per_mm / (math.sqrt(2.0) * blur_px)
    su = np.where(k_u % 2 == 0, 1.0, -1.0) * erf((u_mm - k_u * sq) * scale)
    sv = np.where(k_v % 2 == 0, 1.0, -1.0) * erf((v_mm - k_v * sq) * scale)
    # blurred indicator of the printed squares' area
    bu = 0.5 * (erf((u_mm + sq) * scale) - erf((u_mm - board.cols * sq) * scale))
    bv = 0.5 * (erf((v_mm + sq) * scale) - erf((v_mm - board.rows * sq) * scale))
    inside = (u_mm >= -sq) & (u_mm <= board.cols * sq) & (v_mm >= -sq) & (v_mm <= board.rows * sq)
    return np.stack([su * sv, bu * bv]), inside


def _with_margin(pattern: FloatArray, white_sign: float) -> FloatArray:
    """Blend the checker with the white margin: ``c m + w (1 - m)``."""
    c, m = pattern
    return np.asarray(c * m + white_sign * (1.0 - m), dtype=np.float64)


def _robust_linfit(A: FloatArray, y: FloatArray, iterations: int = 4) -> tuple[FloatArray, float]:
    """Least squares with iterative rejection of 3.5-MAD outliers; (coefficients, MAD sigma)."""
    keep = np.ones(len(y), dtype=bool)
    coef = np.zeros(A.shape[1])
    sigma = math.inf
    for _ in range(iterations):
        if keep.sum() < A.shape[1] + 2:
            break
        Ak = A[keep]
        # normal equations: a handful of columns, many rows (far cheaper than an SVD)
        coef = np.linalg.solve(Ak.T @ Ak + 1e-9 * np.eye(A.shape[1]), Ak.T @ y[keep])
        r = y - A @ coef
        sigma = 1.4826 * float(np.median(np.abs(r[keep] - np.median(r[keep])))) + 1e-9
        keep = np.abs(r) < 3.5 * sigma
    return coef, sigma


def find_spot(
    image: NDArray[np.generic],
    board: Board,
    pose: BoardPose,
    camera: CameraModel,
    *,
    saturation: float | None = None,
) -> Spot:
    """Find the laser spot on the board and its sub-pixel centre.

    Parameters
    ----------
    image:
        (H, W) grey image (8 or 16 bit, or float).
    board, pose, camera:
        The board, its pose in this image and the intrinsics.
    saturation:
        The level at which pixels clip (default: the image type's maximum).

    Raises
    ------
    SpotError
        No spot, several spots, or a fit that does not converge.
    """
    import cv2
    from scipy import ndimage

    img = np.asarray(image)
    if saturation is None:
        saturation = (
            float(np.iinfo(img.dtype).max)
            if np.issubdtype(img.dtype, np.integer)
            else float(img.max())
        )
    im = img.astype(np.float64)
    h, w = im.shape[:2]
    # the board region in the image
    outline = board.outline_mm(1.0 + SEARCH_MARGIN_SQUARES)
    P = outline @ pose.R_cam_board.T + pose.t_cam_board_mm
    poly = project_points(P, camera)
    x0 = int(max(0, math.floor(poly[:, 0].min())))
    x1 = int(min(w, math.ceil(poly[:, 0].max()) + 1))
    y0 = int(max(0, math.floor(poly[:, 1].min())))
    y1 = int(min(h, math.ceil(poly[:, 1].max()) + 1))
    if x1 - x0 < 8 or y1 - y0 < 8:
        raise SpotError("the board is too small in the image to look for the spot")
    mask = np.zeros((y1 - y0, x1 - x0), dtype=np.uint8)
    cv2.fillPoly(mask, [np.round(poly - [x0, y0]).astype(np.int32)], 1)
    # the search runs on every other pixel of a large board (the spot still spans several)
    st = 2 if int(mask.sum()) > COARSE_STRIDE_ABOVE_PX else 1
    mask = np.ascontiguousarray(mask[::st, ::st])
    yy, xx = np.nonzero(mask)
    pix = np.column_stack([xx * st + x0, yy * st + y0]).astype(np.float64)
    u, v = _board_coords(pix, camera, pose)
    corners = board.object_points()
    cpx = project_points(corners @ pose.R_cam_board.T + pose.t_cam_board_mm, camera)
    grid = cpx.reshape(board.rows, board.cols, 2)
    sq_px = float(
        np.median(
            np.concatenate(
                [
                    np.linalg.norm(np.diff(grid, axis=1), axis=2).ravel(),
                    np.linalg.norm(np.diff(grid, axis=0), axis=2).ravel(),
                ]
            )
        )
    )
    ppm = sq_px / board.square_mm
    vals = im[yy * st + y0, xx * st + x0]

    # background over the whole board (blur width chosen on it)
    best = None
    stride = max(1, len(u) // 20000)  # the blur width is chosen on a subsample
    us, vs, ys = u[::stride], v[::stride], vals[::stride]
    for blur in BLUR_CANDIDATES_PX:
        pat, inside = _pattern(us, vs, board, ppm, blur)
        c = pat[0] * pat[1]
        A = np.column_stack([np.ones(inside.sum()), c[inside]])
        coef, sig = _robust_linfit(A, ys[inside])
        if best is None or sig < best[0]:
            best = (sig, blur, coef)
    assert best is not None
    _, blur, (_, b) = best
    pat, inside = _pattern(u, v, board, ppm, blur)
    c = _with_margin(pat, math.copysign(1.0, b))  # the margin is white
    # a smooth illumination: background = (a + b c) scaled by a fitted plane in the image
    A = np.column_stack([np.ones_like(c), c, (pix[:, 0] - x0) * np.ones_like(c), (pix[:, 1] - y0)])
    A = np.column_stack(
        [
            A[:, 0],
            A[:, 1],
            A[:, 2] * 1e-3,
            A[:, 3] * 1e-3,
            c * (pix[:, 0] - x0) * 1e-3,
            c * (pix[:, 1] - y0) * 1e-3,
        ]
    )
    sub = max(1, len(vals) // 30000)
    coef, _ = _robust_linfit(A[::sub], vals[::sub])
    bg = A @ coef
    resid = vals - bg
    white = c * math.copysign(1.0, coef[1]) > 0.5
    black = c * math.copysign(1.0, coef[1]) < -0.5
    sig_w = _mad(resid[white]) if white.sum() > 20 else _mad(resid)
    sig_b = _mad(resid[black]) if black.sum() > 20 else _mad(resid)
    pw = np.clip((c * math.copysign(1.0, coef[1]) + 1) / 2, 0, 1)
    # noise, plus a model-error term at edges (a 0.1 px misregistration of the pattern)
    edge = 0.1 * abs(float(coef[1])) * (1.0 - np.abs(c))
    noise = np.sqrt(sig_b**2 * (1 - pw) + sig_w**2 * pw + edge**2 + 0.5**2)
    z = np.zeros(mask.shape)
    z[yy, xx] = resid / noise
    sm = 1.5 / st
    zs = ndimage.gaussian_filter(z, sm) * (2 * math.sqrt(math.pi) * sm)  # unit-noise scale
    zs[mask == 0] = 0
    peak = float(zs.max())
    if peak < DETECT_SIGMAS:
        raise SpotError(f"no laser spot found on the board (strongest blob {peak:.1f} sigma)")
    labels, _ = ndimage.label(zs > DETECT_SIGMAS)
    sat_img = np.zeros(mask.shape, dtype=bool)
    sat_img[yy, xx] = vals >= saturation - 0.5
    blobs = []
    for k, sl in enumerate(ndimage.find_objects(labels), start=1):
        if sl is None:
            continue
        sel = labels[sl] == k
        zk = np.where(sel, zs[sl], 0.0)
        iy, ix = np.unravel_index(int(np.argmax(zk)), zk.shape)
        blobs.append(
            _Blob(
                float(zk[iy, ix]),
                (ix + sl[1].start) * st + x0,
                (iy + sl[0].start) * st + y0,
                int(sel.sum()) * st * st,
                int(sat_img[sl][sel].sum()),
            )
        )
    blobs.sort(key=lambda bl: -bl.peak)
    # model errors (at edges and corners) make weak blobs everywhere; a spot stands out of them
    weak = [bl.peak for bl in blobs[2:]]
    floor = float(np.median(weak)) if len(weak) >= 3 else 0.5 * DETECT_SIGMAS
    level = max(DETECT_SIGMAS, STANDOUT_RATIO * floor)
    spots = [bl for bl in blobs if bl.peak >= level or bl.saturated >= 3]
    if not spots:
        raise SpotError(
            f"no laser spot found on the board (strongest blob {peak:.1f} sigma, "
            f"{level:.1f} needed)"
        )
    main = spots[0]
    r_main = math.sqrt(main.area / math.pi)
    others = [
        bl
        for bl in spots[1:]
        if bl.area >= 4 * st * st
        and math.hypot(bl.x - main.x, bl.y - main.y) > MERGE_RADII * max(r_main, 2.0)
        and (bl.peak > OTHER_SPOT_RATIO * main.peak or bl.saturated >= 3)
    ]
    if others:
        where = ", ".join(f"({bl.x:.0f}, {bl.y:.0f})" for bl in [main, *others])
        raise SpotError(f"{1 + len(others)} laser spots found on the board, at {where} px")
    # the local fit
    half = int(min(MAX_HALF_WINDOW_PX, max(8, round(2.5 * r_main + 6))))
    cx0, cy0 = main.x, main.y
    wx0, wx1 = max(0, cx0 - half), min(w, cx0 + half + 1)
    wy0, wy1 = max(0, cy0 - half), min(h, cy0 + half + 1)
    WY, WX = np.mgrid[wy0:wy1, wx0:wx1]
    wpix = np.column_stack([WX.ravel(), WY.ravel()]).astype(np.float64)
    wu, wv = _board_coords(wpix, camera, pose)
    wpat, _ = _pattern(wu, wv, board, ppm, blur)
    wc = _with_margin(wpat, math.copysign(1.0, b))
    obs = im[wy0:wy1, wx0:wx1].ravel()
    bg0 = (
        np.column_stack(
            [
                np.ones_like(wc),
                wc,
                (wpix[:, 0] - x0) * 1e-3,
                (wpix[:, 1] - y0) * 1e-3,
                wc * (wpix[:, 0] - x0) * 1e-3,
                wc * (wpix[:, 1] - y0) * 1e-3,
            ]
        )
        @ coef
    )
    excess = obs - bg0
    sat = obs >= saturation - 0.5
    # plain centroid: pixels above half the maximum excess
    thr = 0.5 * float(excess.max())
    sel = excess > thr
    centroid = (wpix[sel] * excess[sel, None]).sum(axis=0) / max(float(excess[sel].sum()), 1e-9)
    wsig = np.sqrt(
        sig_b**2 * (1 - np.clip((wc * math.copysign(1, coef[1]) + 1) / 2, 0, 1))
        + sig_w**2 * np.clip((wc * math.copysign(1, coef[1]) + 1) / 2, 0, 1)
    )
    white_sign = math.copysign(1.0, float(coef[1]))
    sgn = wc * white_sign
    lev_w = float(np.median(bg0[sgn > 0.9])) if np.any(sgn > 0.9) else float(coef[0] + abs(coef[1]))
    lev_b = (
        float(np.median(bg0[sgn < -0.9])) if np.any(sgn < -0.9) else float(coef[0] - abs(coef[1]))
    )
    pixel, cov_px2, radius, blur_fit = _fit_spot(
        (wx0, wy0, wx1, wy1),
        obs.reshape(WY.shape),
        camera,
        pose,
        board,
        white_sign,
        (lev_b, lev_w),
        wsig.reshape(WY.shape),
        saturation,
        centroid,
        r_main,
        blur,
    )
    if not (wx0 - 1 <= pixel[0] <= wx1 and wy0 - 1 <= pixel[1] <= wy1):
        raise SpotError("the spot fit did not converge (centre left its window)")
    return Spot(
        pixel=pixel,
        sigma_px=math.sqrt(max(0.0, 0.5 * float(np.trace(cov_px2)))),
        radius_px=radius,
        peak_dn=float(obs.max()),
        saturated_px=int(sat.sum()),
        significance=peak,
        centroid_px=np.asarray(centroid, dtype=np.float64),
        blur_px=float(blur_fit),
        covariance_px2=cov_px2,
    )


def _mad(x: FloatArray) -> float:
    return 1.4826 * float(np.median(np.abs(x - np.median(x)))) + 1e-9


def _fit_spot(
    box: tuple[int, int, int, int],
    obs: FloatArray,
    camera: CameraModel,
    pose: BoardPose,
    board: Board,
    white_sign: float,
    levels: tuple[float, float],  # black and white levels, DN
    wsig: FloatArray,
    saturation: float,
    start: FloatArray,
    r_blob: float,
    blur0: float,
) -> tuple[FloatArray, FloatArray, float, float]:
    """Fit ``min(blur(h (1 + A g)), saturation)`` in the window ``box`` (x0, y0, x1, y1).

    h is the board's sharp pattern (two levels), g an elliptical Gaussian; the product is
    blurred (Gaussian, width fitted) after the spot's light is reflected by the pattern and
    before the sensor clips, as in a camera. Returns centre (2,), its (2, 2) covariance (px^2),
    the radius and the blur, px.
    """
    import cv2
    from scipy.optimize import least_squares

    x0, y0, x1, y1 = box
    ss = 2  # supersampling
    pad = 4
    nx, ny = x1 - x0 + 2 * pad, y1 - y0 + 2 * pad
    gx = x0 - pad + (np.arange(nx * ss) + 0.5) / ss - 0.5
    gy = y0 - pad + (np.arange(ny * ss) + 0.5) / ss - 0.5
    GX, GY = np.meshgrid(gx, gy)
    pts = np.column_stack([GX.ravel(), GY.ravel()])
    u, v = (c.reshape(GX.shape) for c in _board_coords(pts, camera, pose))
    # the print averaged over each sample (a camera integrates over its pixels)
    checker, in_squares = printed_pattern(u, v, *sample_footprint(u, v), board)
    whiteness = 0.5 * (1.0 + white_sign * (in_squares * checker + (1.0 - in_squares) * white_sign))
    # the margin's width is not known: pixels farther out than MARGIN_SQUARES may be off the
    # board, and are left out of the fit
    sq, m = board.square_mm, MARGIN_SQUARES * board.square_mm
    pu, pv = (c.reshape(ny, ss, nx, ss).mean(axis=(1, 3))[pad:-pad, pad:-pad] for c in (u, v))
    on_print = (pu >= -sq - m) & (pu <= board.cols * sq + m)
    on_print &= (pv >= -sq - m) & (pv <= board.rows * sq + m)
    wsig = np.where(on_print, wsig, np.inf)
    lb = max(levels[0], 0.0)
    lw = max(levels[1], lb + 1.0)
    a0 = max(float(obs.max()) / max(lw, 1.0), 1.0)
    s0 = max(0.6 * r_blob, 1.0)
    p0 = np.array(
        [
            start[0],
            start[1],
            math.log(a0),
            -math.log(s0),
            0.0,
            -math.log(s0),
            lb,
            lw,
            math.log(blur0),
        ]
    )
    s_max = 3.0 * max(r_blob, 1.0) + 3.0
    # the Gaussian is no wider than the blob the detection found (its pixels many sigmas above
    # the noise): a wider one is a faint halo that explains the model's errors at edges
    r_max = 1.5 * max(r_blob, 1.0) + 2.0
    lo = [
        start[0] - s_max,
        start[1] - s_max,
        -3.0,
        -math.log(r_max),
        -5.0,
        -math.log(r_max),
        max(0.0, lb - LEVEL_SLACK * (lw - lb)),
        lw - LEVEL_SLACK * (lw - lb),
        math.log(0.2),
    ]
    hi = [
        start[0] + s_max,
        start[1] + s_max,
        12.0,
        math.log(1 / 0.3),
        5.0,
        math.log(1 / 0.3),
        lb + LEVEL_SLACK * (lw - lb),
        lw + LEVEL_SLACK * (lw - lb),
        math.log(4.0),
    ]
    p0 = np.clip(p0, np.array(lo) + 1e-6, np.array(hi) - 1e-6)

    def unclipped(p: FloatArray, spot: bool = True) -> FloatArray:
        """The image before the sensor clips (the background alone without ``spot``)."""
        cx, cy, la, l11, l21, l22, lvb, lvw, lbl = p
        h = lvb + (lvw - lvb) * whiteness
        if spot:
            dx = GX - cx
            dy = GY - cy
            q1 = math.exp(l11) * dx + l21 * dy
            q2 = math.exp(l22) * dy
            h = h * (1.0 + math.exp(la) * np.exp(-0.5 * (q1 * q1 + q2 * q2)))
        blurred = cv2.GaussianBlur(h, (0, 0), ss * math.exp(lbl))
        return np.asarray(blurred.reshape(ny, ss, nx, ss).mean(axis=(1, 3))[pad:-pad, pad:-pad])

    def model(p: FloatArray) -> FloatArray:
        return np.asarray(np.minimum(unclipped(p), saturation))

    weights = wsig

    def resid(p: FloatArray) -> FloatArray:
        return np.asarray(((model(p) - obs) / weights).ravel())

    def solve(start: FloatArray, tol: float = 1e-8) -> Any:
        return least_squares(
            resid,
            start,
            bounds=(lo, hi),
            loss="soft_l1",
            f_scale=3.0,
            x_scale="jac",
            max_nfev=300,
            tr_solver="lsmr",
            ftol=tol,
            xtol=tol,
        )

    two_passes = MODEL_EDGE_PX > 0 or MODEL_SPECKLE > 0
    res = solve(p0, 1e-4 if two_passes else 1e-8)  # the first pass only sets the weights
    if two_passes:
        # the model's own errors, as noise: a pixel whose value moves fast with the pattern's
        # and the spot's positions (an edge lit by the spot, the rim of the saturated core)
        # depends on the blur's exact shape, and the spot's light carries speckle
        full = np.minimum(unclipped(res.x), saturation)
        gy_, gx_ = np.gradient(full)
        spot_dn = full - np.minimum(unclipped(res.x, spot=False), saturation)
        weights = np.sqrt(
            wsig**2 + (MODEL_EDGE_PX**2) * (gx_**2 + gy_**2) + (MODEL_SPECKLE * spot_dn) ** 2
        )
        res = solve(np.clip(res.x, np.array(lo) + 1e-9, np.array(hi) - 1e-9))
    p = res.x
    J = res.jac
    dof = max(1, int(np.isfinite(weights).sum()) - len(p))
    s2 = 2.0 * float(res.cost) / dof
    cov = np.linalg.pinv(J.T @ J) * s2
    if res.status <= 0:
        raise SpotError("the spot fit did not converge")
    radius = math.exp(-0.5 * (p[3] + p[5]))
    cov_px2 = np.asarray(0.5 * (cov[:2, :2] + cov[:2, :2].T), dtype=np.float64)
    return np.array([p[0], p[1]], dtype=np.float64), cov_px2, radius, math.exp(p[8])
