"""Equivalent viewpoints and crossings: the points that groups of beams share (paper Sec. 2.2.1).

Rows of A whose lines pass through one common point span at most three dimensions (Eqs. 7-11),
wherever that point lies: beams that meet share an *equivalent viewpoint*. A rig has two kinds
of such points, and a user needs to tell them apart:

- **viewpoints**, on the rig's side of the target: a scanner, or its image in a mirror, from
  which several beams leave;
- **crossings**, on the target's side: beams of different scanners that hit (nearly) the same
  target point, as in a design where every target point is hit by two beams.

Both lower the rank; only the first describes the rig a user built. :func:`find_meetings` finds
both, keeps them apart, and names the beams whose grouping the data cannot decide.

**When lines meet.** For an exact rig (no beam stores a ``covariance``) two lines meet when they
pass within ``tol_mm`` of each other, and a larger group when its least-squares common point lies
within ``tol_mm`` of every line in it (``spread_mm``). A calibrated line is accurate near its
spots and poorer far from them, so a fixed tolerance splits scanners whose meeting point lies a
metre and a half behind the spots and joins beams that cross at the target. When beams store the
(6, 6) covariance C of their ``(point at z = 0, direction)`` (four line parameters: two shifts,
two angles), each line's 2 x 2 lateral covariance at the candidate point p = o + s l is, to first
order, ``Sigma(s) = E^T (C_oo + s (C_ol + C_lo) + s^2 C_ll) E`` (E: two unit vectors
perpendicular to l). The common point is the lines' weighted least-squares point and, with r_i
the 2-vector from line i to it and k lines,

    chi2 = sum_i r_i^T Sigma_i^-1 r_i,   accepted when   chi2 / (2k - 3) <= F_(2k-3, nu)(1 - alpha)

with alpha = P(|z| > 3) = 0.27 % (:data:`MEETING_SIGMAS` = 3): for two lines, "the miss
distance is within 3 sigma of its combined uncertainty", and the same false-rejection rate for
more lines. The covariances are scaled by the camera's spot-scatter variance pooled over the
rig's beams (each beam's own rests on two or three spots: ``fit.rms_mm`` and
``fit.points_used``, 2 (K - 2) degrees of freedom per beam, nu their sum), and the F quantile
allows for that variance being estimated; without those statistics the covariances are taken as
exact (nu infinite, a chi2 test: miss <= 3 sigma). A line without a covariance in such a rig
counts as known to ``tol_mm / 3`` (1 sigma, isotropic). The covariance is used as stored: after
``refine`` it is still that of the chessboard fit.

**Which side.** A meeting is on the target's side when it lies at or beyond the nearest spot of
one of its lines, along that line's direction (``fit.z_range_mm`` of a calibrated beam: a
scanner lies before every spot of its beams). Lines without spots (an exact rig) say nothing of
where the target is, only that each leaves its scanner once, before it reaches the target: a
meeting is on the target's side when, for every one of its lines, it lies more than
``2 tol_mm`` beyond another meeting of that line (two beams of two scanners crossing at the
target). Any other meeting is a candidate viewpoint, whichever side it lies on: with nothing
known of the target, six beams through one point are one viewpoint, and that is what the rank
sees.

**Grouping.** Every accepted pair that is not yet part of a group, best first, is grown into a
largest group (adding, while the test passes, the line that fits best), and groups contained in
others are dropped. The viewpoints are then the fewest rig-side groups that, with single beams
for the rest, account for every beam (a scanner explains several beams; a coincidental near
meeting of two beams of different scanners would leave their partners alone); among as many,
larger groups first, then the ones farther back along their lines (beams of different scanners
cross where they converge, towards the target). A beam that lies in another rig-side group with
which an equally short choice exists is *ambiguous*: it is named in ``ambiguous`` and in a
note, shown with the group chosen. Beams in no rig-side group are viewpoints of their own, at
their stored point. Target-side groups are the crossings. Overlapping beams (the same line)
follow the beam they repeat. ``fewest_points`` counts the fewest common points (either side, or
single beams) that every distinct beam passes through: that number, not the table of
viewpoints, is what bounds the rank (one point: rank <= 3, two: <= 5).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from functools import lru_cache
from itertools import combinations
from typing import Any

import numpy as np

from ldvtool._arrays import FloatArray
from ldvtool.core.model import Rig
from ldvtool.core.se3 import perpendicular_basis

#: Default distance (mm) within which exact lines count as meeting (a shared viewpoint).
DEFAULT_VIEWPOINT_TOL_MM = 2.0
#: Default angle (deg) below which two beams count as parallel.
DEFAULT_PARALLEL_TOL_DEG = 0.05
#: Calibrated lines meet when they miss within this many standard deviations (see module doc).
MEETING_SIGMAS = 3.0
#: Smallest lateral 1-sigma (mm) of a calibrated line: keeps the weights finite.
LATERAL_SIGMA_FLOOR_MM = 1e-3


@dataclass(frozen=True)
class Meeting:
    """A point common to a group of beams: a viewpoint or a crossing.

    Attributes
    ----------
    point_mm:
        (3,) the group's common point, mm, calibration frame (a single beam's stored point).
    beam_ids:
        The ids of the beams through it.
    spread_mm:
        Largest distance of the point from any of the group's lines, mm.
    sigma_mm:
        RMS over the group's lines of their 1-sigma lateral uncertainty at the point, mm (0 for
        exact lines).
    side:
        ``"rig"`` (before the spots: a viewpoint) or ``"target"`` (a crossing).
    """

    point_mm: FloatArray
    beam_ids: tuple[int, ...]
    spread_mm: float
    sigma_mm: float = 0.0
    side: str = "rig"


@dataclass(frozen=True)
class Meetings:
    """What :func:`find_meetings` finds.

    Attributes
    ----------
    viewpoints:
        The equivalent viewpoints; every beam is in exactly one.
    crossings:
        Target-side points shared by two or more beams (their beams are also in viewpoints).
    ambiguous:
        Ids of beams that meet two rig-side groups that cannot be merged.
    notes:
        One sentence per ambiguity, and when crossings leave fewer common points than there
        are viewpoints.
    fewest_points:
        The fewest common points (groups of either side, or single beams) through which every
        distinct beam passes.
    statistical:
        True when the tolerance came from the beams' covariances.
    """

    viewpoints: tuple[Meeting, ...]
    crossings: tuple[Meeting, ...]
    ambiguous: tuple[int, ...] = ()
    notes: tuple[str, ...] = ()
    fewest_points: int = 0
    statistical: bool = False


@dataclass(frozen=True)
class _Line:
    point0: FloatArray  # the point the covariance is about (z = 0), mm
    direction: FloatArray
    basis: FloatArray  # (3, 2) unit vectors perpendicular to direction
    cov: FloatArray | None  # (6, 6) of (point0, direction)
    spot_s: float | None  # position of the nearest spot along the line from point0, mm


@dataclass(frozen=True)
class _Fit:
    point: FloatArray
    spread: float
    score: float  # <= 1: the lines meet
    sigma: float


@dataclass
class _Context:
    lines: list[_Line]
    tol_mm: float
    statistical: bool
    scale_dof: float = math.inf
    fits: dict[frozenset[int], _Fit] = field(default_factory=dict)


def _closest_point(origins: FloatArray, directions: FloatArray) -> tuple[FloatArray, float]:
    """Least-squares common point of lines and the largest distance from it to a line."""
    M = np.zeros((3, 3))
    r = np.zeros(3)
    projs = []
    for o, d in zip(origins, directions, strict=True):
        P = np.eye(3) - np.outer(d, d)
        projs.append((P, o))
        M += P
        r += P @ o
    p = np.asarray(np.linalg.lstsq(M, r, rcond=None)[0], dtype=np.float64)
    spread = max(float(np.linalg.norm(P @ (p - o))) for P, o in projs)
    return p, spread


def _line_distance(o1: FloatArray, d1: FloatArray, o2: FloatArray, d2: FloatArray) -> float:
    n = np.cross(d1, d2)
    nn = float(np.linalg.norm(n))
    if nn < 1e-12:
        return float(np.linalg.norm(np.cross(o2 - o1, d1)))
    return abs(float(np.dot(o2 - o1, n))) / nn


def overlapping_pairs(
    rig: Rig,
    tol_mm: float = DEFAULT_VIEWPOINT_TOL_MM,
    parallel_tol_deg: float = DEFAULT_PARALLEL_TOL_DEG,
) -> list[tuple[int, int]]:
    """Pairs of beams that lie on the same line (parallel and within ``tol_mm``)."""
    o, d = rig.points_mm, rig.directions
    cos_tol = np.cos(np.radians(parallel_tol_deg))
    pairs = []
    for i in range(len(o)):
        for j in range(i + 1, len(o)):
            if (
                abs(float(d[i] @ d[j])) >= cos_tol
                and _line_distance(o[i], d[i], o[j], d[j]) < tol_mm
            ):
                pairs.append((rig.beams[i].id, rig.beams[j].id))
    return pairs


def distinct_indices(rig: Rig, pairs: list[tuple[int, int]]) -> list[int]:
    """Indices of the beams left once each overlapping pair (ids) counts once."""
    drop = {rig.index_of(j) for _, j in pairs}
    return [k for k in range(rig.n_beams) if k not in drop]


def _stored_covariance(extra: Any) -> FloatArray | None:
    """A beam's ``covariance`` entry as a finite, symmetric, positive semi-definite (6, 6)."""
    raw = extra.get("covariance") if hasattr(extra, "get") else None
    if raw is None:
        return None
    try:
        C = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if C.shape != (6, 6) or not np.all(np.isfinite(C)):
        return None
    C = 0.5 * (C + C.T)
    w = np.linalg.eigvalsh(C)
    if w[-1] <= 0 or w[0] < -1e-9 * w[-1]:
        return None
    return C


