"""The acquisition model: block-wise determinism, scan order, noise, dropouts, calibration error."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
from conftest import make_random_rig
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from ldvtool.cli.main import app
from ldvtool.core.model import beam_velocities
from ldvtool.core.motion import make_motion
from ldvtool.core.simulate import PAGE_SAMPLES, AcquisitionConfig, Simulator, perturb_rig


def _sim(seed, mode="time-division", **kw):
    rng = np.random.default_rng(seed)
    rig = make_random_rig(rng, beams_per_viewpoint=int(rng.integers(2, 4)))
    motion = make_motion("random", seed=seed, origin_mm=rig.origin_mm)
    cfg = AcquisitionConfig(mode=mode, slot_rate_hz=3000.0, sample_rate_hz=500.0, **kw)
    return rig, motion, Simulator(rig, motion, cfg, seed=seed)


@settings(max_examples=10, deadline=None)
@given(
    st.integers(0, 10_000),
    st.sampled_from(["time-division", "simultaneous"]),
    st.lists(st.floats(0.0, 12.0), min_size=1, max_size=5),
)
def test_blocks_tile_the_recording_exactly(seed, mode, cuts):
    _, _, sim = _sim(
        seed, mode, noise_mm_s=1.0, jitter_s=1e-5, dropout_rate_hz=3.0, dropout_detected=0.5
    )
    edges = [0.0, *sorted(cuts), 12.0]
    whole = sim.generate(0.0, 12.0)
    fresh = Simulator(sim.rig, sim.motion, sim.config, seed=sim.seed)
    parts = [fresh.generate(a, b) for a, b in itertools.pairwise(edges)]
    joined = type(whole).concatenate(parts)
    for name in ("t_s", "beam", "velocity_mm_s", "valid"):
        np.testing.assert_array_equal(getattr(joined, name), getattr(whole, name))
    assert len(whole) > 2 * PAGE_SAMPLES  # the test spans several random pages


def test_time_division_follows_the_scan_order_and_slot_times():
    for seed in range(5):
        rig, motion, sim = _sim(seed, settle_s=1e-4)
        s = sim.generate(0.0, 0.1)
        n = rig.n_beams
        k = np.arange(len(s))
        np.testing.assert_array_equal(s.beam, np.asarray(rig.ids)[k % n])
        np.testing.assert_allclose(s.t_s, k / 3000.0 + 1e-4)
        # noise-free: exactly what the beams see of the true twist at the sample time
        A = rig.matrix()
        X = motion.twist_at(s.t_s, rig.origin_mm)
        expect = np.einsum("mj,mj->m", A[k % n], X)
        np.testing.assert_allclose(s.velocity_mm_s, expect, rtol=1e-12, atol=1e-9)


def test_simultaneous_samples_every_beam_at_each_instant():
    rig, motion, sim = _sim(1, "simultaneous")
    s = sim.generate(0.0, 0.05)
    n = rig.n_beams
    assert len(s) == 25 * n
    t = s.t_s.reshape(-1, n)
    assert np.all(t == t[:, :1])
    np.testing.assert_allclose(
        s.velocity_mm_s.reshape(-1, n),
        beam_velocities(rig.matrix(), motion.twist_at(t[:, 0], rig.origin_mm)),
        atol=1e-9,
    )


def test_noise_has_the_configured_spread_per_beam():
    rig, motion, _ = _sim(2)
    sigma = np.linspace(0.5, 2.0, rig.n_beams)
    clean = Simulator(rig, motion, AcquisitionConfig(slot_rate_hz=3000.0), seed=4)
    noisy = Simulator(rig, motion, AcquisitionConfig(slot_rate_hz=3000.0, noise_mm_s=sigma), seed=4)
    a, b = clean.generate(0, 20), noisy.generate(0, 20)
    d = b.velocity_mm_s - a.velocity_mm_s
    for i, beam in enumerate(rig.ids):
        e = d[a.beam == beam]
        assert abs(np.std(e) / sigma[i] - 1) < 0.05
        assert abs(np.mean(e)) < 4 * sigma[i] / np.sqrt(len(e))


def test_dropouts_come_in_bursts_flagged_as_configured():
    for detected in (1.0, 0.0):
        rig, _, sim = _sim(
            3, dropout_rate_hz=4.0, dropout_mean_samples=3.0, dropout_detected=detected
        )
        s = sim.generate(0, 30)
        clean = Simulator(sim.rig, sim.motion, AcquisitionConfig(slot_rate_hz=3000.0), seed=3)
        spikes = s.velocity_mm_s != clean.generate(0, 30).velocity_mm_s
        rate = spikes.sum() / rig.n_beams / 30 / 3.0  # bursts per second per beam, roughly
        assert 2.0 < rate < 6.0
        if detected == 1.0:
            np.testing.assert_array_equal(~s.valid, spikes)
        else:
            assert s.valid.all()


def test_calibration_error_changes_the_measurements_not_the_rig():
    rig, motion, _ = _sim(5)
    true_rig = perturb_rig(rig, seed=1, angle_sigma_rad=np.radians(0.2), offset_sigma_mm=1.0)
    assert true_rig.ids == rig.ids
    angles = np.degrees(np.arccos(np.clip(np.sum(true_rig.directions * rig.directions, 1), -1, 1)))
    assert 0 < angles.max() < 2.0
    cfg = AcquisitionConfig(slot_rate_hz=3000.0)
    a = Simulator(rig, motion, cfg).generate(0, 1)
    b = Simulator(rig, motion, cfg, true_rig=true_rig).generate(0, 1)
    assert not np.allclose(a.velocity_mm_s, b.velocity_mm_s)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"mode": "scan"}, "mode"),
        ({"slot_rate_hz": 0.0}, "slot_rate_hz"),
        ({"settle_s": 1.0}, "settle_s"),
        ({"noise_mm_s": -1.0}, "noise"),
        ({"dropout_detected": 2.0}, "dropout_detected"),
    ],
)
def test_bad_settings_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        AcquisitionConfig(**kwargs)


# --- the command line ---------------------------------------------------------------------

runner = CliRunner()


def _one_error(res) -> str:
    assert res.exit_code == 1, res.output
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    assert "Traceback" not in res.output and "Warning" not in res.output
    return lines[0]


@pytest.mark.parametrize(
    "args,line",
    [
        (["--seed", "-1"], "error: --seed must be >= 0, got -1"),
        (
            ["--pattern", "rotate-z", "--rate", "nan"],
            "error: --rate must be a finite number of deg/s, got nan",
        ),
        (
            ["--pattern", "translate-z", "--speed", "inf"],
            "error: --speed must be a finite number of mm/s, got inf",
        ),
        (["--scale", "nan"], "error: --scale must be a non-negative number, got nan"),
        (
            ["--scale", "1e300"],
            "error: the motion overflows with --pattern wx and --scale 1e+300: at most 1e+06 "
            "rad/s and 1e+09 mm/s can be simulated",
        ),
        (
            ["--pattern", "translate-z", "--speed", "1e12"],
            "error: the motion reaches 0 rad/s and 1e+12 mm/s with --pattern translate-z and "
            "--speed 1e+12 mm/s: at most 1e+06 rad/s and 1e+09 mm/s can be simulated",
        ),
        (["--mode", "foo"], "error: --mode must be one of time-division, simultaneous, got 'foo'"),
        (
            ["--mode", "time-division", "--sample-rate", "100"],
            "error: --sample-rate applies to --mode simultaneous only; this recording is "
            "time-division: give --slot-rate, or --mode simultaneous",
        ),
        (
            ["--mode", "simultaneous", "--settle", "0.0001"],
            "error: --settle applies to --mode time-division only; this recording is "
            "simultaneous: give --sample-rate, or --mode time-division",
        ),
    ],
)
def test_recording_bad_options_write_nothing(tmp_path: Path, args: list[str], line: str) -> None:
    out = tmp_path / "rec.csv"
    res = runner.invoke(app, ["simulate", "recording", "-o", str(out), "-d", "0.2", *args])
    assert _one_error(res) == line
    assert list(tmp_path.iterdir()) == []


def test_recording_sample_rate_with_the_calibrations_time_division(tmp_path: Path) -> None:
    from ldvtool.io.examples import example_rig_path

    res = runner.invoke(
        app,
        [
            "simulate",
            "recording",
            "-c",
            str(example_rig_path()),
            "-o",
            str(tmp_path / "r.csv"),
            "--sample-rate",
            "100",
        ],
    )
    assert "--sample-rate applies to --mode simultaneous only" in _one_error(res)


def test_recording_truth_in_a_missing_folder_fails_first(tmp_path: Path) -> None:
    truth = tmp_path / "missing" / "t.csv"
    res = runner.invoke(
        app, ["simulate", "recording", "-o", str(tmp_path / "r.csv"), "--truth", str(truth)]
    )
    assert _one_error(res) == f"error: {truth}: cannot write: folder {truth.parent} does not exist"
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "args,line",
    [
        (["--seed", "-1"], "error: --seed must be >= 0, got -1"),
        (["--depth-range", "0"], "error: --depth-range must be a positive number of mm, got 0.0"),
        (["--depth-range", "-5"], "error: --depth-range must be a positive number of mm, got -5.0"),
    ],
)
def test_calibration_dataset_bad_options(tmp_path: Path, args: list[str], line: str) -> None:
    res = runner.invoke(app, ["simulate", "calibration", "-o", str(tmp_path / "dsB"), *args])
    assert _one_error(res) == line
    assert not (tmp_path / "dsB").exists()


def test_sigterm_leaves_no_temporary_file_and_too_much_memory_is_one_line(tmp_path: Path):
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "big.csv"
    proc = subprocess.Popen(
        [sys.executable, "-m", "ldvtool", "simulate", "recording", "-o", str(out), "--duration",
         "100000", "-q"],
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        while not list(tmp_path.glob(".big.csv.*")) and time.monotonic() < deadline:
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.05)
        assert list(tmp_path.glob(".big.csv.*")), "the write never started"
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert err.strip().splitlines()[-1] == "error: terminated (SIGTERM)"
    assert list(tmp_path.iterdir()) == []
    res = runner.invoke(
        app, ["simulate", "frames", "-o", str(tmp_path / "f"), "--duration", "1e12", "-q"]
    )
    assert res.exit_code == 1
    assert _one_error(res).startswith("error: not enough memory: Unable to allocate")
    assert not (tmp_path / "f").exists()


def test_dataset_folders_follow_the_umask(tmp_path: Path) -> None:
    import os

    old = os.umask(0o022)
    try:
        for cmd in (["calibration", "--poses", "2", "--intrinsic-views", "0", "--workers", "1"],
                    ["frames", "--duration", "0.02", "--fps", "100"]):  # fmt: skip
            out = tmp_path / cmd[0]
            res = runner.invoke(app, ["simulate", *cmd, "-o", str(out), "--size", "320x256", "-q"])
            assert res.exit_code == 0, res.output
            assert out.stat().st_mode & 0o777 == 0o755
    finally:
        os.umask(old)


def test_ctrl_c_stops_simulate_calibration_at_once(tmp_path: Path) -> None:
    from test_calib_cli import interrupt_after_start

    out = tmp_path / "ds"

    def started() -> bool:  # the first image is written in the staging folder
        return any(tmp_path.glob(".ds.*/beam_*/*.png")) or any(tmp_path.glob(".ds.*/*/*.png"))

    seconds, err, status = interrupt_after_start(
        ["simulate", "calibration", "-o", str(out), "--poses", "20", "--workers", "2", "-q"],
        started,
    )
    assert status == 130, err
    assert err.strip().splitlines() == ["error: interrupted"]
    assert seconds < 1.5
    assert list(tmp_path.iterdir()) == []


_SMALL_DS = ["--poses", "2", "--intrinsic-views", "0", "--size", "320x256", "-q"]


def _tree(root: Path) -> dict[str, bytes | None]:
    return {
        str(p.relative_to(root)): (p.read_bytes() if p.is_file() else None)
        for p in sorted(root.rglob("*"))
    }


def test_force_replaces_only_a_calibration_dataset(tmp_path: Path) -> None:
    ds = tmp_path / "ds"
    args = ["simulate", "calibration", "-o", str(ds), *_SMALL_DS]
    assert runner.invoke(app, args).exit_code == 0
    res = runner.invoke(app, [*args, "--force", "--seed", "1"])
    assert res.exit_code == 0, res.output
    precious = tmp_path / "precious"
    (precious / "sub").mkdir(parents=True)
    (precious / "notes.txt").write_text("x\n")
    (ds / "beam_1" / "mine.txt").write_text("y\n")
    before = _tree(tmp_path)
    res = runner.invoke(
        app, ["simulate", "calibration", "-o", str(precious), *_SMALL_DS, "--force"]
    )
    assert _one_error(res) == (
        f"error: {precious}: not a calibration dataset (holds notes.txt, sub/): "
        "refusing to replace it"
    )
    res = runner.invoke(app, [*args, "--force"])
    assert "not a calibration dataset (holds beam_1/mine.txt)" in _one_error(res)
    assert _tree(tmp_path) == before


@pytest.mark.parametrize("out", [".", "..", "/"])
@pytest.mark.parametrize("command", ["calibration", "frames"])
def test_the_working_folder_and_its_ancestors_are_never_replaced(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, out: str, command: str
) -> None:
    work = tmp_path / "a" / "work"
    work.mkdir(parents=True)
    if command == "frames" and out == "..":
        (tmp_path / "a" / "other").mkdir()
    monkeypatch.chdir(work)
    extra = _SMALL_DS if command == "calibration" else ["--duration", "0.04", "--fps", "50"]
    before = _tree(tmp_path)
    res = runner.invoke(app, ["simulate", command, "-o", out, *extra, "--force"])
    assert _one_error(res) == (
        f"error: {out}: is the working folder or holds it: refusing to replace it"
    )
    assert _tree(tmp_path) == before


def test_a_dataset_holding_the_calibration_read_is_never_replaced(tmp_path: Path) -> None:
    ds = tmp_path / "ds"
    assert runner.invoke(app, ["simulate", "calibration", "-o", str(ds), *_SMALL_DS]).exit_code == 0
    p2 = tmp_path / "p2"
    p2.mkdir()
    (p2 / "rig.yaml").write_bytes((ds / "truth" / "rig.yaml").read_bytes())
    before = _tree(tmp_path)
    for rig, out in ((ds / "truth" / "rig.yaml", ds), (p2 / "rig.yaml", p2)):
        res = runner.invoke(
            app, ["simulate", "calibration", "-c", str(rig), "-o", str(out), *_SMALL_DS, "--force"]
        )
        assert _one_error(res) == (
            f"error: {out}: holds the calibration {rig}, read by this command: "
            "refusing to replace it"
        )
    assert _tree(tmp_path) == before
