"""The ``sim`` source's options of ``measure`` (``--fast``, ``--pattern``, ``--noise``,
``--dropout-rate``, ``--seed``, ``--sim-calibration``, ``--block-ms``), declared once
(:func:`sim_options`); the simulator is :mod:`ldvtool.acquisition.sim`."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from ldvtool.cli.option_group import F, option_group
from ldvtool.cli.options import Motion, noise_option, non_negative, pattern_option, positive

if TYPE_CHECKING:
    from ldvtool.acquisition.factory import SimOptions
    from ldvtool.io.calibration import Calibration

#: The parameters :func:`sim_options` adds: (name, annotation, default). The names are those of
#: :class:`~ldvtool.acquisition.factory.SimOptions`' fields, but for the two that need work.
SIM_PARAMETERS: tuple[tuple[str, Any, Any], ...] = (
    (
        "fast",
        Annotated[
            bool,
            typer.Option(
                "--fast", help="sim: run unpaced, as fast as possible (tests, benchmarks)."
            ),
        ],
        False,
    ),
    (
        "pattern",
        Annotated[
            Motion,
            pattern_option(
                "sim: motion (wx, vx, wy, vy, wz, vz: the paper's patterns; rotate-z, "
                "translate-z, static, random)."
            ),
        ],
        "random",
    ),
    (
        "noise_mm_s",
        Annotated[float, noise_option("sim: 1-sigma noise per beam, mm/s.", non_negative("mm/s"))],
        0.5,
    ),
    (
        "dropout_rate_hz",
        Annotated[
            float,
            typer.Option(
                "--dropout-rate",
                help="sim: speckle dropout bursts per second per beam.",
                callback=non_negative(),
            ),
        ],
        0.0,
    ),
    (
        "seed",
        Annotated[int, typer.Option("--seed", help="sim: seed of motion and noise.", min=0)],
        0,
    ),
    (
        "sim_calibration",
        Annotated[
            Path | None,
            typer.Option(
                "--sim-calibration",
                help="sim: generate the data with this rig's beams (a calibration error); its "
                "beam ids must match.",
                dir_okay=False,
            ),
        ],
        None,
    ),
    (
        "block_ms",
        Annotated[
            float, typer.Option("--block-ms", help="sim: block length, ms.", callback=positive())
        ],
        10.0,
    ),
)

#: The parameter names of the options, which no source but ``sim`` reads.
SIM_ONLY: tuple[str, ...] = tuple(name for name, _, _ in SIM_PARAMETERS)


@dataclass(frozen=True)
class SimRequest:
    """What the ``sim`` options ask for.

    Attributes
    ----------
    options:
        The simulator's settings, without the other calibration (not yet read).
    calibration:
        ``--sim-calibration``: the file whose beams generate the data, or None.
    """

    options: SimOptions
    calibration: Path | None

    def with_calibration(self, true_calibration: Calibration | None) -> SimOptions:
        """The settings, with the other calibration read from :attr:`calibration`."""
        return replace(self.options, true_calibration=true_calibration)


def sim_request(sim_calibration: Path | None, block_ms: float, **fields: Any) -> SimRequest:
    """The :class:`SimRequest` of the options' values (``block_ms`` in ms)."""
    from ldvtool.acquisition.factory import SimOptions

    return SimRequest(SimOptions(block_s=block_ms / 1e3, **fields), sim_calibration)


def sim_options(command: F) -> F:
    """Give a command the ``sim`` source's options where it declares its parameter ``sim`` (a
    :class:`SimRequest`)."""
    return option_group("sim", SIM_PARAMETERS, sim_request)(command)
