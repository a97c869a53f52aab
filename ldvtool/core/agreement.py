"""Does a truth or reference belong to the recording it is compared with?

A truth table from another recording (a second ``simulate recording`` over ``truth.csv``, a
reference of another take) still overlaps the recording in time, and the metrics against it
look like a very poor rig. The check here compares, per beam, the values the recording's twists
imply, ``y = A X`` (for six beams, the recording's own samples, interpolated), with those the
truth implies, ``A X_truth``, over the rows both have (N beams, K rows, mm/s):

- the truth covers the recording: at least ``MIN_COVERAGE`` (90 %) of the time span of its
  solved rows lies inside the truth's time span (a reference filmed a little after the
  recording started still covers it; a truth of a recording half as long does not);
- the residual, ``r = rms over beams and rows of (y - A X_truth)``, is within what noise and a
  calibration error explain. With the right truth, each beam's part is the noise of its
  estimated value, at most the beam noise ``sigma_i`` measured from its samples
  (:func:`ldvtool.core.kalman.estimate_beam_noise`; interpolation and the solve over more than
  six beams only lower it), and a calibration error adds a part proportional to the motion.
  The truth **disagrees** when ``r > NOISE_FACTOR sigma`` (3 times the RMS of the sigma_i: far
  above the noise, whose RMS over K >= 100 rows is within ~10 % of it) **and**
  ``r > SIGNAL_FRACTION s`` (0.15 of the RMS ``s`` of the values the truth implies: a
  calibration error of 0.2 deg and 1 mm per beam on the example rig leaves 1 to 6 % of it, a
  camera-tracked reference about the same, while the truth of another take of the same
  pattern, another seed, leaves 18 % or more and that of another motion 50 % or more). The
  beams named are those whose own residual ``r_i`` exceeds both limits with their own
  ``sigma_i`` (or the worst beam).

Pure numpy; the replay reports the result (:class:`Agreement`) as a warning.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from ldvtool._arrays import FloatArray
from ldvtool.core.metrics import truth_at
from ldvtool.core.samples import TwistSeries

#: A beam's residual RMS above this many times its noise is more than noise.
NOISE_FACTOR = 3.0
#: ... and above this fraction of the RMS beam value the truth implies is more than a
#: calibration error (0.2 deg and 1 mm per beam leave about 1 %) or a reference's own errors.
SIGNAL_FRACTION = 0.15
#: The truth must cover at least this fraction of the recording's solved time span.
MIN_COVERAGE = 0.9


@dataclass
class Agreement:
    """How a truth or reference agrees with the recording's twists (see the module docstring).

    Attributes
    ----------
    beam_ids:
        (N,) the rig's beam ids.
    residual_rms_mm_s:
        (N,) each beam's RMS of ``A X - A X_truth`` over the common rows, mm/s.
    noise_mm_s:
        (N,) each beam's noise measured from its samples, mm/s.
    signal_rms_mm_s:
        RMS of the values the truth implies, over all beams and common rows, mm/s.
    rows:
        Common rows compared (solved rows inside the truth's time span).
    span_s:
        First and last solved row of the recording, s.
    covered_s:
        First and last time of the truth (on the recording's clock), s.
    """

    beam_ids: list[int]
    residual_rms_mm_s: FloatArray
    noise_mm_s: FloatArray
    signal_rms_mm_s: float
    rows: int
    span_s: tuple[float, float]
    covered_s: tuple[float, float]

    @property
    def residual_mm_s(self) -> float:
        """The residual's RMS over all beams, mm/s."""
        return float(np.sqrt(np.mean(self.residual_rms_mm_s**2)))

    @property
    def noise_all_mm_s(self) -> float:
        """The beam noise's RMS over all beams, mm/s."""
        return float(np.sqrt(np.mean(self.noise_mm_s**2)))

    @property
    def matches(self) -> bool:
        """The residual is within noise or a calibration error (module docstring)."""
        r = self.residual_mm_s
        return (
            r <= NOISE_FACTOR * self.noise_all_mm_s or r <= SIGNAL_FRACTION * self.signal_rms_mm_s
        )

    @property
    def disagreeing(self) -> list[int]:
        """Ids of the beams that disagree (empty when the truth :attr:`matches`)."""
        if self.matches:
            return []
        r = self.residual_rms_mm_s
        bad = (r > NOISE_FACTOR * self.noise_mm_s) & (r > SIGNAL_FRACTION * self.signal_rms_mm_s)
        if not bad.any():
            bad = r == r.max()
        return [b for b, flag in zip(self.beam_ids, bad.tolist(), strict=True) if flag]

    @property
    def coverage(self) -> float:
        """Fraction of the recording's solved time span inside the truth's time span."""
        (t0, t1), (a, b) = self.span_s, self.covered_s
        if t1 <= t0:
            return 1.0 if a <= t0 <= b else 0.0
        return max(0.0, min(t1, b) - max(t0, a)) / (t1 - t0)

    @property
    def covers(self) -> bool:
        """The truth covers at least :data:`MIN_COVERAGE` of the recording's span."""
        return self.coverage >= MIN_COVERAGE

    def problems(self) -> list[str]:
        """What does not match, in words (empty when the truth agrees)."""
        out = []
        if not self.covers:
            out.append(
                f"it covers {self.coverage:.0%} of the recording ({self.covered_s[0]:.4g}-"
                f"{self.covered_s[1]:.4g} s of {self.span_s[0]:.4g}-{self.span_s[1]:.4g} s)"
            )
        bad = self.disagreeing
        if bad:
            out.append(
                f"the beam values it implies differ from the recording's by "
                f"{self.residual_mm_s:.3g} mm/s RMS, against a beam noise of "
                f"{self.noise_all_mm_s:.3g} mm/s and values of {self.signal_rms_mm_s:.3g} mm/s "
                f"RMS (beam(s) {', '.join(map(str, bad))} of {len(self.beam_ids)})"
            )
        return out

    def to_dict(self) -> dict[str, object]:
        """The ``agreement`` object of ``replay --json``."""
        return {
            "agrees": not self.problems(),
            "coverage": self.coverage,
            "covered_s": list(self.covered_s),
            "span_s": list(self.span_s),
            "rows": self.rows,
            "residual_mm_s": self.residual_mm_s,
            "disagreeing_beams": self.disagreeing,
            "residual_rms_mm_s": self.residual_rms_mm_s.tolist(),
            "noise_mm_s": self.noise_mm_s.tolist(),
            "signal_rms_mm_s": self.signal_rms_mm_s,
        }


def check_agreement(
    A: ArrayLike,
    beam_ids: list[int],
    series: TwistSeries,
    truth: TwistSeries,
    noise_mm_s: ArrayLike,
) -> Agreement:
    """Compare ``truth`` with the recording's twists ``series`` (see the module docstring).

    Parameters
    ----------
    A:
        (N, 6) the rig's matrix at the origin of both series (rad/s, mm/s -> mm/s).
    beam_ids:
        (N,) the beams' ids, in the rows' order.
    series:
        The recording's twists (K rows; rows not ok are left out).
    truth:
        The truth or the aligned reference, at the same origin and on the same clock.
    noise_mm_s:
        (N,) each beam's noise, mm/s.
    """
    M = np.asarray(A, dtype=np.float64)
    noise = np.asarray(noise_mm_s, dtype=np.float64).reshape(-1)
    rows = np.flatnonzero(series.ok)
    t = series.t_s[rows]
    ref = truth_at(truth, t)
    both = np.all(np.isfinite(ref), axis=1) & np.all(np.isfinite(series.twist[rows]), axis=1)
    y = series.twist[rows[both]] @ M.T
    y_ref = ref[both] @ M.T
    n = len(y)
    residual = np.sqrt(np.mean((y - y_ref) ** 2, axis=0)) if n else np.zeros(len(M))
    signal = float(np.sqrt(np.mean(y_ref**2))) if n else 0.0
    span = (float(t[0]), float(t[-1])) if len(t) else (0.0, 0.0)
    covered = (float(truth.t_s[0]), float(truth.t_s[-1])) if len(truth) else (0.0, 0.0)
    return Agreement(list(beam_ids), residual, noise, signal, n, span, covered)
