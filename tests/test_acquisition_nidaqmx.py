"""The NI DAQ source against an autospec'd fake of the nidaqmx Task API (no hardware here).

``TaskStandIn`` and ``ReaderStandIn`` mirror the signatures of ``nidaqmx.Task`` (1.x) and
``nidaqmx.stream_readers.AnalogMultiChannelReader`` for the methods the source uses;
``unittest.mock.create_autospec`` turns them into mocks that refuse any call the real API would
refuse (wrong method names, wrong arguments).
"""

from __future__ import annotations

import copy
from typing import Any
from unittest import mock

import numpy as np
import pytest

from ldvtool.acquisition.daq import (
    ERROR_OVERRUN,
    ERROR_TIMEOUT,
    DaqDriver,
    DaqSource,
    NidaqmxDriver,
    demultiplex_simultaneous,
    demultiplex_time_division,
    scan_waveform,
)
from ldvtool.core.model import Rig
from ldvtool.core.samples import BeamSamples
from ldvtool.errors import CalibrationError, SourceError
from ldvtool.io.calibration import load_calibration
from ldvtool.io.daq_config import DaqConfig

READ_ALL_AVAILABLE = -1


# -- faithful stand-ins for the parts of the nidaqmx API the source uses -------------------
class _AIChannelCollection:
    def add_ai_voltage_chan(
        self,
        physical_channel,
        name_to_assign_to_channel="",
        terminal_config=None,
        min_val=-5.0,
        max_val=5.0,
        units=None,
        custom_scale_name="",
    ): ...


class _AOChannelCollection:
    def add_ao_voltage_chan(
        self,
        physical_channel,
        name_to_assign_to_channel="",
        min_val=-10.0,
        max_val=10.0,
        units=None,
        custom_scale_name="",
    ): ...


class _Timing:
    def cfg_samp_clk_timing(
        self, rate, source="", active_edge=None, sample_mode=None, samps_per_chan=1000
    ): ...


class _StartTrigger:
    def cfg_dig_edge_start_trig(self, trigger_source, trigger_edge=None): ...


class _Triggers:
    start_trigger = _StartTrigger()


class _InStream:
    pass


class TaskStandIn:
    ai_channels = _AIChannelCollection()
    ao_channels = _AOChannelCollection()
    timing = _Timing()
    triggers = _Triggers()
    in_stream = _InStream()

    def __init__(self, new_task_name="", *, grpc_options=None): ...
    def __enter__(self): ...
    def __exit__(self, exc_type, exc_val, exc_tb): ...
    def start(self): ...
    def stop(self): ...
    def close(self): ...
    def write(self, data, auto_start=None, timeout=10.0): ...


class ReaderStandIn:
    def __init__(self, task_in_stream): ...
    def read_many_sample(
        self, data, number_of_samples_per_channel=READ_ALL_AVAILABLE, timeout=10.0
    ): ...


class FakeDaqError(Exception):
    """Like ``nidaqmx.errors.DaqError``: a message and an ``error_code``."""

    def __init__(self, message: str, error_code: int) -> None:
        super().__init__(message)
        self.error_code = error_code


class FakeDriver(DaqDriver):
    """Hands out autospec'd tasks; the AI reader plays back what ``ldv_volts`` says."""

    errors = (FakeDaqError,)

    def __init__(self, ldv_volts, fail_on_read: int | None = None, code: int = -1) -> None:
        self.tasks: list[Any] = []
        self.ldv_volts = ldv_volts  # f(first_sample, n) -> (channels, n) volts
        self.fail_on_read = fail_on_read
        self.code = code
        self.reads = 0
        self.calls = mock.Mock()  # the order of start/stop calls across tasks
        self.reader_mock: Any = None

    def new_task(self, name):
        task = mock.create_autospec(TaskStandIn, instance=True)
        task.name = name
        task.start.side_effect = lambda: self.calls.start(name)
        task.stop.side_effect = lambda: self.calls.stop(name)
        task.close.side_effect = lambda: self.calls.close(name)
        self.tasks.append(task)
        return task

    def reader(self, task):
        reader = mock.create_autospec(ReaderStandIn, instance=True)
        position = [0]

        def read_many_sample(data, number_of_samples_per_channel=-1, timeout=10.0):
            self.reads += 1
            if self.fail_on_read is not None and self.reads >= self.fail_on_read:
                raise FakeDaqError("simulated device error", self.code)
            n = number_of_samples_per_channel
            data[:, :n] = self.ldv_volts(position[0], n)
            position[0] += n
            return n

        reader.read_many_sample.side_effect = read_many_sample
        self.reader_mock = reader
        return reader

    def constant(self, enum, name):
        return f"{enum}.{name}"


