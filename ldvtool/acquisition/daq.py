"""The ``nidaqmx`` source: the paper's hardware on National Instruments DAQ devices.

Two schemes, chosen by ``acquisition.mode`` in the calibration file:

- **time-division** (the paper's rig: one LDV, a galvanometer scanner). An analog-output task
  steps the galvo through every beam's scan voltages (``beams[i].scan``, one value per AO
  channel, in beam order), holding each for one slot of ``S = clock_rate_hz / slot_rate_hz``
  clock ticks; the waveform of one scan cycle is written once and regenerated. An analog-input
  task samples the LDV decoder's output on the same sample clock and start trigger (the AO task
  is clocked by ``/Dev/ai/SampleClock`` and started by ``/Dev/ai/StartTrigger``), so AI sample
  ``n`` is taken while AO sample ``n`` is applied. Each slot's AI samples after the settle time
  (the first ``ceil(settle_s * clock_rate_hz)``) are averaged into one beam sample, time
  stamped at the slot centre ``(k + 0.5) / slot_rate_hz`` (s from the start).
- **simultaneous** (one LDV per beam). One AI channel per beam, all on one sample clock;
  ``clock_rate_hz / sample_rate_hz`` consecutive samples of each channel are averaged into one
  sample of every beam at the instant's centre.

Volts become mm/s with the decoder's scale and sign (``v = sign * scale_mm_s_per_v * volts``);
a sample within 0.1 % of the AI range is clipped and marked invalid. Acquisition is
continuous into a preallocated (channels, samples) buffer, read ``reads_per_s`` times a second
with :class:`nidaqmx.stream_readers.AnalogMultiChannelReader` (whole slots per read).

The ``nidaqmx`` package is imported only when this source is opened
(:class:`NidaqmxDriver`), so ldvtool works without it; its absence, a missing NI-DAQmx driver,
a device error or a read timeout are :class:`~ldvtool.errors.SourceError`. The driver sits
behind :class:`DaqDriver`, so tests run the whole source against a fake of the nidaqmx API.

Configuration (the calibration file's ``acquisition`` section, validated by
:meth:`~ldvtool.io.daq_config.DaqConfig.from_calibration`)::

    acquisition:
      mode: time-division          # or simultaneous
      slot_rate_hz: 1500.0         # time-division: slots per second, all beams together
      sample_rate_hz: 250.0        # simultaneous: sample instants per second
      settle_s: 0.0002             # time-division: galvo settle time left out of each slot
      ldv: {scale_mm_s_per_v: 100.0, sign: 1}   # decoder scale; beams[i].ldv overrides
      daq:
        device: Dev1
        ai_channel: ai0            # time-division: the LDV decoder output
        ai_channels: [ai0, ai1, ai2, ai3, ai4, ai5]   # simultaneous (or beams[i].channel)
        ao_channels: [ao0, ao1]    # time-division: galvo x, y (beams[i].scan: volts for each)
        clock_rate_hz: 30000.0     # the shared sample clock; a multiple of the slot rate
        ai_range_v: 10.0           # AI input range +-V
        ao_range_v: 10.0           # AO output range +-V
        terminal: DEFAULT          # DEFAULT, RSE, NRSE, DIFF or PSEUDO_DIFF
        reads_per_s: 10            # buffer reads per second
        buffer_s: 2.0              # driver buffer length, s
        timeout_s: 2.0             # a read waiting longer than this is an error
"""

from __future__ import annotations

import abc
import math
from collections.abc import Iterator
from typing import Any

import numpy as np

from ldvtool._arrays import FloatArray
from ldvtool.acquisition.base import Source
from ldvtool.core.samples import BeamSamples
from ldvtool.errors import SourceError
from ldvtool.io.daq_config import DaqConfig

#: nidaqmx error codes given their own message.
ERROR_TIMEOUT = -200284
ERROR_OVERRUN = -200279
#: A sample this close to the AI range (fraction) is taken as clipped.
CLIP_FRACTION = 0.999


def scan_waveform(config: DaqConfig) -> FloatArray:
    """The AO waveform of one scan cycle, (n_ao, N * S) volts: beam i's scan held for slot i."""
    return np.ascontiguousarray(np.repeat(config.scan_v.T, config.samples_per_slot, axis=1))


