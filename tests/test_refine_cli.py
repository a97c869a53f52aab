"""``ldvtool refine`` end to end on a simulated recording with a perturbed calibration."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml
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


def make_filtered_reference(truth: Path, out: Path, window: float, lag_s: float) -> None:
    """A 500 fps reference as ldvtool track gives it: the true twist through a cubic's fit
    over ``window`` s (stated in the metadata), a little noise, ``lag_s`` behind."""
    from ldvtool.core.reference import derivative_fit_weights

    tr, _ = read_twist_table(truth)
    t = np.arange(0.2, tr.t_s[-1] - 0.2, 1 / 500)
    u = np.linspace(-window / 2, window / 2, 401)
    k = derivative_fit_weights(u, window, 3) * (u[1] - u[0])
    grid = ((t + lag_s)[:, None] + u).ravel()
    smooth = np.einsum("j,kjd->kd", k, truth_at(tr, grid).reshape(len(t), len(u), 6))
    noise = np.random.default_rng(2).normal(0, 1, (len(t), 6)) * np.array([2e-4] * 3 + [0.1] * 3)
    write_twist_table(
        out, TwistSeries(t, smooth + noise, tr.origin_mm), {"window_s": window, "polyorder": 3}
    )


def _refine_json(rec: Path, reference: Path, out: Path) -> dict:
    """``ldvtool refine -c RIG ... -o out --json``, which must succeed: its JSON object."""
    res = runner.invoke(
        app,
        ["refine", "-c", RIG, "--recording", str(rec), "--reference", str(reference),
         "-o", str(out), "--json"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    return dict(json.loads(res.stdout))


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
    data = _refine_json(rec, ref, out)
    assert abs(data["time_offset_s"] - 0.007) < 0.002  # within one frame at 500 fps
    before = np.array(list(data["holdout_rms_before"].values()))
    after = np.array(list(data["holdout_rms_after"].values()))
    assert np.all(after <= 0.5 * before)
    cal = load_calibration(out)
    assert cal.document["provenance"]["details"]["refined_against"] == str(ref)
    assert len(data["beams"]) == 6
    # the example rig states no covariance: the prior is the stated default, smaller than the
    # 0.2 deg and 1 mm simulated here, which the refinement says
    default, too_small = data["warnings"]
    assert default.startswith("beams 1, 2, 3, 4, 5, 6: no covariance in the calibration file")
    assert "the calibration's covariance looks too small" in too_small
    assert data["motion"]["prior"] and data["motion"]["lines_moved"]
    assert all(min(b["gain"]) >= 1 for b in data["beams"])
    for beam, shown in zip(cal.rig.beams, data["beams"], strict=True):
        stats = beam.extra["refined"]
        assert stats["against"] == str(ref)
        assert stats["direction_change_deg"] == shown["direction_change_deg"]
        assert 0 < stats["direction_sigma_deg"] < 0.1 and 0 < stats["position_sigma_mm"] < 5


def test_refine_warns_of_lines_it_pins_worse_and_of_larger_held_out_errors() -> None:
    from types import SimpleNamespace

    from ldvtool.core.model import Beam
    from ldvtool.core.refine_report import refine_warnings

    rig = load_calibration(RIG).rig
    priors = [0.01, 0.05, None, 0.01, 0.05, 0.05]  # chessboard 1-sigma, deg (beam 3: none)
    rig = rig.with_beams(
        [
            Beam(
                b.id,
                b.point_mm,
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
    # a beam whose stored covariance is not one: one line naming the file and the beam
    doc = yaml.safe_load(Path(RIG).read_text())
    doc["beams"][1]["covariance"] = np.triu(np.ones((6, 6))).tolist()
    rig = tmp_path / "rig.yaml"
    rig.write_text(yaml.safe_dump(doc, sort_keys=False))
    kept = rig.read_bytes()
    res = runner.invoke(
        app, ["refine", "-c", str(rig), "--recording", str(rec), "--reference", str(truth)]
    )
    lines = res.stderr.strip().splitlines()
    assert res.exit_code == 1 and len(lines) == 1, res.stderr
    assert lines[0].startswith(f"error: {rig}") and "beams[1].covariance: beam 2:" in lines[0]
    assert rig.read_bytes() == kept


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
    assert data["agreement"]["agrees"] and "does not match" not in res.stderr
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
    before = ref.read_bytes()
    for args, message in (
        (["-o", str(ref), "--reference", str(ref)], f"{ref}: is also --reference"),
        (["-o", str(truth), "--truth", str(truth), "--force"], f"{truth}: is also --truth"),
        (["-o", str(out2), "--max-offset", "1"], "--max-offset needs --reference"),
    ):
        res = runner.invoke(app, ["replay", str(rec), "-c", RIG, *args])
        assert res.exit_code == 1 and message in res.stderr, res.stderr
    assert ref.read_bytes() == before and not out2.exists()


def test_refine_smooths_the_beams_like_the_reference(tmp_path: Path) -> None:
    """A reference that states its fitting window (as ldvtool track writes it): the beams are
    smoothed alike, and the fit halves the held-out error and finds the clock offset."""

    rec, truth, ref = tmp_path / "rec.h5", tmp_path / "truth.csv", tmp_path / "ref.csv"
    res = runner.invoke(
        app,
        ["simulate", "recording", "-c", RIG, "--pattern", "random", "--duration", "8",
         "--noise", "1", "--beam-error-deg", "0.2", "--beam-error-mm", "1", "--seed", "5",
         "-o", str(rec), "--truth", str(truth)],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    window, lag = 0.2, -0.004
    make_filtered_reference(truth, ref, window, lag)
    res = runner.invoke(
        app, ["refine", "-c", RIG, "--recording", str(rec), "--reference", str(ref), "--json",
              "--dry-run"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert data["window_s"] == window and data["polyorder"] == 3 and data["written"] is None
    assert "dry run: nothing written" in res.stderr  # human lines go to stderr with --json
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


def test_replay_compares_like_with_like_through_the_references_filter(tmp_path: Path) -> None:
    """--like-reference: the LDV's twists through the reference's own filter; their error
    against the reference is then far below that of the raw twists, whose noise dominates."""
    rec, truth, ref = tmp_path / "rec.h5", tmp_path / "truth.csv", tmp_path / "ref.csv"
    res = runner.invoke(
        app,
        ["simulate", "recording", "-c", RIG, "--pattern", "random", "--duration", "6",
         "--noise", "1", "--seed", "8", "-o", str(rec), "--truth", str(truth)],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    make_filtered_reference(truth, ref, 0.2, 0.003)
    rms = {}
    for flag in ([], ["--like-reference"]):
        res = runner.invoke(
            app,
            ["replay", str(rec), "-c", RIG, "-o", str(tmp_path / "tw.csv"), "--reference",
             str(ref), "--json", "--force", *flag],
        )  # fmt: skip
        assert res.exit_code == 0, res.output
        data = json.loads(res.stdout)
        assert abs(data["reference"]["offset_s"] - 0.003) < 0.002
        errors = data["metrics"]["errors"]
        rms[bool(flag)] = np.array(
            [errors[d]["rms_deg_s"] for d in ("wx", "wy", "wz")]
            + [errors[d]["rms_mm_s"] for d in ("vx", "vy", "vz")]
        )
    assert data["reference"]["filter"] == {"window_s": 0.2, "polyorder": 3}
    # the filter's noise gain on each beam's 250 Hz samples is 0.22 (its weights' root sum of
    # squares); the raw twists, interpolated between samples, are a little less noisy than that
    assert np.all(rms[True] < 0.4 * rms[False]), rms
    # a reference that states no window, and the flag without a reference
    plain = tmp_path / "plain.csv"
    make_reference(truth, plain, 0.003)
    for args, message in (
        (["--reference", str(plain)], f"error: {plain}: does not state its fitting window"),
        ([], "error: --like-reference needs --reference"),
    ):
        out = tmp_path / "tw2.csv"
        res = runner.invoke(
            app, ["replay", str(rec), "-c", RIG, "-o", str(out), "--like-reference", *args]
        )
        assert res.exit_code == 1 and res.stderr.strip().startswith(message), res.stderr
        assert not out.exists()


def test_refine_refuses_windows_that_do_not_fit_and_worse_lines(tmp_path: Path) -> None:
    """A window no reference time can hold is one error line; a motion that adds nothing to
    the prior leaves the lines as calibrated; a refinement on the motion alone that makes the
    held-out error worse is reported, with the likely cause, and not written; a reference
    without a valid row and an output folder that does not exist are refused before any work."""
    rec, truth, ref = tmp_path / "rec.h5", tmp_path / "truth.csv", tmp_path / "ref.csv"
    res = runner.invoke(
        app,
        ["simulate", "recording", "-c", RIG, "--pattern", "random", "--duration", "6",
         "--noise", "1", "--seed", "4", "-o", str(rec), "--truth", str(truth), "-q"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    make_filtered_reference(truth, ref, 0.2, 0.0)
    rig = tmp_path / "rig.yaml"
    rig.write_bytes(Path(RIG).read_bytes())
    before = rig.read_bytes()
    base = ["refine", "-c", str(rig), "--recording", str(rec), "--reference", str(ref)]
    for window in ("50", "0.001"):
        res = runner.invoke(app, [*base, "--window", window])
        assert res.exit_code == 1, res.output
        assert res.stderr.startswith(f"error: --window {window} s: no reference time has every")
        assert res.stderr.count("\n") == 1
    # with the calibration's covariance as a prior, the mismatched motion moves nothing
    res = runner.invoke(app, [*base, "--window", "2"])
    assert res.exit_code == 0, res.output
    assert "the lines are left as calibrated: nothing written" in res.stdout
    assert rig.read_bytes() == before
    res = runner.invoke(app, [*base, "--window", "2", "--no-prior"])
    assert res.exit_code == 1, res.output
    assert "the beams were smoothed over 2 s (--window), the reference over 0.2 s" in res.stderr
    assert "error: " + str(rig) + ": not written: the refined lines fit the held-out" in res.stderr
    assert rig.read_bytes() == before
    tr, _ = read_twist_table(truth)
    bad = tmp_path / "bad.csv"
    write_twist_table(
        bad, TwistSeries(tr.t_s, tr.twist, tr.origin_mm, np.zeros(len(tr.t_s), dtype=bool))
    )
    res = runner.invoke(
        app, ["refine", "-c", str(rig), "--recording", str(rec), "--reference", str(bad)]
    )
    assert res.exit_code == 1 and f"error: {bad}: has no valid row (ok = 0 in all" in res.stderr
    res = runner.invoke(app, [*base, "-o", str(tmp_path / "nodir" / "r.yaml")])
    assert res.exit_code == 1 and "folder" in res.stderr and "does not exist" in res.stderr
    assert "Refined beams" not in res.output  # refused before the fit
    res = runner.invoke(app, [*base, "-o", str(tmp_path / "refined.txt")])
    assert res.exit_code == 1 and "give it a .yaml or .yml name" in res.stderr
    assert rig.read_bytes() == before


@pytest.mark.slow
def test_refine_against_tracker_poses_reports_its_frame_as_replay_does(tmp_path: Path) -> None:
    """A tracker's TUM poses (240 Hz, its frame 40 deg and 2 m away, 12 ms behind) of a lively
    motion with miscalibrated beams: refine fits T_R_W with the lines and reports it under
    replay's keys; the refined calibration records it."""
    rec, poses = tmp_path / "rec.h5", tmp_path / "poses.tum"
    res = runner.invoke(
        app,
        ["simulate", "recording", "-c", RIG, "--pattern", "random", "--duration", "10",
         "--noise", "1", "--beam-error-deg", "0.2", "--beam-error-mm", "1", "--seed", "2",
         "-o", str(rec), "--tracker-poses", str(poses), "--json", "-q"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    out = tmp_path / "refined.yaml"
    data = _refine_json(rec, poses, out)
    frame = data["reference"]["frame"]
    R = np.array(frame["rotation_matrix"])
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-9)
    # the simulated tracker's frame: 40 deg about (1, -2, 0.5), 2 m along (0.6, -0.8, 0.3)
    assert math.isclose(math.degrees(math.acos((np.trace(R) - 1) / 2)), 40.0, abs_tol=0.5)
    assert math.isclose(float(np.linalg.norm(frame["translation_mm"])), 2000.0, abs_tol=15.0)
    assert 0 < max(frame["rotation_sigma_rad"]) < math.radians(0.1)
    assert 0 < max(frame["translation_sigma_mm"]) < 5
    assert abs(data["reference"]["offset_s"] - 0.012) < 1e-3
    assert data["reference"]["offset_sigma_s"] > 0
    before = np.array(list(data["holdout_rms_before"].values()))
    after = np.array(list(data["holdout_rms_after"].values()))
    assert np.sum(after**2) < 0.25 * np.sum(before**2)
    details = load_calibration(out).document["provenance"]["details"]
    assert details["reference"]["frame"]["rotation_matrix"] == frame["rotation_matrix"]
    recorded = details["reference"]
    assert recorded["offset_s"] == data["reference"]["offset_s"]
    assert recorded["offset_sigma_s"] == data["reference"]["offset_sigma_s"] > 0
    assert set(recorded) == {"offset_s", "offset_sigma_s", "correlation", "filter", "frame"}
