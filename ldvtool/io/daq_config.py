"""The calibration file's ``acquisition`` section as the ``nidaqmx`` source needs it.

:meth:`DaqConfig.from_calibration` validates the section (the keys are described in
:mod:`ldvtool.acquisition.daq`, which drives the device) and reports every problem at once,
each with its place (``acquisition.daq.device: missing``), as the rest of the calibration file
is validated in :mod:`ldvtool.io.calibration`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ldvtool._arrays import FloatArray
from ldvtool.core.model import Rig
from ldvtool.errors import CalibrationError

#: AI terminal configurations.
TERMINALS = ("DEFAULT", "RSE", "NRSE", "DIFF", "PSEUDO_DIFF")
#: The keys of ``acquisition.daq`` (their meaning and defaults: :mod:`ldvtool.acquisition.daq`).
DAQ_KEYS = tuple(
    (
        "device ai_channel ai_channels ao_channels clock_rate_hz ai_range_v ao_range_v "
        "terminal reads_per_s buffer_s timeout_s"
    ).split()
)
#: The keys of ``acquisition.ldv`` and of a beam's ``ldv``: the decoder's scale (mm/s per V)
#: and sign, and the beam noise the estimators assume (mm/s, read by ``measure``).
LDV_KEYS = ("scale_mm_s_per_v", "sign", "noise_mm_s")


@dataclass(frozen=True)
class DaqConfig:
    """The validated NI DAQ configuration (:mod:`ldvtool.acquisition.daq` lists the file keys).

    :meth:`from_calibration` builds it from the calibration's ``acquisition`` section and the
    rig's beams (their scan voltages and order), reporting every problem at once; measure and
    capture drive the NI tasks from it.

    Attributes
    ----------
    mode:
        ``time-division`` or ``simultaneous``.
    device:
        NI device name (``Dev1``).
    ai_channels:
        Physical AI channels without the device (``ai0``): one (time-division) or one per beam.
    ao_channels:
        Time-division: AO channels driving the galvo axes; empty otherwise.
    scan_v:
        (N, n_ao) galvo command per beam, V (time-division; (N, 0) otherwise).
    rate_hz:
        Slot rate (time-division) or instant rate (simultaneous), Hz.
    clock_rate_hz:
        The shared DAQ sample clock, Hz.
    samples_per_slot:
        Clock ticks per slot (or per instant).
    settle_samples:
        Ticks left out at the start of each slot.
    scale_mm_s_per_v, sign:
        (N,) decoder scale and sign per beam (rig order).
    ai_range_v, ao_range_v:
        Input and output ranges, +-V.
    terminal:
        AI terminal configuration name.
    reads_per_s, buffer_s, timeout_s:
        Read cadence, driver buffer length (s), read timeout (s).
    beam_ids:
        The rig's ids, in scan (channel) order.
    """

    mode: str
    device: str
    ai_channels: tuple[str, ...]
    ao_channels: tuple[str, ...]
    scan_v: FloatArray
    rate_hz: float
    clock_rate_hz: float
    samples_per_slot: int
    settle_samples: int
    scale_mm_s_per_v: FloatArray
    sign: FloatArray
    ai_range_v: float
    ao_range_v: float
    terminal: str
    reads_per_s: float
    buffer_s: float
    timeout_s: float
    beam_ids: tuple[int, ...]

    @property
    def n_beams(self) -> int:
        return len(self.beam_ids)

    @property
    def slots_per_read(self) -> int:
        """Slots (or instants) per buffer read: about ``rate_hz / reads_per_s``, at least 1."""
        return max(1, round(self.rate_hz / self.reads_per_s))

    @property
    def samples_per_read(self) -> int:
        """Clock ticks per read (per channel)."""
        return self.slots_per_read * self.samples_per_slot

    def physical(self, channels: Sequence[str]) -> str:
        """``Dev1/ai0,Dev1/ai1`` for the channel names."""
        return ",".join(f"{self.device}/{c}" for c in channels)

    @classmethod
    def from_calibration(
        cls, acquisition: Mapping[str, Any], rig: Rig, path: Path | str | None = None
    ) -> DaqConfig:
        """Validate the ``acquisition`` section for NI DAQ use; report every problem at once.

        Raises
        ------
        CalibrationError
            Listing each problem with its place (``acquisition.daq.device: missing``).
        """
        problems: list[tuple[str, str]] = []
        where = path if path is not None else "calibration"
        mode = acquisition.get("mode", "time-division")
        daq = acquisition.get("daq")
        if not isinstance(daq, Mapping):
            raise CalibrationError(
                where,
                [
                    (
                        "acquisition.daq",
                        "missing: the nidaqmx source needs a daq section "
                        "(device, channels, clock rate; see docs/formats.md)",
                    )
                ],
            )

        def number(src: Mapping[str, Any], key: str, place: str, default: Any = None) -> float:
            value = src.get(key, default)
            if value is None:
                problems.append((place, "missing"))
                return math.nan
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                problems.append((place, f"expected a number, got {value!r}"))
                return math.nan
            if not (math.isfinite(value) and value > 0):
                problems.append((place, f"expected a positive number, got {value!r}"))
                return math.nan
            return float(value)

        device = daq.get("device")
        if not isinstance(device, str) or not device:
            problems.append(("acquisition.daq.device", "missing (the NI device name, e.g. Dev1)"))
            device = ""
        if mode == "time-division":
            rate = number(acquisition, "slot_rate_hz", "acquisition.slot_rate_hz")
        else:
            rate = number(acquisition, "sample_rate_hz", "acquisition.sample_rate_hz")
        default_clock = rate * 20 if mode == "time-division" and math.isfinite(rate) else rate
        clock = number(daq, "clock_rate_hz", "acquisition.daq.clock_rate_hz", default_clock)
        per_slot = 1
        what = "slot" if mode == "time-division" else "sample"
        if math.isfinite(rate) and math.isfinite(clock):
            ratio = clock / rate
            per_slot = round(ratio)
            if per_slot < 1 or abs(ratio - per_slot) > 1e-6 * ratio:
                problems.append(
                    (
                        "acquisition.daq.clock_rate_hz",
                        f"must be a whole multiple of the {what} rate {rate:g} Hz, "
                        f"got {clock:g} Hz",
                    )
                )
                per_slot = max(1, per_slot)
        settle = 0
        if mode == "time-division":
            settle_s = acquisition.get("settle_s", 0.0) or 0.0
            if math.isfinite(clock):
                settle = math.ceil(float(settle_s) * clock - 1e-9)
                if settle >= per_slot:
                    problems.append(
                        (
                            "acquisition.settle_s",
                            f"{settle_s} s leaves no sample of a {per_slot}-sample slot; "
                            "raise clock_rate_hz or lower settle_s",
                        )
                    )
        ai_range = number(daq, "ai_range_v", "acquisition.daq.ai_range_v", 10.0)
        ao_range = number(daq, "ao_range_v", "acquisition.daq.ao_range_v", 10.0)
        reads = number(daq, "reads_per_s", "acquisition.daq.reads_per_s", 10.0)
        buffer_s = number(daq, "buffer_s", "acquisition.daq.buffer_s", 2.0)
        timeout_s = number(daq, "timeout_s", "acquisition.daq.timeout_s", 2.0)
        terminal = str(daq.get("terminal", "DEFAULT")).upper()
        if terminal not in TERMINALS:
            problems.append(
                (
                    "acquisition.daq.terminal",
                    f"expected one of {', '.join(TERMINALS)}, got {terminal!r}",
                )
            )
        ldv = acquisition.get("ldv") or {}
        if not isinstance(ldv, Mapping):
            problems.append(("acquisition.ldv", "expected a mapping (scale_mm_s_per_v, sign)"))
            ldv = {}
        scales, signs = [], []
        for k, beam in enumerate(rig.beams):
            extra_ldv = beam.extra.get("ldv")
            own: Mapping[str, Any] = extra_ldv if isinstance(extra_ldv, Mapping) else {}
            src = {**ldv, **own}
            place = f"beams[{k}].ldv" if own else "acquisition.ldv"
            scales.append(number(src, "scale_mm_s_per_v", f"{place}.scale_mm_s_per_v"))
            sign = src.get("sign", 1)
            if sign not in (1, -1):
                problems.append((f"{place}.sign", f"expected 1 or -1, got {sign!r}"))
                sign = 1
            signs.append(float(sign))
        ao: tuple[str, ...] = ()
        scan = np.zeros((rig.n_beams, 0))
        if mode == "time-division":
            ch = daq.get("ai_channel", "ai0")
            if not isinstance(ch, str) or not ch:
                problems.append(("acquisition.daq.ai_channel", "expected a channel name (ai0)"))
                ch = "ai0"
            ai: tuple[str, ...] = (ch,)
            ao_list = daq.get("ao_channels", ["ao0", "ao1"])
            if not isinstance(ao_list, (list, tuple)) or not all(
                isinstance(c, str) and c for c in ao_list
            ):
                problems.append(("acquisition.daq.ao_channels", "expected a list of AO channels"))
                ao_list = ["ao0", "ao1"]
            ao = tuple(ao_list)
            rows = []
            for k, beam in enumerate(rig.beams):
                s = beam.extra.get("scan")
                if s is None:
                    problems.append((f"beams[{k}].scan", "missing: the galvo command of the beam"))
                    rows.append([0.0] * len(ao))
                    continue
                if len(s) != len(ao):
                    problems.append(
                        (
                            f"beams[{k}].scan",
                            f"has {len(s)} values for {len(ao)} AO channels {list(ao)}",
                        )
                    )
                    rows.append([0.0] * len(ao))
                    continue
                if math.isfinite(ao_range) and any(abs(float(x)) > ao_range for x in s):
                    problems.append(
                        (
                            f"beams[{k}].scan",
                            f"{list(s)} V is outside the AO range +-{ao_range:g} V",
                        )
                    )
                rows.append([float(x) for x in s])
            scan = np.array(rows, dtype=np.float64).reshape(rig.n_beams, len(ao))
        else:
            listed = daq.get("ai_channels")
            chans: list[str] = []
            for k, beam in enumerate(rig.beams):
                c = beam.extra.get("channel")
                if c is None and isinstance(listed, (list, tuple)) and k < len(listed):
                    c = listed[k]
                if not isinstance(c, str) or not c:
                    problems.append(
                        (
                            f"beams[{k}].channel",
                            "missing: the AI channel of this beam's LDV "
                            "(or list them in acquisition.daq.ai_channels)",
                        )
                    )
                    c = f"ai{k}"
                chans.append(c)
            if isinstance(listed, (list, tuple)) and len(listed) != rig.n_beams:
                problems.append(
                    (
                        "acquisition.daq.ai_channels",
                        f"{len(listed)} channels for {rig.n_beams} beams",
                    )
                )
            if len(set(chans)) != len(chans):
                problems.append(("acquisition.daq.ai_channels", f"repeated channels in {chans}"))
            ai = tuple(chans)
        if problems:
            raise CalibrationError(where, problems)
        return cls(
            mode=mode,
            device=device,
            ai_channels=ai,
            ao_channels=ao,
            scan_v=scan,
            rate_hz=rate,
            clock_rate_hz=clock,
            samples_per_slot=per_slot,
            settle_samples=settle,
            scale_mm_s_per_v=np.array(scales),
            sign=np.array(signs),
            ai_range_v=ai_range,
            ao_range_v=ao_range,
            terminal=terminal,
            reads_per_s=reads,
            buffer_s=buffer_s,
            timeout_s=timeout_s,
            beam_ids=tuple(rig.ids),
        )