def demultiplex_time_division(volts: FloatArray, first_slot: int, config: DaqConfig) -> BeamSamples:
    """Turn AI samples of whole slots into beam samples (time-division).

    Parameters
    ----------
    volts:
        (1, n_slots * S) or (n_slots * S,) the decoder's output, V, starting at a slot boundary.
    first_slot:
        Global index of the first slot (slot k samples beam ``k % N`` of the scan order).
    config:
        The DAQ configuration.

    Returns
    -------
    n_slots samples: time at each slot centre (s), beam id, mean of the samples after the
    settle time converted to mm/s, valid = False where any of them was clipped.
    """
    S, n = config.samples_per_slot, config.n_beams
    x = np.asarray(volts, dtype=np.float64).reshape(-1)
    n_slots = len(x) // S
    kept = x[: n_slots * S].reshape(n_slots, S)[:, config.settle_samples :]
    mean_v = kept.mean(axis=1)
    clipped = np.any(np.abs(kept) >= CLIP_FRACTION * config.ai_range_v, axis=1)
    slots = first_slot + np.arange(n_slots, dtype=np.int64)
    index = slots % n
    ids = np.asarray(config.beam_ids, dtype=np.int64)
    velocity = config.sign[index] * config.scale_mm_s_per_v[index] * mean_v
    t = np.asarray((slots + 0.5) / config.rate_hz, dtype=np.float64)
    return BeamSamples(t, ids[index], np.asarray(velocity, dtype=np.float64), ~clipped)


def demultiplex_simultaneous(
    volts: FloatArray, first_instant: int, config: DaqConfig
) -> BeamSamples:
    """Turn AI samples (N channels) into beam samples, one per beam per instant.

    Each instant's S samples of a channel are averaged and scaled by that beam's
    ``scale_mm_s_per_v`` and ``sign``; a beam's sample is marked invalid where one of its S
    samples reaches :data:`CLIP_FRACTION` of the AI range (clipped).

    Parameters
    ----------
    volts:
        (N, n_instants * S) volts, channel i = beam i of the rig, starting at an instant.
    first_instant:
        Global index of the first instant.

    Returns
    -------
    n_instants * N samples in time order (beams in rig order within an instant), time at the
    centre of each instant's S samples, mm/s, valid = False where clipped.
    """
    S, n = config.samples_per_slot, config.n_beams
    x = np.asarray(volts, dtype=np.float64)
    n_inst = x.shape[1] // S
    blocks = x[:, : n_inst * S].reshape(n, n_inst, S)
    mean_v = blocks.mean(axis=2).T  # (n_inst, N)
    clipped = np.any(np.abs(blocks) >= CLIP_FRACTION * config.ai_range_v, axis=2).T
    velocity = mean_v * (config.sign * config.scale_mm_s_per_v)[None, :]
    inst = first_instant + np.arange(n_inst, dtype=np.int64)
    t = np.repeat((inst + 0.5) / config.rate_hz, n)
    ids = np.tile(np.asarray(config.beam_ids, dtype=np.int64), n_inst)
    return BeamSamples(t, ids, velocity.reshape(-1), ~clipped.reshape(-1))


class DaqDriver(abc.ABC):
    """What the source needs from NI-DAQmx; :class:`NidaqmxDriver` is the real one."""

    #: Exception classes the driver raises (mapped to :class:`SourceError`).
    errors: tuple[type[BaseException], ...] = ()

    @abc.abstractmethod
    def new_task(self, name: str) -> Any:
        """A new ``nidaqmx.Task`` (a context manager)."""

    @abc.abstractmethod
    def reader(self, task: Any) -> Any:
        """An ``AnalogMultiChannelReader`` on ``task.in_stream``."""

    @abc.abstractmethod
    def constant(self, enum: str, name: str) -> Any:
        """A member of an ``nidaqmx.constants`` enum (``AcquisitionType``, ``CONTINUOUS``)."""

    def error_code(self, exc: BaseException) -> int | None:
        """The NI error code of ``exc`` if it has one."""
        code = getattr(exc, "error_code", None)
        return int(code) if isinstance(code, int) else None


class NidaqmxDriver(DaqDriver):
    """The real driver: imports :mod:`nidaqmx` (``pip install 'ldvtool[nidaqmx]'``)."""

    def __init__(self) -> None:
        try:
            import nidaqmx
            import nidaqmx.constants
            import nidaqmx.errors
            import nidaqmx.stream_readers
        except ImportError as exc:
            raise SourceError(
                "the nidaqmx source needs NI's Python package and driver: "
                "pip install 'ldvtool[nidaqmx]', then install NI-DAQmx "
                f"(python -m nidaqmx installdriver) ({exc})"
            ) from exc
        self._nidaqmx = nidaqmx
        self.errors = (nidaqmx.errors.Error,)

    def new_task(self, name: str) -> Any:
        return self._nidaqmx.Task(name)

    def reader(self, task: Any) -> Any:
        return self._nidaqmx.stream_readers.AnalogMultiChannelReader(task.in_stream)

    def constant(self, enum: str, name: str) -> Any:
        return getattr(getattr(self._nidaqmx.constants, enum), name)