def _fit_stats(extra: Any) -> dict[str, Any]:
    fit = extra.get("fit") if hasattr(extra, "get") else None
    return fit if isinstance(fit, dict) else {}


def _nearest_spot_z(fit: dict[str, Any]) -> float | None:
    z = fit.get("z_range_mm")
    if not isinstance(z, (list, tuple)) or len(z) != 2:
        return None
    try:
        zmin = float(min(z))
    except (TypeError, ValueError):
        return None
    return zmin if math.isfinite(zmin) else None


def _variance_factor(fit: dict[str, Any]) -> tuple[float, int] | None:
    """The variance of the spots about the line (mm^2) behind its covariance, and its degrees
    of freedom: ``K rms^2 / (2 (K - 2))`` with ``2 (K - 2)``, K the spots used (as
    :func:`ldvtool.calibration.geometry.line_covariance` estimates it)."""
    k, rms = fit.get("points_used"), fit.get("rms_mm")
    if not isinstance(k, int) or isinstance(k, bool) or k < 3:
        return None
    if not isinstance(rms, (int, float)) or not (math.isfinite(rms) and rms > 0):
        return None
    return k * float(rms) ** 2 / (2 * (k - 2)), 2 * (k - 2)


def _lines(rig: Rig) -> tuple[list[_Line], float]:
    """The rig's lines, and the degrees of freedom of their pooled variance factor."""
    out = []
    factors = []
    for b in rig.beams:
        d = b.direction
        p0 = b.point_at_z(0.0) if abs(d[2]) > 1e-9 else b.point_mm
        fit = _fit_stats(b.extra)
        zmin = _nearest_spot_z(fit)
        spot_s = (zmin - p0[2]) / d[2] if zmin is not None and abs(d[2]) > 1e-9 else None
        cov = _stored_covariance(b.extra)
        out.append(_Line(p0, d, np.column_stack(perpendicular_basis(d)), cov, spot_s))
        if cov is not None:
            factors.append(_variance_factor(fit))
    if not factors or any(f is None for f in factors):
        return out, math.inf
    # every spot is found by the same camera and detector: one variance for all the beams,
    # estimated from all their residuals, instead of each beam's own from two or three spots
    known = [f for f in factors if f is not None]
    dof = sum(n for _, n in known)
    pooled = sum(v * n for v, n in known) / dof
    scaled = iter(pooled / v for v, _ in known)
    out = [
        ln if ln.cov is None else dataclasses.replace(ln, cov=ln.cov * next(scaled)) for ln in out
    ]
    return out, float(dof)


