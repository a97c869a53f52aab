"""Acquisition model: what the LDV beams of a rig record while a body moves (the simulator).

Two acquisition modes (the design contract's recording format serves both):

- **time-division**: one LDV, a galvanometer scanner stepping through the beams in the scan order
  of the calibration (the order of ``rig.beams``). Slot ``k`` (k = 0, 1, 2, ...) samples beam
  ``rig.beams[k % N]``; it starts at ``k / slot_rate_hz`` and its sample is taken, and time
  stamped, ``settle_s`` later: ``t_k = k / slot_rate_hz + settle_s``.
- **simultaneous**: N LDVs sampled together at instants ``t_j = j / sample_rate_hz``; one row per
  beam per instant, in the order of ``rig.beams``.

Each sample is ``v = A_true[i] . X(t_true) + noise``, where ``X`` is the motion's twist at the
rig's computation origin c and ``A_true`` is built from the *true* beams: the stored ones, or
perturbed ones (:func:`perturb_rig`) to model a calibration error while the solve uses the
stored beams. ``t_true = t + jitter`` is the instant the sample was really taken (timing jitter,
Gaussian, unknown to the solver); the time stamp stays the nominal ``t``. Noise is Gaussian per
beam. Speckle dropouts come in short bursts per beam (Poisson in time, geometric lengths); during
a burst the values are spikes; bursts the source detects are marked ``valid = 0``, the others
keep ``valid = 1`` (undetected spikes).

Randomness is a pure function of ``(seed, sample index)``: samples are drawn page by page
(:data:`PAGE_SAMPLES` samples of each beam per page) from generators seeded by
``(seed, page)``, so the blocks returned by :meth:`Simulator.generate` (or
:meth:`Simulator.generate_rows`) are identical however the time axis is split:
``generate(0, 1)`` followed by ``generate(1, 2)`` equals ``generate(0, 2)``, sample for sample.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ldvtool._arrays import FloatArray, IntArray
from ldvtool.core.model import Beam, Rig
from ldvtool.core.motion import Motion
from ldvtool.core.samples import BeamSamples, TwistSeries

MODES = ("time-division", "simultaneous")
#: Samples of each beam per random page (see the module docstring).
PAGE_SAMPLES = 2048


@dataclass
class AcquisitionConfig:
    """How the rig samples its beams.

    Attributes
    ----------
    mode:
        ``time-division`` or ``simultaneous``.
    slot_rate_hz:
        Time-division: scanner slots (beam samples) per second, all beams together (the paper:
        6 x 250 Hz = 1500 Hz).
    sample_rate_hz:
        Simultaneous: sample instants per second (each gives one sample of every beam).
    settle_s:
        Time-division: galvo settle time, s; the sample is taken this long after its slot
        starts. Must be shorter than a slot.
    jitter_s:
        1-sigma timing jitter, s: the true sampling instant differs from the time stamp by this.
    noise_mm_s:
        1-sigma Gaussian noise per beam, mm/s: a scalar or one value per beam (rig order).
    dropout_rate_hz:
        Speckle dropout bursts per second, per beam.
    dropout_mean_samples:
        Mean burst length, in samples of that beam (geometric distribution, >= 1).
    dropout_detected:
        Fraction of bursts the source detects and marks ``valid = 0``; the rest are spikes
        recorded with ``valid = 1``.
    spike_mm_s:
        1-sigma of the spike values recorded during a burst, mm/s.
    """

    mode: str = "time-division"
    slot_rate_hz: float = 1500.0
    sample_rate_hz: float = 250.0
    settle_s: float = 0.0
    jitter_s: float = 0.0
    noise_mm_s: float | Sequence[float] = 0.0
    dropout_rate_hz: float = 0.0
    dropout_mean_samples: float = 3.0
    dropout_detected: float = 1.0
    spike_mm_s: float = 500.0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        for name in ("slot_rate_hz", "sample_rate_hz"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value}")
        for name in ("settle_s", "jitter_s", "dropout_rate_hz", "spike_mm_s"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a non-negative number, got {value}")
        if self.mode == "time-division" and self.settle_s >= 1.0 / self.slot_rate_hz:
            raise ValueError(
                f"settle_s ({self.settle_s} s) must be shorter than a slot "
                f"({1.0 / self.slot_rate_hz:.6g} s at {self.slot_rate_hz} Hz)"
            )
        if not self.dropout_mean_samples >= 1.0:
            raise ValueError("dropout_mean_samples must be >= 1")
        if not 0.0 <= self.dropout_detected <= 1.0:
            raise ValueError("dropout_detected must be within [0, 1]")
        noise = np.asarray(self.noise_mm_s, dtype=np.float64)
        if not np.all(np.isfinite(noise)) or np.any(noise < 0):
            raise ValueError("noise_mm_s must be finite and non-negative")

    @classmethod
    def from_acquisition(
        cls, acquisition: Mapping[str, Any], **overrides: Any
    ) -> AcquisitionConfig:
        """Defaults from a calibration's ``acquisition`` section, then ``overrides`` (not None)."""
        kwargs: dict[str, Any] = {}
        for key in ("mode", "slot_rate_hz", "sample_rate_hz", "settle_s"):
            if acquisition.get(key) is not None:
                kwargs[key] = acquisition[key]
        kwargs.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**kwargs)

    @property
    def row_rate_hz(self) -> float:
        """Recording rows per second for an N-beam rig is ``row_rate_hz * (1 or N)``."""
        return self.slot_rate_hz if self.mode == "time-division" else self.sample_rate_hz

    def metadata(self) -> dict[str, Any]:
        """The settings as plain values, for a recording's metadata."""
        d = asdict(self)
        d["noise_mm_s"] = np.asarray(self.noise_mm_s, dtype=np.float64).tolist()
        if self.mode == "time-division":
            d.pop("sample_rate_hz")
        else:
            d.pop("slot_rate_hz")
            d.pop("settle_s")
        return d


