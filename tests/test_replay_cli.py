"""`ldvtool simulate recording` and `ldvtool replay` through the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from ldvtool.cli.main import app
from ldvtool.core.solver import predicted_sigma
from ldvtool.io.calibration import load_calibration
from ldvtool.io.examples import example_rig_path
from ldvtool.io.results import read_twist_table

runner = CliRunner()
RIG = str(example_rig_path())


def _simulate(tmp_path: Path, *args: str, ext: str = ".csv") -> tuple[Path, Path]:
    rec, truth = tmp_path / f"rec{ext}", tmp_path / f"truth{ext}"
    res = runner.invoke(
        app,
        ["simulate", "recording", "-c", RIG, "-o", str(rec), "--truth", str(truth), *args],
    )
    assert res.exit_code == 0, res.output
    return rec, truth


@pytest.mark.parametrize("ext", [".csv", ".h5"])
def test_simulate_then_replay_with_truth_and_json(tmp_path, ext):
    rec, truth = _simulate(
        tmp_path,
        "--pattern",
        "vy",
        "--duration",
        "3",
        "--noise",
        "0.5",
        "--seed",
        "2",
        "--mode",
        "simultaneous",
        "--sample-rate",
        "500",
        ext=ext,
    )
    twist = tmp_path / f"twist{ext}"
    res = runner.invoke(
        app,
        [
            "replay",
            str(rec),
            "-c",
            RIG,
            "-o",
            str(twist),
            "--truth",
            str(truth),
            "--pose-out",
            str(tmp_path / "pose.tum"),
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["samples"] == 1500 * 6 and out["twists"] == 1500 and out["flagged"] == 0
    assert out["latency_slots"] == 0 and out["mode"] == "simultaneous"
    sigma = predicted_sigma(load_calibration(Path(RIG)).rig.matrix(), 0.5)
    errs = out["metrics"]["errors"]
    for k, name in enumerate(("wx", "wy", "wz", "vx", "vy", "vz")):
        key = "std_rad_s" if k < 3 else "std_mm_s"
        assert 0.85 < errs[name][key] / sigma[k] < 1.15
    series, md = read_twist_table(twist)
    assert len(series) == 1500 and md["latency_slots"] == 0
    assert (tmp_path / "pose.tum").is_file()


def test_time_division_replay_states_latency_and_plots(tmp_path):
    rec, truth = _simulate(tmp_path, "--pattern", "wz", "--duration", "2")
    fig = tmp_path / "fig.png"
    res = runner.invoke(
        app,
        [
            "replay",
            str(rec),
            "-c",
            RIG,
            "-o",
            str(tmp_path / "t.csv"),
            "--truth",
            str(truth),
            "--plot",
            str(fig),
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["latency_slots"] == 5 and abs(out["latency_s"] - 5 / 1500) < 1e-12
    assert out["flagged"] == 10  # first and last five rows
    assert out["metrics"]["errors"]["wz"]["rms_deg_s"] < 0.05  # interpolation error only
    assert fig.stat().st_size > 10_000
    assert fig.read_bytes()[:4] == b"\x89PNG"


BAD_ROWS = {
    "empty.csv": ("", "empty file"),
    "cols.csv": ("t_s,velocity_mm_s\n0.1,2\n", "lacks column(s) beam"),
    "text.csv": ("t_s,beam,velocity_mm_s\n0.1,1,x\n", "row 1 (line 2): velocity_mm_s: 'x'"),
    "nan.csv": ("t_s,beam,velocity_mm_s\n0.1,1,nan\n", "row 1 (line 2): velocity_mm_s is nan"),
    "back.csv": (
        "t_s,beam,velocity_mm_s\n0.1,1,1\n0.0,2,1\n",
        "row 2 (line 3): t_s goes backwards",
    ),
    "id.csv": ("t_s,beam,velocity_mm_s\n0.1,1,1\n0.2,8,1\n", "row 2 (line 3): beam 8 is not in"),
    "rig.csv": (
        "# beam_ids: [1, 2, 3, 4, 5, 6, 7]\nt_s,beam,velocity_mm_s\n0.1,1,1\n",
        "do not match the calibration",
    ),
}


@pytest.mark.parametrize("name", sorted(BAD_ROWS))
def test_bad_recordings_give_one_error_line_and_no_output(tmp_path, name):
    text, problem = BAD_ROWS[name]
    rec = tmp_path / name
    rec.write_text(text)
    out = tmp_path / "twist.csv"
    res = runner.invoke(app, ["replay", str(rec), "-c", RIG, "-o", str(out)])
    assert res.exit_code == 1
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"error: {rec}: "), res.stderr
    assert problem in lines[0]
    assert list(tmp_path.iterdir()) == [rec]


def test_bad_row_deep_in_a_long_recording_leaves_no_partial_output(tmp_path):
    rec, _ = _simulate(tmp_path, "--duration", "4")
    lines = rec.read_text().splitlines()
    k = len(lines) - 20
    lines[k] = lines[k].replace(",1,", ",42,", 1) if ",1," in lines[k] else lines[k][:-1] + "7"
    rec.write_text("\n".join(lines) + "\n")
    out = tmp_path / "twist.h5"
    res = runner.invoke(app, ["replay", str(rec), "-c", RIG, "-o", str(out), "--chunk-rows", "500"])
    assert res.exit_code == 1 and "error:" in res.stderr
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec.csv", "truth.csv"]


def test_simulate_options_are_checked(tmp_path):
    for args, problem in (
        (["--duration", "-1"], "--duration"),
        (["--pattern", "spin"], "--pattern must be one of"),
        (["--noise", "nan"], "--noise"),
    ):
        res = runner.invoke(
            app, ["simulate", "recording", "-c", RIG, "-o", str(tmp_path / "r.csv"), *args]
        )
        assert res.exit_code == 1 and problem in res.stderr, res.output
    assert not any(tmp_path.iterdir())


def test_calibration_error_shows_up_as_bias(tmp_path):
    rec, truth = _simulate(
        tmp_path,
        "--pattern",
        "static",
        "--duration",
        "1",
        "--mode",
        "simultaneous",
        "--beam-error-deg",
        "0.5",
    )
    res = runner.invoke(
        app,
        [
            "replay",
            str(rec),
            "-c",
            RIG,
            "-o",
            str(tmp_path / "t.csv"),
            "--truth",
            str(truth),
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    # a static body reads zero whatever the beams: no error
    errs = json.loads(res.stdout)["metrics"]["errors"]
    assert max(abs(errs[n]["mean_mm_s"]) for n in ("vx", "vy", "vz")) < 1e-9
    rec2, truth2 = tmp_path / "r2.csv", tmp_path / "t2.csv"
    res = runner.invoke(
        app,
        [
            "simulate",
            "recording",
            "-c",
            RIG,
            "-o",
            str(rec2),
            "--truth",
            str(truth2),
            "--pattern",
            "translate-z",
            "--duration",
            "1",
            "--mode",
            "simultaneous",
            "--beam-error-deg",
            "0.5",
        ],
    )
    assert res.exit_code == 0
    res = runner.invoke(
        app,
        [
            "replay",
            str(rec2),
            "-c",
            RIG,
            "-o",
            str(tmp_path / "t2o.csv"),
            "--truth",
            str(truth2),
            "--json",
        ],
    )
    errs = json.loads(res.stdout)["metrics"]["errors"]
    assert np.hypot(errs["vx"]["mean_mm_s"], errs["vy"]["mean_mm_s"]) > 0.1


def test_timing_is_estimated_when_neither_file_states_it(tmp_path):
    import yaml

    doc = yaml.safe_load(Path(RIG).read_text())
    doc.pop("acquisition")
    rig = tmp_path / "rig.yaml"
    rig.write_text(yaml.safe_dump(doc))
    rec, _ = _simulate(tmp_path, "--duration", "1", "--slot-rate", "3000")
    text = "".join(ln for ln in rec.read_text().splitlines(True) if not ln.startswith("#"))
    bare = tmp_path / "bare.csv"
    bare.write_text(text)
    res = runner.invoke(
        app, ["replay", str(bare), "-c", str(rig), "-o", str(tmp_path / "t.csv"), "--json"]
    )
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["mode"] == "time-division" and abs(out["rate_hz"] - 3000.0) < 1e-6
    assert out["flagged"] == 10


def test_a_truth_of_another_recording_is_named(tmp_path):
    """The README's sequence run twice: the second simulate's truth replaces the first's (with
    --force, or written over by hand), and the comparison says that it does not match."""
    rec, truth = _simulate(tmp_path, "--pattern", "wx", "--duration", "3", "--noise", "0.5")
    res = runner.invoke(app, ["replay", str(rec), "-c", RIG, "--truth", str(truth), "--json"])
    assert res.exit_code == 0, res.output
    assert "does not match" not in res.stderr
    assert json.loads(res.stdout)["agreement"]["agrees"] is True
    again = ["simulate", "recording", "-c", RIG, "--pattern", "vx", "--duration", "3",
             "-o", str(tmp_path / "rec2.csv"), "--truth", str(truth)]  # fmt: skip
    res = runner.invoke(app, again)
    assert res.exit_code == 1 and f"{truth}: exists; give --force" in res.stderr
    assert runner.invoke(app, [*again, "--force"]).exit_code == 0
    res = runner.invoke(app, ["replay", str(rec), "-c", RIG, "--truth", str(truth), "--json"])
    assert res.exit_code == 0, res.output
    warning = " ".join(res.stderr.split())
    assert f"warning: {truth} does not match {rec}: the beam values it implies differ" in warning
    assert "(beam(s) 1, 2, 3, 4, 5, 6 of 6)" in warning
    data = json.loads(res.stdout)
    assert data["agreement"]["agrees"] is False and data["output"] is None
    # a truth of a shorter recording covers part of it
    short = ["simulate", "recording", "-c", RIG, "--pattern", "wx", "--duration", "1",
             "-o", str(tmp_path / "rec3.csv"), "--truth", str(truth), "--force"]  # fmt: skip
    assert runner.invoke(app, short).exit_code == 0
    res = runner.invoke(app, ["replay", str(rec), "-c", RIG, "--truth", str(truth)])
    assert res.exit_code == 0 and "it covers 33% of the recording" in " ".join(res.stderr.split())


def test_replay_without_output_prints_the_metrics_and_needs_something_to_do(tmp_path):
    rec, truth = _simulate(tmp_path, "--pattern", "wy", "--duration", "2")
    res = runner.invoke(app, ["replay", str(rec), "-c", RIG, "--truth", str(truth)])
    assert res.exit_code == 0, res.output
    assert "Errors against the truth" in res.stdout and "wrote" not in res.stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec.csv", "truth.csv"]
    res = runner.invoke(app, ["replay", str(rec), "-c", RIG])
    assert res.exit_code == 1
    assert res.stderr == (
        "error: nothing to do: give -o, --pose-out, --truth, --reference, --plot, --rerun, "
        "--bag, --beams-uff or --json\n"
    )
    res = runner.invoke(app, ["replay", str(rec), "-c", RIG, "--json"])
    assert res.exit_code == 0 and json.loads(res.stdout)["samples"] == 3000


def test_a_mode_the_recording_states_wins_over_the_calibrations(tmp_path):
    import yaml

    from ldvtool.core.samples import BeamSamples
    from ldvtool.core.timing import AcquisitionTiming, acquisition_timing
    from ldvtool.io.recording import write_recording

    k = np.arange(3000)
    samples = BeamSamples(k / 1500, k % 6 + 1, np.full(3000, 12.5))
    rec = tmp_path / "rec.csv"
    write_recording(rec, samples, {"mode": "time-division"})  # a mode, no rate
    doc = yaml.safe_load(example_rig_path().read_text(encoding="utf-8"))
    doc["acquisition"].pop("slot_rate_hz")
    doc["acquisition"].update(mode="simultaneous", sample_rate_hz=1500.0)
    rig = tmp_path / "rig.yaml"
    rig.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
    res = runner.invoke(app, ["replay", str(rec), "-c", str(rig), "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["mode"] == "time-division" and out["latency_slots"] == 5
    # the rate comes from the calibration only when it states the same mode
    same = {"mode": "time-division", "slot_rate_hz": 1400.0}
    timing = acquisition_timing({"mode": "time-division"}, same, samples, 6)
    assert timing == AcquisitionTiming("time-division", 1400.0)
    other = {"mode": "simultaneous", "sample_rate_hz": 1400.0}
    timing = acquisition_timing({"mode": "time-division"}, other, samples, 6)
    assert timing.mode == "time-division"
    assert timing.rate_hz == pytest.approx(1500.0, rel=1e-9)
