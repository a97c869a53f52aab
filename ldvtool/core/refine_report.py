"""What ``ldvtool refine`` tells the user about a refinement, and what it writes.

The held-out errors by DOF, each line's 1-sigma in the units a user reads (deg, mm), the
warnings to heed before trusting the refined lines, and the refined rig with each beam's
``refined`` entry (:func:`with_refinement_stats`). The fit is :mod:`ldvtool.core.refine`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike

from ldvtool.core.model import Beam, Rig

if TYPE_CHECKING:
    from ldvtool.core.refine import RefineResult

#: A refinement that moves the lines by more than this many prior 1-sigmas (RMS) is warned of:
#: the calibration's covariance is then too small for its actual error.
PRIOR_TOO_SMALL = 2.0


def line_sigmas(res: Any, k: int) -> tuple[float, float]:
    """Beam ``k``'s refined 1-sigma: direction (deg) and perpendicular shift (mm)."""
    sig = res.theta_sigma[k]
    return float(np.degrees(np.hypot(sig[0], sig[1]))), float(np.hypot(sig[2], sig[3]))


def worse_ratio(res: Any) -> float:
    """The held-out error after refinement against before, over the six DOFs: the RMS of each
    DOF's ratio (above 1: the refined lines fit the held-out data worse)."""
    ratio = np.asarray(res.rms_after) / np.asarray(res.rms_before)
    return float(np.sqrt(np.mean(ratio**2)))


def rms_by_dof(rms: ArrayLike) -> dict[str, float]:
    """(6,) RMS errors (rad/s, mm/s) by DOF name, the rotations in deg/s."""
    r = np.asarray(rms, dtype=np.float64)
    names = ("wx_deg_s", "wy_deg_s", "wz_deg_s", "vx_mm_s", "vy_mm_s", "vz_mm_s")
    vals = [*np.degrees(r[:3]), *r[3:]]
    return {n: float(v) for n, v in zip(names, vals, strict=True)}


def refine_warnings(rig: Rig, res: Any, smoothing: str | None = None) -> list[str]:
    """What the user should know before trusting the refined lines: a motion that left them as
    calibrated or missed DOFs (:meth:`ldvtool.core.refine_prior.MotionReport.message`), DOFs
    whose held-out error grew, lines moved far beyond their prior (:data:`PRIOR_TOO_SMALL`),
    and beams whose direction the motion determined less well than their chessboard fit (its
    ``fit.direction_sigma_deg`` in the calibration file). ``smoothing`` says how the beams'
    smoothing differs from the reference's, if it does (the likely cause then)."""
    motion = getattr(res, "motion", None)
    said = motion.message() if motion is not None else None
    messages = [said] if said else []
    names = ("wx", "wy", "wz", "vx", "vy", "vz")
    units = ("deg/s",) * 3 + ("mm/s",) * 3
    scale = np.array([*(np.degrees(1.0),) * 3, 1.0, 1.0, 1.0])
    before, after = res.rms_before * scale, res.rms_after * scale
    worse = [
        f"{names[j]} {before[j]:.3g} -> {after[j]:.3g} {units[j]}"
        for j in range(6)
        if after[j] > before[j]
    ]
    if worse:
        messages.append(
            "the refined lines give larger held-out errors than the calibration in "
            + ", ".join(worse)
            + (
                f": {smoothing}"
                if smoothing
                else ": check that the reference and the recording are of the same motion"
            )
        )
    prior_sigma = getattr(res, "prior_sigma", None)
    moved = getattr(motion, "informative", False)
    if prior_sigma is not None and moved:
        q = float(np.sqrt(np.mean((res.theta / prior_sigma) ** 2)))
        if q > PRIOR_TOO_SMALL:
            messages.append(
                f"the lines moved by {q:.3g} times their calibration 1-sigma (RMS over the "
                "parameters): the calibration's covariance looks too small for its error, and "
                "the prior holds the lines back; check it (or refine with the motion alone)"
            )
    loose = []
    for k, beam in enumerate(rig.beams):
        fit = beam.extra.get("fit")
        prior = fit.get("direction_sigma_deg") if isinstance(fit, dict) else None
        if not isinstance(prior, (int, float)) or not prior > 0:
            continue
        sd, _ = line_sigmas(res, k)
        if sd > prior:
            loose.append(f"beam {beam.id} +/- {sd:.3g} deg against {prior:.3g} deg")
    if loose:
        messages.append(
            "the motion determines these directions less well than the chessboard did: "
            + "; ".join(loose)
            + " (a longer recording, or more rotation about every axis, pins them better)"
        )
    return messages


def with_refinement_stats(res: RefineResult, reference: str) -> Rig:
    """The refined rig with, per beam, a ``refined`` entry: its change, 1-sigma and 4 x 4
    covariance of ``(a1, a2, s1, s2)`` (rad, mm: the posterior's, which the next refinement and
    the error model take as this beam's; ``fit`` and ``covariance``, when present, stay those of
    the chessboard fit before refinement)."""
    beams = []
    for k, b in enumerate(res.rig.beams):
        sd, sp = line_sigmas(res, k)
        stats = {
            "against": reference,
            "direction_change_deg": float(res.direction_change_deg[k]),
            "position_change_mm": float(res.position_change_mm[k]),
            "direction_sigma_deg": sd,
            "position_sigma_mm": sp,
        }
        if res.theta_covariance is not None:
            stats["covariance"] = res.theta_covariance[k].tolist()
        beams.append(Beam(b.id, b.point_mm, b.direction, {**b.extra, "refined": stats}))
    return res.rig.with_beams(beams)
