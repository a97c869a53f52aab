"""Append-only recorders: round trips through replay's readers, flush timing, full disk, crash."""

from __future__ import annotations

import contextlib
import errno
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ldvtool.core.samples import BeamSamples, TwistSeries
from ldvtool.errors import OptionError, RecordingError
from ldvtool.io.recorder import (
    CsvSink,
    SampleRecorder,
    TwistRecorder,
    open_sample_recorder,
    open_twist_recorder,
)
from ldvtool.io.recording import read_recording
from ldvtool.io.results import read_twist_table
from ldvtool.io.tables import LIVE_RECORDING_LAYOUT, LIVE_TWIST_LAYOUT


def _samples(rng: np.random.Generator, n: int, t0: float = 0.0) -> BeamSamples:
    t = t0 + np.arange(n) / 1500.0
    beam = np.arange(n) % 6 + 1
    valid = rng.uniform(size=n) > 0.05
    return BeamSamples(t, beam, rng.normal(0, 100, n), valid)


@pytest.mark.parametrize("ext", ["csv", "h5"])
def test_samples_round_trip_exactly_through_the_replay_reader(tmp_path, rng, ext):
    path = tmp_path / f"rec.{ext}"
    a, b = _samples(rng, 700), _samples(rng, 500, t0=1.0)
    with open_sample_recorder(path, {"mode": "time-division", "beam_ids": [1, 2, 3, 4, 5, 6]}) as r:
        r.append_samples(a)
        r.append_samples(b)
    samples, md = read_recording(path, [1, 2, 3, 4, 5, 6])
    both = BeamSamples.concatenate([a, b])
    assert md["mode"] == "time-division"
    assert np.array_equal(samples.t_s, both.t_s)
    assert np.array_equal(samples.beam, both.beam)
    assert np.array_equal(samples.velocity_mm_s, both.velocity_mm_s)
    assert np.array_equal(samples.valid, both.valid)


@pytest.mark.parametrize("ext", ["csv", "h5"])
def test_twists_round_trip_with_flagged_rows(tmp_path, rng, ext):
    path = tmp_path / f"tw.{ext}"
    X = rng.normal(size=(50, 6))
    ok = np.ones(50, dtype=bool)
    ok[[0, 7, 49]] = False
    series = TwistSeries(np.arange(50) * 0.01, X, np.array([1.0, 2.0, 3.0]), ok)
    with open_twist_recorder(path, {"origin_mm": [1.0, 2.0, 3.0]}) as r:
        r.append_twists(series)
    back, _ = read_twist_table(path)
    assert np.array_equal(back.ok, ok)
    assert np.array_equal(back.twist[ok], X[ok])
    assert np.isnan(back.twist[~ok]).all()
    np.testing.assert_array_equal(back.origin_mm, [1.0, 2.0, 3.0])


def test_rows_reach_the_file_within_the_flush_interval(tmp_path, rng):
    now = [0.0]
    sink = CsvSink(tmp_path / "rec.csv", LIVE_RECORDING_LAYOUT, {})
    rec = SampleRecorder(sink, flush_interval_s=0.05, background=False, clock=lambda: now[0])
    rec.append_samples(_samples(rng, 10))
    assert rec.rows_written == 0  # buffered
    now[0] = 0.049
    rec.append_samples(_samples(rng, 10, t0=1.0))
    assert rec.rows_written == 0
    now[0] = 0.051  # the oldest pending row is now 51 ms old
    rec.append_samples(BeamSamples.empty())
    assert rec.rows_written == 20
    rec.close()
    assert len(read_recording(tmp_path / "rec.csv")[0]) == 20


def test_twists_never_reach_the_file_before_their_samples(tmp_path, rng):
    now = [0.0]
    samples = SampleRecorder(
        CsvSink(tmp_path / "rec.csv", LIVE_RECORDING_LAYOUT, {}),
        flush_interval_s=0.05,
        background=False,
        clock=lambda: now[0],
    )
    twists = TwistRecorder(
        CsvSink(tmp_path / "tw.csv", LIVE_TWIST_LAYOUT, {}),
        flush_interval_s=0.05,
        background=False,
        clock=lambda: now[0],
        upstream=samples,
    )
    t = np.arange(4) * 1e-3
    twists.append_twists(TwistSeries(t, rng.normal(size=(4, 6))))
    now[0] = 0.03
    samples.append_samples(_samples(rng, 12))  # 30 ms younger: not due by itself
    now[0] = 0.06
    twists.append_twists(TwistSeries(t + 0.01, rng.normal(size=(4, 6))))
    assert twists.rows_written == 8
    assert samples.rows_written == 12  # written first, though only 30 ms old
    assert len(read_recording(tmp_path / "rec.csv")[0]) == 12
    twists.close()
    samples.close()


def test_background_thread_flushes_while_the_caller_waits(tmp_path, rng):
    rec = open_sample_recorder(tmp_path / "rec.csv", {}, flush_interval_s=0.02)
    try:
        rec.append_samples(_samples(rng, 30))
        deadline = time.monotonic() + 10.0
        while rec.rows_written == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert rec.rows_written == 30
        assert len(read_recording(tmp_path / "rec.csv")[0]) == 30
    finally:
        rec.close()


