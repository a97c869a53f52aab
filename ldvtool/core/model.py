"""Beams, rigs and the measurement matrix (paper Eqs. 2-5, 13).

A beam i is the line ``p = o_i + s l_i`` in the calibration frame, with ``l_i`` a unit vector
pointing from the rig towards the target. For a rigid body with angular velocity ``w`` (rad/s)
and linear velocity ``v`` (mm/s, of the body point at the computation origin ``c``), the beam
measures

    v_i = ((o_i - c) x l_i) . w + l_i . v          (Eq. 4 with the origin moved to c, Eq. 13)

whatever point of the line the beam hits. Stacking the beams gives ``A(c) X = b`` (Eq. 5) with
``X = (wx, wy, wz, vx, vy, vz)``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ldvtool._arrays import FloatArray, IntArray
from ldvtool.errors import UnknownBeamError

#: Names of the six twist components, in the order of X.
DOF_NAMES: tuple[str, ...] = ("wx", "wy", "wz", "vx", "vy", "vz")
#: The same, with the units used in files and in the API.
DOF_COLUMNS: tuple[str, ...] = (
    "wx_rad_s",
    "wy_rad_s",
    "wz_rad_s",
    "vx_mm_s",
    "vy_mm_s",
    "vz_mm_s",
)


def as_vector3(value: ArrayLike, name: str = "vector") -> FloatArray:
    """Return ``value`` as a float64 array of shape (3,), or raise ``ValueError``."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {arr.shape}")
    return arr


