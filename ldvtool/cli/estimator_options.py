"""The ``--estimator`` family of options, shared by ``replay`` and ``measure``."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Any

import typer

from ldvtool.errors import OptionError

EstimatorOption = Annotated[
    str,
    typer.Option(
        "--estimator",
        help="interp: the paper's pipeline (interpolation, N - 1 slots of latency); "
        "kalman: a Kalman filter over the twist, one estimate per sample, no added latency; "
        "smoother: kalman plus a backward pass (replay only), the most accurate.",
    ),
]
BeamNoiseOption = Annotated[
    float | None,
    typer.Option(
        "--beam-noise",
        help="1-sigma noise of each beam that the estimators assume, mm/s (weights of kalman "
        "and smoother, scale of the outlier tests, covariance). Default: measured from the "
        "recording (replay), or the calibration's acquisition.ldv.noise_mm_s (measure).",
    ),
]
BandwidthOption = Annotated[
    float,
    typer.Option(
        "--bandwidth",
        help="kalman/smoother: how fast the motion changes, Hz (sets the process noise; "
        "0.5 suits motion by hand; larger follows faster motion with more noise).",
    ),
]
ModelOption = Annotated[
    str,
    typer.Option(
        "--model",
        help="kalman/smoother process model: ca (constant acceleration) or cv (constant velocity).",
    ),
]
GateOption = Annotated[
    float | None,
    typer.Option(
        "--gate",
        help="Outlier test threshold, in sigmas: the innovation test of kalman/smoother "
        "(default 5), the per-beam speckle-spike test in front of interp (default off, as in "
        "the paper; 5 is a good value); inf switches it off.",
    ),
]

#: The outlier test threshold of kalman and smoother when --gate is not given, sigmas.
DEFAULT_GATE = 5.0
CovarianceOption = Annotated[
    bool,
    typer.Option(
        "--covariance",
        help="Add each estimate's 1-sigma columns (sigma_wx_rad_s ... sigma_vz_mm_s) to the "
        "twist table.",
    ),
]

ESTIMATOR_NAMES = ("interp", "kalman", "smoother")


@dataclass(frozen=True)
class EstimatorChoice:
    """The validated estimator options of a command."""

    name: str
    beam_noise_mm_s: float | None
    bandwidth_hz: float
    model: str
    gate: float
    covariance: bool

    def kalman_settings(self) -> Any:
        from ldvtool.core.kalman import KalmanSettings, process_noise_from_motion

        q = process_noise_from_motion(self.model, bandwidth_hz=self.bandwidth_hz)
        return KalmanSettings(model=self.model, process_psd=tuple(q), gate=self.gate)


def check_estimator_options(
    name: str,
    beam_noise: float | None,
    bandwidth: float,
    model: str,
    gate: float | None,
    covariance: bool,
    live: bool,
) -> EstimatorChoice:
    """Validate the options (``OptionError`` with the option's name on a bad value)."""
    if name not in ESTIMATOR_NAMES:
        raise OptionError(f"--estimator must be one of {', '.join(ESTIMATOR_NAMES)}, got {name!r}")
    if live and name == "smoother":
        raise OptionError("--estimator smoother needs future samples: use it with replay")
    if beam_noise is not None and not (math.isfinite(beam_noise) and beam_noise > 0):
        raise OptionError(f"--beam-noise must be a positive number of mm/s, got {beam_noise}")
    if not (math.isfinite(bandwidth) and bandwidth > 0):
        raise OptionError(f"--bandwidth must be a positive number of Hz, got {bandwidth}")
    if model not in ("ca", "cv"):
        raise OptionError(f"--model must be ca or cv, got {model!r}")
    if gate is None:
        gate = math.inf if name == "interp" else DEFAULT_GATE
    if not (gate > 0):
        raise OptionError(f"--gate must be a positive number of sigmas (or inf), got {gate}")
    return EstimatorChoice(name, beam_noise, bandwidth, model, gate, covariance)


def build_estimator(
    choice: EstimatorChoice,
    rig: Any,
    mode: str,
    rate_hz: float | None,
    sigma_mm_s: Any,
    max_gap_s: float | None = None,
) -> Any:
    """The streaming estimator for the options (interp gets the spike test in front)."""
    import ldvtool.core.estimators as est

    kwargs: dict[str, Any] = {"mode": mode, "slot_rate_hz": rate_hz}
    if choice.name == "interp":
        if max_gap_s is not None:
            kwargs["max_gap_s"] = max_gap_s
        inner = est.make_estimator("interp", rig, **kwargs)
        if math.isinf(choice.gate):
            return inner
        return est.DespikedEstimator(inner, sigma_mm_s, choice.gate)
    kwargs.update(
        sigma_mm_s=sigma_mm_s, settings=choice.kalman_settings(), covariance=choice.covariance
    )
    return est.make_estimator(choice.name, rig, **kwargs)
