"""Sources: the line protocol (stdin, UDP), the simulator source, and the block checks."""

from __future__ import annotations

import os
import socket
import threading

import numpy as np
import pytest

from ldvtool.acquisition.base import BlockChecker, check_source_matches_rig
from ldvtool.acquisition.lines import LineParser, format_lines
from ldvtool.acquisition.sim import SimSource
from ldvtool.acquisition.stdin import StreamSource
from ldvtool.acquisition.udp import UdpSource, parse_host_port
from ldvtool.core.motion import make_motion
from ldvtool.core.samples import BeamSamples
from ldvtool.core.simulate import AcquisitionConfig, Simulator
from ldvtool.errors import SourceError
from ldvtool.io.calibration import load_calibration


@pytest.fixture(scope="module")
def rig():
    from ldvtool.io.examples import example_rig_path

    return load_calibration(example_rig_path()).rig


def test_line_parser_skips_and_counts_malformed_lines():
    p = LineParser()
    text = (
        b"# a comment\n"
        b"t_s,beam,velocity_mm_s,valid\n"
        b"0.001,1,12.5\n"
        b"0.002, 2 , -3.25 ,0\n"
        b"\n"
        b"0.003,3\n"  # too few fields
        b"0.004,x,1.0\n"  # text in a number field
        b"nan,4,1.0\n"  # not finite
        b"0.005,5,1.0,2\n"  # valid not 0/1
        b"0.006,6,1e3,1\n"
        b"0.007,1,4."  # incomplete: kept until the rest arrives
    )
    block = p.feed(text)
    assert p.malformed == 4
    np.testing.assert_array_equal(block.t_s, [0.001, 0.002, 0.006])
    np.testing.assert_array_equal(block.beam, [1, 2, 6])
    np.testing.assert_array_equal(block.velocity_mm_s, [12.5, -3.25, 1000.0])
    np.testing.assert_array_equal(block.valid, [True, False, True])
    rest = p.feed(b"5\n")
    assert rest.velocity_mm_s.tolist() == [4.5]


def test_a_byte_order_mark_before_the_header_is_not_a_malformed_line():
    p = LineParser()
    block = p.feed(b"\xef\xbb\xbft_s,beam,velocity_mm_s\n0.0,1,1.0\n")
    assert p.malformed == 0 and block.beam.tolist() == [1]
    p = LineParser()  # without a header, the first sample keeps its values
    block = p.feed(b"\xef\xbb\xbf0.0,1,1.0\n0.1,2,2.0\n")
    assert p.malformed == 0 and block.beam.tolist() == [1, 2]
    p = LineParser()  # the mark arriving alone in the first piece
    block = BeamSamples.concatenate([p.feed(b"\xef\xbb"), p.feed(b"\xbf0.0,1,1.0\n")])
    assert p.malformed == 0 and block.beam.tolist() == [1]


def test_format_lines_round_trips(rng):
    block = BeamSamples(
        np.sort(rng.uniform(0, 1, 20)),
        rng.integers(1, 7, 20),
        rng.normal(0, 50, 20),
        rng.uniform(size=20) > 0.3,
    )
    back = LineParser().feed(format_lines(block))
    for name in ("t_s", "beam", "velocity_mm_s", "valid"):
        np.testing.assert_array_equal(getattr(back, name), getattr(block, name))


def test_stream_source_reads_a_pipe_until_end_of_input():
    r, w = os.pipe()
    os.write(w, b"0.0,1,1.0\n0.1,2,2.0\nbad line\n0.2,3,3.0")
    os.close(w)
    with os.fdopen(r, "rb", buffering=0) as stream:
        src = StreamSource(stream, timeout_s=5.0, block_s=0.01)
        with src:
            blocks = list(src.blocks())
    got = BeamSamples.concatenate(blocks)
    assert got.beam.tolist() == [1, 2, 3]
    assert src.stats.malformed == 1 and src.stats.samples == 3


def test_stream_source_ends_when_the_sender_goes_silent():
    r, w = os.pipe()
    try:
        os.write(w, b"0.0,1,1.0\n")
        with os.fdopen(r, "rb", buffering=0) as stream:
            src = StreamSource(stream, timeout_s=0.2, block_s=0.01)
            with src:
                blocks = list(src.blocks())  # a quiet sender ends the source, normally
            assert src.ended_quiet_s == 0.2 and sum(len(b) for b in blocks) == 1
    finally:
        os.close(w)


def test_udp_source_on_loopback():
    src = UdpSource("127.0.0.1", 0, timeout_s=0.3, block_s=0.01)
    received = []
    with src:
        host, port = src.address
        sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

        def send() -> None:
            sender.sendto(b"0.0,1,1.5\n0.001,2,2.5\n", (host, port))
            sender.sendto(b"garbage\n0.002,3,3.5,0", (host, port))

        threading.Timer(0.05, send).start()
        for block in src.blocks():
            received.append(block)
        sender.close()
    assert src.ended_quiet_s == 0.3
    got = BeamSamples.concatenate(received)
    assert got.beam.tolist() == [1, 2, 3]
    assert got.valid.tolist() == [True, True, False]
    assert src.stats.malformed == 1


