"""Pose trajectories from a tracker, and the spatial twists they imply.

A tracker (motion capture, a robot's encoders, a ROS node) reports poses ``T_W_M(t_k)`` of a
marker frame M in its own world frame W, on its own clock (:class:`PoseTrajectory`).
``T_W_M`` maps coordinates in M to coordinates in W, translation in mm.

Differentiation
---------------
The spatial twist of the body in W is ``X_W^ = (dT_W_M/dt) T_W_M^-1`` (``X_W = (omega_W,
v_W)``): ``omega_W`` is the body's angular velocity in W's axes and ``v_W`` the velocity, in W's
axes, of the body point that is at W's origin at that instant. It does not depend on where M
sits on the body (the marker frame cancels out), so two trackers of the same body in the same
world frame give the same spatial twist. :func:`reference_twists` computes it with the local
polynomial fit of :func:`ldvtool.core.reference.twist_from_poses`, the one ``ldvtool track``
uses, at W's origin.

Frame drops and lost frames
---------------------------
A tracker at a steady rate skips frames now and then (a frame drop: two consecutive times more
than half a period further apart than the nominal period, the median step) and loses the body
in others (a lost frame: a row without a pose, NaN). The dropped frames are put back on the
nominal grid without a pose, so that both kinds are bridged as ``track`` bridges frames where
the board was not found: a frame inside a stretch without poses no longer than ``max_gap_s``
still gets a twist, and longer stretches leave the frames of the windows that cross them without
one. :class:`ReferenceTwists` reports how many frames were dropped, lost and bridged, and the
stretches left without twists.

Putting the twists in the rig's frame (the adjoint of ``T_R_W``) and on the LDV's clock is the
business of :mod:`ldvtool.core.frame_align`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ldvtool._arrays import BoolArray, FloatArray
from ldvtool.core.samples import TwistSeries

#: Largest departure of a quaternion's norm from 1 that is taken as rounding (the quaternion is
#: then normalised); beyond it the row is refused: not a rotation, or not the columns it seems.
QUATERNION_NORM_TOL = 1e-3
#: A step between consecutive frames this many nominal periods long or longer is a frame drop.
DROP_STEP = 1.5


@dataclass(frozen=True)
class PoseTrajectory:
    """Poses of a tracked marker frame M in a tracker's world frame W, on the tracker's clock.

    Attributes
    ----------
    t_s:
        (K,) frame times on the tracker's clock, s, strictly increasing.
    T_W_M:
        (K, 4, 4) homogeneous transforms mapping coordinates in M to coordinates in W,
        translation in mm. A row of NaN is a frame where the tracker lost the body.
    source:
        What the poses were read from, for messages (a file, and a topic or rigid body name).
    format:
        The format they were read in (``tum``, ``pose-csv``, ``motive``, ``columns``, ``rosbag``),
        or ``simulated``.
    """

    t_s: FloatArray
    T_W_M: FloatArray
    source: str = ""
    format: str = ""

    def __post_init__(self) -> None:
        t = np.asarray(self.t_s, dtype=np.float64).reshape(-1)
        T = np.asarray(self.T_W_M, dtype=np.float64).reshape(-1, 4, 4)
        if len(t) != len(T):
            raise ValueError(f"{len(t)} times for {len(T)} poses")
        object.__setattr__(self, "t_s", t)
        object.__setattr__(self, "T_W_M", T)

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


@dataclass(frozen=True)
class ReferenceTwists:
    """The spatial twists of a tracked body in the tracker's world frame W, on its clock.

    Attributes
    ----------
    t_s:
        (K,) times on the tracker's clock, s: its frames, with the dropped ones put back on the
        nominal grid. Add the clock offset (:mod:`ldvtool.core.frame_align`) to put them on the
        LDV's clock.
    twist_W:
        (K, 6) ``(omega_W [rad/s], v_W [mm/s])``: the spatial twist ``(dT_W_M/dt) T_W_M^-1`` in
        W. ``omega_W`` is the angular velocity in W's axes; ``v_W`` is the velocity, in W's
        axes, of the body point that is at W's origin at that instant (not of M's origin). In
        the rig's frame R the twist is ``Ad(T_R_W) X_W``, at R's origin. NaN rows where no
        twist was estimated (see ``ok``).
    ok:
        (K,) where a twist was estimated.
    window_s, polyorder:
        The local polynomial fit that differentiated the poses (its window, s, and degree): the
        filter the twists went through, which a comparison can apply to the LDV's twists.
    rate_hz:
        The tracker's nominal frame rate (one over the median step between frames), Hz.
    max_gap_s:
        Longest stretch without poses that was bridged, s.
    dropped:
        Frames missing from the nominal grid (put back, without a pose).
    lost:
        Frames the tracker reported without a pose.
    bridged:
        Frames without a pose (dropped or lost) that still got a twist.
    gaps_s:
        (G, 2) start and end times, s, of the stretches without poses longer than
        ``max_gap_s`` (from the last pose before to the first after): not bridged.
    source, format:
        As the :class:`PoseTrajectory`'s.
    """

    t_s: FloatArray
    twist_W: FloatArray
    ok: BoolArray
    window_s: float
    polyorder: int
    rate_hz: float
    max_gap_s: float
    dropped: int = 0
    lost: int = 0
    bridged: int = 0
    gaps_s: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))
    source: str = ""
    format: str = ""

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    def series(self) -> TwistSeries:
        """The twists as a :class:`TwistSeries` in W at W's origin, on the tracker's clock (not
        yet a twist in the rig's frame: its ``origin_mm`` is W's origin, zero)."""
        return TwistSeries(self.t_s, self.twist_W, np.zeros(3), self.ok)

    def summary(self) -> str:
        """One line: rate, frames, and the drops, losses and gaps (for a command's output)."""
        parts = [f"{len(self)} frames at {self.rate_hz:.4g} Hz"]
        if self.dropped:
            parts.append(f"{self.dropped} dropped")
        if self.lost:
            parts.append(f"{self.lost} without a pose")
        if self.dropped or self.lost:
            parts.append(f"{self.bridged} bridged")
        if len(self.gaps_s):
            longest = float(np.max(self.gaps_s[:, 1] - self.gaps_s[:, 0]))
            parts.append(
                f"{len(self.gaps_s)} gap(s) longer than {self.max_gap_s:g} s left without "
                f"twists (longest {longest:.3g} s, from {self.gaps_s[0, 0]:.6g} s)"
            )
        return ", ".join(parts)

    def to_dict(self) -> dict[str, object]:
        """The figures of :meth:`summary` for ``--json`` and metadata."""
        return {
            "source": self.source,
            "format": self.format,
            "frames": len(self),
            "rate_hz": self.rate_hz,
            "window_s": self.window_s,
            "polyorder": self.polyorder,
            "max_gap_s": self.max_gap_s,
            "dropped_frames": self.dropped,
            "lost_frames": self.lost,
            "bridged_frames": self.bridged,
            "gaps_s": self.gaps_s.tolist(),
            "twists": int(np.count_nonzero(self.ok)),
        }


def time_order_problem(t_s: ArrayLike) -> tuple[int, str] | None:
    """The first row whose time is not a finite number, repeats the one before or goes back
    before it, and the problem (``t_s repeats 1.25 s``), or None when the times increase."""
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    bad = np.flatnonzero(~np.isfinite(t))
    if len(bad):
        return int(bad[0]), "the time is not a finite number"
    step = np.diff(t)
    back = np.flatnonzero(step <= 0)
    if len(back):
        k = int(back[0]) + 1
        if step[k - 1] == 0:
            return k, f"the time repeats the row before's ({t[k]:.17g} s)"
        return k, f"the time goes backwards ({t[k]:.9g} s after {t[k - 1]:.9g} s)"
    return None


def quaternion_problem(q: ArrayLike, tol: float = QUATERNION_NORM_TOL) -> tuple[int, str] | None:
    """The first row of (K, 4) quaternions (any order; NaN rows are lost frames only when all
    four are NaN) that is partly NaN, infinite or not of unit norm within ``tol``, and the
    problem, or None."""
    Q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    nan = np.isnan(Q)
    partly = np.flatnonzero(nan.any(axis=1) & ~nan.all(axis=1))
    inf = np.flatnonzero(np.isinf(Q).any(axis=1))
    norm = np.linalg.norm(Q, axis=1)
    off = np.flatnonzero(np.abs(norm - 1.0) > tol)  # NaN compares False: lost rows pass
    candidates = [(int(a[0]), kind) for a, kind in ((partly, 0), (inf, 1), (off, 2)) if len(a)]
    if not candidates:
        return None
    k, kind = min(candidates)
    if kind == 0:
        return k, "the quaternion is partly NaN"
    if kind == 1:
        return k, "the quaternion is not finite"
    return k, f"the quaternion is not of unit norm ({norm[k]:.6g}; within {tol:g} expected)"


def poses_from_parts(
    position_mm: ArrayLike,
    *,
    quaternion_xyzw: ArrayLike | None = None,
    rotvec_rad: ArrayLike | None = None,
) -> FloatArray:
    """(K, 4, 4) ``T_W_M`` from (K, 3) positions (mm) and either (K, 4) quaternions ``(qx, qy,
    qz, qw)`` (normalised here) or (K, 3) rotation vectors (rad). A row with any NaN is a lost
    frame: all NaN. Check the quaternions first (:func:`quaternion_problem`)."""
    from ldvtool.core.se3 import quaternion_to_rotation, so3_exp

    p = np.asarray(position_mm, dtype=np.float64).reshape(-1, 3)
    if (quaternion_xyzw is None) == (rotvec_rad is None):
        raise ValueError("give quaternion_xyzw or rotvec_rad")
    if quaternion_xyzw is not None:
        rot = np.asarray(quaternion_xyzw, dtype=np.float64).reshape(-1, 4)
        R = quaternion_to_rotation(np.where(np.isfinite(rot), rot, 1.0))
    else:
        rot = np.asarray(rotvec_rad, dtype=np.float64).reshape(-1, 3)
        R = so3_exp(np.where(np.isfinite(rot), rot, 0.0))
    T = np.zeros((len(p), 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = p
    T[:, 3, 3] = 1.0
    lost = ~(np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(rot), axis=1))
    T[lost] = np.nan
    return T


def nominal_period(t_s: ArrayLike) -> float:
    """The tracker's nominal frame period, s: the median step between consecutive frames."""
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    if len(t) < 2:
        raise ValueError("fewer than two frames: no frame rate")
    return float(np.median(np.diff(t)))


def fill_dropped_frames(t_s: ArrayLike, period_s: float) -> tuple[FloatArray, NDArray[np.intp]]:
    """The frame times with the dropped frames put back: each step of ``DROP_STEP`` periods or
    more gets ``round(step / period) - 1`` frames evenly inside it.

    Returns the (K') times and the (K,) index in them of each original frame.
    """
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    step = np.diff(t)
    missing = np.where(step >= DROP_STEP * period_s, np.rint(step / period_s) - 1, 0).astype(
        np.intp
    )
    if not missing.any():
        return t.copy(), np.arange(len(t))
    where = np.concatenate([[0], np.cumsum(missing + 1)])
    out = np.empty(int(where[-1]) + 1)
    out[where] = t
    for k in np.flatnonzero(missing):
        n = int(missing[k])
        out[where[k] + 1 : where[k] + 1 + n] = t[k] + step[k] * np.arange(1, n + 1) / (n + 1)
    return out, where


def reference_twists(
    trajectory: PoseTrajectory,
    window_s: float | None = None,
    polyorder: int | None = None,
    max_gap_s: float | None = None,
) -> ReferenceTwists:
    """The spatial twists in W of a tracked body, at W's origin (see the module docstring).

    One twist per frame of the nominal grid, from the local polynomial fit of the poses around
    it (:func:`ldvtool.core.reference.twist_from_poses`, as ``track`` does); the frames a
    tracker dropped are put back without a pose, and stretches without poses up to
    ``max_gap_s`` are bridged. The result counts the drops, losses and bridges and lists the
    gaps left.

    Parameters
    ----------
    trajectory:
        The poses ``T_W_M`` (K frames, times strictly increasing).
    window_s:
        Width of the fitting window, s; default
        :data:`ldvtool.core.reference.DEFAULT_WINDOW_S`.
    polyorder:
        Degree of the local polynomial; default
        :data:`ldvtool.core.reference.DEFAULT_POLYORDER`.
    max_gap_s:
        Longest stretch without poses that is bridged, s; default a quarter of the window, as
        ``track`` has it.

    Raises
    ------
    ValueError
        Fewer than two frames, or times that do not increase.
    """
    from ldvtool.core.reference import DEFAULT_POLYORDER, DEFAULT_WINDOW_S, twist_from_poses

    window = DEFAULT_WINDOW_S if window_s is None else float(window_s)
    order = DEFAULT_POLYORDER if polyorder is None else int(polyorder)
    gap = window / 4 if max_gap_s is None else float(max_gap_s)
    problem = time_order_problem(trajectory.t_s)
    if problem is not None:
        raise ValueError(f"frame {problem[0]}: {problem[1]}")
    period = nominal_period(trajectory.t_s)
    t, where = fill_dropped_frames(trajectory.t_s, period)
    if len(t) == len(trajectory):
        T = trajectory.T_W_M
    else:
        T = np.full((len(t), 4, 4), np.nan)
        T[where] = trajectory.T_W_M
    have = np.all(np.isfinite(T.reshape(len(t), -1)), axis=1)
    twist, ok = twist_from_poses(t, T, np.zeros(3), window, order, gap)
    lost = int(len(trajectory) - np.count_nonzero(have))
    dropped = int(len(t) - len(trajectory))
    idx = np.flatnonzero(have)
    if len(idx) >= 2:
        step = np.diff(t[idx])
        long = np.flatnonzero(step > gap + 1e-12)
        gaps = np.column_stack([t[idx][long], t[idx][long + 1]])
    else:
        gaps = np.zeros((0, 2))
    return ReferenceTwists(
        t_s=t,
        twist_W=twist,
        ok=ok,
        window_s=window,
        polyorder=order,
        rate_hz=1.0 / period if period > 0 else math.inf,
        max_gap_s=gap,
        dropped=dropped,
        lost=lost,
        bridged=int(np.count_nonzero(ok & ~have)),
        gaps_s=gaps,
        source=trajectory.source,
        format=trajectory.format,
    )


# -- a simulated tracker ---------------------------------------------------------------------
@dataclass(frozen=True)
class SimulatedTracker:
    """A tracker for simulations: its rate, noise, world frame and clock.

    The defaults are a motion-capture system at 240 Hz with 0.1 mm and 0.05 deg of noise per
    frame, its world frame W turned 40 deg about an oblique axis and 2 m away from the rig's
    frame R, its clock 12 ms behind the LDV's.

    Attributes
    ----------
    rate_hz:
        Frame rate, Hz.
    noise_mm:
        1-sigma noise of each coordinate of the marker's position, per frame, mm.
    noise_deg:
        1-sigma noise of a rotation about each of the marker's axes, per frame, deg.
    angle_deg, axis:
        ``T_R_W``'s rotation: ``angle_deg`` about the (3,) ``axis`` (normalised), in R.
    distance_mm, direction:
        ``T_R_W``'s translation (W's origin in R): ``distance_mm`` along the (3,)
        ``direction`` (normalised).
    offset_s:
        The clock offset: seconds to add to the tracker's time stamps to put them on the
        LDV's clock (positive: the tracker's clock is behind).
    """

    rate_hz: float = 240.0
    noise_mm: float = 0.1
    noise_deg: float = 0.05
    angle_deg: float = 40.0
    axis: tuple[float, float, float] = (1.0, -2.0, 0.5)
    distance_mm: float = 2000.0
    direction: tuple[float, float, float] = (0.6, -0.8, 0.3)
    offset_s: float = 0.012

    def T_R_W(self) -> FloatArray:
        """(4, 4) the transform from the tracker's world frame W to the rig's frame R, mm."""
        from ldvtool.core.se3 import so3_exp

        axis = np.asarray(self.axis, dtype=np.float64)
        direction = np.asarray(self.direction, dtype=np.float64)
        T = np.eye(4)
        T[:3, :3] = so3_exp(axis / np.linalg.norm(axis) * math.radians(self.angle_deg))
        T[:3, 3] = direction / np.linalg.norm(direction) * self.distance_mm
        return T

    def to_dict(self) -> dict[str, object]:
        """The settings and the true ``T_R_W`` (for ``--json`` and the file's metadata)."""
        T = self.T_R_W()
        return {
            "rate_hz": self.rate_hz,
            "noise_mm": self.noise_mm,
            "noise_deg": self.noise_deg,
            "T_R_W_rotation_matrix": T[:3, :3].tolist(),
            "T_R_W_translation_mm": T[:3, 3].tolist(),
            "offset_s": self.offset_s,
        }


def simulated_trajectory(
    motion: object,
    origin_mm: ArrayLike,
    duration_s: float,
    tracker: SimulatedTracker,
    rng: np.random.Generator | None = None,
    marker_mm: ArrayLike = (0.0, 0.0, 0.0),
) -> PoseTrajectory:
    """The poses a :class:`SimulatedTracker` reports of a marker moving with ``motion``.

    The marker frame M sits on the body at ``origin_mm + marker_mm`` (R's axes) at the
    motion's time 0; the tracker's frames are at ``k / rate_hz`` on its clock, the motion's
    times ``k / rate_hz + offset_s``, for those inside ``[0, duration_s]``; it reports
    ``T_W_M = T_R_W^-1 T_R_M`` with independent per-frame noise: ``N(0, noise_mm)`` on each
    coordinate of the position and a rotation of ``N(0, noise_deg)`` about each of the
    marker's axes.

    Parameters
    ----------
    motion:
        A :class:`ldvtool.core.motion.Motion` (its ``pose(t)``: (K, 4, 4) in the frame with
        origin c, identity at t = 0).
    origin_mm:
        (3,) the motion's origin c in R, mm.
    """
    from ldvtool.core.reference import poses_from_twist_truth
    from ldvtool.core.se3 import invert, so3_exp

    rng = rng if rng is not None else np.random.default_rng()
    c = np.asarray(origin_mm, dtype=np.float64).reshape(3)
    off = tracker.offset_s
    first = math.ceil(-off * tracker.rate_hz - 1e-9)
    last = math.floor((duration_s - off) * tracker.rate_hz + 1e-9)
    t = np.arange(first, last + 1) / tracker.rate_hz
    start = np.eye(4)
    start[:3, 3] = c + np.asarray(marker_mm, dtype=np.float64).reshape(3)
    T_R_M = poses_from_twist_truth(motion.pose(t + off), c, start)  # type: ignore[attr-defined]
    T_W_M = invert(tracker.T_R_W()) @ T_R_M
    sigma = math.radians(tracker.noise_deg)
    T_W_M[:, :3, :3] = T_W_M[:, :3, :3] @ so3_exp(rng.normal(0, sigma, (len(t), 3)))
    T_W_M[:, :3, 3] += rng.normal(0, tracker.noise_mm, (len(t), 3))
    return PoseTrajectory(t, T_W_M, source="simulated tracker", format="simulated")


__all__ = [
    "DROP_STEP",
    "QUATERNION_NORM_TOL",
    "PoseTrajectory",
    "ReferenceTwists",
    "SimulatedTracker",
    "fill_dropped_frames",
    "nominal_period",
    "poses_from_parts",
    "quaternion_problem",
    "reference_twists",
    "simulated_trajectory",
    "time_order_problem",
]
