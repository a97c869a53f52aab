"""How ``simulate recording`` samples the beams (``--mode``, ``--slot-rate``, ``--sample-rate``,
``--settle``, ``--jitter``, ``--noise``, ``--dropout-rate``, ``--dropout-detected``), declared
once (:func:`sampling_options`)."""

from __future__ import annotations

from typing import Annotated, Any

import typer

from ldvtool.cli.option_group import F, option_group
from ldvtool.cli.options import AcquisitionMode, checked, noise_option, non_negative, positive

#: The options' values by :class:`~ldvtool.core.simulate.AcquisitionConfig` field (None: the
#: calibration's acquisition section, else the default).
Sampling = dict[str, Any]


def _rate(name: str, help: str) -> Any:
    return typer.Option(name, help=help, callback=positive("Hz"))


def zero_up(name: str, help: str, unit: str) -> Any:
    """An option of a number >= 0 in ``unit``."""
    return typer.Option(name, help=help, callback=non_negative(unit))


#: The parameters :func:`sampling_options` adds: (name, annotation, default); the names are
#: those of :class:`~ldvtool.core.simulate.AcquisitionConfig`' fields.
SAMPLING_PARAMETERS: tuple[tuple[str, Any, Any], ...] = (
    (
        "mode",
        Annotated[
            AcquisitionMode | None,
            typer.Option(
                "--mode",
                help="Acquisition mode (default: the calibration's acquisition.mode, else "
                "time-division).",
            ),
        ],
        None,
    ),
    (
        "slot_rate_hz",
        Annotated[
            float | None,
            _rate(
                "--slot-rate",
                "Time-division scanner slots per second, Hz, all beams together "
                "(default: acquisition.slot_rate_hz, else 1500).",
            ),
        ],
        None,
    ),
    (
        "sample_rate_hz",
        Annotated[
            float | None,
            _rate("--sample-rate", "Simultaneous sample instants per second, Hz (default 250)."),
        ],
        None,
    ),
    (
        "settle_s",
        Annotated[
            float | None, zero_up("--settle", "Galvo settle time before each sample, s.", "s")
        ],
        None,
    ),
    (
        "jitter_s",
        Annotated[float, zero_up("--jitter", "1-sigma timing jitter of the samples, s.", "s")],
        0.0,
    ),
    (
        "noise_mm_s",
        Annotated[
            float, noise_option("1-sigma Gaussian noise per beam, mm/s.", non_negative("mm/s"))
        ],
        0.0,
    ),
    (
        "dropout_rate_hz",
        Annotated[
            float,
            zero_up("--dropout-rate", "Speckle dropout bursts per second per beam, Hz.", "Hz"),
        ],
        0.0,
    ),
    (
        "dropout_detected",
        Annotated[
            float,
            typer.Option(
                "--dropout-detected",
                help="Fraction of dropout bursts the source flags valid = 0 (the rest are "
                "undetected spikes).",
                callback=checked(lambda f: 0.0 <= f <= 1.0, "within [0, 1]"),
            ),
        ],
        1.0,
    ),
)


def sampling_options(command: F) -> F:
    """Give a command the sampling options where it declares its parameter ``sampling`` (a
    :data:`Sampling`)."""
    return option_group("sampling", SAMPLING_PARAMETERS, dict)(command)
