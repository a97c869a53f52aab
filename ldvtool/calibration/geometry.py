"""Pure maths of the beam calibration (paper Sec. 3.3): spot rays to board points, points to lines.

Frames: the calibration camera's (OpenCV: x right, y down, z forward). Lengths in mm.

- :func:`intersect_rays_with_board` is Eq. 15: the board pose (R, T) maps board coordinates to
  camera coordinates, the board plane is ``n . x = n . T`` with ``n = R [0 0 1]^T``, and the camera
  ray ``x = s r`` through an undistorted spot pixel meets it at ``s = (n . T) / (n . r)``.
- :func:`fit_line_paper` is the paper's fit: ``o = [x_o, y_o, 0]``, ``l = [x_l, y_l, 1]``, two
  linear regressions (x on z, y on z), then ``l`` normalised.
- :func:`fit_line_tls` is the total-least-squares line (centroid and principal axis), and
  :func:`fit_line_robust` wraps it in a least-median-of-squares start and iterative rejection of
  points farther than a robust multiple of the residual scale.

Both fits report the same statistics (:class:`LineFit`), including the covariance of the line
parameters propagated from the scatter of the points about the line.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from ldvtool._arrays import BoolArray, FloatArray
from ldvtool.core.model import as_points, as_vector3
from ldvtool.core.se3 import perpendicular_basis

#: Points farther from the robust line than this many robust standard deviations are rejected.
DEFAULT_REJECT_SIGMAS = 3.0
#: ... but never when closer than this (mm): below it, scatter is as good as a lab can measure.
DEFAULT_REJECT_FLOOR_MM = 0.2
#: Fewer points than this along a beam and the fit cannot reject anything.
MIN_POINTS_FOR_REJECTION = 4


@dataclass(frozen=True)
class LineFit:
    """A 3-D line fitted to points, with its statistics.

    :func:`fit_line_robust`, :func:`fit_line_tls` and :func:`fit_line_paper` return it for a
    beam's spots on the board (camera frame, mm); ``point_mm`` and ``direction`` are what the
    calibration file stores for the beam.

    Attributes
    ----------
    method:
        ``"robust"`` (total least squares with outlier rejection) or ``"paper"`` (Sec. 3.3).
    point_mm:
        (3,) the point where the line crosses z = 0, mm (the point files store).
    direction:
        (3,) unit direction, oriented towards +z.
    inliers:
        (K,) True for points used in the final fit.
    distances_mm:
        (K,) distance of every point (used or rejected) from the fitted line, mm.
    rms_mm, max_mm:
        RMS and largest distance of the used points from the line, mm.
    span_mm:
        Extent of the used points along the line, mm.
    z_range_mm:
        (2,) smallest and largest depth z of the used points, mm.
    covariance:
        (6, 6) covariance of ``(point_mm, direction)`` (mm and unit-vector components), from
        the scatter of the used points about the line; NaN when there are too few points.
    direction_sigma_deg:
        1-sigma angular uncertainty of the direction, deg (root of the larger eigenvalue of the
        direction covariance).
    """

    method: str
    point_mm: FloatArray
    direction: FloatArray
    inliers: BoolArray
    distances_mm: FloatArray
    rms_mm: float
    max_mm: float
    span_mm: float
    z_range_mm: FloatArray
    covariance: FloatArray = field(repr=False)
    direction_sigma_deg: float = math.nan

    @property
    def n_used(self) -> int:
        return int(np.count_nonzero(self.inliers))

    @property
    def n_rejected(self) -> int:
        return int(self.inliers.size - np.count_nonzero(self.inliers))

    def point_at_z(self, z_mm: float) -> FloatArray:
        """(3,) the point of the line at depth ``z_mm``, mm."""
        return np.asarray(
            self.point_mm + (z_mm - self.point_mm[2]) / self.direction[2] * self.direction,
            dtype=np.float64,
        )

    def position_sigma_mm(self, z_mm: float) -> float:
        """1-sigma lateral uncertainty (mm, RMS of the two axes) of the line at depth ``z_mm``."""
        if not np.all(np.isfinite(self.covariance)):
            return math.nan
        # the point at depth z is o + (z / l_z) l: linear in (o, l) to first order
        lz = self.direction[2]
        s = z_mm / lz
        J = np.zeros((3, 6))
        J[:, :3] = np.eye(3)
        J[:, 3:] = s * np.eye(3) - np.outer(self.direction, [0.0, 0.0, z_mm / lz**2])
        C = J @ self.covariance @ J.T
        return float(math.sqrt(max(0.0, 0.5 * (C[0, 0] + C[1, 1]))))


def board_normal(R_cam_board: ArrayLike) -> FloatArray:
    """The board's normal in the camera frame, ``n = R [0 0 1]^T`` (3,)."""
    R = np.asarray(R_cam_board, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"R_cam_board must have shape (3, 3), got {R.shape}")
    return np.asarray(R[:, 2], dtype=np.float64)