# -- configuration -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cal():
    from ldvtool.io.examples import example_rig_path

    c = load_calibration(example_rig_path())
    c.document = copy.deepcopy(c.document)
    c.document["acquisition"]["daq"] = {
        "device": "Dev1",
        "ai_channel": "ai0",
        "ao_channels": ["ao0", "ao1"],
        "clock_rate_hz": 30000.0,
        "reads_per_s": 10,
        "timeout_s": 1.0,
    }
    return c


def test_config_from_the_calibration(cal):
    cfg = DaqConfig.from_calibration(cal.acquisition, cal.rig)
    assert cfg.samples_per_slot == 20  # 30 kHz / 1500 slots/s
    assert cfg.settle_samples == 6  # ceil(0.2 ms * 30 kHz)
    assert cfg.slots_per_read == 150 and cfg.samples_per_read == 3000
    np.testing.assert_array_equal(cfg.scan_v[0], [-1.2061, -0.3819])
    assert cfg.physical(cfg.ao_channels) == "Dev1/ao0,Dev1/ao1"
    np.testing.assert_array_equal(cfg.scale_mm_s_per_v, 100.0)


def test_config_reports_every_problem(cal):
    acq = copy.deepcopy(cal.acquisition)
    acq["daq"] = {"clock_rate_hz": 31000.0, "terminal": "weird", "ao_channels": ["ao0"]}
    acq["ldv"] = {"scale_mm_s_per_v": 100.0, "sign": 2}
    with pytest.raises(CalibrationError) as info:
        DaqConfig.from_calibration(acq, cal.rig, "rig.yaml")
    text = str(info.value)
    for part in (
        "acquisition.daq.device: missing",
        "clock_rate_hz: must be a whole multiple of the slot rate 1500 Hz",
        "acquisition.daq.terminal",
        "acquisition.ldv.sign: expected 1 or -1",
        "beams[0].scan: has 2 values for 1 AO channels",
    ):
        assert part in text
    with pytest.raises(CalibrationError, match=r"acquisition\.daq: missing"):
        DaqConfig.from_calibration({"mode": "time-division", "slot_rate_hz": 1500}, cal.rig)


def test_scan_waveform_holds_each_beams_voltage_for_one_slot(cal):
    cfg = DaqConfig.from_calibration(cal.acquisition, cal.rig)
    wave = scan_waveform(cfg)
    assert wave.shape == (2, 6 * 20)
    for i, beam in enumerate(cal.rig.beams):
        np.testing.assert_array_equal(wave[:, 20 * i : 20 * (i + 1)].T, [beam.extra["scan"]] * 20)


def _ldv_signal(cfg: DaqConfig, values_mm_s: np.ndarray, glitch_v: float = 5.0):
    """Decoder volts for beam velocities ``values_mm_s`` (N,), with a settle transient."""

    def volts(first: int, n: int) -> np.ndarray:
        k = first + np.arange(n)
        slot, within = k // cfg.samples_per_slot, k % cfg.samples_per_slot
        v = values_mm_s[slot % cfg.n_beams] / cfg.scale_mm_s_per_v[0]
        v = np.where(within < cfg.settle_samples, glitch_v, v)  # galvo still moving
        return v[None, :]

    return volts


