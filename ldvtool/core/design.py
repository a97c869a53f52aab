"""Rig planning studies (paper Sec. 2.2.2, Fig. 2): kappa against the layout of a rig.

**Separation study** (Fig. 2(a)/(b)). The viewpoints lie on the plane z = 0: the first at the
frame origin, the second on the x axis and the third on the y axis, both at distance d from the
first. With more than three viewpoints, viewpoints 2 ... V sit at distance d at angles spread
evenly from the x axis (0 deg) to the y axis (90 deg), which keeps the paper's layout for V = 3.
Each viewpoint sends ``beams_per_viewpoint`` beams to fixed points of a target plane at
distance D, arranged by ``pattern``:

- ``interleaved`` (default): N = V * B points evenly spaced on a circle of radius R about the
  target centre, point p hit from viewpoint ``p mod V`` -- with 3 x 2 beams, each viewpoint's
  two beams hit opposite corners of a regular hexagon;
- ``grouped``: the same circle, consecutive points from the same viewpoint;
- ``random``: N points drawn uniformly in the disc of radius R (seeded), ``p mod V``.

The paper does not give the points of Fig. 2(a); ``interleaved`` with R = 100 mm (the
200 mm-diameter pattern limit of Sec. 2.2.2) is the assumption that reproduces its curve best
(kappa 521 at d = 600 mm and 484 at 650 mm, against the paper's "about 550 at 650 mm").

**Pattern study** (Sec. 2.2.2, text). d fixed (the paper: 600 mm); many random patterns of n
points drawn uniformly in a disc of radius R at distance D, point p from viewpoint ``p mod V``;
the distribution of kappa, the fractions below thresholds (the paper: 500 and 1000), and how
they change with n.

**Which origin.** kappa depends on the computation origin c (Eq. 13); at the frame origin (the
first viewpoint) it is 10-50 times larger than at c*, far from the paper's figures, so both
studies report kappa at the optimised origin c* = argmin kappa(A(c)) (Eq. 14), as a lab would
use the rig after ``ldvtool optimize-origin``. The separation study also gives kappa at the
frame origin [0, 0, 0] for comparison. The separation study finds c* with
:func:`~ldvtool.core.origin.global_method`; the pattern study, for thousands of rigs at once,
starts each rig at its closed-form variance-optimal origin and refines it with the batched
quasi-Newton descent :func:`~ldvtool.core.origin.refine_origins_stack` (on 200 seeded 6-point
patterns, 25 iterations end within 0.2 % of the global method's kappa for 90 % of them and
within 3 % for all). The per-DOF sigmas are predicted at the same origin as kappa, for
``noise_mm_s`` of white noise on every beam.

Lengths are mm; kappa is for mm with rad/s; sigmas are rad/s and mm/s.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ldvtool._arrays import FloatArray
from ldvtool.core.model import Rig
from ldvtool.core.origin import (
    Box,
    covariance_stack,
    global_method,
    kappa_of_stack,
    line_moments,
    matrices_at,
    refine_origins_stack,
    variance_optimal_offset,
)

PATTERNS: tuple[str, ...] = ("interleaved", "grouped", "random")
#: The paper's target distance (Sec. 2.2.2), mm.
PAPER_TARGET_DISTANCE_MM = 1500.0
#: Radius of the paper's largest scan pattern (a 200 mm-diameter circle at 1500 mm), mm.
PAPER_PATTERN_RADIUS_MM = 100.0
#: The paper's separation for the pattern study, mm.
PAPER_PATTERN_SEPARATION_MM = 600.0
#: The paper's thresholds for the pattern study.
PAPER_THRESHOLDS: tuple[float, ...] = (500.0, 1000.0)


@dataclass(frozen=True)
class Layout:
    """The Fig. 2(a)-type layout, apart from the separation d.

    Attributes
    ----------
    n_viewpoints:
        V >= 2 (the paper: 3).
    beams_per_viewpoint:
        B >= 1 (the paper: 2).
    target_distance_mm:
        D, depth of the target plane, mm (the paper: 1500).
    pattern:
        One of :data:`PATTERNS`.
    pattern_radius_mm:
        R, radius of the circle (or disc) of target points, mm (the paper's limit: 100).
    target_centre_mm:
        (2,) x, y of the pattern centre on the target plane, mm.
    seed:
        Seed of the ``random`` pattern.
    """

    n_viewpoints: int = 3
    beams_per_viewpoint: int = 2
    target_distance_mm: float = PAPER_TARGET_DISTANCE_MM
    pattern: str = "interleaved"
    pattern_radius_mm: float = PAPER_PATTERN_RADIUS_MM
    target_centre_mm: tuple[float, float] = (0.0, 0.0)
    seed: int = 0

    def __post_init__(self) -> None:
        if self.n_viewpoints < 2:
            raise ValueError(f"at least 2 viewpoints are needed, got {self.n_viewpoints}")
        if self.beams_per_viewpoint < 1:
            raise ValueError(f"at least 1 beam per viewpoint, got {self.beams_per_viewpoint}")
        if not (np.isfinite(self.target_distance_mm) and self.target_distance_mm > 0):
            raise ValueError(f"target distance must be > 0 mm, got {self.target_distance_mm}")
        if not (np.isfinite(self.pattern_radius_mm) and self.pattern_radius_mm > 0):
            raise ValueError(f"pattern radius must be > 0 mm, got {self.pattern_radius_mm}")
        if self.pattern not in PATTERNS:
            raise ValueError(f"pattern must be one of {', '.join(PATTERNS)}, got {self.pattern!r}")
        if len(self.target_centre_mm) != 2 or not np.all(np.isfinite(self.target_centre_mm)):
            raise ValueError(
                f"target centre must be two finite numbers, got {self.target_centre_mm}"
            )

    @property
    def n_beams(self) -> int:
        return self.n_viewpoints * self.beams_per_viewpoint

    @property
    def target_centre_3d_mm(self) -> FloatArray:
        """(3,) the pattern centre on the target plane, mm."""
        x, y = self.target_centre_mm
        return np.array([x, y, self.target_distance_mm], dtype=np.float64)


def viewpoints_mm(d_mm: float, n_viewpoints: int = 3) -> FloatArray:
    """The viewpoints of the Fig. 2(a) layout, (V, 3) mm on the plane z = 0.

    The first at the origin; the others at distance ``d_mm`` from it at angles spread evenly
    from the x axis to the y axis (for V = 3: on the x and the y axis).
    """
    vps = np.zeros((n_viewpoints, 3))
    if n_viewpoints == 2:
        vps[1, 0] = d_mm
    elif n_viewpoints > 2:
        angles = np.linspace(0.0, np.pi / 2, n_viewpoints - 1)
        vps[1:, 0] = d_mm * np.cos(angles)
        vps[1:, 1] = d_mm * np.sin(angles)
    return vps


def target_points_mm(layout: Layout) -> tuple[FloatArray, NDArray[np.int64]]:
    """The fixed target points of ``layout`` (N, 3) mm and the viewpoint of each (N,)."""
    n = layout.n_beams
    V = layout.n_viewpoints
    R = layout.pattern_radius_mm
    idx = np.arange(n)
    if layout.pattern == "random":
        rng = np.random.default_rng(layout.seed)
        r = R * np.sqrt(rng.uniform(size=n))
        phi = rng.uniform(0.0, 2 * np.pi, n)
        viewpoint = idx % V
    else:
        r = np.full(n, R)
        phi = np.pi / 2 + 2 * np.pi * idx / n
        viewpoint = (
            idx % V if layout.pattern == "interleaved" else idx // layout.beams_per_viewpoint
        )
    pts = layout.target_centre_3d_mm + np.column_stack(
        [r * np.cos(phi), r * np.sin(phi), np.zeros(n)]
    )
    return pts, viewpoint.astype(np.int64)


def separation_rig(d_mm: float, layout: Layout | None = None) -> Rig:
    """The Fig. 2(a) rig for separation ``d_mm`` (origin at the first viewpoint)."""
    layout = layout or Layout()
    vps = viewpoints_mm(d_mm, layout.n_viewpoints)
    pts, vp_of = target_points_mm(layout)
    o = vps[vp_of]
    return Rig.from_arrays(o, pts - o)


@dataclass(frozen=True)
class SeparationStudy:
    """kappa and predicted sigmas against the viewpoint separation d.

    Attributes
    ----------
    layout:
        Everything but d.
    d_mm:
        (D,) separations, mm.
    kappa:
        (D,) kappa at the optimised origin c* (``inf`` where rank < 6).
    origin_mm:
        (D, 3) c*, mm (NaN where rank < 6).
    kappa_frame_origin:
        (D,) kappa at the frame origin [0, 0, 0] (the first viewpoint).
    sigma:
        (D, 6) predicted 1-sigma error per DOF at c*, rad/s and mm/s, for ``noise_mm_s``.
    n_agree, n_starts:
        (D,) the multi-start evidence of each c* (see :class:`~ldvtool.core.origin.StartsSpread`).
    noise_mm_s:
        The beam noise of ``sigma``.
    """

    layout: Layout
    d_mm: FloatArray
    kappa: FloatArray
    origin_mm: FloatArray
    kappa_frame_origin: FloatArray
    sigma: FloatArray
    n_agree: NDArray[np.int64]
    n_starts: NDArray[np.int64]
    noise_mm_s: float


def _sigma_stack(m: FloatArray, lv: FloatArray, c: FloatArray, noise_mm_s: float) -> FloatArray:
    """Predicted per-DOF sigma (..., 6) for rigs (..., N, 3) at origins (..., 3)."""
    S = covariance_stack(m, lv, c)
    diag = np.diagonal(S, axis1=-2, axis2=-1)
    return np.asarray(noise_mm_s * np.sqrt(np.maximum(diag, 0.0)), dtype=np.float64)


def separation_study(
    d_values_mm: ArrayLike,
    layout: Layout | None = None,
    *,
    noise_mm_s: float = 1.0,
    n_samples: int = 1000,
    n_starts: int = 4,
    seed: int = 0,
    progress: Callable[[int], None] | None = None,
) -> SeparationStudy:
    """kappa(d) for the Fig. 2(a) layout, at the optimised origin and at the frame origin.

    Parameters
    ----------
    d_values_mm:
        (D,) separations, mm (>= 0).
    layout:
        The rest of the layout (default: the paper's 3 x 2 beams, D = 1500 mm, R = 100 mm).
    noise_mm_s:
        Beam noise for the predicted sigmas, mm/s.
    n_samples, n_starts, seed:
        Passed to :func:`~ldvtool.core.origin.global_method` (box: 1000 x 1000 x 2D mm
        centred on the target centre at depth D).
    progress:
        Called with 1 after each d (for a progress bar).
    """
    layout = layout or Layout()
    d = np.atleast_1d(np.asarray(d_values_mm, dtype=np.float64))
    if d.ndim != 1 or not np.all(np.isfinite(d)) or np.any(d < 0):
        raise ValueError("separations must be finite and >= 0 mm")
    D = layout.target_distance_mm
    box = Box(layout.target_centre_3d_mm, np.array([1000.0, 1000.0, 2.0 * D]))
    kappa = np.full(len(d), np.inf)
    origins = np.full((len(d), 3), np.nan)
    k_frame = np.full(len(d), np.inf)
    sigma = np.full((len(d), 6), np.inf)
    n_agree = np.zeros(len(d), dtype=np.int64)
    n_st = np.zeros(len(d), dtype=np.int64)
    for j, dj in enumerate(d):
        rig = separation_rig(float(dj), layout)
        m = line_moments(rig.points_mm, rig.directions)
        k_frame[j] = float(kappa_of_stack(matrices_at(m, rig.directions, np.zeros(3))))
        if np.isfinite(k_frame[j]) and k_frame[j] < 1e12:
            try:
                res = global_method(rig, box, n_samples=n_samples, n_starts=n_starts, seed=seed)
            except ValueError:  # rank < 6 at this d
                res = None
            if res is not None:
                kappa[j] = res.kappa
                origins[j] = res.origin_mm
                sigma[j] = _sigma_stack(m, rig.directions, res.origin_mm, noise_mm_s)
                assert res.spread is not None
                n_agree[j] = res.spread.n_agree
                n_st[j] = res.spread.n_starts
        if progress is not None:
            progress(1)
    return SeparationStudy(layout, d, kappa, origins, k_frame, sigma, n_agree, n_st, noise_mm_s)


@dataclass(frozen=True)
class PatternStudy:
    """The distribution of kappa over random scan patterns, for several point counts.

    Attributes
    ----------
    d_mm, target_distance_mm, pattern_radius_mm, n_viewpoints:
        The layout (points drawn uniformly in the disc of radius R at depth D).
    n_points:
        (P,) points per pattern.
    kappa:
        (P, K) kappa of each pattern at its optimised origin.
    sigma:
        (P, K, 6) predicted per-DOF 1-sigma error there, rad/s and mm/s, for ``noise_mm_s``.
    thresholds:
        (T,) kappa thresholds.
    noise_mm_s:
        Beam noise of ``sigma``.
    """

    d_mm: float
    target_distance_mm: float
    pattern_radius_mm: float
    n_viewpoints: int
    n_points: NDArray[np.int64]
    kappa: FloatArray
    sigma: FloatArray
    thresholds: FloatArray
    noise_mm_s: float

    @property
    def fractions_below(self) -> FloatArray:
        """(P, T) fraction of patterns with kappa below each threshold."""
        return np.asarray(
            np.mean(self.kappa[:, :, None] < self.thresholds[None, None, :], axis=1),
            dtype=np.float64,
        )

    def percentiles(self, q: Sequence[float] = (10, 50, 90)) -> FloatArray:
        """(P, len(q)) percentiles of kappa over the patterns."""
        return np.asarray(np.percentile(self.kappa, q, axis=1).T, dtype=np.float64)

    @property
    def median_sigma(self) -> FloatArray:
        """(P, 6) median predicted sigma per DOF, rad/s and mm/s."""
        return np.asarray(np.median(self.sigma, axis=1), dtype=np.float64)


def random_pattern_rigs(
    rng: np.random.Generator,
    n_patterns: int,
    n_points: int,
    *,
    d_mm: float = PAPER_PATTERN_SEPARATION_MM,
    n_viewpoints: int = 3,
    target_distance_mm: float = PAPER_TARGET_DISTANCE_MM,
    pattern_radius_mm: float = PAPER_PATTERN_RADIUS_MM,
) -> tuple[FloatArray, FloatArray]:
    """Beams of ``n_patterns`` random-pattern rigs: line points and directions, (K, n, 3) each.

    Points are uniform in the disc of radius ``pattern_radius_mm`` about (0, 0, D); point p is
    hit from viewpoint ``p mod n_viewpoints`` of :func:`viewpoints_mm`.
    """
    vps = viewpoints_mm(d_mm, n_viewpoints)
    r = pattern_radius_mm * np.sqrt(rng.uniform(size=(n_patterns, n_points)))
    phi = rng.uniform(0.0, 2 * np.pi, (n_patterns, n_points))
    pts = np.stack([r * np.cos(phi), r * np.sin(phi), np.full_like(r, target_distance_mm)], -1)
    o = np.broadcast_to(vps[np.arange(n_points) % n_viewpoints], pts.shape)
    lv = pts - o
    lv = lv / np.linalg.norm(lv, axis=-1, keepdims=True)
    return np.ascontiguousarray(o), lv


def pattern_study(
    *,
    n_patterns: int = 10_000,
    n_points: Sequence[int] = (6,),
    d_mm: float = PAPER_PATTERN_SEPARATION_MM,
    n_viewpoints: int = 3,
    target_distance_mm: float = PAPER_TARGET_DISTANCE_MM,
    pattern_radius_mm: float = PAPER_PATTERN_RADIUS_MM,
    thresholds: Sequence[float] = PAPER_THRESHOLDS,
    noise_mm_s: float = 1.0,
    refine_iterations: int = 25,
    seed: int = 0,
    progress: Callable[[int], None] | None = None,
) -> PatternStudy:
    """kappa over ``n_patterns`` random scan patterns for each count in ``n_points``.

    Each pattern's kappa is taken at its own optimised origin: the closed-form
    variance-optimal origin, refined by ``refine_iterations`` batched quasi-Newton
    iterations on log kappa (0: kappa at the variance-optimal origin). Everything is
    batched over the patterns (stacks of (K, n, 6) matrices).

    Parameters
    ----------
    n_patterns:
        K, patterns per point count (the paper: 10000).
    n_points:
        Points per pattern, each >= 6 (the paper: 6).
    d_mm, n_viewpoints, target_distance_mm, pattern_radius_mm:
        The layout (the paper: 600 mm, 3, 1500 mm, 100 mm).
    thresholds:
        kappa thresholds for the fractions (the paper: 500, 1000).
    noise_mm_s:
        Beam noise for the predicted sigmas, mm/s.
    seed:
        Seed of the patterns.
    progress:
        Called with 1 after each point count.
    """
    counts = np.asarray(list(n_points), dtype=np.int64)
    if counts.size == 0 or np.any(counts < 6):
        raise ValueError("every pattern needs at least 6 points")
    if n_patterns < 1:
        raise ValueError("n_patterns must be at least 1")
    if not (np.isfinite(d_mm) and d_mm > 0):
        raise ValueError(f"separation must be > 0 mm, got {d_mm}")
    if n_viewpoints < 3:
        raise ValueError("6-DOF sensing needs at least 3 viewpoints")
    if not (np.isfinite(pattern_radius_mm) and pattern_radius_mm > 0):
        raise ValueError(f"pattern radius must be > 0 mm, got {pattern_radius_mm}")
    if not (np.isfinite(target_distance_mm) and target_distance_mm > 0):
        raise ValueError(f"target distance must be > 0 mm, got {target_distance_mm}")
    rng = np.random.default_rng(seed)
    kappas = np.empty((len(counts), n_patterns))
    sigmas = np.empty((len(counts), n_patterns, 6))
    for j, n in enumerate(counts):
        o, lv = random_pattern_rigs(
            rng,
            n_patterns,
            int(n),
            d_mm=d_mm,
            n_viewpoints=n_viewpoints,
            target_distance_mm=target_distance_mm,
            pattern_radius_mm=pattern_radius_mm,
        )
        m = line_moments(o, lv)
        c0 = np.zeros((n_patterns, 3))
        with np.errstate(all="ignore"):
            offset, _ = variance_optimal_offset(covariance_stack(m, lv, c0))
        c = c0 + np.nan_to_num(offset)
        if refine_iterations > 0:
            c, k = refine_origins_stack(m, lv, c, iterations=refine_iterations)
        else:
            k = kappa_of_stack(matrices_at(m, lv, c))
        kappas[j] = k
        with np.errstate(all="ignore"):
            sigmas[j] = _sigma_stack(m, lv, c, noise_mm_s)
        if progress is not None:
            progress(1)
    return PatternStudy(
        d_mm=float(d_mm),
        target_distance_mm=float(target_distance_mm),
        pattern_radius_mm=float(pattern_radius_mm),
        n_viewpoints=int(n_viewpoints),
        n_points=counts,
        kappa=kappas,
        sigma=sigmas,
        thresholds=np.asarray(thresholds, dtype=np.float64),
        noise_mm_s=float(noise_mm_s),
    )