class _FullDisk:
    """``os.write`` stand-in: accepts ``capacity`` bytes (the last write partially), then ENOSPC."""

    def __init__(self, capacity: int) -> None:
        self.left = capacity

    def __call__(self, fd: int, data) -> int:
        if self.left <= 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        n = min(len(data), self.left)
        self.left -= n
        return os.write(fd, bytes(data[:n]))


def test_full_disk_stops_with_a_clear_error_and_a_readable_file(tmp_path, rng):
    path = tmp_path / "rec.csv"
    sink = CsvSink(path, LIVE_RECORDING_LAYOUT, {"mode": "time-division"}, write=_FullDisk(6000))
    rec = SampleRecorder(sink, flush_interval_s=0.0, background=False)
    with pytest.raises(RecordingError, match="disk is full") as info:
        for k in range(100):
            rec.append_samples(_samples(rng, 20, t0=k))
    assert "recording stopped" in str(info.value)
    rec.close()
    samples, _ = read_recording(path)
    assert len(samples) == sink.rows > 0  # the partial last write was cut back
    assert path.read_bytes().endswith(b"\n")


def test_unknown_extension_and_missing_folder(tmp_path):
    with pytest.raises(OptionError, match=r"use \.csv or \.h5"):
        open_sample_recorder(tmp_path / "rec.txt", {})
    with pytest.raises(RecordingError, match="does not exist"):
        open_twist_recorder(tmp_path / "nope" / "tw.csv", {})


_WRITER = """
import sys, numpy as np
from ldvtool.core.samples import BeamSamples
from ldvtool.io.recorder import open_sample_recorder
rec = open_sample_recorder(sys.argv[1], {"mode": "time-division"}, flush_interval_s=0.0)
rng = np.random.default_rng(5)
k = 0
while True:
    n = 64
    t = (k + np.arange(n)) / 1500.0
    rec.append_samples(BeamSamples(t, (k + np.arange(n)) % 6 + 1, rng.normal(0, 1, n)))
    k += n
    if k == 64 * 20:
        print("writing", flush=True)
"""


@pytest.mark.parametrize("ext", ["csv", "h5"])
def test_kill_9_while_writing_leaves_a_readable_file(tmp_path, ext):
    # the writer flushes continuously, so the kill lands in or near a flush
    path = tmp_path / f"rec.{ext}"
    for attempt in range(3):
        proc = subprocess.Popen(
            [sys.executable, "-c", _WRITER, str(path)], stdout=subprocess.PIPE, text=True
        )
        try:
            assert proc.stdout is not None
            assert proc.stdout.readline().strip() == "writing"
            time.sleep(0.05 * (attempt + 1))
        finally:
            proc.kill()
            proc.wait()
        samples, _ = read_recording(path, [1, 2, 3, 4, 5, 6])
        assert len(samples) >= 64 * 20
        np.testing.assert_array_equal(samples.t_s, np.arange(len(samples)) / 1500.0)


def _mount_tmpfs(path: Path, size: str) -> bool:
    if os.geteuid() != 0:
        return False
    path.mkdir()
    res = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
        capture_output=True,
    )
    return res.returncode == 0


@pytest.mark.parametrize("ext", ["csv", "h5"])
def test_full_tmpfs_gives_a_readable_file(tmp_path, rng, ext):
    mnt = tmp_path / "tiny"
    if not _mount_tmpfs(mnt, "2m"):
        pytest.skip("cannot mount a tmpfs here (needs root)")
    try:
        path = mnt / f"rec.{ext}"
        rec = open_sample_recorder(path, {"mode": "time-division"}, flush_interval_s=0.0)
        with pytest.raises(RecordingError, match=r"disk is full|write failed"):
            for k in range(1000):
                rec.append_samples(_samples(rng, 500, t0=k))
        rec.close()
        assert rec.error is not None
        samples, _ = read_recording(path)
        assert len(samples) > 0 and len(samples) % 500 == 0
        np.testing.assert_array_equal(np.diff(samples.t_s) > 0, True)
    finally:
        with contextlib.suppress(Exception):
            subprocess.run(["umount", str(mnt)], check=False)


def test_h5_torn_by_a_kill_inside_a_flush_reads_its_complete_rows(tmp_path, rng):
    # a process killed inside HDF5's flush may leave one dataset longer than the others (its
    # extent reached the disk, its rows perhaps not): the reader keeps the rows the writer
    # stated complete instead of refusing the recording
    import h5py

    path = tmp_path / "rec.h5"
    rec = open_sample_recorder(path, {"mode": "time-division"}, flush_interval_s=0.0)
    first, second = _samples(rng, 300), _samples(rng, 200, t0=1.0)
    rec.append_samples(first)
    rec.flush()
    rec.append_samples(second)
    rec.close()
    with h5py.File(path, "r+") as f:
        assert int(f["t_s"].attrs["rows_complete"]) == 500
        f["t_s"].attrs["rows_complete"] = 300  # the count of the last complete flush
        f["valid"].resize((450,))  # a flush cut in the middle
    samples, _ = read_recording(path, [1, 2, 3, 4, 5, 6])
    assert len(samples) == 300
    np.testing.assert_array_equal(samples.t_s, first.t_s)
    np.testing.assert_array_equal(samples.velocity_mm_s, first.velocity_mm_s)
    # without the writer's statement, datasets of different lengths stay an error
    with h5py.File(path, "r+") as f:
        del f["t_s"].attrs["rows_complete"]
    with pytest.raises(RecordingError, match="datasets differ in length"):
        read_recording(path, [1, 2, 3, 4, 5, 6])
