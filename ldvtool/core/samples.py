"""Containers for beam samples and twist estimates, shared by the simulator, files and solvers."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from ldvtool._arrays import BoolArray, FloatArray, IntArray


@dataclass
class BeamSamples:
    """One row per beam sample, in time order (the recording format of the design contract).

    Attributes
    ----------
    t_s:
        (M,) sample times, s, non-decreasing.
    beam:
        (M,) beam ids (as in the calibration file).
    velocity_mm_s:
        (M,) measured velocity along each beam's direction, mm/s.
    valid:
        (M,) signal-quality flag from the source; invalid samples are left out of solves.
    """

    t_s: FloatArray
    beam: IntArray
    velocity_mm_s: FloatArray
    valid: BoolArray = field(default_factory=lambda: np.ones(0, dtype=bool))

    def __post_init__(self) -> None:
        self.t_s = np.asarray(self.t_s, dtype=np.float64).reshape(-1)
        self.beam = np.asarray(self.beam, dtype=np.int64).reshape(-1)
        self.velocity_mm_s = np.asarray(self.velocity_mm_s, dtype=np.float64).reshape(-1)
        n = self.t_s.shape[0]
        if self.valid is None or (np.asarray(self.valid).size == 0 and n > 0):
            self.valid = np.ones(n, dtype=bool)
        self.valid = np.asarray(self.valid, dtype=bool).reshape(-1)
        shapes = {self.t_s.shape, self.beam.shape, self.velocity_mm_s.shape, self.valid.shape}
        if len(shapes) != 1:
            raise ValueError(f"sample columns differ in length: {sorted(shapes)}")

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    @classmethod
    def empty(cls) -> BeamSamples:
        return cls(np.zeros(0), np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0, dtype=bool))

    @classmethod
    def concatenate(cls, parts: list[BeamSamples]) -> BeamSamples:
        if not parts:
            return cls.empty()
        return cls(
            np.concatenate([p.t_s for p in parts]),
            np.concatenate([p.beam for p in parts]),
            np.concatenate([p.velocity_mm_s for p in parts]),
            np.concatenate([p.valid for p in parts]),
        )

    def slice(self, start: int, stop: int) -> BeamSamples:
        return BeamSamples(
            self.t_s[start:stop],
            self.beam[start:stop],
            self.velocity_mm_s[start:stop],
            self.valid[start:stop],
        )


@dataclass
class TwistSeries:
    """Twist estimates over time, at one computation origin.

    Attributes
    ----------
    t_s:
        (K,) estimate times, s.
    twist:
        (K, 6) ``(wx, wy, wz [rad/s], vx, vy, vz [mm/s])`` at ``origin_mm``; NaN rows where no
        estimate could be made (see ``ok``).
    origin_mm:
        (3,) computation origin c, mm, calibration frame.
    ok:
        (K,) False where too few valid beams were available and the row was not estimated.
    covariance:
        Optional (K, 6, 6) covariance of each estimate, (rad/s, mm/s) units.
    n_used:
        Optional (K,) number of beams each estimate used (the paper's pipeline gives it; twist
        tables write it as ``beams_used``).
    """

    t_s: FloatArray
    twist: FloatArray
    origin_mm: FloatArray = field(default_factory=lambda: np.zeros(3))
    ok: BoolArray = field(default_factory=lambda: np.ones(0, dtype=bool))
    covariance: FloatArray | None = None
    n_used: IntArray | None = None

    def __post_init__(self) -> None:
        self.t_s = np.asarray(self.t_s, dtype=np.float64).reshape(-1)
        self.twist = np.asarray(self.twist, dtype=np.float64).reshape(-1, 6)
        self.origin_mm = np.asarray(self.origin_mm, dtype=np.float64).reshape(3)
        if np.asarray(self.ok).size == 0 and len(self.t_s) > 0:
            self.ok = np.all(np.isfinite(self.twist), axis=1)
        self.ok = np.asarray(self.ok, dtype=bool).reshape(-1)
        if not (len(self.t_s) == len(self.twist) == len(self.ok)):
            raise ValueError("t_s, twist and ok differ in length")
        if self.n_used is not None:
            self.n_used = np.asarray(self.n_used, dtype=np.int64).reshape(-1)
            if len(self.n_used) != len(self.t_s):
                raise ValueError(
                    f"n_used has {len(self.n_used)} rows, the estimates {len(self.t_s)}"
                )

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


def as_samples(
    t_s: ArrayLike, beam: ArrayLike, velocity_mm_s: ArrayLike, valid: ArrayLike | None = None
) -> BeamSamples:
    """Build :class:`BeamSamples` from array-likes (``valid`` defaults to all True)."""
    n = np.asarray(t_s).reshape(-1).shape[0]
    v = np.ones(n, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    return BeamSamples(np.asarray(t_s), np.asarray(beam), np.asarray(velocity_mm_s), v)