def test_time_division_demultiplex_averages_after_settle_and_scales(cal):
    cfg = DaqConfig.from_calibration(cal.acquisition, cal.rig)
    truth = np.array([10.0, -20.0, 30.0, -40.0, 50.0, -60.0])
    volts = _ldv_signal(cfg, truth)(0, 12 * 20)
    volts[0, 7 * 20 + 10] = 10.0  # clipped sample in slot 7
    block = demultiplex_time_division(volts, 0, cfg)
    assert len(block) == 12
    np.testing.assert_allclose(block.velocity_mm_s[[0, 1, 2, 3, 4, 5]], truth)
    np.testing.assert_array_equal(block.beam, np.tile(cal.rig.ids, 2))
    np.testing.assert_allclose(block.t_s, (np.arange(12) + 0.5) / 1500.0)
    assert block.valid.tolist() == [True] * 7 + [False] + [True] * 4


def test_simultaneous_demultiplex(cal):
    acq = {
        "mode": "simultaneous",
        "sample_rate_hz": 1000.0,
        "ldv": {"scale_mm_s_per_v": 50.0, "sign": -1},
        "daq": {
            "device": "Dev2",
            "ai_channels": [f"ai{k}" for k in range(6)],
            "clock_rate_hz": 4000.0,
        },
    }
    cfg = DaqConfig.from_calibration(acq, cal.rig)
    assert cfg.samples_per_slot == 4 and cfg.ai_channels[5] == "ai5"
    volts = np.repeat(np.arange(6, dtype=float)[:, None] * 0.1, 8, axis=1)  # 2 instants
    block = demultiplex_simultaneous(volts, 10, cfg)
    np.testing.assert_allclose(block.velocity_mm_s, np.tile(-50.0 * 0.1 * np.arange(6), 2))
    np.testing.assert_allclose(block.t_s, np.repeat([10.5e-3, 11.5e-3], 6))
    np.testing.assert_array_equal(block.beam, np.tile(cal.rig.ids, 2))


def test_source_runs_the_tasks_like_nidaqmx_wants(cal):
    cfg = DaqConfig.from_calibration(cal.acquisition, cal.rig)
    truth = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0]) * 10
    drv = FakeDriver(_ldv_signal(cfg, truth))
    src = DaqSource(cfg, driver=drv, duration_s=0.3)
    with src:
        blocks = list(src.blocks())
    got = BeamSamples.concatenate(blocks)
    assert len(blocks) == 3 and len(got) == 450  # 0.3 s at 1500 slots/s, read 10 times/s
    np.testing.assert_allclose(got.velocity_mm_s, np.tile(truth, 75))
    ai, ao = drv.tasks
    ai.ai_channels.add_ai_voltage_chan.assert_called_once_with(
        "Dev1/ai0", terminal_config="TerminalConfiguration.DEFAULT", min_val=-10.0, max_val=10.0
    )
    ao.ao_channels.add_ao_voltage_chan.assert_called_once_with(
        "Dev1/ao0,Dev1/ao1", min_val=-10.0, max_val=10.0
    )
    ao.timing.cfg_samp_clk_timing.assert_called_once_with(
        30000.0,
        source="/Dev1/ai/SampleClock",
        sample_mode="AcquisitionType.CONTINUOUS",
        samps_per_chan=120,
    )
    ao.triggers.start_trigger.cfg_dig_edge_start_trig.assert_called_once_with(
        "/Dev1/ai/StartTrigger"
    )
    (wave,), kwargs = ao.write.call_args
    np.testing.assert_array_equal(wave, scan_waveform(cfg))
    assert kwargs == {"auto_start": False}
    # the AO task is armed before the AI task starts; both are stopped and closed
    names = [c for c in drv.calls.mock_calls]
    assert names.index(mock.call.start("ldvtool-ao")) < names.index(mock.call.start("ldvtool-ai"))
    for name in ("ldvtool-ai", "ldvtool-ao"):
        assert mock.call.stop(name) in names and mock.call.close(name) in names
    # every read went into the same caller-allocated buffer
    buffers = {id(c.args[0]) for c in drv.reader_mock.read_many_sample.call_args_list}
    assert len(buffers) == 1


