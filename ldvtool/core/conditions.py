"""Can this rig sense 6 DOF, and how well? (paper Sec. 2.2.1 and 2.2.2).

The rank of A is 6 only if (1) there are at least six non-overlapping beams, (2) they come from
at least three viewpoints and (3) the viewpoints are not collinear (Eqs. 7-11). Beams that
intersect share a viewpoint: a scanner and its mirror images are *equivalent viewpoints*, the
points where the beams' lines meet. :mod:`ldvtool.core.viewpoints` finds them, with a tolerance
that follows each calibrated line's own uncertainty, and keeps apart the crossings on the
target's side. Condition (2) counts the fewest common points through which every beam passes,
crossings included, since any shared point lowers the rank; the rank of A stays the verdict.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ldvtool._arrays import FloatArray
from ldvtool.core.model import DOF_NAMES, Rig
from ldvtool.core.solver import condition_number, predicted_sigma
from ldvtool.core.viewpoints import (
    DEFAULT_PARALLEL_TOL_DEG,
    DEFAULT_VIEWPOINT_TOL_MM,
    Meeting,
    distinct_indices,
    find_meetings,
    overlapping_pairs,
)

#: Singular values below this fraction of the largest do not count towards the rank.
RANK_RTOL = 1e-9


@dataclass(frozen=True)
class RigReport:
    """What :func:`analyse_rig` finds out about a rig.

    Attributes
    ----------
    n_beams, n_distinct_beams:
        Beams in the rig, and beams left once overlapping ones (the same line) count once.
    viewpoints:
        The equivalent viewpoints (rig side); every beam is in exactly one.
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
    crossings:
        Points on the target's side shared by two or more beams (not viewpoints).
    ambiguous:
        Ids of beams whose viewpoint the geometry cannot decide (two rig-side groups).
    notes:
        Sentences on ambiguous beams and on crossings that lower the count of common points.
    fewest_points:
        The fewest common points (crossings included) through which every distinct beam
        passes; condition (2) needs three.
    """

    n_beams: int
    n_distinct_beams: int
    viewpoints: tuple[Meeting, ...]
    six_beams: bool
    three_viewpoints: bool
    non_collinear: bool
    rank: int
    condition_number: float
    sigma: dict[str, float]
    noise_mm_s: float
    origin_mm: FloatArray
    overlapping: tuple[tuple[int, int], ...] = field(default=())
    crossings: tuple[Meeting, ...] = field(default=())
    ambiguous: tuple[int, ...] = field(default=())
    notes: tuple[str, ...] = field(default=())
    fewest_points: int = 0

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
        Tolerances for lines that meet or overlap, see
        :func:`~ldvtool.core.viewpoints.find_meetings`.
    """
    if not (np.isfinite(noise_mm_s) and noise_mm_s > 0):
        raise ValueError("noise_mm_s must be finite and positive")
    overl = overlapping_pairs(rig, viewpoint_tol_mm, parallel_tol_deg)
    n_distinct = len(distinct_indices(rig, overl))
    found = find_meetings(rig, tol_mm=viewpoint_tol_mm, parallel_tol_deg=parallel_tol_deg)
    vps = found.viewpoints
    three = found.fewest_points >= 3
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
        viewpoints=vps,
        six_beams=n_distinct >= 6,
        three_viewpoints=three,
        non_collinear=three
        and not points_collinear(np.array([v.point_mm for v in vps]), viewpoint_tol_mm),
        rank=rank,
        condition_number=kappa,
        sigma=sigma,
        noise_mm_s=float(noise_mm_s),
        origin_mm=rig.origin_mm.copy(),
        overlapping=tuple(overl),
        crossings=found.crossings,
        ambiguous=found.ambiguous,
        notes=found.notes,
        fewest_points=found.fewest_points,
    )