def as_points(value: ArrayLike, name: str = "points") -> FloatArray:
    """Return ``value`` as a float64 array of shape (N, 3), or raise ``ValueError``."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {arr.shape}")
    return arr


class BeamRows:
    """The position of each beam id in a fixed list of ids, looked up for many ids at once.

    :meth:`Rig.rows_of` is this lookup for the rig's ids (the rows of A); modules that know
    only a list of ids use it directly.

    Parameters
    ----------
    ids:
        (N,) distinct beam ids; id ``ids[k]`` maps to ``k``.
    """

    def __init__(self, ids: ArrayLike) -> None:
        ids_ = np.asarray(ids, dtype=np.int64).reshape(-1)
        self.n = len(ids_)
        self._order = np.argsort(ids_, kind="stable").astype(np.int64)
        self._sorted = ids_[self._order]
        if self.n > 1 and np.any(self._sorted[1:] == self._sorted[:-1]):
            raise ValueError(f"duplicate beam ids in {ids_.tolist()}")
        # ids k0, k0 + 1, ... in this order map to positions by a subtraction
        consecutive = self.n > 0 and np.array_equal(ids_, ids_[0] + np.arange(self.n))
        self._first: int | None = int(ids_[0]) if consecutive else None

    def __call__(self, beam_ids: ArrayLike) -> IntArray:
        """The position of each id: a new contiguous int64 array of the shape of ``beam_ids``.

        Raises :class:`~ldvtool.errors.UnknownBeamError` (naming the first such id) for an id
        that is not in the list.
        """
        ids = np.asarray(beam_ids, dtype=np.int64)
        if self._first is not None:
            rows = ids - self._first
            if rows.size == 0 or (rows.min() >= 0 and rows.max() < self.n):
                return rows
        if self.n == 0:
            if ids.size:
                raise UnknownBeamError(int(ids.reshape(-1)[0]))
            return np.zeros(ids.shape, dtype=np.int64)
        pos = np.minimum(np.searchsorted(self._sorted, ids), self.n - 1)
        bad = self._sorted[pos] != ids
        if np.any(bad):
            raise UnknownBeamError(int(ids.reshape(-1)[np.argmax(bad.reshape(-1))]))
        return self._order[pos]


@dataclass(frozen=True, eq=False)
class Beam:
    """One laser beam: a line in the calibration frame.

    Attributes
    ----------
    id:
        The beam's integer id (recordings name beams by it).
    point_mm:
        (3,) a point o_i of the line, mm, calibration frame. Any point is as good as any other
        (Eq. 4); files store the point where the line crosses z = 0 (the YAML key ``origin``).
        Not to be confused with :attr:`Rig.origin_mm`, the computation origin c.
    direction:
        (3,) unit vector from the rig towards the target.
    extra:
        Optional per-beam data kept verbatim from the calibration file (``scan``, ``channel``,
        fit statistics, covariance, ...).
    """

    id: int
    point_mm: FloatArray
    direction: FloatArray
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        o = as_vector3(self.point_mm, "point_mm")
        d = as_vector3(self.direction, "direction")
        n = float(np.linalg.norm(d))
        if not np.isfinite(n) or n == 0.0:
            raise ValueError("direction must be a non-zero finite vector")
        object.__setattr__(self, "point_mm", o)
        object.__setattr__(self, "direction", d / n)
        object.__setattr__(self, "id", int(self.id))

    def point_at_z(self, z_mm: float = 0.0) -> FloatArray:
        """The point of the line at depth ``z_mm`` (3,), mm. Needs a direction with l_z != 0."""
        lz = self.direction[2]
        if abs(lz) < 1e-12:
            raise ValueError(f"beam {self.id} is parallel to the plane z = {z_mm}")
        s = (z_mm - self.point_mm[2]) / lz
        return np.asarray(self.point_mm + s * self.direction, dtype=np.float64)

    def canonical(self) -> Beam:
        """The same line with its point where it crosses z = 0 (kept as is if l_z ~ 0)."""
        if abs(self.direction[2]) < 1e-9:
            return self
        return Beam(self.id, self.point_at_z(0.0), self.direction, dict(self.extra))

    def moved_along(self, s_mm: float) -> Beam:
        """The same line with its point moved by ``s_mm`` along the direction."""
        return Beam(self.id, self.point_mm + s_mm * self.direction, self.direction, self.extra)


@dataclass(frozen=True, eq=False)
class Rig:
    """A set of beams and the computation origin c.

    Attributes
    ----------
    beams:
        The beams, in the order of the rows of A (and, for time-division rigs, the scan order).
    origin_mm:
        (3,) the computation origin c, mm, calibration frame. Twists are expressed at c.
    """

    beams: tuple[Beam, ...]
    origin_mm: FloatArray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        object.__setattr__(self, "beams", tuple(self.beams))
        object.__setattr__(self, "origin_mm", as_vector3(self.origin_mm, "origin_mm"))
        ids = [b.id for b in self.beams]
        if len(set(ids)) != len(ids):
            raise ValueError(f"duplicate beam ids in {ids}")

    @classmethod
    def from_arrays(
        cls,
        points_mm: ArrayLike,
        directions: ArrayLike,
        ids: Sequence[int] | None = None,
        origin_mm: ArrayLike = (0.0, 0.0, 0.0),
    ) -> Rig:
        """Build a rig from (N, 3) line points and (N, 3) directions (normalised here)."""
        o = as_points(points_mm, "points_mm")
        d = as_points(directions, "directions")
        if o.shape != d.shape:
            raise ValueError(f"origins {o.shape} and directions {d.shape} differ in shape")
        ids_list = list(range(1, len(o) + 1)) if ids is None else [int(i) for i in ids]
        if len(ids_list) != len(o):
            raise ValueError(f"{len(ids_list)} ids for {len(o)} beams")
        beams = tuple(Beam(i, oi, di) for i, oi, di in zip(ids_list, o, d, strict=True))
        return cls(beams, np.asarray(origin_mm, dtype=np.float64))

    @property
    def n_beams(self) -> int:
        return len(self.beams)

    @property
    def ids(self) -> list[int]:
        return [b.id for b in self.beams]

    @property
    def points_mm(self) -> FloatArray:
        """(N, 3) the stored point of each line, mm."""
        return np.array([b.point_mm for b in self.beams], dtype=np.float64).reshape(-1, 3)

    @property
    def directions(self) -> FloatArray:
        """(N, 3) the unit direction of each beam."""
        return np.array([b.direction for b in self.beams], dtype=np.float64).reshape(-1, 3)

    @cached_property
    def _rows(self) -> BeamRows:
        return BeamRows(self.ids)

    def rows_of(self, beam_ids: ArrayLike) -> IntArray:
        """The row of A of each beam id: (K,) int64 for (K,) ids (any shape is kept).

        Raises :class:`~ldvtool.errors.UnknownBeamError` for an id the rig does not have.
        """
        return self._rows(beam_ids)

    def index_of(self, beam_id: int) -> int:
        """Row of A for one beam id (see :meth:`rows_of`)."""
        return int(self.rows_of(beam_id))

    def matrix(self, origin_mm: ArrayLike | None = None) -> FloatArray:
        """The measurement matrix A(c), shape (N, 6); c defaults to the rig's origin."""
        c = self.origin_mm if origin_mm is None else as_vector3(origin_mm, "origin_mm")
        return measurement_matrix(self.points_mm, self.directions, c)

    def with_origin(self, origin_mm: ArrayLike) -> Rig:
        """The same beams with another computation origin."""
        return Rig(self.beams, as_vector3(origin_mm, "origin_mm"))

    def with_beams(self, beams: Sequence[Beam]) -> Rig:
        """Other beams, same computation origin."""
        return Rig(tuple(beams), self.origin_mm)

    def subset(self, ids: Sequence[int]) -> Rig:
        """The rig restricted to the beams ``ids`` (in that order)."""
        return Rig(tuple(self.beams[k] for k in self.rows_of(list(ids)).tolist()), self.origin_mm)