@pytest.mark.parametrize(
    ("code", "message"),
    [
        (ERROR_TIMEOUT, "no samples for 1 s while reading samples \\(timeout\\)"),
        (ERROR_OVERRUN, "buffer overflowed"),
        (-50103, "device error while reading samples: simulated device error"),
    ],
)
def test_errors_mid_run_are_source_errors_and_close_the_tasks(cal, code, message):
    cfg = DaqConfig.from_calibration(cal.acquisition, cal.rig)
    drv = FakeDriver(_ldv_signal(cfg, np.ones(6)), fail_on_read=3, code=code)
    src = DaqSource(cfg, driver=drv)
    got = []
    with pytest.raises(SourceError, match=message), src:
        for block in src.blocks():
            got.append(block)
    assert len(got) == 2
    for task in drv.tasks:
        task.stop.assert_called_once_with()
        task.close.assert_called_once_with()


def test_stop_event_ends_the_acquisition_after_the_current_read(cal):
    cfg = DaqConfig.from_calibration(cal.acquisition, cal.rig)
    drv = FakeDriver(_ldv_signal(cfg, np.ones(6)))
    src = DaqSource(cfg, driver=drv)  # no duration: runs until stopped
    got = []
    with src:
        for block in src.blocks():
            got.append(block)
            if len(got) == 2:
                src.stop_event.set()  # Ctrl-C / SIGTERM
    assert len(got) == 2 and not src.ended_by_duration
    assert drv.reader_mock.read_many_sample.call_count == 2
    for task in drv.tasks:
        task.close.assert_called_once_with()


def test_configuration_error_closes_what_was_opened(cal):
    cfg = DaqConfig.from_calibration(cal.acquisition, cal.rig)
    drv = FakeDriver(_ldv_signal(cfg, np.ones(6)))
    real_new_task = drv.new_task

    def new_task(name):
        task = real_new_task(name)
        if name == "ldvtool-ao":
            task.ao_channels.add_ao_voltage_chan.side_effect = FakeDaqError(
                "Device identifier is invalid.", -200220
            )
        return task

    drv.new_task = new_task  # type: ignore[method-assign]
    with pytest.raises(SourceError, match="configuring the tasks: Device identifier"):
        DaqSource(cfg, driver=drv).open()
    for task in drv.tasks:
        task.close.assert_called_once_with()


def test_missing_nidaqmx_is_a_clear_error():
    try:
        import nidaqmx  # noqa: F401
    except ImportError:
        with pytest.raises(SourceError, match="pip install 'ldvtool\\[nidaqmx\\]'"):
            NidaqmxDriver()
    else:  # pragma: no cover - only where the package is installed
        pytest.skip("nidaqmx is installed here")


def _device_present() -> bool:
    try:
        import nidaqmx.system

        return len(nidaqmx.system.System.local().devices) > 0
    except Exception:
        return False


@pytest.mark.hardware
@pytest.mark.skipif(not _device_present(), reason="needs an NI-DAQmx device")
def test_hardware_time_division_acquires(cal):  # pragma: no cover - needs hardware
    cfg = DaqConfig.from_calibration(cal.acquisition, cal.rig)
    with DaqSource(cfg, duration_s=0.2) as src:
        got = BeamSamples.concatenate(list(src.blocks()))
    assert len(got) == 300


def test_rig_without_scan_voltages_is_refused(cal):
    beams = [type(b)(b.id, b.point_mm, b.direction, {}) for b in cal.rig.beams]
    with pytest.raises(CalibrationError, match=r"beams\[0\].scan: missing"):
        DaqConfig.from_calibration(cal.acquisition, Rig(tuple(beams), cal.rig.origin_mm))