def _lateral_cov(line: _Line, s: float, default_sigma_mm: float) -> FloatArray:
    """(2, 2) covariance (mm^2) of the line's position perpendicular to it, at ``s`` mm along
    it from its z = 0 point."""
    if line.cov is None:
        return np.eye(2) * default_sigma_mm**2
    C = line.cov
    C3 = C[:3, :3] + s * (C[:3, 3:] + C[3:, :3]) + s * s * C[3:, 3:]
    E = line.basis
    return np.asarray(E.T @ C3 @ E, dtype=np.float64) + np.eye(2) * LATERAL_SIGMA_FLOOR_MM**2


def _betainc(a: float, b: float, x: float) -> float:
    """The regularised incomplete beta function I_x(a, b) (continued fraction, Lentz)."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    if x > (a + 1.0) / (a + b + 2.0):
        return 1.0 - _betainc(b, a, 1.0 - x)
    log_front = (
        math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    )
    tiny = 1e-300
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 500):
        for num in (
            m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
            -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1)),
        ):
            d = 1.0 + num * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + num / c
            c = c if abs(c) > tiny else tiny
            h *= c * d
        if abs(c * d - 1.0) < 1e-15:
            break
    return math.exp(log_front) * h / a


def ratio_survival(x: float, dof: int, scale_dof: float) -> float:
    """P(chi2 / dof > x) for a chi2 of ``dof`` degrees of freedom, its variance factor
    estimated with ``scale_dof`` degrees of freedom (an F(dof, scale_dof) variable; ``inf``:
    the variance is known, chi2 / dof itself)."""
    if x <= 0:
        return 1.0
    if math.isinf(scale_dof):
        # the regularised upper incomplete gamma Q(dof / 2, dof x / 2), in closed form
        h = 0.5 * dof * x
        if dof % 2 == 0:
            term = total = 1.0
            for k in range(1, dof // 2):
                term *= h / k
                total += term
            return math.exp(-h) * total
        total = math.erfc(math.sqrt(h))
        term = math.sqrt(4.0 * h / math.pi) * math.exp(-h)
        for k in range(1, (dof - 1) // 2 + 1):
            total += term
            term *= 2.0 * h / (2 * k + 1)
        return total
    return _betainc(0.5 * scale_dof, 0.5 * dof, scale_dof / (scale_dof + dof * x))


@lru_cache(maxsize=256)
def meeting_limit(dof: int, scale_dof: float) -> float:
    """The largest accepted ``chi2 / dof`` for a group with ``dof`` degrees of freedom: exceeded
    as rarely as a normal deviate exceeds :data:`MEETING_SIGMAS` in size, when the lines'
    variance factor is estimated with ``scale_dof`` degrees of freedom (``inf``: the
    covariances are exact; for one degree of freedom the limit is then 9, (3 sigma)^2)."""
    alpha = math.erfc(MEETING_SIGMAS / math.sqrt(2.0))
    lo, hi = 0.0, 1.0
    while ratio_survival(hi, dof, scale_dof) > alpha:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if ratio_survival(mid, dof, scale_dof) > alpha:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-12 * hi:
            break
    return 0.5 * (lo + hi)


def _fit(ctx: _Context, members: frozenset[int]) -> _Fit:
    cached = ctx.fits.get(members)
    if cached is not None:
        return cached
    idx = sorted(members)
    lines = [ctx.lines[k] for k in idx]
    o = np.array([ln.point0 for ln in lines])
    d = np.array([ln.direction for ln in lines])
    p, spread = _closest_point(o, d)
    if not ctx.statistical:
        # two lines: their distance (twice the spread); more: the spread
        miss = 2.0 * spread if len(idx) == 2 else spread
        res = _Fit(p, spread, miss / ctx.tol_mm, 0.0)
        ctx.fits[members] = res
        return res
    default_sigma = ctx.tol_mm / MEETING_SIGMAS
    weights: list[tuple[FloatArray, FloatArray]] = []
    # the weights depend on where the point is: a few fixed-point steps settle it
    for _ in range(4):
        M = np.zeros((3, 3))
        r = np.zeros(3)
        weights = []
        for ln in lines:
            S = _lateral_cov(ln, _along(ln, p), default_sigma)
            W = ln.basis @ np.linalg.inv(S) @ ln.basis.T
            weights.append((W, S))
            M += W
            r += W @ ln.point0
        p = np.asarray(np.linalg.lstsq(M, r, rcond=None)[0], dtype=np.float64)
    chi2 = 0.0
    variances: list[float] = []
    dist: list[float] = []
    for ln, (W, S) in zip(lines, weights, strict=True):
        q = p - ln.point0
        chi2 += float(q @ W @ q)
        variances.append(0.5 * float(np.trace(S)))
        dist.append(float(np.linalg.norm(ln.basis.T @ q)))
    dof = 2 * len(lines) - 3
    score = chi2 / dof / meeting_limit(dof, ctx.scale_dof)
    res = _Fit(p, max(dist), score, math.sqrt(float(np.mean(variances))))
    ctx.fits[members] = res
    return res


def _maximal_groups(
    ctx: _Context, distinct: list[int], parallel_tol_deg: float
) -> list[frozenset[int]]:
    """Every accepted pair not yet in a group, best first, grown into a largest group; groups
    inside others dropped."""
    cos_tol = np.cos(np.radians(parallel_tol_deg))
    seeds = []
    neighbours: dict[int, set[int]] = {k: set() for k in distinct}
    for a, i in enumerate(distinct):
        for j in distinct[a + 1 :]:
            di, dj = ctx.lines[i].direction, ctx.lines[j].direction
            if abs(float(di @ dj)) >= cos_tol:
                continue
            f = _fit(ctx, frozenset((i, j)))
            if f.score <= 1.0:
                seeds.append((f.score, i, j))
                neighbours[i].add(j)
                neighbours[j].add(i)
    seeds.sort()
    found: set[frozenset[int]] = set()
    for _, i, j in seeds:
        group = frozenset((i, j))
        if any(group <= g for g in found):
            continue
        while True:
            near = set().union(*(neighbours[m] for m in group)) - group
            best: tuple[float, int] | None = None
            for k in sorted(near):
                f = _fit(ctx, group | {k})
                if f.score <= 1.0 and (best is None or f.score < best[0]):
                    best = (f.score, k)
            if best is None:
                break
            group = group | {best[1]}
        found.add(group)
    return sorted(
        (g for g in found if not any(g < h for h in found)), key=lambda g: (-len(g), min(g))
    )


def _along(line: _Line, point: FloatArray) -> float:
    """Where ``point`` projects on the line, mm along its direction from its z = 0 point."""
    return float((point - line.point0) @ line.direction)


def _sides(ctx: _Context, groups: list[frozenset[int]]) -> dict[frozenset[int], str]:
    """``"target"`` for a group that reaches the spots of one of its lines or, among lines
    without spots, lies beyond an earlier meeting of every one of them; else ``"rig"``."""
    along = {g: {k: _along(ctx.lines[k], _fit(ctx, g).point) for k in g} for g in groups}
    first: dict[int, float] = {}
    for g in groups:
        for k, s in along[g].items():
            first[k] = min(s, first.get(k, math.inf))
    margin = 2.0 * ctx.tol_mm
    sides = {}
    for g, where in along.items():
        spots = {k: ctx.lines[k].spot_s for k in g}
        at_spots = any(spot is not None and where[k] >= spot for k, spot in spots.items())
        beyond = all(spot is None and where[k] > first[k] + margin for k, spot in spots.items())
        sides[g] = "target" if at_spots or beyond else "rig"
    return sides


#: Exact covers of the beams by common points are searched up to this many groups.
_MAX_COVER_GROUPS = 12


def _cover(everyone: frozenset[int], groups: list[frozenset[int]]) -> list[frozenset[int]]:
    """The fewest groups that, with single beams for the rest, cover ``everyone``; among equal
    counts the one leaving the fewest single beams, then the earliest in the order of
    ``groups``. Exhaustive up to :data:`_MAX_COVER_GROUPS` useful groups, else greedy."""
    useful = [g & everyone for g in groups if len(g & everyone) >= 2]
    left, greedy = set(everyone), []
    while useful:
        g = max(useful, key=lambda h: len(left & h))
        if len(left & g) < 2:
            break
        greedy.append(g)
        left -= g
    if len(useful) > _MAX_COVER_GROUPS:
        return greedy
    # the greedy cover bounds the search; any cover found as short replaces it
    best_key: tuple[int, int, tuple[int, ...]] = (
        len(greedy) + len(left),
        len(left),
        (len(useful),),
    )
    best: list[frozenset[int]] = greedy
    order = {g: k for k, g in reversed(list(enumerate(useful)))}
    for n in range(len(useful) + 1):
        if n > best_key[0]:
            break
        for combo in combinations(useful, n):
            uncovered = len(everyone - frozenset().union(*combo))
            key = (n + uncovered, uncovered, tuple(order[g] for g in combo))
            if key < best_key:
                best_key, best = key, list(combo)
    return best


def _cost(everyone: frozenset[int], cover: list[frozenset[int]]) -> int:
    """Viewpoints a cover gives: its groups and the beams it leaves alone."""
    return len(cover) + len(everyone - frozenset().union(*cover))


def find_meetings(rig: Rig, *, tol_mm: float, parallel_tol_deg: float) -> Meetings:
    """Group the beams into equivalent viewpoints and crossings (see the module docstring).

    Parameters
    ----------
    rig:
        The rig; beams may store ``covariance`` ((6, 6) of (point at z = 0 in mm, unit
        direction)) and ``fit.z_range_mm`` (the depth range of their spots, mm).
    tol_mm:
        For exact lines: how close (mm) to a common point lines must pass to meet it. In a rig
        with covariances, the 3-sigma radius assumed for a line that has none.
        :data:`DEFAULT_VIEWPOINT_TOL_MM` is what ``inspect`` uses unless told otherwise.
    parallel_tol_deg:
        Beams closer than this in direction (:data:`DEFAULT_PARALLEL_TOL_DEG`) are parallel:
        they do not define a common point.
    """
    lines, scale_dof = _lines(rig)
    ctx = _Context(lines, tol_mm, any(ln.cov is not None for ln in lines), scale_dof)
    overl = overlapping_pairs(rig, tol_mm, parallel_tol_deg)
    distinct = distinct_indices(rig, overl)
    groups = _maximal_groups(ctx, distinct, parallel_tol_deg)
    sides = _sides(ctx, groups)
    ids = [b.id for b in rig.beams]

    # an overlapping beam follows the beam it repeats
    repeats = {rig.index_of(j): rig.index_of(i) for i, j in overl}
    followers: dict[int, list[int]] = {}
    for j in repeats:
        root = j
        while root in repeats:
            root = repeats[root]
        followers.setdefault(root, []).append(j)

    def meeting(members: frozenset[int], side: str) -> Meeting:
        every = sorted({*members, *(f for k in members for f in followers.get(k, ()))})
        if len(members) == 1:
            (k,) = members
            return Meeting(rig.points_mm[k].copy(), tuple(ids[m] for m in every), 0.0, 0.0, side)
        f = _fit(ctx, members)
        return Meeting(f.point.copy(), tuple(ids[m] for m in every), f.spread, f.sigma, side)

    # the fewest viewpoints that explain the beams; among as many, larger groups first, then
    # the ones farther back along their lines (beams of different scanners cross where they
    # converge, towards the target)
    rig_groups = sorted(
        (g for g in groups if sides[g] == "rig"),
        key=lambda g: (-len(g), np.mean([_along(lines[k], _fit(ctx, g).point) for k in g])),
    )
    everyone = frozenset(distinct)
    cover = _cover(everyone, rig_groups)
    least = _cost(everyone, cover)
    chosen: list[frozenset[int]] = []
    source: dict[int, frozenset[int]] = {}
    for g in cover:
        rest = g.difference(source)
        if len(rest) >= 2:
            chosen.append(rest)
            source.update(dict.fromkeys(rest, g))
    chosen += [frozenset((k,)) for k in distinct if k not in source]
    chosen.sort(key=min)

    notes: list[str] = []
    ambiguous: list[int] = []
    for k in distinct:
        won = source.get(k)
        if won is None:
            continue
        # a rival is real when a choice of viewpoints with it is as short as the one shown
        rivals = [
            g
            for g in rig_groups
            if k in g
            and g != won
            and 1 + _cost(everyone - g, _cover(everyone - g, rig_groups)) <= least
        ]
        if not rivals:
            continue
        ambiguous.append(ids[k])
        home = next(c for c in chosen if k in c)
        others = "; ".join(
            f"beams {_names(ids, g)} at {_vec(_fit(ctx, g).point)} mm" for g in [won, *rivals]
        )
        notes.append(
            f"beam {ids[k]} meets two groups on the rig's side of the target ({others}): its "
            f"viewpoint is ambiguous, shown with beams {_names(ids, home)}"
        )
    fewest = _cost(everyone, _cover(everyone, groups))
    crossings = [g for g in groups if sides[g] == "target"]
    if crossings and fewest < len(chosen):
        notes.append(
            "counting the crossings on the target side "
            f"({', '.join(f'beams {_names(ids, g)}' for g in crossings)}), the beams pass "
            f"through only {fewest} common point{'' if fewest == 1 else 's'} (three are needed): "
            "rows of A through one point span at most 3 dimensions, whichever side of the "
            "target it lies on"
        )
    return Meetings(
        viewpoints=tuple(meeting(g, "rig") for g in chosen),
        crossings=tuple(meeting(g, "target") for g in sorted(crossings, key=min)),
        ambiguous=tuple(ambiguous),
        notes=tuple(notes),
        fewest_points=fewest,
        statistical=ctx.statistical,
    )


def viewpoints(
    rig: Rig,
    tol_mm: float = DEFAULT_VIEWPOINT_TOL_MM,
    parallel_tol_deg: float = DEFAULT_PARALLEL_TOL_DEG,
) -> list[Meeting]:
    """The equivalent viewpoints of :func:`find_meetings`, every beam in exactly one."""
    return list(find_meetings(rig, tol_mm=tol_mm, parallel_tol_deg=parallel_tol_deg).viewpoints)


def _names(ids: list[int], members: frozenset[int]) -> str:
    return ", ".join(str(ids[k]) for k in sorted(members))


def _vec(p: FloatArray) -> str:
    return "[" + ", ".join(f"{0.0 if abs(x) < 0.05 else x:.1f}" for x in p) + "]"
