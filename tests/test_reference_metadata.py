"""The reference's alignment in the metadata of replay's outputs (twist table, pose file, bag),
the CSV header's kept room, and a tracker's clock on another epoch (--reference-shift)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from ldvtool.cli.main import app
from ldvtool.core.samples import TwistSeries
from ldvtool.io import results, tables
from ldvtool.io.examples import example_rig_path
from ldvtool.io.results import TwistTableWriter, read_twist_table

runner = CliRunner()
RIG = str(example_rig_path())
#: What the simulated tracker's clock is behind the LDV's (``SimulatedTracker``'s default).
TRACKER_OFFSET_S = 0.012


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> tuple[Path, Path, Path]:
    """6 s of lively motion, a tracker's poses of it (TUM) and the twists' truth."""
    tmp = tmp_path_factory.mktemp("meta")
    rec, poses, truth = tmp / "rec.h5", tmp / "poses.tum", tmp / "truth.csv"
    args = ["simulate", "recording", "-c", RIG, "-o", str(rec), "--tracker-poses", str(poses)]
    args += ["-p", "random", "--scale", "2", "--noise", "1", "-d", "6", "--seed", "11"]
    res = runner.invoke(app, [*args, "--truth", str(truth)])
    assert res.exit_code == 0, res.output
    return rec, poses, truth


def _replay(rec: Path, *args: str):
    return runner.invoke(app, ["replay", str(rec), "-c", RIG, *args])


def _csv_metadata(path: Path) -> tuple[dict, int]:
    """A CSV's metadata lines before its header line, and that line's number."""
    md: dict = {}
    with tables.open_csv(path) as fh:
        _, header_line = tables.read_csv_header(path, fh, md)
    return md, header_line


def test_replay_writes_the_alignment_into_every_output(recorded, tmp_path):
    rec, poses, _ = recorded
    csv, h5 = tmp_path / "twist.csv", tmp_path / "twist.h5"
    pose_csv, pose_tum = tmp_path / "pose.csv", tmp_path / "pose.tum"
    res = _replay(rec, "--reference", str(poses), "-o", str(csv), "--pose-out", str(pose_csv))
    res_json = _replay(
        rec, "--reference", str(poses), "-o", str(h5), "--pose-out", str(pose_tum), "--json"
    )
    assert res.exit_code == 0 and res_json.exit_code == 0, res.output + res_json.output
    want = json.loads(res_json.stdout)["reference"]
    frame = want["frame"]
    assert frame is not None and frame["given"] is False
    assert abs(want["offset_s"] - TRACKER_OFFSET_S) < 5e-4
    # the CSV's header holds it, before the column names (the room kept for it, filled in)
    head, header_line = _csv_metadata(csv)
    assert head["reference"] == want
    assert head["format"] == "ldvtool-twist" and "provenance" in head
    lines = csv.read_text(encoding="utf-8").splitlines()
    assert lines[header_line - 1].startswith("t_s,")
    assert not any(ln.startswith("#") for ln in lines[header_line:])
    ref_line = next(ln for ln in lines if ln.startswith("# reference:"))
    assert len(ref_line) + 1 == results.LATE_METADATA_BYTES
    # read back by the readers, rows and metadata
    for path in (csv, h5):
        series, md = read_twist_table(path)
        assert md["reference"] == want, path
        assert len(series) > 5000 and series.ok.mean() > 0.99
        assert md["origin_mm"] == pytest.approx(series.origin_mm.tolist())
    np.testing.assert_array_equal(read_twist_table(csv)[0].twist, read_twist_table(h5)[0].twist)
    # the pose files: CSV metadata lines, TUM comment lines of the same form
    for path in (pose_csv, pose_tum):
        md = {}
        for line in path.read_text(encoding="utf-8").splitlines():
            if line.startswith("#") and (item := tables.parse_metadata_line(line)):
                md[item[0]] = item[1]
        assert md["reference"] == want, path
        assert md["frame"] == "calibration axes, origin c"


def test_a_twist_table_reference_writes_its_clock_offset(recorded, tmp_path):
    rec, _, truth = recorded
    out, pose = tmp_path / "twist.csv", tmp_path / "pose.csv"
    res = _replay(rec, "--reference", str(truth), "-o", str(out), "--pose-out", str(pose), "--json")
    assert res.exit_code == 0, res.output
    want = json.loads(res.stdout)["reference"]
    assert want["frame"] is None and abs(want["offset_s"]) < 5e-4
    assert read_twist_table(out)[1]["reference"] == want
    assert _csv_metadata(pose)[0]["reference"] == want


def test_without_a_reference_the_header_keeps_no_room(recorded, tmp_path):
    rec, _, truth = recorded
    out = tmp_path / "twist.csv"
    assert _replay(rec, "--truth", str(truth), "-o", str(out)).exit_code == 0
    text = out.read_text(encoding="utf-8")
    assert "reference" not in read_twist_table(out)[1]
    assert "#   " not in text and len(text.splitlines()[0]) < 100


def test_an_error_in_the_replay_leaves_no_file(tmp_path):
    rec, poses = tmp_path / "rz.h5", tmp_path / "rz.tum"
    args = ["simulate", "recording", "-c", RIG, "-o", str(rec), "--tracker-poses", str(poses)]
    res = runner.invoke(app, [*args, "-p", "rotate-z", "-d", "4", "--noise", "1"])
    assert res.exit_code == 0, res.output
    before = set(tmp_path.iterdir())
    outs = ["-o", str(tmp_path / "twist.csv"), "--pose-out", str(tmp_path / "pose.csv")]
    res = _replay(rec, "--reference", str(poses), *outs)
    assert res.exit_code == 1
    assert sum(ln.startswith("error:") for ln in res.output.splitlines()) == 1
    assert set(tmp_path.iterdir()) == before  # neither the outputs nor a staged file


def test_a_truth_outside_the_recording_leaves_no_pose_file(recorded, tmp_path):
    rec, _, truth = recorded
    series, md = read_twist_table(truth)
    far = tmp_path / "far.csv"
    shifted = TwistSeries(series.t_s + 100.0, series.twist, series.origin_mm, series.ok)
    results.write_twist_table(far, shifted, md, extras=False)
    before = set(tmp_path.iterdir())
    outs = ["-o", str(tmp_path / "twist.csv"), "--pose-out", str(tmp_path / "pose.csv")]
    res = _replay(rec, "--truth", str(far), *outs, "--plot", str(tmp_path / "fig.png"))
    assert res.exit_code == 1 and "does not overlap the recording" in res.output
    assert set(tmp_path.iterdir()) == before


@pytest.mark.parametrize("kind", ["csv", "h5"])
@pytest.mark.parametrize("late", [True, False])
def test_the_writer_adds_metadata_at_the_end(tmp_path, kind, late, monkeypatch):
    rng = np.random.default_rng(3)
    series = TwistSeries(np.arange(500) * 1e-3, rng.normal(size=(500, 6)), np.zeros(3))
    extra = {"reference": {"offset_s": 0.0123, "frame": {"rotation_matrix": np.eye(3).tolist()}}}
    path = tmp_path / f"t.{kind}"
    with TwistTableWriter(path, np.zeros(3), {"recording": "r.h5"}, late_metadata=late) as w:
        for lo in range(0, 500, 128):
            part = slice(lo, lo + 128)
            w.write(TwistSeries(series.t_s[part], series.twist[part], np.zeros(3)))
        w.add_metadata(extra)
    back, md = read_twist_table(path)
    assert md["reference"] == extra["reference"] and md["recording"] == "r.h5"
    np.testing.assert_array_equal(back.twist, series.twist)
    if kind == "csv":
        head, _ = _csv_metadata(path)
        # in the header when room was kept, else after the last row
        assert ("reference" in head) is late
    # too long for the room kept: after the last row, read back the same
    monkeypatch.setattr(results, "LATE_METADATA_BYTES", 40)
    with TwistTableWriter(path, np.zeros(3), late_metadata=True) as w:
        w.write(series)
        w.add_metadata(extra)
    assert read_twist_table(path)[1]["reference"] == extra["reference"]


def test_room_kept_but_not_filled_reads_as_before(tmp_path):
    series = TwistSeries(np.arange(10) * 1e-3, np.ones((10, 6)), np.zeros(3))
    path = tmp_path / "t.csv"
    with TwistTableWriter(path, np.zeros(3), late_metadata=True) as w:
        w.write(series)
    back, md = read_twist_table(path)
    assert "reference" not in md and md["format"] == "ldvtool-twist"
    np.testing.assert_array_equal(back.twist, series.twist)


def test_a_tracker_clock_on_the_unix_epoch_says_how_to_shift_it(recorded, tmp_path):
    rec, poses, _ = recorded
    epoch = 1_765_432_100.0
    unix = tmp_path / "unix.tum"
    lines = []
    for line in poses.read_text(encoding="utf-8").splitlines():
        if not line.startswith("#"):
            fields = line.split()
            line = " ".join([f"{float(fields[0]) + epoch:.6f}", *fields[1:]])
        lines.append(line)
    unix.write_text("\n".join(lines) + "\n", encoding="utf-8")
    out = tmp_path / "twist.csv"
    res = _replay(rec, "--reference", str(unix), "-o", str(out))
    assert res.exit_code == 1 and not out.exists()
    errors = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1
    assert errors[0].startswith(f"error: {unix}: the reference does not overlap the recording")
    assert "another epoch" in errors[0] and " s apart" in errors[0]
    found = re.search(r"give --reference-shift (\S+) ", errors[0])
    assert found is not None, errors[0]
    shift = float(found.group(1))
    assert abs(shift + epoch) < 0.1
    # refine says the same
    res = runner.invoke(
        app, ["refine", "-c", RIG, "--recording", str(rec), "--reference", str(unix), "--dry-run"]
    )
    assert res.exit_code == 1 and f"give --reference-shift {found.group(1)} " in res.output
    res = _replay(rec, "--reference", str(unix), "--reference-shift", str(shift), "--json")
    assert res.exit_code == 0, res.output
    offset = json.loads(res.stdout)["reference"]["offset_s"]
    # the offset found is what is left after the shift
    assert abs(offset - (TRACKER_OFFSET_S - epoch - shift)) < 5e-4


def test_reference_shift_needs_a_reference(recorded):
    rec, _, _ = recorded
    res = _replay(rec, "--reference-shift", "3", "--json")
    assert res.exit_code == 1 and "error: --reference-shift needs --reference" in res.output


def test_the_bag_holds_the_alignment(recorded, tmp_path):
    pytest.importorskip("rosbags")
    yaml = pytest.importorskip("yaml")
    rec, poses, _ = recorded
    bag = tmp_path / "run_bag"
    res = _replay(rec, "--reference", str(poses), "--bag", str(bag), "--json")
    assert res.exit_code == 0, res.output
    want = json.loads(res.stdout)["reference"]
    info = yaml.safe_load((bag / "metadata.yaml").read_text(encoding="utf-8"))
    custom = info["rosbag2_bagfile_information"]["custom_data"]
    assert json.loads(custom["ldvtool.reference"]) == want


def test_the_3d_view_passes_the_metadata_to_the_table(recorded, tmp_path):
    pytest.importorskip("rerun")
    rec, poses, _ = recorded
    out, rrd = tmp_path / "twist.h5", tmp_path / "run.rrd"
    res = _replay(rec, "--reference", str(poses), "-o", str(out), "--rerun-save", str(rrd))
    assert res.exit_code == 0, res.output
    assert read_twist_table(out)[1]["reference"]["frame"]["given"] is False
