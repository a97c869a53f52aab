"""The one place where a source is chosen: ``--source sim|stdin|udp:HOST:PORT|nidaqmx``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from ldvtool.acquisition.base import Source
from ldvtool.errors import OptionError
from ldvtool.io.calibration import Calibration

SOURCE_KINDS = ("sim", "stdin", "udp", "nidaqmx")


@dataclass
class SimOptions:
    """Settings of the ``sim`` source (``--pattern``, ``--noise``, ``--seed``, ...).

    Attributes
    ----------
    pattern:
        Motion name (:data:`ldvtool.core.motion.MOTION_NAMES`).
    noise_mm_s:
        1-sigma noise per beam, mm/s.
    dropout_rate_hz:
        Speckle dropout bursts per second per beam.
    seed:
        Seed of the motion and the noise.
    fast:
        Unpaced: as fast as possible.
    block_s:
        Block length, s.
    true_calibration:
        Optional other calibration whose beams generate the data (a calibration error).
    """

    pattern: str = "random"
    noise_mm_s: float = 0.5
    dropout_rate_hz: float = 0.0
    seed: int = 0
    fast: bool = False
    block_s: float = 0.01
    true_calibration: Calibration | None = None


def source_kind(spec: str) -> str:
    """The kind of a ``--source`` specification; :class:`OptionError` if unknown."""
    kind = spec.split(":", 1)[0].strip().lower()
    if kind not in SOURCE_KINDS:
        raise OptionError(f"--source {spec!r}: expected sim, stdin, udp:HOST:PORT or nidaqmx")
    return kind


def open_source(
    spec: str,
    cal: Calibration,
    *,
    duration_s: float | None = None,
    timeout_s: float = 5.0,
    sim: SimOptions | None = None,
    daq_driver: Any = None,
) -> Source:
    """Build the source named by ``spec`` for the rig of ``cal`` (not yet opened).

    ``sim`` simulates the rig (:mod:`ldvtool.acquisition.sim`), ``stdin`` and ``udp`` read the
    line protocol (``t_s,beam,velocity_mm_s[,valid]``), ``nidaqmx`` acquires with NI's driver
    per the calibration's ``acquisition.daq`` section (imported only then). Every source
    yields :class:`~ldvtool.core.samples.BeamSamples` blocks once opened.

    Parameters
    ----------
    spec:
        ``sim``, ``stdin``, ``udp:HOST:PORT`` or ``nidaqmx``.
    cal:
        The calibration (rig, acquisition settings).
    duration_s:
        For sources with their own clock (sim, nidaqmx): stop after this much data, s.
    timeout_s:
        Line-protocol sources: a silence longer than this is an error, s.
    sim:
        Settings of the simulator source.
    daq_driver:
        A :class:`~ldvtool.acquisition.daq.DaqDriver` (default: the real nidaqmx driver).
    """
    kind = source_kind(spec)
    acq = cal.acquisition
    mode = str(acq.get("mode", "time-division"))
    if kind == "sim":
        from ldvtool.acquisition.sim import SimSource
        from ldvtool.core.motion import make_motion
        from ldvtool.core.simulate import AcquisitionConfig

        opts = sim or SimOptions()
        try:
            motion = make_motion(opts.pattern, seed=opts.seed, origin_mm=cal.rig.origin_mm)
            config = AcquisitionConfig.from_acquisition(
                acq, noise_mm_s=opts.noise_mm_s, dropout_rate_hz=opts.dropout_rate_hz
            )
        except ValueError as exc:
            raise OptionError(f"sim source: {exc}") from None
        true_rig = None
        if opts.true_calibration is not None:
            from ldvtool.acquisition.base import check_source_matches_rig

            check_source_matches_rig(opts.true_calibration.rig.ids, cal.rig.ids)
            true_rig = opts.true_calibration.rig.subset(cal.rig.ids).with_origin(cal.rig.origin_mm)
        return SimSource(
            cal.rig,
            motion,
            config,
            seed=opts.seed,
            block_s=opts.block_s,
            fast=opts.fast,
            duration_s=duration_s,
            true_rig=true_rig,
        )
    if kind == "stdin":
        from ldvtool.acquisition.stdin import StreamSource

        src: Source = StreamSource(timeout_s=timeout_s, mode=mode)
        _rates_from_calibration(src, acq, cal.rig.n_beams)
        return src
    if kind == "udp":
        from ldvtool.acquisition.udp import UdpSource, parse_host_port

        try:
            host, port = parse_host_port(
                spec.split(":", 1)[1] if ":" in spec else "", "--source udp"
            )
        except ValueError as exc:
            raise OptionError(f"{exc} (use --source udp:127.0.0.1:9000)") from None
        src = UdpSource(host, port, timeout_s=timeout_s, mode=mode)
        _rates_from_calibration(src, acq, cal.rig.n_beams)
        return src
    from ldvtool.acquisition.daq import DaqSource
    from ldvtool.io.daq_config import DaqConfig

    config_daq = DaqConfig.from_calibration(acq, cal.rig, cal.path)
    return DaqSource(config_daq, driver=daq_driver, duration_s=duration_s)


def _rates_from_calibration(src: Source, acq: dict[str, Any], n_beams: int) -> None:
    """Line-protocol sources take their nominal rates from the calibration's settings."""
    if src.mode == "time-division" and acq.get("slot_rate_hz"):
        src.rate_hz = float(acq["slot_rate_hz"])
        src.nominal_rate_hz = src.rate_hz
    elif src.mode == "simultaneous" and acq.get("sample_rate_hz"):
        src.rate_hz = float(acq["sample_rate_hz"])
        src.nominal_rate_hz = src.rate_hz * n_beams