def test_parse_host_port():
    assert parse_host_port("127.0.0.1:9000") == ("127.0.0.1", 9000)
    for bad in ("9000", "host:", "host:x", "h:70000"):
        with pytest.raises(ValueError):
            parse_host_port(bad)


def test_sim_source_unpaced_equals_the_simulator(rig):
    cfg = AcquisitionConfig(noise_mm_s=0.5)
    motion = make_motion("wx", seed=2, origin_mm=rig.origin_mm)
    src = SimSource(rig, motion, cfg, seed=4, block_s=0.0037, fast=True, duration_s=0.5)
    with src:
        got = BeamSamples.concatenate(list(src.blocks()))
    ref = Simulator(rig, motion, cfg, seed=4).generate(0.0, 0.5)
    np.testing.assert_array_equal(got.t_s, ref.t_s)
    np.testing.assert_array_equal(got.velocity_mm_s, ref.velocity_mm_s)
    assert src.ended_by_duration and src.beam_ids == rig.ids
    assert src.rate_hz == 1500.0


def test_sim_source_paced_waits_for_the_wall_clock(rig):
    now = [100.0]
    sleeps: list[float] = []

    def sleep(s: float) -> None:
        sleeps.append(s)
        now[0] += s

    src = SimSource(
        rig,
        make_motion("static"),
        AcquisitionConfig(),
        block_s=0.01,
        duration_s=0.05,
        clock=lambda: now[0],
        sleep=sleep,
    )
    blocks = list(src.blocks())
    assert len(blocks) == 5
    np.testing.assert_allclose(sleeps, [0.01] * 5)


def test_block_checker_rejects_bad_samples():
    chk = BlockChecker([1, 2, 3])
    chk.check(BeamSamples(np.array([0.0, 0.1]), np.array([1, 2]), np.array([1.0, 2.0])))
    with pytest.raises(SourceError, match=r"out of order: sample 3 .* t = 0\.050000 s after"):
        chk.check(BeamSamples(np.array([0.05]), np.array([3]), np.array([1.0])))
    chk = BlockChecker([1, 2, 3])
    with pytest.raises(SourceError, match=r"unknown beam id 7 \(the calibration has \[1, 2, 3\]\)"):
        chk.check(BeamSamples(np.array([0.0, 0.1]), np.array([1, 7]), np.array([1.0, 2.0])))
    with pytest.raises(SourceError, match="velocity is not a finite number"):
        BlockChecker([1]).check(BeamSamples(np.array([0.0]), np.array([1]), np.array([np.inf])))


def test_source_beams_must_match_the_calibration():
    check_source_matches_rig(None, [1, 2])
    check_source_matches_rig([2, 1], [1, 2])
    with pytest.raises(SourceError, match=r"beams \[9\] are not in the calibration.*\[2\] are not"):
        check_source_matches_rig([1, 9], [1, 2])


def _ends_after_stop(src, stop_after_s: float = 0.2):
    """Iterate ``src`` in a thread, set its stop event after ``stop_after_s``; return the
    blocks and the exception (None when the iteration just ended)."""
    got: list[BeamSamples] = []
    failure: list[BaseException] = []

    def consume() -> None:
        try:
            for block in src.blocks():
                got.append(block)
        except BaseException as exc:  # reported to the test
            failure.append(exc)

    worker = threading.Thread(target=consume, daemon=True)
    worker.start()
    threading.Timer(stop_after_s, src.stop_event.set).start()
    worker.join(timeout=60.0)  # far below the sources' 600 s timeout
    assert not worker.is_alive(), "the source did not end after its stop event was set"
    return got, (failure[0] if failure else None)


def test_stream_source_stops_while_the_sender_is_silent():
    r, w = os.pipe()
    try:
        os.write(w, b"0.0,1,1.0\n0.001,2,2.0\n")  # data, then silence (the pipe stays open)
        with os.fdopen(r, "rb", buffering=0) as stream:
            src = StreamSource(stream, timeout_s=600.0, block_s=0.01)
            with src:
                got, failure = _ends_after_stop(src)
    finally:
        os.close(w)
    assert failure is None
    assert BeamSamples.concatenate(got).beam.tolist() == [1, 2]


def test_udp_source_stops_while_no_datagram_arrives():
    src = UdpSource("127.0.0.1", 0, timeout_s=600.0, block_s=0.01)
    with src:
        got, failure = _ends_after_stop(src)
    assert failure is None and got == []


def test_sim_source_paced_stops_while_waiting_for_the_wall_clock(rig):
    from ldvtool.acquisition.base import STOP_POLL_S

    now = [0.0]
    sleeps: list[float] = []
    stop = threading.Event()

    def sleep(s: float) -> None:
        sleeps.append(s)
        now[0] += s
        if len(sleeps) == 3:
            stop.set()  # Ctrl-C while the first 10 s block is being waited for

    src = SimSource(
        rig,
        make_motion("static"),
        AcquisitionConfig(),
        block_s=10.0,
        clock=lambda: now[0],
        sleep=sleep,
    )
    src.stop_event = stop
    assert list(src.blocks()) == []
    assert sleeps == [STOP_POLL_S] * 3
