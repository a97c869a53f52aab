"""``replay``/``measure`` with ``--bag``, ``-o twist.uff`` and ``--beams-uff``, and bags and
UFF files replayed as recordings, through the CLI."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from ldvtool.cli.main import app
from ldvtool.io.examples import example_rig_path
from ldvtool.io.results import read_twist_table

pytest.importorskip("rosbags")
pytest.importorskip("pyuff")

runner = CliRunner()
RIG = str(example_rig_path())
START = "2026-03-04T05:06:07.5Z"


def _recording(tmp_path: Path, *args: str) -> Path:
    rec = tmp_path / "rec.csv"
    res = runner.invoke(
        app, ["simulate", "recording", "-c", RIG, "-o", str(rec), "--duration", "1", *args]
    )
    assert res.exit_code == 0, res.output
    # a recording that states its start (as measure's recordings do)
    text = rec.read_text()
    rec.write_text(f'# start_utc: "{START}"\n' + text)
    return rec


def _error_line(output: str) -> str:
    lines = [ln for ln in output.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, output
    return lines[0]


def _tum(path: Path) -> np.ndarray:
    return np.loadtxt(path, comments="#")


@pytest.mark.parametrize("pattern", ["wz", "random"])
def test_replay_bag_pose_agrees_with_the_tum_file(tmp_path: Path, pattern: str) -> None:
    """The bag's pose topic (read with rosbags, and with evo when it is installed) is the
    --pose-out TUM file of the same replay within 1e-6 m; replaying the bag gives the
    recording's twists."""
    from ldvtool.io import rosbag
    from ldvtool.io.provenance import parse_utc_ns

    rec = _recording(tmp_path, "--pattern", pattern, "--seed", "3")
    bag, tum, tw = tmp_path / "out_bag", tmp_path / "pose.tum", tmp_path / "tw.csv"
    args = ["replay", str(rec), "-c", RIG, "--bag", str(bag), "--pose-out", str(tum)]
    res = runner.invoke(app, [*args, "-o", str(tw), "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["bag"] == str(bag)
    want = _tum(tum)
    start_s = parse_utc_ns(START) / 1e9
    with rosbag.open_bag(bag) as reader:
        conns = rosbag.require_topic(bag, reader, "/ldvtool/pose")
        msgs = list(rosbag.read_messages(bag, reader, conns))
    got = np.array(
        [
            [
                m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 - start_s,
                m.pose.position.x, m.pose.position.y, m.pose.position.z,
                m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z,
                m.pose.orientation.w,
            ]
            for _, m in msgs
        ]
    )  # fmt: skip
    assert got.shape == want.shape
    np.testing.assert_allclose(got[:, 0], want[:, 0], atol=2e-6)
    np.testing.assert_allclose(got[:, 1:4], want[:, 1:4], atol=1e-6)
    np.testing.assert_allclose(got[:, 4:], want[:, 4:], atol=1e-6)
    _evo_agrees(bag, tum)

    # the bag replays as the recording did (velocities through m/s and back)
    again = tmp_path / "again.csv"
    res = runner.invoke(app, ["replay", str(bag), "-c", RIG, "-o", str(again)])
    assert res.exit_code == 0, res.output
    a, _ = read_twist_table(tw)
    b, _ = read_twist_table(again)
    np.testing.assert_array_equal(a.t_s, b.t_s)
    np.testing.assert_allclose(b.twist, a.twist, rtol=1e-9, atol=1e-12)


def _evo_agrees(bag: Path, tum: Path) -> None:
    """evo's own reading of the bag's pose topic against its reading of the TUM file."""
    try:
        from evo.tools import file_interface
        from rosbags.rosbag2 import Reader
    except ImportError:
        return
    with Reader(bag) as reader:
        traj = file_interface.read_bag_trajectory(reader, "/ldvtool/pose")
    ref = file_interface.read_tum_trajectory_file(str(tum))
    assert traj.num_poses == ref.num_poses
    np.testing.assert_allclose(traj.positions_xyz, ref.positions_xyz, atol=1e-6)
    # evo's quaternions are (w, x, y, z)
    np.testing.assert_allclose(traj.orientations_quat_wxyz, ref.orientations_quat_wxyz, atol=1e-6)


def test_replay_writes_twist_and_beam_uff_files_that_replay(tmp_path: Path) -> None:
    import pyuff

    rec = tmp_path / "rec.csv"
    res = runner.invoke(
        app,
        ["simulate", "recording", "-c", RIG, "-o", str(rec), "--duration", "0.5",
         "--mode", "simultaneous", "--sample-rate", "2000"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    tw, beams, table = tmp_path / "twist.uff", tmp_path / "beams.uff", tmp_path / "tw.csv"
    res = runner.invoke(
        app,
        ["replay", str(rec), "-c", RIG, "-o", str(tw), "--beams-uff", str(beams)],
    )
    assert res.exit_code == 0, res.output
    # the report names every file written
    assert f"wrote {tw}" in res.output
    assert f"wrote {beams} (beam velocities, UFF 58)" in res.output
    assert [s["rsp_dir"] for s in pyuff.UFF(str(tw)).read_sets()] == [4, 5, 6, 1, 2, 3]
    # the beams' file is a recording: replayed, it gives the same twists to the printed
    # precision as the recording does
    res = runner.invoke(app, ["replay", str(rec), "-c", RIG, "-o", str(table)])
    assert res.exit_code == 0, res.output
    again = tmp_path / "again.csv"
    res = runner.invoke(app, ["replay", str(beams), "-c", RIG, "-o", str(again)])
    assert res.exit_code == 0, res.output
    a, _ = read_twist_table(table)
    b, _ = read_twist_table(again)
    np.testing.assert_allclose(b.t_s, a.t_s, atol=1e-9)
    np.testing.assert_allclose(b.twist, a.twist, rtol=1e-8, atol=1e-8)


def test_bad_inputs_are_one_error_line(tmp_path: Path) -> None:
    rec = _recording(tmp_path)
    bag = tmp_path / "b"
    res = runner.invoke(app, ["replay", str(rec), "-c", RIG, "--bag", str(bag)])
    assert res.exit_code == 0, res.output
    # an existing bag needs --force; with it, it is replaced
    res = runner.invoke(app, ["replay", str(rec), "-c", RIG, "--bag", str(bag)])
    assert res.exit_code == 1
    assert "exists; give --force" in _error_line(res.output)
    res = runner.invoke(app, ["replay", str(rec), "-c", RIG, "--bag", str(bag), "--force"])
    assert res.exit_code == 0, res.output
    # a bag without the sample topic names the topics it has
    res = runner.invoke(app, ["replay", str(bag), "-c", RIG, "--bag-name", "samples=/x", "--json"])
    assert res.exit_code == 1
    line = _error_line(res.output)
    assert re.search(r"no topic /x; its topics are .*/ldvtool/twist", line), line
    # a corrupt bag
    mcap = next(bag.glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[:100])
    res = runner.invoke(app, ["replay", str(bag), "-c", RIG, "--json"])
    assert res.exit_code == 1
    assert "not a readable ROS 2 bag" in _error_line(res.output)
    # a corrupt UFF file
    bad = tmp_path / "bad.uff"
    bad.write_text("    -1\n    58\ngarbage\n")
    res = runner.invoke(app, ["replay", str(bad), "-c", RIG, "--json"])
    assert res.exit_code == 1
    assert re.search(r"bad\.uff: not a (readable )?UFF file", _error_line(res.output))
    # a misspelt name key
    res = runner.invoke(app, ["replay", str(rec), "-c", RIG, "--bag", str(tmp_path / "c"),
                              "--bag-name", "twst=/t"])  # fmt: skip
    assert res.exit_code == 1
    assert "did you mean `twist`" in _error_line(res.output)
    assert not (tmp_path / "c").exists()


def test_a_missing_extra_is_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    rec = _recording(tmp_path)
    monkeypatch.setitem(sys.modules, "rosbags", None)
    monkeypatch.setitem(sys.modules, "pyuff", None)
    res = runner.invoke(app, ["replay", str(rec), "-c", RIG, "--bag", str(tmp_path / "b")])
    assert res.exit_code == 1
    assert 'pip install "ldvtool[ros]"' in _error_line(res.output)
    res = runner.invoke(app, ["replay", str(rec), "-c", RIG, "-o", str(tmp_path / "t.uff")])
    assert res.exit_code == 1
    assert 'pip install "ldvtool[uff]"' in _error_line(res.output)


def test_measure_writes_a_bag_live(tmp_path: Path) -> None:
    from ldvtool.io import rosbag

    bag, rec = tmp_path / "live", tmp_path / "rec.csv"
    res = runner.invoke(
        app,
        ["measure", "--duration", "0.5", "--fast", "-q", "--bag", str(bag), "--record",
         str(rec), "--bag-storage", "sqlite3", "--bag-name", "twist=/rig/twist"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    # the recording states the start the bag's stamps count from: replayed into a bag of its
    # own, it gives the same stamps (bags of the same run line up)
    again = tmp_path / "again"
    res = runner.invoke(app, ["replay", str(rec), "-c", RIG, "--bag", str(again)])
    assert res.exit_code == 0, res.output
    assert "start_utc" not in res.output  # no warning: the recording states it
    stamps = []
    for b, topic in ((bag, "/rig/twist"), (again, "/ldvtool/twist")):
        with rosbag.open_bag(b) as reader:
            conns = rosbag.require_topic(b, reader, topic)
            stamps.append([t for t, _ in rosbag.read_messages(b, reader, conns)])
    assert stamps[0] == stamps[1] and len(stamps[0]) > 100
    with rosbag.open_bag(bag) as reader:
        topics = rosbag.bag_topics(reader)
        assert topics["/rig/twist"] == "geometry_msgs/msg/TwistWithCovarianceStamped"
        n = {
            t: sum(
                1 for _ in rosbag.read_messages(bag, reader, rosbag.require_topic(bag, reader, t))
            )
            for t in topics
        }
    assert n["/rig/twist"] > 100 and n["/ldvtool/pose"] > 100 and n["/ldvtool/calibration"] == 1
    # and it replays as a recording
    res = runner.invoke(app, ["replay", str(bag), "-c", RIG, "--json"])
    assert res.exit_code == 0, res.output


def test_uneven_samples_for_uff_leave_no_output(tmp_path: Path) -> None:
    """A recording with timing jitter cannot be UFF 58 time series: one error line, and
    neither the bag nor the twist table of the same replay is left."""
    from ldvtool.io.recording import read_recording, write_recording

    samples, meta = read_recording(_recording(tmp_path))
    samples.t_s = samples.t_s + 2e-4 * np.sin(7.0 * samples.t_s)  # a drifting clock
    rec = tmp_path / "rec.csv"
    write_recording(rec, samples, meta)
    bag, table, beams = tmp_path / "b", tmp_path / "tw.csv", tmp_path / "beams.uff"
    res = runner.invoke(
        app,
        ["replay", str(rec), "-c", RIG, "--bag", str(bag), "-o", str(table),
         "--beams-uff", str(beams)],
    )  # fmt: skip
    assert res.exit_code == 1
    assert "UFF 58 needs evenly spaced times" in _error_line(res.output)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec.csv"]
    # the twist as UFF: the same
    res = runner.invoke(
        app, ["replay", str(rec), "-c", RIG, "--bag", str(bag), "-o", str(tmp_path / "t.uff")]
    )
    assert res.exit_code == 1
    assert "UFF 58 needs evenly spaced times" in _error_line(res.output)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec.csv"]


@pytest.mark.parametrize(
    ("recording", "given", "message"),
    [
        ("rec.csv", {"uff_beams": "1,2"}, "--uff-beams needs a UFF recording (.uff) to read"),
        ("run_bag", {"uff_beams": "1,2"}, "--uff-beams needs a UFF recording (.uff) to read"),
        ("run_bag", {"storage": "sqlite3"}, "--bag-storage needs --bag"),
        ("rec.csv", {"storage": "sqlite3"}, "--bag-storage needs --bag"),
        ("rec.csv", {"names": ("samples=/s",)}, "--bag-name 'samples=/s' needs --bag"),
        ("m.uff", {"names": ("samples=/s",)}, "--bag-name 'samples=/s' needs --bag"),
        ("run_bag", {"names": ("twist=/t",)}, "--bag-name 'twist=/t' needs --bag (a bag read"),
        ("run_bag", {"names": ("samples=/s",)}, None),
        ("m.uff", {"uff_beams": "1,2"}, None),
    ],
)
def test_import_options_not_read_are_refused(
    tmp_path: Path, recording: str, given: dict[str, Any], message: str | None
) -> None:
    """--uff-beams reads a UFF recording only, --bag-storage writes a bag only, --bag-name
    without --bag names a bag recording's sample topic only: each given where it is not read
    is an error naming it, not ignored."""
    from ldvtool.cli.export_options import ExportRequest, exports
    from ldvtool.errors import OptionError

    (tmp_path / "run_bag").mkdir()
    rec = tmp_path / recording
    request = ExportRequest(**given)
    if message is None:
        assert not exports(request, force=False, inputs={"the recording": rec}).asked
        return
    with pytest.raises(OptionError) as err:
        exports(request, force=False, inputs={"the recording": rec})
    assert str(err.value).startswith(message), err.value