#: A simulated motion faster than this is refused as absurd (the simulated numbers would lose
#: all precision, or overflow): mm/s ...
MAX_SPEED_MM_S = 1e9
#: ... and rad/s.
MAX_RATE_RAD_S = 1e6


def motion_out_of_range(motion: Motion, duration_s: float) -> str | None:
    """What is wrong with simulating ``motion`` from 0 to ``duration_s`` (s): ``overflows``
    (a twist or pose that is not finite) or ``reaches W rad/s and V mm/s`` (faster than
    :data:`MAX_RATE_RAD_S` or :data:`MAX_SPEED_MM_S`), checked on a fine time grid; None when
    it can be simulated."""
    t = np.linspace(0.0, duration_s, 2001)
    with np.errstate(all="ignore"):
        twist = motion.twist(t)
        pose = motion.pose(t[::100])
        w = float(np.max(np.linalg.norm(twist[:, :3], axis=1)))
        v = float(np.max(np.linalg.norm(twist[:, 3:], axis=1)))
    if not (np.all(np.isfinite(twist)) and np.all(np.isfinite(pose))):
        return "overflows"
    if not (w <= MAX_RATE_RAD_S and v <= MAX_SPEED_MM_S):
        return f"reaches {w:.3g} rad/s and {v:.3g} mm/s"
    return None


def perturb_rig(
    rig: Rig, seed: int, angle_sigma_rad: float = 0.0, offset_sigma_mm: float = 0.0
) -> Rig:
    """A rig whose beams are the stored ones with random calibration errors.

    Each direction is turned by a random small rotation (1-sigma ``angle_sigma_rad`` about each
    axis) and each line is shifted by a random offset (1-sigma ``offset_sigma_mm`` per axis,
    across the line). The computation origin is kept.
    """
    from ldvtool.core.se3 import so3_exp

    rng = np.random.default_rng([seed, 202])
    beams = []
    for b in rig.beams:
        R = so3_exp(rng.normal(0.0, angle_sigma_rad, 3))
        d = R @ b.direction
        shift = rng.normal(0.0, offset_sigma_mm, 3)
        shift -= np.dot(shift, d) * d
        beams.append(Beam(b.id, b.point_mm + shift, d, dict(b.extra)))
    return rig.with_beams(beams)