def intersect_rays_with_board(
    rays_cam: ArrayLike, R_cam_board: ArrayLike, t_cam_board_mm: ArrayLike
) -> FloatArray:
    """Where camera rays meet the board plane (Eq. 15).

    Parameters
    ----------
    rays_cam:
        (N, 3) or (3,) ray directions from the camera centre, camera frame (for an undistorted
        pixel p: ``K^-1 [u, v, 1]^T``; any positive scale).
    R_cam_board:
        (3, 3) rotation from board to camera coordinates.
    t_cam_board_mm:
        (3,) the board origin in the camera frame, mm (OpenCV's tvec).

    Returns
    -------
    (N, 3) or (3,) the intersection points, mm, camera frame. A ray parallel to the board, or one
    meeting it behind the camera, gives NaN.
    """
    r = np.asarray(rays_cam, dtype=np.float64)
    single = r.ndim == 1
    r2 = as_points(r.reshape(1, 3) if single else r, "rays_cam")
    n = board_normal(R_cam_board)
    t = as_vector3(t_cam_board_mm, "t_cam_board_mm")
    denom = r2 @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        s = float(n @ t) / denom
    s = np.where((np.abs(denom) > 1e-12) & (s > 0), s, np.nan)
    p = s[:, None] * r2
    return p[0] if single else p


def point_line_distances(
    points_mm: ArrayLike, line_point_mm: ArrayLike, direction: ArrayLike
) -> FloatArray:
    """(K,) distances (mm) of (K, 3) points from the line through ``line_point_mm`` along
    ``direction``."""
    P = as_points(points_mm)
    o = as_vector3(line_point_mm, "line_point_mm")
    d = as_vector3(direction, "direction")
    d = d / np.linalg.norm(d)
    q = P - o
    perp = q - np.outer(q @ d, d)
    return np.asarray(np.linalg.norm(perp, axis=1), dtype=np.float64)


def _orient(direction: FloatArray) -> FloatArray:
    d = direction / np.linalg.norm(direction)
    return -d if d[2] < 0 else d


def _z0_point(point: FloatArray, direction: FloatArray) -> FloatArray:
    if abs(direction[2]) < 1e-12:
        return point.copy()
    return np.asarray(point - point[2] / direction[2] * direction, dtype=np.float64)


def line_covariance(
    points_mm: ArrayLike, line_point_mm: ArrayLike, direction: ArrayLike
) -> FloatArray:
    """Covariance (6, 6) of a line's ``(origin at z = 0 [mm], unit direction)`` from its points.

    The points' offsets perpendicular to the line are modelled as independent, isotropic and of
    the variance estimated from the residuals (``sum r^2 / (2 (K - 2))``). In the line's own
    frame the fit is then two straight-line regressions (offset and slope along two
    perpendicular axes, against the position t along the line); their covariance is propagated
    to the stored parametrisation by a numerical Jacobian. NaN for fewer than three points.

    Parameters
    ----------
    points_mm:
        (K, 3) the points used in the fit, mm.
    line_point_mm, direction:
        (3,) the fitted line.
    """
    P = as_points(points_mm)
    d = _orient(as_vector3(direction, "direction"))
    o = as_vector3(line_point_mm, "line_point_mm")
    K = P.shape[0]
    if K < 3:
        return np.full((6, 6), np.nan)
    c, e1, e2, t, r = _line_frame(P, o, d)
    r1, r2 = r[:, 0], r[:, 1]
    dof = max(1, 2 * (K - 2))
    var = float((r1 @ r1 + r2 @ r2) / dof)
    # per axis: r = a + b t  ->  cov([a, b]) = var * inv(G)
    G = np.array([[K, t.sum()], [t.sum(), t @ t]], dtype=np.float64)
    if np.linalg.cond(G) > 1e12:
        return np.full((6, 6), np.nan)
    Ginv = np.linalg.inv(G)
    C4 = np.zeros((4, 4))  # parameters (a1, a2, b1, b2)
    C4[np.ix_([0, 2], [0, 2])] = var * Ginv
    C4[np.ix_([1, 3], [1, 3])] = var * Ginv
    return _stored_covariance(c, d, e1, e2, C4)