class DaqSource(Source):
    """Continuous acquisition from an NI DAQ device (see the module docstring).

    Parameters
    ----------
    config:
        From :meth:`DaqConfig.from_calibration`.
    driver:
        The driver (default: :class:`NidaqmxDriver`, created when the source opens).
    duration_s:
        Stop after this much data (s), or ``None``.
    """

    def __init__(
        self, config: DaqConfig, driver: DaqDriver | None = None, duration_s: float | None = None
    ) -> None:
        super().__init__()
        self.config = config
        self.mode = config.mode
        self.rate_hz = config.rate_hz
        self.nominal_rate_hz = (
            config.rate_hz if config.mode == "time-division" else config.rate_hz * config.n_beams
        )
        self.name = f"nidaqmx:{config.device}"
        self.duration_s = duration_s
        self._driver = driver
        self._ai: Any = None
        self._ao: Any = None
        self._reader: Any = None
        # caller-allocated read buffer: (AI channels, samples per read), reused for every read
        self._buffer = np.zeros((len(config.ai_channels), config.samples_per_read))

    @property
    def beam_ids(self) -> list[int]:
        return list(self.config.beam_ids)

    def _source_error(self, exc: BaseException, doing: str) -> SourceError:
        assert self._driver is not None
        code = self._driver.error_code(exc)
        if code == ERROR_TIMEOUT:
            return SourceError(
                f"{self.name}: no samples for {self.config.timeout_s:g} s while {doing} "
                "(timeout): is the device running and its clock and trigger wired?"
            )
        if code == ERROR_OVERRUN:
            self.stats.overruns += 1
            return SourceError(
                f"{self.name}: the device buffer overflowed while {doing} (samples lost): the "
                "computer did not read fast enough; lower the clock rate or raise buffer_s"
            )
        return SourceError(f"{self.name}: device error while {doing}: {exc}")

    def open(self) -> None:
        if self._driver is None:
            self._driver = NidaqmxDriver()
        drv, cfg = self._driver, self.config
        try:
            self._configure(drv, cfg)
        except drv.errors as exc:
            err = self._source_error(exc, "configuring the tasks")
            self.close()
            raise err from exc
        except BaseException:
            self.close()
            raise

    def _configure(self, drv: DaqDriver, cfg: DaqConfig) -> None:
        continuous = drv.constant("AcquisitionType", "CONTINUOUS")
        buffer_samples = max(cfg.samples_per_read * 2, math.ceil(cfg.buffer_s * cfg.clock_rate_hz))
        ai = drv.new_task("ldvtool-ai")
        self._ai = ai
        ai.ai_channels.add_ai_voltage_chan(
            cfg.physical(cfg.ai_channels),
            terminal_config=drv.constant("TerminalConfiguration", cfg.terminal),
            min_val=-cfg.ai_range_v,
            max_val=cfg.ai_range_v,
        )
        ai.timing.cfg_samp_clk_timing(
            cfg.clock_rate_hz, sample_mode=continuous, samps_per_chan=buffer_samples
        )
        if cfg.mode == "time-division":
            ao = drv.new_task("ldvtool-ao")
            self._ao = ao
            ao.ao_channels.add_ao_voltage_chan(
                cfg.physical(cfg.ao_channels), min_val=-cfg.ao_range_v, max_val=cfg.ao_range_v
            )
            wave = scan_waveform(cfg)
            ao.timing.cfg_samp_clk_timing(
                cfg.clock_rate_hz,
                source=f"/{cfg.device}/ai/SampleClock",
                sample_mode=continuous,
                samps_per_chan=wave.shape[1],
            )
            ao.triggers.start_trigger.cfg_dig_edge_start_trig(f"/{cfg.device}/ai/StartTrigger")
            # one channel takes a 1-D array, several a (channels, samples) array
            ao.write(wave[0] if wave.shape[0] == 1 else wave, auto_start=False)
            ao.start()  # armed: waits for the AI start trigger
        self._reader = drv.reader(ai)
        ai.start()

    def close(self) -> None:
        for attr in ("_ai", "_ao"):
            task = getattr(self, attr)
            if task is None:
                continue
            setattr(self, attr, None)
            try:
                task.stop()
            except Exception:
                pass
            try:
                task.close()
            except Exception:
                pass

    def blocks(self) -> Iterator[BeamSamples]:
        if self._reader is None or self._driver is None:
            raise SourceError(f"{self.name}: the source is not open")
        cfg = self.config
        per_read = cfg.samples_per_read
        slot = 0
        while not self.stop_requested:
            if self.duration_s is not None and slot / cfg.rate_hz >= self.duration_s:
                self.ended_by_duration = True
                return
            try:
                got = self._reader.read_many_sample(
                    self._buffer, number_of_samples_per_channel=per_read, timeout=cfg.timeout_s
                )
            except self._driver.errors as exc:
                raise self._source_error(exc, "reading samples") from exc
            if got != per_read:
                raise SourceError(
                    f"{self.name}: the driver returned {got} of {per_read} samples per channel"
                )
            if cfg.mode == "time-division":
                block = demultiplex_time_division(self._buffer, slot, cfg)
            else:
                block = demultiplex_simultaneous(self._buffer, slot, cfg)
            slot += cfg.slots_per_read
            yield self._count(block)
