"""Rigid-body motion generators: ground truth for the simulator (paper Sec. 4.2 and 4.3).

Every motion gives, at any array of times, the exact spatial twist ``X(t) = (w, v)`` at its
computation origin c (rad/s, mm/s) and the exact pose ``G(t)`` (4, 4), mm, with ``G(0) = I`` and
``dG/dt = X^ G`` (the conventions of :mod:`ldvtool.core.se3`). Poses are analytic, not
integrated, so they are true ground truth for checking pose integration.

Kinds of motion:

- :class:`SmoothMotion`: the pose is given by a rotation vector ``r(t)`` and a translation
  ``p(t)``, each a sum of sinusoids; ``w = J(r) dr/dt`` (left Jacobian of SO(3)) and
  ``v = dp/dt - w x p`` (velocity of the body point at c). The paper's six patterns (a dominant
  back-and-forth motion in wx, vx, wy, vy, wz or vz with smaller hand-like components in the
  other DOFs) and a mixed random smooth motion are of this kind.
- :class:`ConstantTwist`: a screw motion, ``G(t) = exp(t X^)``: a DC motor rotating about an axis
  or translating along one (Sec. 4.3, Fig. 9), and the static object of Table 1.

:func:`make_motion` builds any of them by name; all are reproducible from a seed.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from ldvtool._arrays import FloatArray
from ldvtool.core.model import as_vector3, shift_twist
from ldvtool.core.se3 import se3_exp, so3_exp, so3_left_jacobian

#: The paper's six patterns (Sec. 4.2), in its order: the dominant DOF of pattern 1 ... 6.
PAPER_PATTERNS: tuple[str, ...] = ("wx", "vx", "wy", "vy", "wz", "vz")
#: Every name :func:`make_motion` accepts (pattern numbers "1" ... "6" are accepted too).
MOTION_NAMES: tuple[str, ...] = (
    *PAPER_PATTERNS,
    "rotate-z",
    "translate-z",
    "static",
    "random",
)

#: Defaults of the hand-like patterns: dominant rotation amplitude (rad) and translation (mm).
DEFAULT_ROTATION_AMPLITUDE_RAD = np.deg2rad(15.0)
DEFAULT_TRANSLATION_AMPLITUDE_MM = 50.0
#: Frequency of the dominant back-and-forth motion, Hz.
DEFAULT_FREQUENCY_HZ = 0.5
#: Secondary (hand-like) components are this fraction of the dominant amplitude.
SECONDARY_FRACTION = 0.1


class Motion(ABC):
    """A rigid-body motion: exact twist and pose at any time, at the origin ``origin_mm``."""

    #: (3,) the computation origin c the twists are expressed at, mm, calibration frame.
    origin_mm: FloatArray

    @abstractmethod
    def twist(self, t_s: ArrayLike) -> FloatArray:
        """(M, 6) spatial twist ``(wx, wy, wz [rad/s], vx, vy, vz [mm/s])`` at c, times (M,) s."""

    @abstractmethod
    def pose(self, t_s: ArrayLike) -> FloatArray:
        """(M, 4, 4) pose at times (M,) s: ``G(0) = I``, translation mm, frame with origin c."""

    def twist_at(self, t_s: ArrayLike, origin_mm: ArrayLike) -> FloatArray:
        """(M, 6) the twist re-expressed at another origin (mm)."""
        return shift_twist(self.twist(t_s), self.origin_mm, origin_mm)


def _sinusoids(
    t: FloatArray, amp: FloatArray, freq_hz: FloatArray, phase: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Value and derivative of ``sum_k a_k (sin(2 pi f_k t + phi_k) - sin phi_k)``.

    ``amp``, ``freq_hz``, ``phase`` are (3, K): three components, K terms; returns two (M, 3).
    """
    arg = 2.0 * np.pi * t[:, None, None] * freq_hz[None] + phase[None]
    value = np.sum(amp * (np.sin(arg) - np.sin(phase)[None]), axis=2)
    rate = np.sum(amp * 2.0 * np.pi * freq_hz * np.cos(arg), axis=2)
    return value, rate


