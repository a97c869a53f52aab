"""Pointing the beam at one target for the calibration images: the galvo parked, or the user.

``ldvtool capture`` needs one beam at a time on the board. With ``--source nidaqmx`` the
galvanometer scanner is *parked*: an on-demand analog-output task on the same AO channels and
range as ``measure``'s scan (``acquisition.daq.ao_channels``, ``ao_range_v``, validated by
:meth:`~ldvtool.io.daq_config.DaqConfig.from_calibration`) writes beam i's ``beams[i].scan``
volts once and holds them. :meth:`GalvoParker.release` writes 0 V on every channel (the
scanner's centre) and stops and closes the task; it runs on every way out of the ``with``
block, Ctrl-C and errors included. With any other source the user aims the beam
(:class:`ManualAim`): nothing is driven, and the capture asks for a confirmation.

The DAQ is reached through :class:`~ldvtool.acquisition.daq.DaqDriver`, so the tests run the
parking against the same fake of the nidaqmx API as the ``nidaqmx`` source.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ldvtool._arrays import FloatArray
from ldvtool.acquisition.daq import DaqDriver, NidaqmxDriver
from ldvtool.errors import SourceError, UnknownBeamError
from ldvtool.io.daq_config import DaqConfig


class BeamAim:
    """What a capture needs of the pointing: aim at a beam, release (on every way out).

    Attributes
    ----------
    beam:
        The beam aimed at (None before the first aim and after the release).
    volts:
        (n_ao,) the AO command written last, V (None when nothing is driven).
    driven:
        True when a device points the beam (no confirmation by the user is needed).
    """

    driven = False

    def __init__(self) -> None:
        self.beam: int | None = None
        self.volts: FloatArray | None = None

    def aim(self, beam: int) -> None:
        self.beam = beam

    def release(self) -> None:
        self.beam = None

    def describe(self) -> dict[str, Any]:
        """What is logged for the beam aimed at (``capture.yaml``)."""
        return {"source": "manual (aimed by the user)"}


class ManualAim(BeamAim):
    """The user aims the beam (any source but ``nidaqmx``): nothing is driven."""


class GalvoParker(BeamAim):
    """Parks the galvo at each beam's scan voltages through an on-demand AO task.

    Parameters
    ----------
    config:
        The DAQ configuration (time-division: AO channels, range, ``scan_v``).
    driver:
        The driver (default: :class:`~ldvtool.acquisition.daq.NidaqmxDriver`, created here, so
        that a missing ``nidaqmx`` is an error before any frame is captured).
    """

    driven = True

    def __init__(self, config: DaqConfig, driver: DaqDriver | None = None) -> None:
        super().__init__()
        if config.mode != "time-division" or not config.ao_channels:
            raise SourceError(
                "parking the galvo needs a time-division rig with acquisition.daq.ao_channels "
                f"(this one is {config.mode})"
            )
        self.config = config
        self._driver = driver if driver is not None else NidaqmxDriver()
        self._task: Any = None
        #: Every AO command written, (beam or None for the release, volts), in order.
        self.history: list[tuple[int | None, list[float]]] = []

    def volts_of(self, beam: int) -> FloatArray:
        """(n_ao,) beam ``beam``'s scan voltages, V."""
        ids = list(self.config.beam_ids)
        if beam not in ids:
            raise UnknownBeamError(beam)
        return np.asarray(self.config.scan_v[ids.index(beam)], dtype=np.float64)

    def _open(self) -> Any:
        cfg = self.config
        task = self._driver.new_task("ldvtool-galvo")
        self._task = task
        task.ao_channels.add_ao_voltage_chan(
            cfg.physical(cfg.ao_channels), min_val=-cfg.ao_range_v, max_val=cfg.ao_range_v
        )
        return task

    def _write(self, volts: FloatArray) -> None:
        task = self._task
        # one channel takes a scalar, several one value per channel (on-demand: no timing)
        task.write(float(volts[0]) if len(volts) == 1 else [float(v) for v in volts])

    def aim(self, beam: int) -> None:
        volts = self.volts_of(beam)
        try:
            if self._task is None:
                self._open()
            self._write(volts)
        except self._driver.errors as exc:
            self.release()
            raise SourceError(
                f"nidaqmx:{self.config.device}: cannot park the galvo at beam {beam}'s scan "
                f"{volts.tolist()} V: {exc}"
            ) from exc
        except BaseException:
            self.release()
            raise
        self.beam = beam
        self.volts = volts
        self.history.append((beam, volts.tolist()))

    def release(self) -> None:
        """0 V on every AO channel, then the task stopped and closed (each step tried even
        when the one before failed)."""
        task = self._task
        self.beam = None
        if task is None:
            return
        zero = np.zeros(len(self.config.ao_channels))
        try:
            self._write(zero)
            self.volts = zero
            self.history.append((None, zero.tolist()))
        except Exception:
            pass
        self._task = None
        for step in (task.stop, task.close):
            try:
                step()
            except Exception:
                pass

    def describe(self) -> dict[str, Any]:
        cfg = self.config
        return {
            "source": f"nidaqmx:{cfg.device}",
            "ao_channels": list(cfg.ao_channels),
            "volts": None if self.volts is None else [float(v) for v in self.volts],
        }
