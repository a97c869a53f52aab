"""--estimator in replay and measure: the same samples give the same twists in both."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from ldvtool.cli.main import app
from ldvtool.core.model import DOF_COLUMNS
from ldvtool.io.examples import example_rig_path
from ldvtool.io.results import read_twist_table

runner = CliRunner()
RIG = str(example_rig_path())


@pytest.mark.parametrize(
    "args",
    [
        ["--estimator", "kalman"],
        ["--estimator", "interp", "--gate", "5"],
        ["--estimator", "kalman", "--model", "cv", "--bandwidth", "2", "--gate", "4"],
    ],
)
def test_measure_and_replay_agree_for_causal_estimators(tmp_path: Path, args: list[str]) -> None:
    rec, live = tmp_path / "rec.h5", tmp_path / "live.csv"
    common = [*args, "--beam-noise", "1.0", "--covariance"]
    res = runner.invoke(
        app,
        ["measure", "-c", RIG, "--fast", "--duration", "2", "--noise", "1", "--dropout-rate", "2",
         "--record", str(rec), "-o", str(live), "--quiet", *common],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    off = tmp_path / "off.csv"
    res = runner.invoke(app, ["replay", str(rec), "-c", RIG, "-o", str(off), "--json", *common])
    assert res.exit_code == 0, res.output
    a, _ = read_twist_table(live)
    b, _md = read_twist_table(off)
    assert len(a) == len(b) > 2000
    np.testing.assert_array_equal(a.t_s, b.t_s)
    np.testing.assert_array_equal(np.isnan(a.twist), np.isnan(b.twist))
    np.testing.assert_array_equal(np.nan_to_num(a.twist), np.nan_to_num(b.twist))
    out = json.loads(res.stdout)
    assert out["estimator"]["estimator"] == args[1]
    assert out["latency_slots"] == (0 if args[1] == "kalman" else 5)


def test_smoother_replay_writes_sigma_columns_and_refuses_live(tmp_path: Path) -> None:
    rec, truth = tmp_path / "rec.csv", tmp_path / "truth.csv"
    res = runner.invoke(
        app,
        ["simulate", "recording", "-c", RIG, "--pattern", "wz", "--duration", "3", "--noise", "1",
         "-o", str(rec), "--truth", str(truth)],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    errors = {}
    for est in ("interp", "kalman", "smoother"):
        out = tmp_path / f"{est}.csv"
        res = runner.invoke(
            app,
            ["replay", str(rec), "-c", RIG, "-o", str(out), "--truth", str(truth), "--estimator",
             est, "--covariance", "--json"],
        )  # fmt: skip
        assert res.exit_code == 0, res.output
        data = json.loads(res.stdout)
        errors[est] = data["metrics"]["errors"]["vx"]["rms_mm_s"]
        header = next(ln for ln in out.read_text().splitlines() if not ln.startswith("#"))
        columns = header.split(",")
        # the noise's 1-sigma per DOF, then the calibration's and the total (docs/formats.md)
        for part in ("sigma", "sigma_cal", "sigma_total"):
            wanted = [f"{part}_{c}" for c in DOF_COLUMNS]
            at = columns.index(wanted[0])
            assert columns[at : at + 6] == wanted
    assert errors["smoother"] < errors["kalman"] < errors["interp"]
    res = runner.invoke(
        app, ["measure", "-c", RIG, "--fast", "--duration", "1", "--estimator", "smoother"]
    )
    assert res.exit_code == 1 and "use it with replay" in res.stderr


@pytest.mark.parametrize(
    ("args", "text"),
    [
        (["--estimator", "magic"], "--estimator must be one of"),
        (["--beam-noise", "-1"], "--beam-noise"),
        (["--bandwidth", "0"], "--bandwidth"),
        (["--model", "xx"], "--model must be one of ca, cv"),
        (["--gate", "0"], "--gate"),
    ],
)
def test_bad_estimator_options(tmp_path: Path, args: list[str], text: str) -> None:
    rec = tmp_path / "rec.csv"
    runner.invoke(app, ["simulate", "recording", "-c", RIG, "--duration", "0.2", "-o", str(rec)])
    out = tmp_path / "o.csv"
    res = runner.invoke(app, ["replay", str(rec), "-c", RIG, "-o", str(out), *args])
    assert res.exit_code == 1
    assert res.stderr.startswith("error: ") and text in res.stderr
    assert not out.exists()


@pytest.mark.parametrize(
    ("option", "line"),
    [
        ("--pose-out", "error: {p}: is a folder; --pose-out expects a file"),
        ("--plot", "error: {p}: is a folder; --plot expects a file"),
        ("--chunk-rows", "error: --chunk-rows must be positive, got 0"),
    ],
)
def test_replay_folder_for_a_file_is_one_error_line(tmp_path: Path, option: str, line: str) -> None:
    rec = tmp_path / "rec.csv"
    runner.invoke(app, ["simulate", "recording", "-c", RIG, "--duration", "0.2", "-o", str(rec)])
    folder = tmp_path / ("dir.tum" if option == "--pose-out" else "figdir.png")
    folder.mkdir()
    value = "0" if option == "--chunk-rows" else str(folder)
    out = tmp_path / "o.csv"
    res = runner.invoke(app, ["replay", str(rec), "-c", RIG, "-o", str(out), option, value])
    assert res.exit_code == 1, res.output
    assert res.stderr.strip().splitlines() == [line.format(p=folder)]
    assert not out.exists()


@pytest.mark.parametrize(
    ("args", "line"),
    [
        (["--model", "cv"], "warning: --model applies to kalman and smoother; ignored by interp"),
        (
            ["--bandwidth", "3"],
            "warning: --bandwidth applies to kalman and smoother; ignored by interp",
        ),
        (
            ["--model", "ca", "--bandwidth", "0.5"],
            "warning: --model and --bandwidth apply to kalman and smoother; ignored by interp",
        ),
    ],
)
def test_kalman_options_with_interp_warn(tmp_path: Path, args: list[str], line: str) -> None:
    rec = tmp_path / "rec.csv"
    runner.invoke(app, ["simulate", "recording", "-c", RIG, "--duration", "0.2", "-o", str(rec)])
    out = tmp_path / "o.csv"
    res = runner.invoke(app, ["replay", str(rec), "-c", RIG, "-o", str(out), "-q", *args])
    assert res.exit_code == 0, res.output
    assert line in res.stderr.splitlines()
    res = runner.invoke(app, ["measure", "-c", RIG, "--fast", "--duration", "0.2", "-q", *args])
    assert res.exit_code == 0, res.output
    assert line in res.stderr.splitlines()
    kalman = ["--force", "--estimator", "kalman", *args]
    res = runner.invoke(app, ["replay", str(rec), "-c", RIG, "-o", str(out), "-q", *kalman])
    assert res.exit_code == 0, res.output
    assert "ignored" not in res.stderr
