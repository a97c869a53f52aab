"""``ldvtool measure`` end to end: CLI runs, bad input and faults, kill -9, SIGTERM, UDP out."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from ldvtool.cli.main import app
from ldvtool.core.pipeline import solve_samples
from ldvtool.io.calibration import load_calibration
from ldvtool.io.examples import example_rig_path
from ldvtool.io.recording import read_recording
from ldvtool.io.results import read_twist_table

runner = CliRunner()
IDS = [1, 2, 3, 4, 5, 6]


def _run(*args: str, input: str | None = None):
    return runner.invoke(app, ["measure", *args], input=input)


def _error_line(result) -> str:
    lines = [ln for ln in result.output.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, result.output
    return lines[0]


@pytest.fixture(scope="module")
def rig():
    return load_calibration(example_rig_path()).rig


def test_fast_run_json_summary(tmp_path):
    res = _run("--fast", "--duration", "0.5", "--quiet", "--json", "--noise", "1")
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["stop_reason"] == "duration"
    assert out["samples"] == 750 and out["estimates"] == 750
    assert out["not_estimated"] == 10  # N - 1 rows at each end
    assert out["latency"]["algorithmic_s"] == pytest.approx(5 / 1500)
    assert out["latency"]["processing_p99_ms"] > 0
    assert out["kappa"] == pytest.approx(465.8, abs=0.1)


@pytest.mark.parametrize("ext", ["csv", "h5"])
def test_recorded_samples_replay_to_the_live_twists(tmp_path, rig, ext):
    rec, tw = tmp_path / f"rec.{ext}", tmp_path / f"tw.{ext}"
    res = _run(
        "--fast",
        "--duration",
        "0.4",
        "-q",
        "--record",
        str(rec),
        "-o",
        str(tw),
        "--dropout-rate",
        "3",
        "--noise",
        "1",
        "--pattern",
        "vy",
    )
    assert res.exit_code == 0, res.output
    samples, md = read_recording(rec, IDS)
    live, tmd = read_twist_table(tw)
    assert md["mode"] == "time-division" and md["slot_rate_hz"] == 1500.0
    assert tmd["latency_slots"] == 5
    batch = solve_samples(samples, rig, tmd["max_gap_s"])
    np.testing.assert_array_equal(live.t_s, batch.t_s)
    np.testing.assert_array_equal(live.ok, batch.ok)
    np.testing.assert_array_equal(live.twist, batch.twist)


def test_plain_status_lines_when_not_a_terminal():
    res = _run("--duration", "1.1", "--block-ms", "50")
    assert res.exit_code == 0, res.output
    assert "in " in res.stderr and "deg/s" in res.stderr and "latency 3.33 ms" in res.stderr
    assert "stopped (duration reached): 1650 samples -> 1650 twists" in res.output


def _lines(rows) -> str:
    return "".join(f"{t!r},{b},{v!r}\n" for t, b, v in rows)


def test_stdin_source_counts_malformed_lines(tmp_path):
    t = (np.arange(60) / 1500.0).tolist()
    rows = [(ti, k % 6 + 1, 10.0) for k, ti in enumerate(t)]
    text = _lines(rows[:30]) + "this is not a sample\n1,2\n" + _lines(rows[30:])
    res = _run("--source", "stdin", "-q", "--json", input=text)
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["stop_reason"] == "end of input"
    assert out["samples"] == 60 and out["malformed_lines"] == 2
    res = _run("--source", "stdin", input=text)
    assert res.exit_code == 0, res.output
    assert "stopped (end of input): 60 samples -> 60 twists" in res.stdout


@pytest.mark.parametrize(
    ("bad_row", "message"),
    [
        ((0.0, 3, 1.0), r"samples out of order: sample 31 \(beam 3\) has t = 0\.000000 s"),
        ((0.5, 42, 1.0), r"sample 31 \(t = 0\.500000 s\): unknown beam id 42"),
    ],
)
def test_bad_samples_stop_with_one_error_and_a_readable_recording(tmp_path, bad_row, message):
    rec, tw = tmp_path / "rec.csv", tmp_path / "tw.csv"
    rows = [(k / 1500.0, k % 6 + 1, 10.0) for k in range(30)]
    rows_after = [((30 + k) / 1500.0, k % 6 + 1, 10.0) for k in range(30)]
    res = _run(
        "--source",
        "stdin",
        "-q",
        "--record",
        str(rec),
        "-o",
        str(tw),
        input=_lines(rows) + _lines([bad_row]) + _lines(rows_after),
    )
    assert res.exit_code == 1
    import re

    assert re.search(message, _error_line(res)), res.output
    samples, _ = read_recording(rec, IDS)
    assert len(samples) == 30  # everything before the bad sample
    assert len(read_twist_table(tw)[0]) == 30  # and every estimate those samples allow


def test_calibration_not_matching_the_source(tmp_path):
    doc = yaml.safe_load(example_rig_path().read_text())
    doc["beams"][5]["id"] = 60
    other = tmp_path / "other.yaml"
    other.write_text(yaml.safe_dump(doc))
    res = _run("--fast", "--duration", "0.1", "-q", "--sim-calibration", str(other))
    assert res.exit_code == 1
    line = _error_line(res)
    assert "do not match the calibration's [1, 2, 3, 4, 5, 6]" in line
    assert "beams [60] are not in the calibration" in line


def test_nidaqmx_without_a_daq_section_or_driver(tmp_path):
    res = _run("--source", "nidaqmx", "--duration", "0.1", "-q")
    assert res.exit_code == 1
    assert "acquisition.daq: missing" in _error_line(res)
    assert "see docs/formats.md" in _error_line(res)
    doc = yaml.safe_load(example_rig_path().read_text())
    doc["acquisition"]["daq"] = {"device": "Dev1", "clock_rate_hz": 30000.0}
    cal = tmp_path / "rig.yaml"
    cal.write_text(yaml.safe_dump(doc))
    rec, tw = tmp_path / "nrec.h5", tmp_path / "ntw.csv"
    args = ["--source", "nidaqmx", "--duration", "0.1", "-q", "--record", str(rec), "-o", str(tw)]
    res = _run("-c", str(cal), *args)
    assert res.exit_code == 1
    assert "needs NI's Python package and driver" in _error_line(res)
    # the source could not be opened: no (header-only) files are left behind
    assert not rec.exists() and not tw.exists()


@pytest.mark.parametrize("udp_out", ["foo", "nohost.invalid:9000"])
def test_a_run_that_cannot_start_leaves_existing_files_as_they_were(tmp_path, udp_out):
    rec, tw = tmp_path / "rec.csv", tmp_path / "tw.csv"
    rec.write_text("an earlier recording\n")
    tw.write_text("earlier twists\n")
    res = _run("--fast", "--duration", "0.1", "-q", "--record", str(rec), "-o", str(tw),
               "--udp-out", udp_out)  # fmt: skip
    assert res.exit_code == 1, res.output
    assert _error_line(res).startswith("error: ")
    assert rec.read_text() == "an earlier recording\n" and tw.read_text() == "earlier twists\n"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--seed", "-1"], "--seed must be >= 0, got -1"),
        (["--duration", "-1"], "--duration must be a positive number"),
        (["--source", "serial"], "expected sim, stdin, udp:HOST:PORT or nidaqmx"),
        (["--record", "rec.txt"], "use .csv or .h5"),
        (["--udp-out", "localhost"], "--udp-out must be HOST:PORT"),
        (["--estimator", "magic"], "--estimator must be one of interp, kalman, smoother"),
        (["--pattern", "zigzag"], "--pattern must be one of"),
        (["--source", "udp:nowhere"], "HOST:PORT"),
    ],
)
def test_bad_options(tmp_path, args, message):
    res = _run(
        "--fast",
        "--duration",
        "0.1",
        "-q",
        *[a.replace("rec.txt", str(tmp_path / "r.txt")) for a in args],
    )
    assert res.exit_code == 1, res.output
    assert message in _error_line(res)


def test_udp_out_publishes_every_twist_on_loopback():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    port = sock.getsockname()[1]
    try:
        res = _run("--fast", "--duration", "0.1", "-q", "--json", "--udp-out", f"127.0.0.1:{port}")
        assert res.exit_code == 0, res.output
        summary = json.loads(res.stdout)
        assert summary["udp_out"] == {"sent": 150, "dropped": 0}
        sock.settimeout(1.0)
        packets = [json.loads(sock.recv(4096)) for _ in range(150)]
    finally:
        sock.close()
    assert [p["seq"] for p in packets] == list(range(150))
    assert packets[0]["ok"] is False and packets[0]["wx_rad_s"] is None
    good = packets[20]
    assert good["ok"] is True
    assert set(good) == {
        "seq",
        "t_s",
        "ok",
        "wx_rad_s",
        "wy_rad_s",
        "wz_rad_s",
        "vx_mm_s",
        "vy_mm_s",
        "vz_mm_s",
    }


# -- real processes: kill -9, SIGTERM, a silent source ---------------------------------------
def _ldvtool() -> list[str]:
    return [sys.executable, "-m", "ldvtool"]


def _wait_for_rows(path: Path, rows: int, proc: subprocess.Popen, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        if path.exists() and path.read_bytes().count(b"\n") > rows + 12:
            return
        time.sleep(0.05)
    raise AssertionError(f"{path} did not grow")


@pytest.mark.parametrize("ext", ["csv", "h5"])
def test_kill_9_leaves_recordings_replay_can_read(tmp_path, rig, ext):
    rec, tw = tmp_path / f"rec.{ext}", tmp_path / "tw.csv"
    proc = subprocess.Popen(
        [*_ldvtool(), "measure", "--duration", "60", "-q", "--record", str(rec), "-o", str(tw)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        _wait_for_rows(tw, 300, proc)
        if ext == "h5":
            time.sleep(0.3)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    samples, _ = read_recording(rec, IDS)
    live, md = read_twist_table(tw)
    assert len(live) >= 300 and len(samples) >= 150
    # everything the twist file holds was computed from samples the recording holds
    batch = solve_samples(samples, rig, md["max_gap_s"])
    n = min(len(live), len(batch) - 5)
    np.testing.assert_array_equal(live.twist[5:n], batch.twist[5:n])


def test_sigterm_flushes_and_closes_cleanly(tmp_path):
    rec, tw = tmp_path / "rec.h5", tmp_path / "tw.csv"
    proc = subprocess.Popen(
        [*_ldvtool(), "measure", "--duration", "60", "--record", str(rec), "-o", str(tw)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        _wait_for_rows(tw, 150, proc)
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert out.startswith("stopped (Ctrl-C or SIGTERM): ")
    samples, _ = read_recording(rec, IDS)
    live, _ = read_twist_table(tw)
    assert len(live) == len(samples)  # the pending estimates were written too


def test_a_source_gone_quiet_ends_the_run_normally(tmp_path):
    rec = tmp_path / "rec.csv"
    proc = subprocess.Popen(
        [
            *_ldvtool(),
            "measure",
            "--source",
            "stdin",
            "--timeout",
            "0.5",
            "--json",
            "--record",
            str(rec),
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdin is not None
    proc.stdin.write("".join(f"{k / 1500.0!r},{k % 6 + 1},1.0\n" for k in range(40)))
    proc.stdin.flush()
    try:
        proc.wait(timeout=30)  # stdin stays open: the sender is silent, not gone
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdin.close()
    assert proc.stderr is not None and proc.stdout is not None
    err, summary = proc.stderr.read(), json.loads(proc.stdout.read())
    assert proc.returncode == 0, err
    assert "error" not in err
    assert summary["stop_reason"] == "no data" and summary["quiet_s"] == 0.5
    assert summary["samples"] == 40 and summary["recording"] == str(rec)
    assert len(read_recording(rec, IDS)[0]) == 40


def test_no_recording_folder_is_one_error(tmp_path):
    res = _run("--fast", "--duration", "0.1", "-q", "--record", str(tmp_path / "no" / "r.csv"))
    assert res.exit_code == 1
    assert "does not exist" in _error_line(res)
    assert not os.path.exists(tmp_path / "no")


def test_live_pose_is_exact_for_a_constant_twist():
    from ldvtool.core.samples import TwistSeries
    from ldvtool.core.se3 import PoseIntegrator, se3_exp

    X = np.array([0.3, -0.2, 0.5, 40.0, -10.0, 25.0])
    t = np.arange(20000) / 20000.0  # 1 s at 20 kHz: averaged over 1 ms windows
    integ = PoseIntegrator()
    for k in range(0, len(t), 3000):
        sl = slice(k, k + 3000)
        n = len(t[sl])
        integ.add(TwistSeries(t[sl], np.tile(X, (n, 1)), np.zeros(3), np.ones(n, dtype=bool)))
    np.testing.assert_allclose(integ.G, se3_exp(X, t[-1] - t[0]), atol=1e-9)


def test_live_view_renders_a_state():
    from rich.console import Console

    from ldvtool.acquisition.run import LiveState
    from ldvtool.cli.live_view import render, sparkline, status_line

    assert sparkline(np.array([0.0, 1.0, 2.0, 3.0])) == "▁▃▆█"
    assert sparkline(np.array([5.0, 5.0])) == "▄▄"
    state = LiveState(kappa=465.8, latency_s=5 / 1500, source="sim", estimator="interp")
    state.twist = np.array([np.radians(10.0), 0, 0, 1.5, 0, 0])
    state.trend.extend([state.twist * k for k in range(5)])
    console = Console(width=120, record=True, file=open(os.devnull, "w"))
    console.print(render(state))
    text = console.export_text()
    assert "10.000" in text and "deg/s" in text and "kappa 465.8" in text
    assert "latency 3.33 ms" in status_line(state)


def test_udp_source_end_to_end_on_loopback(tmp_path, monkeypatch):
    import threading

    from ldvtool.acquisition.udp import UdpSource

    port = _free_udp_port()
    rows = [(k / 1500.0, k % 6 + 1, 5.0 * (k % 6)) for k in range(300)]
    bound = threading.Event()
    open_socket = UdpSource.open

    def open_and_signal(self: UdpSource) -> None:
        open_socket(self)
        bound.set()

    # send once measure has bound the port, however slowly the command starts on a loaded
    # machine (probing the port by binding it would race with measure's own bind)
    monkeypatch.setattr(UdpSource, "open", open_and_signal)

    def send() -> None:
        if not bound.wait(120.0):
            return
        out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for k in range(0, 300, 50):
            out.sendto(_lines(rows[k : k + 50]).encode(), ("127.0.0.1", port))
        out.sendto(b"garbage\n", ("127.0.0.1", port))
        out.close()

    sender = threading.Thread(target=send)
    sender.start()
    tw = tmp_path / "tw.csv"
    res = _run("--source", f"udp:127.0.0.1:{port}", "--timeout", "1", "-o", str(tw))
    sender.join()
    assert res.exit_code == 0, res.output  # the sender went silent: the run ends normally
    assert "stopped (no data for 1 s): 300 samples -> 300 twists" in res.stdout
    assert f"twists: {tw} (300 rows)" in res.stdout
    live, _ = read_twist_table(tw)
    assert len(live) == 300 and live.ok[5:-5].all()


def test_simultaneous_rig_from_the_calibration(tmp_path):
    doc = yaml.safe_load(example_rig_path().read_text())
    doc["acquisition"] = {"mode": "simultaneous", "sample_rate_hz": 500.0}
    cal = tmp_path / "rig.yaml"
    cal.write_text(yaml.safe_dump(doc))
    res = _run("-c", str(cal), "--fast", "--duration", "0.2", "-q", "--json")
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["samples"] == 600 and out["estimates"] == 100 and out["not_estimated"] == 0
    assert out["latency"]["algorithmic_s"] == 0.0


def test_rig_that_cannot_sense_6_dof_is_refused(tmp_path):
    doc = yaml.safe_load(example_rig_path().read_text())
    for k in range(3, 6):  # three beams repeat the lines of the first three: rank(A) < 6
        doc["beams"][k]["origin"] = doc["beams"][k - 3]["origin"]
        doc["beams"][k]["direction"] = doc["beams"][k - 3]["direction"]
    cal = tmp_path / "rig.yaml"
    cal.write_text(yaml.safe_dump(doc))
    res = _run("-c", str(cal), "--fast", "--duration", "0.1", "-q")
    assert res.exit_code == 1
    assert "cannot sense 6 DOF" in _error_line(res)


# -- stopping while the source is silent ------------------------------------------------------
def _free_udp_port() -> int:
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = int(probe.getsockname()[1])
    probe.close()
    return port


def _poll(condition, proc: subprocess.Popen, what: str, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        if condition():
            return
        time.sleep(0.05)
    raise AssertionError(f"{what} did not happen within {timeout_s} s")


def _recorded_rows(path: Path) -> int:
    try:
        return len(read_recording(path, IDS)[0])
    except Exception:
        return -1


def _twist_rows(path: Path) -> int:
    try:
        return len(read_twist_table(path)[0])
    except Exception:
        return -1


@pytest.mark.parametrize(
    ("kind", "sig", "with_data"),
    [
        ("stdin", signal.SIGINT, True),
        ("stdin", signal.SIGTERM, False),
        ("udp", signal.SIGINT, False),
        ("udp", signal.SIGTERM, True),
    ],
)
def test_signals_stop_a_silent_source_at_once(tmp_path, kind, sig, with_data):
    """Ctrl-C / SIGTERM end the run cleanly while the source is silent (before the first
    sample, or after data flowed and stopped), long before its --timeout."""
    rec, tw = tmp_path / "rec.csv", tmp_path / "tw.csv"
    port = _free_udp_port()
    spec = "stdin" if kind == "stdin" else f"udp:127.0.0.1:{port}"
    # the files are created before the first sample when the estimator needs none: a rig
    # stating no rate and --max-gap (a stated rate is checked on the first samples)
    doc = yaml.safe_load(example_rig_path().read_text())
    doc.pop("acquisition")
    cal = tmp_path / "rig.yaml"
    cal.write_text(yaml.safe_dump(doc))
    args = ["-c", str(cal), "--max-gap", "0.01", "--source", spec, "--timeout", "600"]
    args += ["--record", str(rec), "-o", str(tw)]
    proc = subprocess.Popen(
        [*_ldvtool(), "measure", *args],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdin is not None
    text = "".join(f"{k / 1500.0!r},{k % 6 + 1},{k % 7 - 3.0!r}\n" for k in range(60))
    try:
        # the files are created once the signal handlers are in place and the source is open
        _poll(tw.exists, proc, "creating the twist file")
        if with_data:
            if kind == "stdin":
                proc.stdin.write(text)
                proc.stdin.flush()
            else:
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as out:
                    out.sendto(text.encode(), ("127.0.0.1", port))
            # the samples are recorded and processed (the twists they allow are written): the
            # source is now silent, waiting for more
            _poll(lambda: _recorded_rows(rec) == 60, proc, "recording the samples")
            _poll(lambda: _twist_rows(tw) == 55, proc, "writing the twists")
        proc.send_signal(sig)
        # stdin stays open (communicate would close it: an end of input); far less than
        # --timeout: before the fix this waited for the 600 s timeout
        proc.wait(timeout=60)
        out, err = proc.communicate()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    n = 60 if with_data else 0
    assert out.startswith(f"stopped (Ctrl-C or SIGTERM): {n} samples -> {n} twists"), out
    assert "error" not in err
    if n:
        samples, _ = read_recording(rec, IDS)
        live, _ = read_twist_table(tw)
        assert len(samples) == n and len(live) == n  # flushed, pending estimates written
    else:  # closed with their header, no rows
        assert rec.read_text().endswith("\nt_s,beam,velocity_mm_s,valid\n")
        assert tw.read_text().endswith(",ok,beams_used\n")


def test_run_measurement_stop_reaches_a_silent_source(rig):
    import threading

    from ldvtool.acquisition.run import Outputs, run_measurement
    from ldvtool.acquisition.stdin import StreamSource
    from ldvtool.core.estimators import make_estimator

    r, w = os.pipe()
    stop = threading.Event()
    try:
        os.write(w, _lines([(k / 1500.0, k % 6 + 1, 10.0) for k in range(30)]).encode())
        with os.fdopen(r, "rb", buffering=0) as stream:
            src = StreamSource(stream, timeout_s=600.0, block_s=0.01)
            est = make_estimator("interp", rig, rate_hz=1500.0)
            threading.Timer(0.3, stop.set).start()
            with src:
                summary = run_measurement(src, est, Outputs(), rig_ids=IDS, kappa=1.0, stop=stop)
    finally:
        os.close(w)
    assert summary.stop_reason == "stopped"
    assert summary.state.samples == 30 and summary.state.estimates == 30


# -- warm-up -----------------------------------------------------------------------------------
def _estimator(rig, name: str, gate: float | None = None, mode: str = "time-division"):
    from ldvtool.cli.estimator_options import check_estimator_options
    from ldvtool.core.estimators import build_estimator

    choice = check_estimator_options(name, None, 0.5, "ca", gate, False, live=True)
    rate = 1500.0 if mode == "time-division" else 250.0
    return build_estimator(choice, rig, mode, rate, 1.0, None)


def _sim_blocks(rig, mode: str = "time-division"):
    from ldvtool.acquisition.sim import SimSource
    from ldvtool.core.motion import make_motion
    from ldvtool.core.simulate import AcquisitionConfig

    acq = {"mode": mode, "slot_rate_hz": 1500.0, "sample_rate_hz": 250.0}
    config = AcquisitionConfig.from_acquisition(acq, noise_mm_s=1.0, dropout_rate_hz=3.0)
    src = SimSource(rig, make_motion("random", seed=7), config, seed=7, fast=True, duration_s=0.3)
    return list(src.blocks())


@pytest.mark.parametrize(
    ("name", "gate", "mode"),
    [
        ("interp", None, "time-division"),
        ("interp", 6.0, "time-division"),
        ("interp", None, "simultaneous"),
        ("kalman", None, "time-division"),
    ],
)
def test_warm_up_leaves_the_estimator_untouched(rig, name, gate, mode):
    from ldvtool.acquisition.run import warm_up

    blocks = _sim_blocks(rig, mode)
    warmed = _estimator(rig, name, gate, mode)
    assert warm_up(warmed)
    got = [warmed.update(b) for b in blocks] + [warmed.finish()]
    ref_est = _estimator(rig, name, gate, mode)
    ref = [ref_est.update(b) for b in blocks] + [ref_est.finish()]
    assert sum(len(s) for s in got) > 0
    for a, b in zip(got, ref, strict=True):  # the same twists, bit for bit
        np.testing.assert_array_equal(a.t_s, b.t_s)
        np.testing.assert_array_equal(a.ok, b.ok)
        np.testing.assert_array_equal(a.twist, b.twist)
    assert warmed.stats.estimates == ref_est.stats.estimates


class _FirstUseCost:
    """Stands for compilation on first use: the first ``update`` in the process (of any copy)
    advances the fake clock by 2 s; later calls take no time."""

    now: ClassVar[list[float]] = [0.0]
    compiled = False

    @classmethod
    def hit(cls) -> None:
        if not cls.compiled:
            cls.compiled = True
            cls.now[0] += 2.0


def _slow_first_use_estimator(rig):
    from ldvtool.core.streaming import InterpolationEstimator

    class Est(InterpolationEstimator):
        def update(self, block):
            _FirstUseCost.hit()
            return super().update(block)

    return Est(rig, rate_hz=1500.0)


def test_warm_up_keeps_first_use_cost_out_of_the_processing_delay(rig):
    from ldvtool.acquisition.run import Outputs, run_measurement, warm_up

    def run(est):
        from ldvtool.acquisition.sim import SimSource
        from ldvtool.core.motion import make_motion
        from ldvtool.core.simulate import AcquisitionConfig

        src = SimSource(rig, make_motion("static"), AcquisitionConfig(), fast=True, duration_s=0.1)
        with src:
            return run_measurement(
                src, est, Outputs(), rig_ids=IDS, kappa=1.0, clock=lambda: _FirstUseCost.now[0]
            )

    _FirstUseCost.compiled = False
    cold = run(_slow_first_use_estimator(rig))
    assert cold.delays_ms[0] == pytest.approx(2000.0)  # what the first block used to show
    _FirstUseCost.compiled = False
    est = _slow_first_use_estimator(rig)
    assert warm_up(est)
    warm = run(est)
    assert len(warm.delays_ms) == len(cold.delays_ms)
    assert warm.delays_ms.max() == 0.0 and warm.state.wall_s == 0.0
    assert warm.state.estimates == cold.state.estimates == 150


def test_measure_warms_the_estimator_before_opening_the_source(monkeypatch):
    import ldvtool.acquisition.run as run_mod
    from ldvtool.acquisition.sim import SimSource

    calls: list[str] = []
    real_warm_up, real_open = run_mod.warm_up, SimSource.open

    def warm_up(est):
        calls.append("warm up")
        return real_warm_up(est)

    def open_(self):
        calls.append("open source")
        real_open(self)

    monkeypatch.setattr(run_mod, "warm_up", warm_up)
    monkeypatch.setattr(SimSource, "open", open_)
    res = _run("--fast", "--duration", "0.1", "-q")
    assert res.exit_code == 0, res.output
    assert calls == ["warm up", "open source"]


def test_input_rate_of_a_steady_stream_is_exact():
    from ldvtool.acquisition.run import _Rate

    rate = _Rate()
    for k in range(1, 301):  # 15 samples every 10 ms: 1500 samples/s
        rate.add(k * 0.01, 15)
    assert rate.rate(3.0) == pytest.approx(1500.0)


@pytest.mark.parametrize("source", ["stdin", "udp"])
def test_input_with_nothing_valid_is_one_error_and_keeps_the_files(tmp_path, source):
    rec = tmp_path / "rec.csv"
    text = "garbage\n1,2\n0.1,1,nan\n"
    if source == "stdin":
        res = _run("--source", "stdin", "--record", str(rec), input=text)
        why = "3 line(s), all malformed"
    else:
        res = _run("--source", "udp:127.0.0.1:0", "--timeout", "0.3", "--record", str(rec))
        why = "no data for 0.3 s"
    assert res.exit_code == 1, res.output
    assert _error_line(res).startswith(f"error: {source}")
    assert _error_line(res).endswith(f": nothing valid arrived ({why}); no twist was estimated")
    assert "stopped (" in res.stdout  # the summary is printed first
    assert rec.read_text().splitlines()[-1] == "t_s,beam,velocity_mm_s,valid"  # kept, empty


def test_timeout_zero_or_inf_waits_forever_and_bad_values_are_refused():
    text = "".join(f"{k / 1500.0!r},{k % 6 + 1},1.0\n" for k in range(60))
    for value in ("0", "inf"):
        res = _run("--source", "stdin", "--timeout", value, "-q", "--json", input=text)
        assert res.exit_code == 0, res.output
        assert json.loads(res.stdout)["stop_reason"] == "end of input"
    for value in ("-1", "nan"):
        res = _run("--source", "stdin", "--timeout", value, input=text)
        assert res.exit_code == 1
        assert _error_line(res).startswith("error: --timeout must be a number of s >= 0")
    res = runner.invoke(app, ["measure", "--help"], terminal_width=200)
    assert "0 or inf: wait for data forever" in " ".join(res.stdout.split())


@pytest.mark.parametrize(
    ("text", "why"),
    [
        ("0.0,1,1.0\n0.001,2,1.0\n0.002,3,1.0\n", "only 3 of the rig's 6 beams had samples"),
        (
            "".join(f"{k / 1500.0!r},{k % 6 + 1},1.0\n" for k in range(6)),
            "all 6 beams had samples, but too few of them for one estimate"
            " (is the stated rate right?)",
        ),
    ],
)
def test_samples_but_no_twist_estimated_is_one_error_and_keeps_the_files(tmp_path, text, why):
    out = tmp_path / "twists.csv"
    n = len(text.splitlines())
    res = _run("--source", "stdin", "-o", str(out), input=text)
    assert res.exit_code == 1, res.output
    assert "stopped (" in res.stdout  # the summary is printed first
    assert f"twists: {out} ({n} rows)" in res.stdout
    assert _error_line(res) == f"error: stdin: no twist was estimated from {n} samples ({why})"
    rows = [ln for ln in out.read_text().splitlines() if not ln.startswith("#")]
    assert len(rows) == n + 1  # kept: the header and n rows without a twist
    res = _run("--source", "stdin", "-q", "--json", input=text)
    assert res.exit_code == 1
    assert json.loads(res.stdout)["estimates"] == n  # the --json summary comes first


def test_a_run_with_one_twist_estimated_exits_0():
    text = "".join(f"{k / 1500.0!r},{k % 6 + 1},1.0\n" for k in range(60))
    res = _run("--source", "stdin", "-q", "--json", input=text)
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["estimates"] > out["not_estimated"]


def test_sim_options_with_another_source_warn():
    text = "".join(f"{k / 1500.0!r},{k % 6 + 1},1.0\n" for k in range(60))
    sim = ["--pattern", "vx", "--noise", "5", "--seed", "4"]
    res = _run("--source", "stdin", "-q", *sim, input=text)
    assert res.exit_code == 0, res.output
    want = "warning: --pattern, --noise, --seed apply to --source sim; ignored by stdin"
    assert want in res.stderr.splitlines()
    res = _run("--source", "stdin", "-q", input=text)
    assert res.exit_code == 0, res.output
    assert "ignored" not in res.stderr


def test_stdin_at_a_rate_the_calibration_contradicts_gives_replays_twists(tmp_path):
    from ldvtool.core.samples import BeamSamples
    from ldvtool.io.recording import write_recording

    k = np.arange(3000)
    t, beam = k / 150, k % 6 + 1
    lines = "".join(f"{ti!r},{b},12.5\n" for ti, b in zip(t.tolist(), beam.tolist(), strict=True))
    rec = tmp_path / "samples.csv"
    write_recording(rec, BeamSamples(t, beam, np.full(3000, 12.5)), {})
    live_out, replay_out = tmp_path / "live.csv", tmp_path / "replay.csv"
    res = _run("--source", "stdin", "-q", "-o", str(live_out), input=lines)
    assert res.exit_code == 0, res.output
    want = (
        "the calibration states 1500 Hz (time-division) but the samples of each beam are "
        "40 ms apart: using 150 Hz"
    )
    assert f"warning: stdin: {want}" in res.stderr.splitlines()
    res = runner.invoke(
        app, ["replay", str(rec), "-c", str(example_rig_path()), "-o", str(replay_out)]
    )
    assert res.exit_code == 0, res.output
    assert f"warning: {rec}: {want}" in res.stderr.splitlines()
    live, live_md = read_twist_table(live_out)
    batch, _ = read_twist_table(replay_out)
    assert live_md["slot_rate_hz"] == pytest.approx(150.0, rel=1e-9)
    assert live.ok.sum() > 2900
    np.testing.assert_array_equal(live.t_s, batch.t_s)
    np.testing.assert_array_equal(live.ok, batch.ok)
    np.testing.assert_array_equal(live.twist, batch.twist)
