"""The ``--estimator`` family of options, shared by ``replay`` and ``measure``.

They are declared once: :func:`estimator_options` adds them to a command's signature and hands
the command one validated :class:`~ldvtool.core.estimators.EstimatorSpec`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Annotated, Any, Literal

import typer

from ldvtool.cli.option_group import F, option_group
from ldvtool.cli.options import positive
from ldvtool.errors import OptionError

if TYPE_CHECKING:
    from ldvtool.core.estimators import EstimatorSpec

#: The estimators of :data:`ldvtool.core.estimators.ESTIMATORS`.
Estimator = Literal["interp", "kalman", "smoother"]

EstimatorOption = Annotated[
    Estimator,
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
    float | None,
    typer.Option(
        "--bandwidth",
        help="kalman/smoother: how fast the motion changes, Hz (sets the process noise; "
        "0.5 suits motion by hand; larger follows faster motion with more noise). "
        "[default: 0.5]",
    ),
]
ModelOption = Annotated[
    Literal["ca", "cv"] | None,
    typer.Option(
        "--model",
        help="kalman/smoother process model: ca (constant acceleration) or cv (constant "
        "velocity). [default: ca]",
    ),
]

#: The process noise bandwidth and model of kalman and smoother when not given.
DEFAULT_BANDWIDTH = 0.5
DEFAULT_MODEL = "ca"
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
MaxGapOption = Annotated[
    float | None,
    typer.Option(
        "--max-gap",
        help="Longest gap between two valid samples of a beam that is interpolated across, s "
        "(default 2.5 beam periods).",
        callback=positive("s"),
    ),
]


CovarianceOption = Annotated[
    bool,
    typer.Option(
        "--covariance",
        help="Add each estimate's 1-sigma columns (sigma_wx_rad_s ... sigma_vz_mm_s) to the "
        "twist table.",
    ),
]
RobustOption = Annotated[
    bool,
    typer.Option(
        "--robust",
        help="interp, rigs of more than six beams: solve each row by a Huber fit with "
        "studentised elimination, so that a beam that does not fit the others (a spike, a "
        "bias) is left out; rows of six beams are solved as before. Whether a biased beam "
        "can be told apart depends on the rig's geometry (see docs/estimators.md).",
    ),
]


def check_estimator_options(
    name: str,
    beam_noise: float | None,
    bandwidth: float | None,
    model: str | None,
    gate: float | None,
    covariance: bool,
    live: bool,
    robust: bool = False,
) -> EstimatorSpec:
    """Validate the options (``OptionError`` with the option's name on a bad value).

    ``bandwidth`` and ``model`` are None when not given: they take their defaults, and a
    ``warning:`` line says when they are given to interp, which does not use them.
    """
    from ldvtool.cli.common import print_warnings
    from ldvtool.core.estimators import ESTIMATORS, EstimatorSpec

    if name not in ESTIMATORS:
        raise OptionError(f"--estimator must be one of {', '.join(ESTIMATORS)}, got {name!r}")
    if live and name == "smoother":
        raise OptionError("--estimator smoother needs future samples: use it with replay")
    given = [o for o, v in (("--model", model), ("--bandwidth", bandwidth)) if v is not None]
    bandwidth = DEFAULT_BANDWIDTH if bandwidth is None else bandwidth
    model = DEFAULT_MODEL if model is None else model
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
    if robust and name != "interp":
        raise OptionError(f"--robust applies to --estimator interp, not {name}")
    if name == "interp" and given:
        verb = "applies" if len(given) == 1 else "apply"
        print_warnings([f"{' and '.join(given)} {verb} to kalman and smoother; ignored by interp"])
    return EstimatorSpec(name, beam_noise, bandwidth, model, gate, covariance, robust)


#: The parameters :func:`estimator_options` adds, with their annotations and defaults.
_PARAMETERS: tuple[tuple[str, Any, Any], ...] = (
    ("estimator", EstimatorOption, "interp"),
    ("beam_noise", BeamNoiseOption, None),
    ("bandwidth", BandwidthOption, None),
    ("model", ModelOption, None),
    ("gate", GateOption, None),
    ("covariance", CovarianceOption, False),
    ("robust", RobustOption, False),
)


def estimator_options(live: bool) -> Callable[[F], F]:
    """Give a command the estimator options, checked into one ``EstimatorSpec``.

    The command declares a parameter ``spec`` (annotated ``EstimatorSpec``) where the options
    are to stand in its ``--help``; typer sees ``--estimator``, ``--beam-noise``,
    ``--bandwidth``, ``--model``, ``--gate``, ``--covariance`` and ``--robust`` there instead,
    and the command is called with ``spec`` = :func:`check_estimator_options` of their values
    (``live``: the command measures live, so the smoother is refused).
    """

    def build(
        estimator: str,
        beam_noise: float | None,
        bandwidth: float | None,
        model: str | None,
        gate: float | None,
        covariance: bool,
        robust: bool,
    ) -> EstimatorSpec:
        return check_estimator_options(
            estimator, beam_noise, bandwidth, model, gate, covariance, live=live, robust=robust
        )

    return option_group("spec", _PARAMETERS, build)
