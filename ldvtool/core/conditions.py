"""Can this rig sense 6 DOF, and how well? (paper Sec. 2.2.1 and 2.2.2).

The rank of A is 6 only if (1) there are at least six non-overlapping beams, (2) they come from
at least three viewpoints and (3) the viewpoints are not collinear (Eqs. 7-11). Beams that
intersect share a viewpoint: a scanner and its mirror images are *equivalent viewpoints*, the
points where the beams' lines meet. :func:`viewpoints` finds them by grouping beams whose lines
pass, within a tolerance, through one common point; a beam that meets no other is a viewpoint of
its own, represented by its stored origin.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from ldvtool.core.model import DOF_NAMES, Rig
from ldvtool.core.solver import condition_number, predicted_sigma

FloatArray = NDArray[np.float64]

#: Default distance (mm) within which lines count as meeting (a shared viewpoint).
DEFAULT_VIEWPOINT_TOL_MM = 2.0
#: Default angle (deg) below which two beams count as parallel.
DEFAULT_PARALLEL_TOL_DEG = 0.05
#: Singular values below this fraction of the largest do not count towards the rank.
RANK_RTOL = 1e-9


@dataclass(frozen=True)
class Viewpoint:
    """An (equivalent) viewpoint: the common point of a group of beams.

    Attributes
    ----------
    point_mm:
        (3,) least-squares common point of the group's lines, mm, calibration frame.
    beam_ids:
        The ids of the beams through it.
    spread_mm:
        Largest distance of the point from any of the group's lines, mm.
    """

    point_mm: FloatArray
    beam_ids: tuple[int, ...]
    spread_mm: float


@dataclass(frozen=True)
class RigReport:
    """What :func:`analyse_rig` finds out about a rig.

    Attributes
    ----------
    n_beams, n_distinct_beams:
        Beams in the rig, and beams left once overlapping ones (the same line) count once.
    viewpoints:
        The equivalent viewpoints.
    six_beams, three_viewpoints, non_collinear:
        The three conditions of Sec. 2.2.1, each on its own.
    rank:
        Numerical rank of A.
    condition_number:
        kappa(A(c)) at the rig's origin, mm with rad/s (``inf`` for rank < 6).
    sigma:
        Predicted 1-sigma error of each DOF for ``noise_mm_s`` per beam, keyed ``wx`` ... ``vz``
        (rad/s, mm/s); ``inf`` for rank < 6.
    noise_mm_s:
        The beam noise the sigmas are for.
    overlapping:
        Pairs of beam ids that lie on the same line.
    """

    n_beams: int
    n_distinct_beams: int
    viewpoints: tuple[Viewpoint, ...]
    six_beams: bool
    three_viewpoints: bool
    non_collinear: bool
    rank: int
    condition_number: float
    sigma: dict[str, float]
    noise_mm_s: float
    origin_mm: FloatArray
    overlapping: tuple[tuple[int, int], ...] = field(default=())

    @property
    def can_sense_6dof(self) -> bool:
        """True when A has rank 6."""
        return self.rank == 6

    @property
    def conditions(self) -> dict[str, bool]:
        return {
            "six_beams": self.six_beams,
            "three_viewpoints": self.three_viewpoints,
            "non_collinear": self.non_collinear,
        }

    def failed_conditions(self) -> list[str]:
        return [name for name, ok in self.conditions.items() if not ok]

    def viewpoint_of(self, beam_id: int) -> int:
        """Index of the viewpoint through which beam ``beam_id`` passes."""
        for k, vp in enumerate(self.viewpoints):
            if beam_id in vp.beam_ids:
                return k
        raise KeyError(beam_id)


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


def _distinct_indices(rig: Rig, pairs: list[tuple[int, int]]) -> list[int]:
    drop: set[int] = set()
    for _, j in pairs:
        drop.add(rig.index_of(j))
    return [k for k in range(rig.n_beams) if k not in drop]


def viewpoints(
    rig: Rig,
    tol_mm: float = DEFAULT_VIEWPOINT_TOL_MM,
    parallel_tol_deg: float = DEFAULT_PARALLEL_TOL_DEG,
) -> list[Viewpoint]:
    """Group the beams into equivalent viewpoints.

    Lines are merged, closest pairs first, as long as the merged group still has a common point
    within ``tol_mm`` of every line in it. Overlapping beams (the same line) join the group of
    the beam they repeat. A beam that meets no other line is a viewpoint of its own, at its
    stored origin.

    Parameters
    ----------
    rig:
        The rig.
    tol_mm:
        How close (mm) lines must pass to count as meeting.
    parallel_tol_deg:
        Beams closer than this in direction are parallel: they do not define a common point.
    """
    o, d = rig.points_mm, rig.directions
    n = len(o)
    overl = overlapping_pairs(rig, tol_mm, parallel_tol_deg)
    distinct = _distinct_indices(rig, overl)
    cos_tol = np.cos(np.radians(parallel_tol_deg))
    candidates = []
    for a_pos, i in enumerate(distinct):
        for j in distinct[a_pos + 1 :]:
            if abs(float(d[i] @ d[j])) >= cos_tol:
                continue
            dist = _line_distance(o[i], d[i], o[j], d[j])
            if dist < tol_mm:
                candidates.append((dist, i, j))
    candidates.sort()
    group_of = {k: k for k in distinct}
    members: dict[int, list[int]] = {k: [k] for k in distinct}
    for _, i, j in candidates:
        gi, gj = group_of[i], group_of[j]
        if gi == gj:
            continue
        merged = members[gi] + members[gj]
        _, spread = _closest_point(o[merged], d[merged])
        if spread < tol_mm:
            members[gi] = merged
            for k in members.pop(gj):
                group_of[k] = gi
    # an overlapping beam joins the group of the beam it repeats
    repeats = {rig.index_of(id_j): rig.index_of(id_i) for id_i, id_j in overl}
    for j in repeats:
        root = j
        while root in repeats:
            root = repeats[root]
        members[group_of[root]].append(j)
    result = []
    for idx in sorted(members, key=lambda g: min(members[g])):
        grp = sorted(set(members[idx]))
        if len(grp) == 1 or len({tuple(np.round(d[k], 9)) for k in grp}) == 1:
            point, spread = o[grp[0]].copy(), 0.0
        else:
            point, spread = _closest_point(o[grp], d[grp])
        result.append(Viewpoint(point, tuple(rig.beams[k].id for k in grp), spread))
    assert sum(len(v.beam_ids) for v in result) == n
    return result


def points_collinear(points_mm: FloatArray, tol_mm: float = DEFAULT_VIEWPOINT_TOL_MM) -> bool:
    """True when all points (K, 3) lie within ``tol_mm`` of one straight line."""
    pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    if len(pts) < 3:
        return True
    centred = pts - pts.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    # s[1] / sqrt(K) is the RMS distance of the points from their best-fit line
    return bool(s[1] / np.sqrt(len(pts)) < tol_mm)


def numerical_rank(A: FloatArray, rtol: float = RANK_RTOL) -> int:
    """Rank of A: singular values above ``rtol`` times the largest."""
    s = np.linalg.svd(np.asarray(A, dtype=np.float64), compute_uv=False)
    if s.size == 0 or s[0] == 0:
        return 0
    return int(np.sum(s > s[0] * rtol))


def analyse_rig(
    rig: Rig,
    noise_mm_s: float = 1.0,
    viewpoint_tol_mm: float = DEFAULT_VIEWPOINT_TOL_MM,
    parallel_tol_deg: float = DEFAULT_PARALLEL_TOL_DEG,
) -> RigReport:
    """Check the three sensing conditions, the rank, kappa and the predicted per-DOF sigma.

    Parameters
    ----------
    rig:
        The rig; A is built at its origin.
    noise_mm_s:
        1-sigma noise of every beam, mm/s, for the predicted sigmas.
    viewpoint_tol_mm, parallel_tol_deg:
        Tolerances for lines that meet or overlap, see :func:`viewpoints`.
    """
    if not (np.isfinite(noise_mm_s) and noise_mm_s > 0):
        raise ValueError("noise_mm_s must be finite and positive")
    overl = overlapping_pairs(rig, viewpoint_tol_mm, parallel_tol_deg)
    n_distinct = len(_distinct_indices(rig, overl))
    vps = viewpoints(rig, viewpoint_tol_mm, parallel_tol_deg)
    A = rig.matrix()
    rank = numerical_rank(A)
    kappa = condition_number(A) if rig.n_beams >= 6 else float("inf")
    if rank == 6:
        sig = predicted_sigma(A, noise_mm_s)
        sigma = {name: float(s) for name, s in zip(DOF_NAMES, sig, strict=True)}
    else:
        sigma = {name: float("inf") for name in DOF_NAMES}
    return RigReport(
        n_beams=rig.n_beams,
        n_distinct_beams=n_distinct,
        viewpoints=tuple(vps),
        six_beams=n_distinct >= 6,
        three_viewpoints=len(vps) >= 3,
        non_collinear=len(vps) >= 3
        and not points_collinear(np.array([v.point_mm for v in vps]), viewpoint_tol_mm),
        rank=rank,
        condition_number=kappa,
        sigma=sigma,
        noise_mm_s=float(noise_mm_s),
        origin_mm=rig.origin_mm.copy(),
        overlapping=tuple(overl),
    )