def _line_frame(
    P: FloatArray, o: FloatArray, d: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """The line's point nearest the centroid of (K, 3) points ``P``, its perpendicular axes
    ``e1, e2``, the points' positions t (K,) along it and their offsets (K, 2) along e1, e2."""
    c = o + ((P.mean(axis=0) - o) @ d) * d
    e1, e2 = perpendicular_basis(d)
    q = P - c
    return c, e1, e2, q @ d, np.column_stack([q @ e1, q @ e2])


def line_covariance_propagated(
    points_mm: ArrayLike,
    point_covariances_mm2: ArrayLike,
    line_point_mm: ArrayLike,
    direction: ArrayLike,
) -> tuple[FloatArray, float]:
    """Covariance (6, 6) of a line's ``(origin at z = 0 [mm], unit direction)`` fitted by (total)
    least squares to points of known covariances, and the factor it was inflated by.

    The fit is, in the line's frame, two straight-line regressions of the offsets along e1 and
    e2 on the position t along the line, ``(a, b) = G^-1 sum_k x_k r_k`` with ``x_k = (1, t_k)``;
    each point's error enters through its offsets, of covariance ``S_k = E^T C_k E``
    (E = [e1 e2]), so to first order ``Cov(theta) = sum_k (G^-1 x_k)(G^-1 x_k)^T (x) S_k`` (the
    two axes correlated where the points' errors are). Where the points scatter about the line
    more than their covariances allow, the covariance is multiplied by the ratio of the sum of
    the squared offsets ``sum_k |r_k|^2`` to its expectation ``tr((I - H) S (I - H)^T)`` (the
    returned factor, else 1): when the ratio exceeds the 95 % quantile of a chi-square of
    Satterthwaite's degrees of freedom ``nu = tr(S_r)^2 / tr(S_r^2)`` over nu, S_r the
    residuals' covariance. NaN for fewer than three points.

    Parameters
    ----------
    points_mm:
        (K, 3) the points used in the fit, mm.
    point_covariances_mm2:
        (K, 3, 3) their covariances, mm^2.
    line_point_mm, direction:
        (3,) the fitted line.
    """
    from scipy.stats import chi2 as chi2_dist

    P = as_points(points_mm)
    Ck = np.asarray(point_covariances_mm2, dtype=np.float64).reshape(-1, 3, 3)
    d = _orient(as_vector3(direction, "direction"))
    o = as_vector3(line_point_mm, "line_point_mm")
    K = P.shape[0]
    if K < 3 or Ck.shape[0] != K:
        return np.full((6, 6), np.nan), math.nan
    c, e1, e2, t, r = _line_frame(P, o, d)
    X = np.column_stack([np.ones(K), t])
    G = X.T @ X
    if np.linalg.cond(G) > 1e12:
        return np.full((6, 6), np.nan), math.nan
    W = X @ np.linalg.inv(G)  # (K, 2): row k is (G^-1 x_k)^T
    E = np.column_stack([e1, e2])
    S = np.einsum("ai,kab,bj->kij", E, Ck, E)  # (K, 2, 2)
    C4 = np.zeros((4, 4))  # parameters (a1, a2, b1, b2)
    M = np.eye(K) - X @ W.T  # residuals r = M delta, per axis
    Sr = np.zeros((2 * K, 2 * K))  # covariance of the residuals (axis 1 then axis 2)
    for i in (0, 1):
        for j in (0, 1):  # the block of (a_i, b_i) with (a_j, b_j)
            C4[np.ix_([i, 2 + i], [j, 2 + j])] = np.einsum("k,kp,kq->pq", S[:, i, j], W, W)
            Sr[i * K : (i + 1) * K, j * K : (j + 1) * K] = (M * S[:, i, j]) @ M.T
    # the sum of squared offsets against its expectation; a weighted sum of chi-squares,
    # tested as a scaled chi-square of Satterthwaite's degrees of freedom
    expected = float(np.trace(Sr))
    dof = expected**2 / max(float(np.sum(Sr * Sr)), 1e-300)
    ratio = float(np.sum(r * r)) / expected if expected > 0 else math.nan
    factor = 1.0
    if math.isfinite(ratio) and ratio > float(chi2_dist.ppf(0.95, dof)) / dof:
        factor = ratio
    return _stored_covariance(c, d, e1, e2, factor * C4), factor


def _stored_covariance(
    c: FloatArray, d: FloatArray, e1: FloatArray, e2: FloatArray, C4: FloatArray
) -> FloatArray:
    """(6, 6) covariance of the stored ``(z = 0 point, direction)`` from the (4, 4) one of
    ``(a1, a2, b1, b2)``: offsets of the point ``c`` and slopes of ``d`` along ``e1, e2``."""

    def stored(theta: FloatArray) -> FloatArray:
        p = c + theta[0] * e1 + theta[1] * e2
        dd = d + theta[2] * e1 + theta[3] * e2
        dd = dd / np.linalg.norm(dd)
        return np.concatenate([_z0_point(p, dd), dd])

    J = np.zeros((6, 4))
    h = np.array([1e-3, 1e-3, 1e-6, 1e-6])
    for k in range(4):
        step = np.zeros(4)
        step[k] = h[k]
        J[:, k] = (stored(step) - stored(-step)) / (2 * h[k])
    return np.asarray(J @ C4 @ J.T, dtype=np.float64)


def with_covariance(fit: LineFit, covariance: FloatArray) -> LineFit:
    """``fit`` with another (6, 6) covariance (and the direction's 1-sigma that follows)."""
    from dataclasses import replace

    return replace(fit, covariance=covariance, direction_sigma_deg=_direction_sigma_deg(covariance))


def _direction_sigma_deg(cov: FloatArray) -> float:
    if not np.all(np.isfinite(cov)):
        return math.nan
    w = np.linalg.eigvalsh(cov[3:, 3:])
    return math.degrees(math.sqrt(max(0.0, float(w[-1]))))


def _make_fit(
    method: str, P: FloatArray, inliers: BoolArray, point: FloatArray, direction: FloatArray
) -> LineFit:
    d = _orient(direction)
    o = _z0_point(point, d)
    dist = point_line_distances(P, o, d)
    used = P[inliers]
    du = dist[inliers]
    t = (used - o) @ d
    cov = line_covariance(used, o, d)
    return LineFit(
        method=method,
        point_mm=o,
        direction=d,
        inliers=inliers.copy(),
        distances_mm=dist,
        rms_mm=float(np.sqrt(np.mean(du**2))) if du.size else math.nan,
        max_mm=float(du.max()) if du.size else math.nan,
        span_mm=float(t.max() - t.min()) if t.size else 0.0,
        z_range_mm=np.array([used[:, 2].min(), used[:, 2].max()]),
        covariance=cov,
        direction_sigma_deg=_direction_sigma_deg(cov),
    )


def _check_points(points_mm: ArrayLike) -> FloatArray:
    P = as_points(points_mm, "points_mm")
    if P.shape[0] < 2:
        raise ValueError(f"a line needs at least 2 points, got {P.shape[0]}")
    if not np.all(np.isfinite(P)):
        raise ValueError("points_mm contains NaN or infinite values")
    return P


def fit_line_paper(points_mm: ArrayLike) -> LineFit:
    """The paper's line fit (Sec. 3.3).

    With ``o = [x_o, y_o, 0]`` and ``l = [x_l, y_l, 1]``, each point ``p_j = o + k_j l`` has
    ``k_j = z_j``, so the fit is two linear least-squares regressions, ``x = x_o + x_l z`` and
    ``y = y_o + y_l z``; ``l`` is then normalised.

    Parameters
    ----------
    points_mm:
        (K, 3) points on the beam, mm, camera frame, K >= 2 at distinct depths.
    """
    P = _check_points(points_mm)
    z = P[:, 2]
    if float(np.ptp(z)) < 1e-9:
        raise ValueError("the paper's fit needs points at more than one depth z")
    M = np.column_stack([np.ones_like(z), z])
    coef, *_ = np.linalg.lstsq(M, P[:, :2], rcond=None)
    (xo, yo), (xl, yl) = coef[0], coef[1]
    return _make_fit(
        "paper",
        P,
        np.ones(P.shape[0], dtype=bool),
        np.array([xo, yo, 0.0]),
        np.array([xl, yl, 1.0]),
    )


def _tls(P: FloatArray) -> tuple[FloatArray, FloatArray]:
    c = P.mean(axis=0)
    _, _, vt = np.linalg.svd(P - c, full_matrices=False)
    return c, _orient(vt[0])


def fit_line_tls(points_mm: ArrayLike) -> LineFit:
    """Total-least-squares line through (K, 3) points (mm): centroid and principal axis."""
    P = _check_points(points_mm)
    c, d = _tls(P)
    return _make_fit("tls", P, np.ones(P.shape[0], dtype=bool), c, d)


def fit_line_robust(
    points_mm: ArrayLike,
    *,
    reject_sigmas: float = DEFAULT_REJECT_SIGMAS,
    floor_mm: float = DEFAULT_REJECT_FLOOR_MM,
    max_iterations: int = 10,
) -> LineFit:
    """Total-least-squares line with robust outlier rejection.

    Starts from the line through the pair of points with the least median of squared
    distances (all pairs are tried: beams have tens of points, not thousands), estimates the
    residual scale robustly (Rousseeuw's LMedS scale), rejects points farther than
    ``max(reject_sigmas * scale, floor_mm)``, refits by total least squares on the rest, and
    repeats with the scale of the kept points until the set of kept points stops changing.
    At most half of the points (minus one) are ever rejected.

    Parameters
    ----------
    points_mm:
        (K, 3) points on the beam, mm, camera frame, K >= 2.
    reject_sigmas:
        Rejection threshold in robust standard deviations of the distances.
    floor_mm:
        Points closer than this (mm) are always kept.
    max_iterations:
        Bound on the reweighting loop.
    """
    P = _check_points(points_mm)
    K = P.shape[0]
    if K < MIN_POINTS_FOR_REJECTION:
        fit = fit_line_tls(P)
        return _replace_method(fit, "robust")
    best: tuple[float, FloatArray, FloatArray] | None = None
    for i, j in itertools.combinations(range(K), 2):
        d = P[j] - P[i]
        n = float(np.linalg.norm(d))
        if n < 1e-9:
            continue
        med = float(np.median(point_line_distances(P, P[i], d / n) ** 2))
        if best is None or med < best[0]:
            best = (med, P[i], d / n)
    if best is None:
        raise ValueError("all points coincide: no line is defined")
    # LMedS scale with the small-sample correction (the line has 4 degrees of freedom)
    scale = 1.4826 * (1.0 + 5.0 / max(1, K - 4)) * math.sqrt(best[0])
    dist = point_line_distances(P, best[1], best[2])
    max_reject = (K - 1) // 2
    inliers = _keep(dist, max(reject_sigmas * scale, floor_mm), max_reject)
    c, d = _tls(P[inliers])
    for _ in range(max_iterations):
        dist = point_line_distances(P, c, d)
        used = dist[inliers]
        dof = max(1, used.size - 2)
        sigma = math.sqrt(float(used @ used) / dof)
        new = _keep(dist, max(reject_sigmas * sigma, floor_mm), max_reject)
        if np.array_equal(new, inliers):
            break
        inliers = new
        c, d = _tls(P[inliers])
    return _make_fit("robust", P, inliers, c, d)


def _keep(dist: FloatArray, threshold: float, max_reject: int) -> BoolArray:
    keep = dist <= threshold
    n_rej = dist.size - int(keep.sum())
    if n_rej > max_reject:
        # keep the closest points only
        order = np.argsort(dist)
        keep = np.zeros(dist.size, dtype=bool)
        keep[order[: dist.size - max_reject]] = True
    return keep


def _replace_method(fit: LineFit, method: str) -> LineFit:
    from dataclasses import replace

    return replace(fit, method=method)


def angle_between_deg(a: ArrayLike, b: ArrayLike) -> float:
    """Angle (deg) between two (3,) directions, ignoring their sign."""
    u = as_vector3(a, "a")
    v = as_vector3(b, "b")
    c = abs(float(u @ v)) / (float(np.linalg.norm(u)) * float(np.linalg.norm(v)))
    return math.degrees(math.acos(min(1.0, c)))
