"""Accuracy figures of the paper's Table 1 and Sec. 4.3: estimated twists against ground truth.

- Per DOF (wx, wy, wz in rad/s; vx, vy, vz in mm/s) and for the norms ``|w|`` and ``|v|``
  (error of the norm, ``||w_est|| - ||w_true||``, as Fig. 10 compares speeds): the mean error
  (bias), its standard deviation and the RMS error, over the rows where an estimate exists.
- Drift: both twist series are integrated on SE(3) (:func:`ldvtool.core.se3.integrate_twists`)
  from the identity at the first common time, on the estimate's time axis; the drift is the
  pose difference ``G_est G_true^-1`` after ``drift_after_s`` (10 s, or the end of the series if
  it is shorter): rotation vector (deg) per axis and its angle, translation (mm) per axis and its
  length. Rows without an estimate are bridged by linear interpolation of the twist.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ldvtool._arrays import FloatArray
from ldvtool.core.model import DOF_NAMES
from ldvtool.core.samples import TwistSeries
from ldvtool.core.se3 import integrate_twists, invert, so3_log

#: Names of the error rows: the six DOFs then the two norms.
ERROR_NAMES: tuple[str, ...] = (*DOF_NAMES, "|w|", "|v|")


@dataclass
class ErrorStats:
    """Mean, standard deviation and RMS of an error, in rad/s (w) or mm/s (v)."""

    mean: float
    std: float
    rms: float


@dataclass
class Metrics:
    """Accuracy of a twist series against ground truth.

    Attributes
    ----------
    errors:
        :data:`ERROR_NAMES` -> :class:`ErrorStats` (rad/s for w rows, mm/s for v rows).
    n_rows:
        Rows compared (both an estimate and a truth value).
    n_missing:
        Estimate rows without a twist (flagged, not invented).
    drift_time_s:
        Time after the first common row at which the drift is taken, s.
    drift_rotation_deg:
        (3,) rotation-vector components of the pose error, deg.
    drift_rotation_angle_deg:
        Angle of the pose error's rotation, deg.
    drift_translation_mm:
        (3,) translation of the pose error, mm.
    drift_translation_norm_mm:
        Its length, mm.
    """

    errors: dict[str, ErrorStats]
    n_rows: int
    n_missing: int
    drift_time_s: float
    drift_rotation_deg: FloatArray = field(default_factory=lambda: np.full(3, np.nan))
    drift_rotation_angle_deg: float = float("nan")
    drift_translation_mm: FloatArray = field(default_factory=lambda: np.full(3, np.nan))
    drift_translation_norm_mm: float = float("nan")

    def to_dict(self) -> dict[str, Any]:
        """Plain values for JSON: rad/s and deg/s for w rows, mm/s for v rows."""
        errs: dict[str, Any] = {}
        for name, st in self.errors.items():
            entry: dict[str, float] = {}
            if name in ("wx", "wy", "wz", "|w|"):
                entry.update(mean_rad_s=st.mean, std_rad_s=st.std, rms_rad_s=st.rms)
                entry.update(
                    mean_deg_s=float(np.degrees(st.mean)),
                    std_deg_s=float(np.degrees(st.std)),
                    rms_deg_s=float(np.degrees(st.rms)),
                )
            else:
                entry.update(mean_mm_s=st.mean, std_mm_s=st.std, rms_mm_s=st.rms)
            errs[name] = entry
        return {
            "rows_compared": self.n_rows,
            "rows_without_estimate": self.n_missing,
            "errors": errs,
            "drift": {
                "after_s": self.drift_time_s,
                "rotation_deg": self.drift_rotation_deg.tolist(),
                "rotation_angle_deg": self.drift_rotation_angle_deg,
                "translation_mm": self.drift_translation_mm.tolist(),
                "translation_norm_mm": self.drift_translation_norm_mm,
            },
        }


def truth_at(truth: TwistSeries, t_s: FloatArray) -> FloatArray:
    """(K, 6) the truth at times (K,): exact where a truth row has that time, else linear
    interpolation; NaN outside the truth's time span."""
    t = np.asarray(t_s, dtype=np.float64)
    out = np.full((len(t), 6), np.nan)
    if len(truth) == 0:
        return out
    pos = np.clip(np.searchsorted(truth.t_s, t), 0, len(truth) - 1)
    exact = truth.t_s[pos] == t
    out[exact] = truth.twist[pos[exact]]
    rest = ~exact & (t >= truth.t_s[0]) & (t <= truth.t_s[-1])
    if np.any(rest):
        for k in range(6):
            out[rest, k] = np.interp(t[rest], truth.t_s, truth.twist[:, k])
    return out


