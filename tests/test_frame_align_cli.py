"""replay --reference with a tracker's poses: T_R_W and the offset in --json, --reference-frame."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from ldvtool.cli.main import app
from ldvtool.core.se3 import so3_log
from ldvtool.core.trajectory import SimulatedTracker
from ldvtool.io.examples import example_rig_path
from ldvtool.io.reference_frame import reference_frame_document

runner = CliRunner()
RIG = str(example_rig_path())


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> tuple[Path, Path]:
    """8 s of the lively random motion and a default tracker's poses of it (TUM)."""
    tmp = tmp_path_factory.mktemp("tracker")
    rec, poses = tmp / "rec.h5", tmp / "poses.tum"
    args = ["simulate", "recording", "-c", RIG, "-o", str(rec), "--tracker-poses", str(poses)]
    args += ["-p", "random", "--scale", "2", "--noise", "1", "-d", "8", "--seed", "5"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    return rec, poses


def _replay(rec: Path, *args: str):
    return runner.invoke(app, ["replay", str(rec), "-c", RIG, *args])


def test_replay_finds_the_tracker_frame_and_clock(recorded):
    rec, poses = recorded
    res = _replay(rec, "--reference", str(poses), "--json")
    assert res.exit_code == 0, res.output
    # the pose file's own figures: its frames and rate, nothing dropped by the simulator
    read = json.loads(res.stdout)["reference_poses"]
    assert read["format"] == "tum" and read["dropped_frames"] == 0
    assert read["rate_hz"] == pytest.approx(SimulatedTracker().rate_hz, rel=1e-6)
    d = json.loads(res.stdout)["reference"]
    truth = SimulatedTracker()
    T = truth.T_R_W()
    R = np.asarray(d["frame"]["rotation_matrix"])
    rot = so3_log(R @ T[:3, :3].T)
    trans = np.asarray(d["frame"]["translation_mm"]) - T[:3, 3]
    # TUM stores metres to 0.1 um: nothing lost at these tolerances
    assert math.degrees(np.linalg.norm(rot)) < 0.05
    assert np.linalg.norm(trans) < 1.0
    assert abs(d["offset_s"] - truth.offset_s) < 5e-4
    assert np.all(np.abs(rot) < 4 * np.asarray(d["frame"]["rotation_sigma_rad"]))
    assert np.all(np.abs(trans) < 4 * np.asarray(d["frame"]["translation_sigma_mm"]))
    assert abs(d["offset_s"] - truth.offset_s) < 4 * d["offset_sigma_s"]
    assert d["frame"]["given"] is False
    # the printed report names the frame and its sigmas
    human = _replay(rec, "--reference", str(poses))
    assert human.exit_code == 0, human.output
    assert "tracker frame T_R_W (estimated): rotation 40.0" in human.output
    assert "residual after alignment" in human.output


@pytest.mark.parametrize("suffix", [".yaml", ".json"])
def test_a_known_frame_leaves_only_the_clock(recorded, tmp_path, suffix):
    rec, poses = recorded
    T = SimulatedTracker().T_R_W()
    frame = tmp_path / f"frame{suffix}"
    frame.write_text(json.dumps(reference_frame_document(T)))
    res = _replay(rec, "--reference", str(poses), "--reference-frame", str(frame), "--json")
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)["reference"]
    assert d["frame"]["given"] is True
    np.testing.assert_allclose(d["frame"]["rotation_matrix"], T[:3, :3], atol=1e-12)
    np.testing.assert_allclose(d["frame"]["translation_mm"], T[:3, 3], atol=1e-9)
    assert abs(d["offset_s"] - 0.012) < 5e-4


def test_a_bad_frame_file_is_one_error_line(recorded, tmp_path):
    rec, poses = recorded
    frame = tmp_path / "frame.yaml"
    frame.write_text(
        "rotation_matrix: [[1, 0, 0], [0, 1, 0], [0, 0, -1]]\ntranslation_mm: [0, 0, 0]\n"
    )
    out = tmp_path / "twist.csv"
    res = _replay(rec, "--reference", str(poses), "--reference-frame", str(frame), "-o", str(out))
    assert res.exit_code == 1
    lines = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
    assert lines == [f"error: {frame}: rotation_matrix: not a rotation matrix: a reflection"]
    assert not out.exists()


def test_a_frame_for_a_twist_table_is_refused(tmp_path):
    truth = tmp_path / "truth.csv"
    sim = ["simulate", "recording", "-c", RIG, "-o", str(tmp_path / "r.h5"), "--truth", str(truth)]
    assert runner.invoke(app, [*sim, "-d", "3"]).exit_code == 0
    frame = tmp_path / "frame.yaml"
    frame.write_text(json.dumps(reference_frame_document(np.eye(4))))
    res = _replay(tmp_path / "r.h5", "--reference", str(truth), "--reference-frame", str(frame))
    assert res.exit_code == 1
    assert "--reference-frame needs a tracker's poses" in res.output


def test_a_motion_about_one_axis_names_what_it_leaves_free(tmp_path):
    rec, poses = tmp_path / "rz.h5", tmp_path / "rz.tum"
    args = ["simulate", "recording", "-c", RIG, "-o", str(rec), "--tracker-poses", str(poses)]
    res = runner.invoke(app, [*args, "-p", "rotate-z", "-d", "4", "--noise", "1"])
    assert res.exit_code == 0, res.output
    out = tmp_path / "twist.csv"
    res = _replay(rec, "--reference", str(poses), "-o", str(out))
    assert res.exit_code == 1
    lines = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and lines[0].startswith(f"error: {poses}: ")
    assert "the clock offset cannot be found" in lines[0]
    assert not out.exists()


def test_a_tracker_not_overlapping_the_recording_is_one_error(tmp_path):
    rec, poses = tmp_path / "late.h5", tmp_path / "late.tum"
    args = ["simulate", "recording", "-c", RIG, "-o", str(rec), "--tracker-poses", str(poses)]
    res = runner.invoke(app, [*args, "-p", "random", "-d", "4", "--tracker", "offset_s=-30"])
    assert res.exit_code == 0, res.output
    res = _replay(rec, "--reference", str(poses), "--json")
    assert res.exit_code == 1
    lines = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1
    assert lines[0].startswith(f"error: {poses}: the reference does not overlap the recording")