@dataclass
class SmoothMotion(Motion):
    """A smooth motion from sums of sinusoids (exact twist and pose, ``G(0) = I``).

    Attributes
    ----------
    rot_amp_rad, rot_freq_hz, rot_phase_rad:
        (3, K) the terms of the rotation vector r(t), rad.
    trans_amp_mm, trans_freq_hz, trans_phase_rad:
        (3, K) the terms of the translation p(t), mm.
    origin_mm:
        (3,) computation origin c the twist is expressed at (the pose frame's origin), mm.
    """

    rot_amp_rad: FloatArray
    rot_freq_hz: FloatArray
    rot_phase_rad: FloatArray
    trans_amp_mm: FloatArray
    trans_freq_hz: FloatArray
    trans_phase_rad: FloatArray
    origin_mm: FloatArray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        self.origin_mm = as_vector3(self.origin_mm, "origin_mm")
        for name in (
            "rot_amp_rad",
            "rot_freq_hz",
            "rot_phase_rad",
            "trans_amp_mm",
            "trans_freq_hz",
            "trans_phase_rad",
        ):
            arr = np.asarray(getattr(self, name), dtype=np.float64)
            if arr.ndim != 2 or arr.shape[0] != 3:
                raise ValueError(f"{name} must have shape (3, K), got {arr.shape}")
            setattr(self, name, arr)

    def _state(self, t_s: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        r, r_dot = _sinusoids(t, self.rot_amp_rad, self.rot_freq_hz, self.rot_phase_rad)
        p, p_dot = _sinusoids(t, self.trans_amp_mm, self.trans_freq_hz, self.trans_phase_rad)
        return r, r_dot, p, p_dot

    def twist(self, t_s: ArrayLike) -> FloatArray:
        r, r_dot, p, p_dot = self._state(t_s)
        w = np.einsum("mij,mj->mi", so3_left_jacobian(r), r_dot)
        v = p_dot - np.cross(w, p)
        return np.hstack([w, v])

    def pose(self, t_s: ArrayLike) -> FloatArray:
        r, _, p, _ = self._state(t_s)
        out = np.zeros((len(r), 4, 4))
        out[:, :3, :3] = so3_exp(r)
        out[:, :3, 3] = p
        out[:, 3, 3] = 1.0
        return out


@dataclass
class ConstantTwist(Motion):
    """A constant twist (screw motion): ``G(t) = exp(t X^)``.

    Attributes
    ----------
    twist_value:
        (6,) the twist at ``origin_mm`` (rad/s, mm/s).
    origin_mm:
        (3,) computation origin c, mm.
    """

    twist_value: FloatArray
    origin_mm: FloatArray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        self.twist_value = np.asarray(self.twist_value, dtype=np.float64).reshape(6)
        self.origin_mm = as_vector3(self.origin_mm, "origin_mm")

    def twist(self, t_s: ArrayLike) -> FloatArray:
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        return np.tile(self.twist_value, (len(t), 1))

    def pose(self, t_s: ArrayLike) -> FloatArray:
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        return se3_exp(np.broadcast_to(self.twist_value, (len(t), 6)), t)


def constant_rotation(
    rate_rad_s: float,
    axis: ArrayLike = (0.0, 0.0, 1.0),
    axis_point_mm: ArrayLike | None = None,
    origin_mm: ArrayLike = (0.0, 0.0, 0.0),
) -> ConstantTwist:
    """Rotation at ``rate_rad_s`` about the line through ``axis_point_mm`` (default c) along
    ``axis`` (normalised): ``w = rate axis``, ``v = w x (c - q)`` at c."""
    c = as_vector3(origin_mm, "origin_mm")
    q = c if axis_point_mm is None else as_vector3(axis_point_mm, "axis_point_mm")
    a = as_vector3(axis, "axis")
    w = rate_rad_s * a / np.linalg.norm(a)
    return ConstantTwist(np.concatenate([w, np.cross(w, c - q)]), c)


def constant_translation(
    speed_mm_s: float,
    direction: ArrayLike = (0.0, 0.0, 1.0),
    origin_mm: ArrayLike = (0.0, 0.0, 0.0),
) -> ConstantTwist:
    """Translation at ``speed_mm_s`` along ``direction`` (normalised), no rotation."""
    d = as_vector3(direction, "direction")
    return ConstantTwist(
        np.concatenate([np.zeros(3), speed_mm_s * d / np.linalg.norm(d)]),
        as_vector3(origin_mm, "origin_mm"),
    )


def static_motion(origin_mm: ArrayLike = (0.0, 0.0, 0.0)) -> ConstantTwist:
    """The object at rest (Table 1's reference measurement)."""
    return ConstantTwist(np.zeros(6), as_vector3(origin_mm, "origin_mm"))


def _hand_terms(
    rng: np.random.Generator, amplitude: float, n_terms: int
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(3, n_terms) random small sinusoid terms: amplitudes, 0.2-1.0 Hz, random phases."""
    amp = rng.normal(0.0, amplitude / np.sqrt(n_terms), (3, n_terms))
    freq = rng.uniform(0.2, 1.0, (3, n_terms))
    phase = rng.uniform(0.0, 2 * np.pi, (3, n_terms))
    return amp, freq, phase


def paper_pattern(
    dominant: str,
    seed: int = 0,
    origin_mm: ArrayLike = (0.0, 0.0, 0.0),
    rotation_amplitude_rad: float = DEFAULT_ROTATION_AMPLITUDE_RAD,
    translation_amplitude_mm: float = DEFAULT_TRANSLATION_AMPLITUDE_MM,
    frequency_hz: float = DEFAULT_FREQUENCY_HZ,
) -> SmoothMotion:
    """One of the paper's six patterns: back-and-forth in ``dominant`` plus hand-like wobble.

    The pose moves as sums of sinusoids: the dominant DOF's angle (rad) or displacement (mm)
    with the full amplitude at ``frequency_hz`` and a random phase, plus smaller terms; the
    five others with random terms of 0.2-1.0 Hz and about :data:`SECONDARY_FRACTION` of the
    amplitude, as a board held by hand wobbles.

    Parameters
    ----------
    dominant:
        ``wx``, ``vx``, ``wy``, ``vy``, ``wz`` or ``vz`` (patterns 1 ... 6).
    seed:
        Seed of the secondary components and the dominant motion's phase.
    origin_mm:
        (3,) computation origin c, mm.
    rotation_amplitude_rad, translation_amplitude_mm:
        Amplitude of the dominant back-and-forth motion (rad for w, mm for v); the other DOFs
        get about :data:`SECONDARY_FRACTION` of these.
    frequency_hz:
        Frequency of the dominant motion, Hz.
    """
    if dominant not in PAPER_PATTERNS:
        raise ValueError(f"dominant must be one of {', '.join(PAPER_PATTERNS)}, got {dominant!r}")
    rng = np.random.default_rng([seed, 1 + PAPER_PATTERNS.index(dominant)])
    k = 3
    r_amp, r_freq, r_phase = _hand_terms(rng, SECONDARY_FRACTION * rotation_amplitude_rad, k)
    p_amp, p_freq, p_phase = _hand_terms(rng, SECONDARY_FRACTION * translation_amplitude_mm, k)
    axis = "xyz".index(dominant[1])
    phase = rng.uniform(0, 2 * np.pi)
    amp, freq, ph = (p_amp, p_freq, p_phase) if dominant[0] == "v" else (r_amp, r_freq, r_phase)
    total = translation_amplitude_mm if dominant[0] == "v" else rotation_amplitude_rad
    amp[axis, 0] = total
    freq[axis, 0] = frequency_hz
    ph[axis, 0] = phase
    amp[axis, 1:] *= 0.3
    return SmoothMotion(
        r_amp, r_freq, r_phase, p_amp, p_freq, p_phase, as_vector3(origin_mm, "origin_mm")
    )


def random_smooth_motion(
    seed: int = 0,
    origin_mm: ArrayLike = (0.0, 0.0, 0.0),
    rotation_amplitude_rad: float = DEFAULT_ROTATION_AMPLITUDE_RAD,
    translation_amplitude_mm: float = DEFAULT_TRANSLATION_AMPLITUDE_MM,
    n_terms: int = 4,
) -> SmoothMotion:
    """A mixed smooth motion with all six DOFs of similar size (random sinusoids, 0.2-1.0 Hz)."""
    rng = np.random.default_rng([seed, 101])
    r_amp, r_freq, r_phase = _hand_terms(rng, rotation_amplitude_rad, n_terms)
    p_amp, p_freq, p_phase = _hand_terms(rng, translation_amplitude_mm, n_terms)
    return SmoothMotion(
        r_amp, r_freq, r_phase, p_amp, p_freq, p_phase, as_vector3(origin_mm, "origin_mm")
    )


def make_motion(
    name: str,
    *,
    seed: int = 0,
    origin_mm: ArrayLike = (0.0, 0.0, 0.0),
    scale: float = 1.0,
    rate_rad_s: float = np.deg2rad(90.0),
    speed_mm_s: float = 100.0,
) -> Motion:
    """Build a motion by name (see :data:`MOTION_NAMES`).

    Parameters
    ----------
    name:
        ``wx``/``vx``/``wy``/``vy``/``wz``/``vz`` (or ``1``-``6``): the paper's patterns;
        ``rotate-z``: constant rotation about the z axis through c at ``rate_rad_s``;
        ``translate-z``: constant translation along z at ``speed_mm_s``; ``static``;
        ``random``: mixed random smooth motion.
    seed:
        Seed for the random parts.
    origin_mm:
        (3,) computation origin c the twists are expressed at, mm.
    scale:
        Multiplies the amplitudes of the hand-like and random motions.
    rate_rad_s, speed_mm_s:
        The constant motions' speeds.
    """
    key = name.strip().lower()
    if key in {str(k + 1) for k in range(6)}:
        key = PAPER_PATTERNS[int(key) - 1]
    rot = DEFAULT_ROTATION_AMPLITUDE_RAD * scale
    trans = DEFAULT_TRANSLATION_AMPLITUDE_MM * scale
    if key in PAPER_PATTERNS:
        return paper_pattern(key, seed, origin_mm, rot, trans)
    if key == "random":
        return random_smooth_motion(seed, origin_mm, rot, trans)
    if key == "rotate-z":
        return constant_rotation(rate_rad_s, (0.0, 0.0, 1.0), None, origin_mm)
    if key == "translate-z":
        return constant_translation(speed_mm_s, (0.0, 0.0, 1.0), origin_mm)
    if key == "static":
        return static_motion(origin_mm)
    raise ValueError(f"unknown motion {name!r}; expected one of {', '.join(MOTION_NAMES)}")