def fill_missing(t_s: FloatArray, twist: FloatArray) -> FloatArray:
    """Twists with NaN rows replaced by linear interpolation between finite rows (the edges
    take the nearest finite row); all-NaN input gives zeros."""
    ok = np.all(np.isfinite(twist), axis=1)
    if np.all(ok):
        return twist
    if not np.any(ok):
        return np.zeros_like(twist)
    out = twist.copy()
    for k in range(6):
        out[~ok, k] = np.interp(t_s[~ok], t_s[ok], twist[ok, k])
    return out


def _stats(e: FloatArray) -> ErrorStats:
    if len(e) == 0:
        return ErrorStats(float("nan"), float("nan"), float("nan"))
    return ErrorStats(float(np.mean(e)), float(np.std(e)), float(np.sqrt(np.mean(e * e))))


def compare(estimate: TwistSeries, truth: TwistSeries, drift_after_s: float = 10.0) -> Metrics:
    """Accuracy figures of ``estimate`` against ``truth`` (see the module docstring).

    Both series must be at the same computation origin (the caller re-expresses them).
    """
    t = estimate.t_s
    X_true = truth_at(truth, t)
    have_truth = np.all(np.isfinite(X_true), axis=1)
    have_est = estimate.ok & np.all(np.isfinite(estimate.twist), axis=1)
    both = have_truth & have_est
    E = estimate.twist[both] - X_true[both]
    errors = {name: _stats(E[:, k]) for k, name in enumerate(DOF_NAMES)}
    est_b, tru_b = estimate.twist[both], X_true[both]
    errors["|w|"] = _stats(
        np.linalg.norm(est_b[:, :3], axis=1) - np.linalg.norm(tru_b[:, :3], axis=1)
    )
    errors["|v|"] = _stats(
        np.linalg.norm(est_b[:, 3:], axis=1) - np.linalg.norm(tru_b[:, 3:], axis=1)
    )
    metrics = Metrics(errors, int(both.sum()), int((~have_est).sum()), float("nan"))
    span = np.flatnonzero(have_truth)
    if len(span) >= 2:
        lo, hi = span[0], span[-1] + 1
        tt = t[lo:hi]
        end = min(tt[0] + drift_after_s, tt[-1])
        k_end = int(np.searchsorted(tt, end, side="right"))
        tt = tt[:k_end]
        # rows without an estimate are bridged like missing truth, whatever values they hold
        est = np.where(have_est[lo : lo + k_end, None], estimate.twist[lo : lo + k_end], np.nan)
        G_est = integrate_twists(tt, fill_missing(tt, est))
        G_true = integrate_twists(tt, fill_missing(tt, X_true[lo : lo + k_end]))
        D = G_est[-1] @ invert(G_true[-1])
        rot = so3_log(D[:3, :3])
        metrics.drift_time_s = float(tt[-1] - tt[0])
        metrics.drift_rotation_deg = np.degrees(rot)
        metrics.drift_rotation_angle_deg = float(np.degrees(np.linalg.norm(rot)))
        # translation error of the body point at c: compare where c's body point went
        dp = G_est[-1][:3, 3] - G_true[-1][:3, 3]
        metrics.drift_translation_mm = dp
        metrics.drift_translation_norm_mm = float(np.linalg.norm(dp))
    return metrics