def measurement_matrix(
    points_mm: ArrayLike, directions: ArrayLike, origin_mm: ArrayLike = (0.0, 0.0, 0.0)
) -> FloatArray:
    """Measurement matrix A(c) of Eqs. 5 and 13.

    Parameters
    ----------
    points_mm:
        (N, 3) a point o_i of each beam's line, mm.
    directions:
        (N, 3) unit directions l_i.
    origin_mm:
        (3,) computation origin c, mm.

    Returns
    -------
    (N, 6) array; row i is ``[((o_i - c) x l_i)^T, l_i^T]`` so that ``A @ X`` gives mm/s for
    ``X = (w [rad/s], v [mm/s])``.
    """
    o = as_points(points_mm, "points_mm")
    d = as_points(directions, "directions")
    c = as_vector3(origin_mm, "origin_mm")
    return np.hstack([np.cross(o - c, d), d])


def beam_velocities(A: ArrayLike, twist: ArrayLike) -> FloatArray:
    """What the beams measure for a twist: ``A @ X``.

    Parameters
    ----------
    A:
        (N, 6) measurement matrix.
    twist:
        (6,) or (M, 6) twists (rad/s, mm/s) at the origin A was built for.

    Returns
    -------
    (N,) or (M, N) beam velocities, mm/s.
    """
    A_ = np.asarray(A, dtype=np.float64)
    X = np.asarray(twist, dtype=np.float64)
    return np.asarray(X @ A_.T, dtype=np.float64)


def shift_twist(twist: ArrayLike, from_origin_mm: ArrayLike, to_origin_mm: ArrayLike) -> FloatArray:
    """Re-express a twist at another origin: ``v' = v + w x (c' - c)``, w unchanged.

    Parameters
    ----------
    twist:
        (6,) or (M, 6) twists at ``from_origin_mm``.
    from_origin_mm, to_origin_mm:
        (3,) the two origins, mm.
    """
    X = np.array(twist, dtype=np.float64, copy=True)
    d = as_vector3(to_origin_mm, "to_origin_mm") - as_vector3(from_origin_mm, "from_origin_mm")
    X[..., 3:] = X[..., 3:] + np.cross(X[..., :3], d)
    return X
