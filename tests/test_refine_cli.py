"""``ldvtool refine`` end to end on a simulated recording with a perturbed calibration."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from ldvtool.cli.main import app
from ldvtool.core.metrics import truth_at
from ldvtool.core.samples import TwistSeries
from ldvtool.io.calibration import load_calibration
from ldvtool.io.examples import example_rig_path
from ldvtool.io.results import read_twist_table, write_twist_table

runner = CliRunner()
RIG = str(example_rig_path())


def make_reference(truth: Path, out: Path, lag_s: float, seed: int = 1) -> None:
    tr, _ = read_twist_table(truth)
    t = np.arange(0.02, tr.t_s[-1] - 0.02, 1 / 500)
    rng = np.random.default_rng(seed)
    noise = rng.normal(0, 1, (len(t), 6)) * np.array([1e-3] * 3 + [0.3] * 3)
    write_twist_table(out, TwistSeries(t, truth_at(tr, t + lag_s) + noise, tr.origin_mm))


def test_refine_halves_the_held_out_error_and_writes_the_rig(tmp_path: Path) -> None:
    rec, truth, ref = tmp_path / "rec.h5", tmp_path / "truth.csv", tmp_path / "ref.csv"
    res = runner.invoke(
        app,
        ["simulate", "recording", "-c", RIG, "--pattern", "random", "--duration", "10",
         "--noise", "0.5", "--beam-error-deg", "0.2", "--beam-error-mm", "1", "--seed", "3",
         "-o", str(rec), "--truth", str(truth)],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    make_reference(truth, ref, 0.007)
    out = tmp_path / "refined.yaml"
    res = runner.invoke(
        app,
        ["refine", "-c", RIG, "--recording", str(rec), "--reference", str(ref), "-o", str(out),
         "--json"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert abs(data["time_offset_s"] - 0.007) < 0.002  # within one frame at 500 fps
    before = np.array(list(data["holdout_rms_before"].values()))
    after = np.array(list(data["holdout_rms_after"].values()))
    assert np.all(after <= 0.5 * before)
    cal = load_calibration(out)
    assert cal.document["provenance"]["details"]["refined_against"] == str(ref)
    assert len(data["beams"]) == 6
    assert data["warnings"] == []
    for beam, shown in zip(cal.rig.beams, data["beams"], strict=True):
        stats = beam.extra["refined"]
        assert stats["against"] == str(ref)
        assert stats["direction_change_deg"] == shown["direction_change_deg"]
        assert 0 < stats["direction_sigma_deg"] < 0.1 and 0 < stats["position_sigma_mm"] < 5


def test_refine_warns_of_lines_it_pins_worse_and_of_larger_held_out_errors() -> None:
    from types import SimpleNamespace

    from ldvtool.cli.refine_cmd import refine_warnings
    from ldvtool.core.model import Beam

    rig = load_calibration(RIG).rig
    priors = [0.01, 0.05, None, 0.01, 0.05, 0.05]  # chessboard 1-sigma, deg (beam 3: none)
    rig = rig.with_beams(
        [
            Beam(
                b.id,
                b.origin_mm,
                b.direction,
                {} if p is None else {"fit": {"direction_sigma_deg": p}},
            )
            for b, p in zip(rig.beams, priors, strict=True)
        ]
    )
    sigma = np.zeros((6, 4))
    sigma[:, :2] = np.radians(0.02) / np.sqrt(2)  # refined: 0.02 deg for every beam
    before = np.array([0.01, 0.01, 0.01, 1.0, 1.0, 1.0])
    res = SimpleNamespace(theta_sigma=sigma, rms_before=before, rms_after=0.5 * before)
    assert refine_warnings(rig, res) == [
        "the motion determines these directions less well than the chessboard did: "
        "beam 1 +/- 0.02 deg against 0.01 deg; beam 4 +/- 0.02 deg against 0.01 deg "
        "(a longer recording, or more rotation about every axis, pins them better)"
    ]
    res.rms_after = before * np.array([0.5, 0.5, 0.5, 0.5, 0.5, 2.0])
    first = refine_warnings(rig, res)[0]
    assert "larger held-out errors than the calibration in vz 1 -> 2 mm/s:" in first


def test_short_streams_search_a_shorter_offset_by_default(tmp_path: Path) -> None:
    """4 s of recording: the default search (1 s) shrinks to a fifth of the overlap, while an
    explicit --max-offset that the overlap cannot hold is refused, naming the file."""
    rec, truth, ref = tmp_path / "rec.h5", tmp_path / "truth.csv", tmp_path / "ref.csv"
    res = runner.invoke(
        app,
        ["simulate", "recording", "-c", RIG, "--pattern", "random", "--duration", "4",
         "--noise", "0.5", "--seed", "5", "-o", str(rec), "--truth", str(truth), "-q"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    make_reference(truth, ref, 0.004)
    res = runner.invoke(
        app, ["refine", "-c", RIG, "--recording", str(rec), "--reference", str(ref), "--dry-run",
              "--json"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert abs(json.loads(res.stdout)["time_offset_s"] - 0.004) < 0.002
    res = runner.invoke(
        app, ["refine", "-c", RIG, "--recording", str(rec), "--reference", str(ref), "--dry-run",
              "--max-offset", "1"],
    )  # fmt: skip
    assert res.exit_code == 1
    assert f"error: {ref}: the streams overlap" in res.stderr and "up to 1.0 s" in res.stderr


def test_refine_bad_inputs(tmp_path: Path) -> None:
    rec, truth, ref = tmp_path / "rec.csv", tmp_path / "truth.csv", tmp_path / "ref.csv"
    runner.invoke(
        app,
        ["simulate", "recording", "-c", RIG, "--duration", "3", "-o", str(rec), "--truth",
         str(truth)],
    )  # fmt: skip
    tr, _ = read_twist_table(truth)
    write_twist_table(ref, TwistSeries(tr.t_s + 100.0, tr.twist, tr.origin_mm))
    before = Path(RIG).read_bytes()
    res = runner.invoke(
        app, ["refine", "-c", RIG, "--recording", str(rec), "--reference", str(ref)]
    )
    assert res.exit_code == 1 and "does not overlap the recording" in res.stderr
    assert Path(RIG).read_bytes() == before


def test_replay_against_a_reference_finds_its_clock_offset(tmp_path: Path) -> None:
    rec, truth, ref = tmp_path / "rec.csv", tmp_path / "truth.csv", tmp_path / "ref.csv"
    res = runner.invoke(
        app,
        ["simulate", "recording", "-c", RIG, "--pattern", "random", "--duration", "8",
         "--noise", "0.5", "-o", str(rec), "--truth", str(truth)],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    make_reference(truth, ref, -0.012)
    out = tmp_path / "tw.csv"
    res = runner.invoke(
        app, ["replay", str(rec), "-c", RIG, "-o", str(out), "--reference", str(ref), "--json"]
    )
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert abs(data["reference"]["offset_s"] + 0.012) < 0.002  # within one 500 fps frame
    assert data["metrics"]["errors"]["wx"]["rms_deg_s"] < 1.0
    res = runner.invoke(
        app,
        ["replay", str(rec), "-c", RIG, "-o", str(out), "--reference", str(ref), "--truth",
         str(truth)],
    )  # fmt: skip
    assert res.exit_code == 1 and "not both" in res.stderr
    tr, _ = read_twist_table(truth)
    far = tmp_path / "far.csv"
    write_twist_table(far, TwistSeries(tr.t_s + 100.0, tr.twist, tr.origin_mm))
    out2 = tmp_path / "tw2.csv"
    res = runner.invoke(
        app, ["replay", str(rec), "-c", RIG, "-o", str(out2), "--reference", str(far)]
    )
    assert res.exit_code == 1 and "does not overlap" in res.stderr
    assert not out2.exists()


def test_refine_smooths_the_beams_like_the_reference(tmp_path: Path) -> None:
    """A reference that states its fitting window (as ldvtool track writes it): the beams are
    smoothed alike, and the fit halves the held-out error and finds the clock offset."""
    from ldvtool.core.reference import derivative_fit_weights

    rec, truth, ref = tmp_path / "rec.h5", tmp_path / "truth.csv", tmp_path / "ref.csv"
    res = runner.invoke(
        app,
        ["simulate", "recording", "-c", RIG, "--pattern", "random", "--duration", "8",
         "--noise", "1", "--beam-error-deg", "0.2", "--beam-error-mm", "1", "--seed", "5",
         "-o", str(rec), "--truth", str(truth)],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    tr, _ = read_twist_table(truth)
    window, lag = 0.2, -0.004
    t = np.arange(0.2, tr.t_s[-1] - 0.2, 1 / 500)
    u = np.linspace(-window / 2, window / 2, 401)
    k = derivative_fit_weights(u, window, 3) * (u[1] - u[0])
    grid = ((t + lag)[:, None] + u).ravel()
    smooth = np.einsum("j,kjd->kd", k, truth_at(tr, grid).reshape(len(t), len(u), 6))
    noise = np.random.default_rng(2).normal(0, 1, (len(t), 6)) * np.array([2e-4] * 3 + [0.1] * 3)
    write_twist_table(
        ref, TwistSeries(t, smooth + noise, tr.origin_mm), {"window_s": window, "polyorder": 3}
    )
    res = runner.invoke(
        app, ["refine", "-c", RIG, "--recording", str(rec), "--reference", str(ref), "--json",
              "--dry-run"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert data["window_s"] == window and data["polyorder"] == 3 and data["written"] is None
    assert abs(data["time_offset_s"] - lag) < 0.002  # within one frame at 500 fps
    assert data["time_offset_sigma_s"] > 0
    before = np.array(list(data["holdout_rms_before"].values()))
    after = np.array(list(data["holdout_rms_after"].values()))
    assert np.all(after <= 0.5 * before)
    for bad in (["--window", "-1"], ["--polyorder", "0"]):
        res = runner.invoke(
            app, ["refine", "-c", RIG, "--recording", str(rec), "--reference", str(ref), *bad]
        )
        assert res.exit_code == 1 and res.stderr.count("error:") == 1