@dataclass
class _Page:
    jitter: FloatArray  # (P * N,) s
    noise: FloatArray  # (P * N,) standard normal
    spike: FloatArray  # (P * N,) standard normal
    bursts: list[tuple[int, int, int, bool]] = field(default_factory=list)
    # (beam index, first beam-sample number, length, detected)


class Simulator:
    """Block-wise acquisition simulator.

    Parameters
    ----------
    rig:
        The rig (beams in scan order, computation origin c). Its ids name the beams in the
        samples.
    motion:
        The body's motion (twists are re-expressed at ``rig.origin_mm``).
    config:
        The acquisition settings.
    seed:
        Seed of all noise, jitter and dropouts.
    true_rig:
        Optional rig with the same beam ids whose beams generate the measurements (calibration
        error); defaults to ``rig``.

    Notes
    -----
    Rows are numbered globally from 0. Time-division: row k is slot k, beam ``k % N``, time
    ``k / slot_rate_hz + settle_s``. Simultaneous: row ``j N + i`` is beam i at instant j, time
    ``j / sample_rate_hz``. :meth:`generate_rows` gives any row range; :meth:`generate` gives the
    rows whose time stamp falls in ``[t_start_s, t_end_s)``, with the boundary computed by
    :meth:`row_at` so consecutive windows tile the time axis exactly.
    """

    def __init__(
        self,
        rig: Rig,
        motion: Motion,
        config: AcquisitionConfig | None = None,
        seed: int = 0,
        true_rig: Rig | None = None,
    ) -> None:
        self.rig = rig
        self.motion = motion
        self.config = config if config is not None else AcquisitionConfig()
        self.seed = int(seed)
        self.true_rig = rig if true_rig is None else true_rig
        if self.true_rig.ids != rig.ids:
            raise ValueError("true_rig must have the same beam ids, in the same order, as rig")
        self.n_beams = rig.n_beams
        self._A_true = self.true_rig.matrix(rig.origin_mm)
        noise = np.broadcast_to(
            np.asarray(self.config.noise_mm_s, dtype=np.float64), (self.n_beams,)
        )
        self._noise = np.array(noise, dtype=np.float64)
        self._ids = np.asarray(rig.ids, dtype=np.int64)
        self._page_cache: dict[int, _Page] = {}

    # -- time <-> rows -------------------------------------------------------------------
    def row_at(self, t_s: float) -> int:
        """Index of the first row whose time stamp is at or after ``t_s`` (a block boundary)."""
        cfg = self.config
        if cfg.mode == "time-division":
            return max(0, math.ceil((t_s - cfg.settle_s) * cfg.slot_rate_hz - 1e-9))
        return self.n_beams * max(0, math.ceil(t_s * cfg.sample_rate_hz - 1e-9))

    def row_times(self, rows: IntArray) -> FloatArray:
        """(M,) nominal time stamps of rows (M,), s."""
        cfg = self.config
        r = np.asarray(rows, dtype=np.int64)
        if cfg.mode == "time-division":
            return np.asarray(r / cfg.slot_rate_hz + cfg.settle_s, dtype=np.float64)
        return np.asarray((r // self.n_beams) / cfg.sample_rate_hz, dtype=np.float64)

    @property
    def latency_rows(self) -> int:
        """How many rows after a sample the interpolation pipeline needs (N - 1 slots, or 0)."""
        return self.n_beams - 1 if self.config.mode == "time-division" else 0

    # -- random pages --------------------------------------------------------------------
    def _page(self, p: int) -> _Page:
        page = self._page_cache.get(p)
        if page is not None:
            return page
        cfg = self.config
        n = self.n_beams
        size = PAGE_SAMPLES * n
        rng = np.random.default_rng([self.seed, 7, p])
        jitter_draw = rng.standard_normal(size if cfg.mode == "time-division" else PAGE_SAMPLES)
        if cfg.mode == "simultaneous":
            jitter_draw = np.repeat(jitter_draw, n)
        noise = rng.standard_normal(size)
        spike = rng.standard_normal(size)
        bursts: list[tuple[int, int, int, bool]] = []
        if cfg.dropout_rate_hz > 0:
            per_beam_rate = (
                cfg.slot_rate_hz / n if cfg.mode == "time-division" else cfg.sample_rate_hz
            )
            expected = cfg.dropout_rate_hz * PAGE_SAMPLES / per_beam_rate
            counts = rng.poisson(expected, n)
            for i in range(n):
                for _ in range(int(counts[i])):
                    start = p * PAGE_SAMPLES + int(rng.integers(0, PAGE_SAMPLES))
                    length = min(PAGE_SAMPLES, int(rng.geometric(1.0 / cfg.dropout_mean_samples)))
                    detected = bool(rng.uniform() < cfg.dropout_detected)
                    bursts.append((i, start, length, detected))
        page = _Page(cfg.jitter_s * jitter_draw, noise, spike, bursts)
        if len(self._page_cache) > 8:
            self._page_cache.pop(next(iter(self._page_cache)))
        self._page_cache[p] = page
        return page

    # -- generation ----------------------------------------------------------------------
    def generate_rows(self, row_start: int, row_stop: int) -> BeamSamples:
        """The samples of rows ``[row_start, row_stop)`` (global row numbers, see Notes)."""
        row_start = max(0, int(row_start))
        row_stop = max(row_start, int(row_stop))
        m = row_stop - row_start
        if m == 0:
            return BeamSamples.empty()
        n = self.n_beams
        rows = np.arange(row_start, row_stop, dtype=np.int64)
        beam_index = rows % n
        sample_no = rows // n
        t = self.row_times(rows)
        page_rows = PAGE_SAMPLES * n
        p0, p1 = row_start // page_rows, (row_stop - 1) // page_rows
        jitter = np.empty(m)
        noise = np.empty(m)
        spike = np.empty(m)
        bursts: list[tuple[int, int, int, bool]] = []
        for p in range(max(0, p0 - 1), p1 + 1):
            page = self._page(p)
            if p >= p0:
                lo = max(row_start, p * page_rows)
                hi = min(row_stop, (p + 1) * page_rows)
                sl = slice(lo - p * page_rows, hi - p * page_rows)
                jitter[lo - row_start : hi - row_start] = page.jitter[sl]
                noise[lo - row_start : hi - row_start] = page.noise[sl]
                spike[lo - row_start : hi - row_start] = page.spike[sl]
            bursts.extend(page.bursts)
        t_true = t + jitter
        X = self.motion.twist_at(t_true, self.rig.origin_mm)
        v = np.einsum("mj,mj->m", self._A_true[beam_index], X)
        v += self._noise[beam_index] * noise
        valid = np.ones(m, dtype=bool)
        for i, start, length, detected in bursts:
            hit = (beam_index == i) & (sample_no >= start) & (sample_no < start + length)
            if np.any(hit):
                v[hit] = self.config.spike_mm_s * spike[hit]
                if detected:
                    valid[hit] = False
        return BeamSamples(t, self._ids[beam_index], v, valid)

    def generate(self, t_start_s: float, t_end_s: float) -> BeamSamples:
        """The samples whose time stamps fall in ``[t_start_s, t_end_s)``, in time order.

        Consecutive windows tile the recording exactly: ``generate(a, b)`` then
        ``generate(b, c)`` gives the same rows and values as ``generate(a, c)``.
        """
        return self.generate_rows(self.row_at(t_start_s), self.row_at(t_end_s))

    def truth(self, t_s: ArrayLike) -> FloatArray:
        """(M, 6) the true twist at times (M,) s, at the rig's origin (rad/s, mm/s)."""
        return self.motion.twist_at(np.asarray(t_s, dtype=np.float64), self.rig.origin_mm)

    def metadata(self) -> dict[str, Any]:
        """Recording metadata: the acquisition settings, beam ids, seed, latency."""
        md: dict[str, Any] = {"source": "simulator", **self.config.metadata()}
        md["beam_ids"] = list(self.rig.ids)
        md["seed"] = self.seed
        if self.true_rig is not self.rig:
            md["calibration_error"] = True
        return md


def recording_simulator(
    rig: Rig,
    acquisition: Mapping[str, Any],
    *,
    pattern: str,
    seed: int = 0,
    scale: float = 1.0,
    rate_rad_s: float = math.pi / 2,
    speed_mm_s: float = 100.0,
    beam_error_rad: float = 0.0,
    beam_error_mm: float = 0.0,
    **config: Any,
) -> Simulator:
    """The simulator of a recording: the acquisition from a calibration's ``acquisition``
    section overridden by ``config`` (the :class:`AcquisitionConfig` fields that are not
    None), the motion ``pattern`` of :func:`~ldvtool.core.motion.make_motion` about the rig's
    origin, and (``beam_error_rad``, ``beam_error_mm``: 1-sigma direction and offset errors)
    beams perturbed by :func:`perturb_rig` for the data while ``rig`` solves them.
    :class:`ValueError` for settings that do not fit.
    """
    from ldvtool.core.motion import make_motion

    cfg = AcquisitionConfig.from_acquisition(acquisition, **config)
    motion = make_motion(
        pattern,
        seed=seed,
        origin_mm=rig.origin_mm,
        scale=scale,
        rate_rad_s=rate_rad_s,
        speed_mm_s=speed_mm_s,
    )
    true_rig = None
    if beam_error_rad > 0 or beam_error_mm > 0:
        true_rig = perturb_rig(rig, seed, beam_error_rad, beam_error_mm)
    return Simulator(rig, motion, cfg, seed, true_rig)


@dataclass
class Simulation:
    """A whole simulated recording and its ground truth.

    Attributes
    ----------
    samples:
        The recording (one row per beam sample).
    truth:
        True twist at every distinct sample time, at the rig's origin.
    metadata:
        The simulator's metadata (for the recording file).
    """

    samples: BeamSamples
    truth: TwistSeries
    metadata: dict[str, Any]


def simulate(
    rig: Rig,
    motion: Motion,
    duration_s: float,
    config: AcquisitionConfig | None = None,
    seed: int = 0,
    true_rig: Rig | None = None,
) -> Simulation:
    """Simulate ``duration_s`` seconds of acquisition from t = 0 (see :class:`Simulator`)."""
    sim = Simulator(rig, motion, config, seed, true_rig)
    samples = sim.generate(0.0, duration_s)
    t_unique = np.unique(samples.t_s)
    truth = TwistSeries(t_unique, sim.truth(t_unique), rig.origin_mm)
    return Simulation(samples, truth, sim.metadata())


def board_poses(
    motion: Motion, t_s: ArrayLike, origin_mm: ArrayLike, grid_mm: tuple[float, float]
) -> FloatArray:
    """(K, 4, 4) board-to-camera poses, mm, of a chessboard moving with ``motion`` at the
    times ``t_s`` (K,) s.

    At t = 0 the board faces the camera (its normal along the camera's -z), the centre of its
    inner-corner grid (``grid_mm``: width and height, mm) on ``origin_mm`` (3,), tilted by
    20 deg and 15 deg about the camera's x and y axes: a board seen square-on has a two-fold
    ambiguous planar pose.
    """
    from ldvtool.core.reference import poses_from_twist_truth
    from ldvtool.core.se3 import so3_exp

    c = np.asarray(origin_mm, dtype=np.float64).reshape(3)
    start = np.eye(4)
    start[:3, :3] = so3_exp(np.radians([20.0, 15.0, 0.0])) @ np.diag([1.0, -1.0, -1.0])
    start[:3, 3] = c - start[:3, :3] @ np.array([grid_mm[0] / 2, grid_mm[1] / 2, 0.0])
    return poses_from_twist_truth(motion.pose(np.asarray(t_s, dtype=np.float64)), c, start)
