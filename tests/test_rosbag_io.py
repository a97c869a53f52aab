"""ROS 2 bags: opening, topics, the bag writer and bags read back as recordings."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ldvtool.core.samples import BeamSamples, TwistSeries
from ldvtool.errors import InputFileError

pytest.importorskip("rosbags")

from ldvtool.io import rosbag


def _tiny_bag(path: Path) -> None:
    """A bag with one std_msgs/String topic, written by rosbags itself."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = rosbag.typestore()
    String = ts.types["std_msgs/msg/String"]
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection("/chatter", String.__msgtype__, typestore=ts)
        for k in range(3):
            w.write(conn, 1_000 + k, ts.serialize_cdr(String(data=f"m{k}"), String.__msgtype__))


def test_open_bag_lists_topics_and_reads_messages(tmp_path: Path) -> None:
    bag = tmp_path / "b"
    _tiny_bag(bag)
    with rosbag.open_bag(bag) as reader:
        assert rosbag.bag_topics(reader) == {"/chatter": "std_msgs/msg/String"}
        conns = rosbag.require_topic(bag, reader, "/chatter", ["std_msgs/msg/String"])
        got = [(t, m.data) for t, m in rosbag.read_messages(bag, reader, conns)]
    assert got == [(1000, "m0"), (1001, "m1"), (1002, "m2")]


def test_require_topic_names_the_topics_the_bag_has(tmp_path: Path) -> None:
    bag = tmp_path / "b"
    _tiny_bag(bag)
    with rosbag.open_bag(bag) as reader:
        with pytest.raises(InputFileError, match=r"no topic /x; its topics are /chatter \(std_"):
            rosbag.require_topic(bag, reader, "/x")
        with pytest.raises(InputFileError, match="carries std_msgs/msg/String; expected"):
            rosbag.require_topic(bag, reader, "/chatter", ["geometry_msgs/msg/PoseStamped"])


def test_missing_and_corrupt_bags_are_one_error(tmp_path: Path) -> None:
    with pytest.raises(InputFileError, match="no such bag"):
        with rosbag.open_bag(tmp_path / "none"):
            pass
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputFileError, match=r"no metadata\.yaml"):
        with rosbag.open_bag(tmp_path / "empty"):
            pass
    bag = tmp_path / "b"
    _tiny_bag(bag)
    mcap = next(bag.glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[:40])
    with pytest.raises(InputFileError, match="not a readable ROS 2 bag"):
        with rosbag.open_bag(bag) as reader:
            list(rosbag.read_messages(bag, reader, reader.connections))
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(InputFileError, match=re.escape(str(bad))):
        with rosbag.open_bag(bad) as reader:
            list(rosbag.read_messages(bad, reader, reader.connections))


# -- the bag writer ------------------------------------------------------------------------
START_NS = 1_765_000_000_123_456_789


def _series(rng: np.random.Generator, n: int, cov: bool) -> TwistSeries:
    t = np.sort(rng.uniform(0.0, 2.0, n))
    twist = rng.normal(size=(n, 6)) * [0.1, 0.2, 0.3, 10.0, 20.0, 30.0]
    ok = rng.uniform(size=n) > 0.1
    twist[~ok] = np.nan
    covariance = None
    if cov:
        m = rng.normal(size=(n, 6, 6))
        covariance = m @ np.swapaxes(m, 1, 2)
    return TwistSeries(t, twist, np.zeros(3), ok, covariance)


def _rows(s: TwistSeries, lo: int, hi: int) -> TwistSeries:
    cov = None if s.covariance is None else s.covariance[lo:hi]
    return TwistSeries(s.t_s[lo:hi], s.twist[lo:hi], s.origin_mm, s.ok[lo:hi], cov)


def _write_bag(path: Path, series: TwistSeries, samples: BeamSamples, **kw: object) -> Any:
    from ldvtool.core.se3 import integrate_twists

    predicted = np.diag([1e-4, 2e-4, 3e-4, 1.0, 2.0, 3.0])
    with rosbag.BagWriter(
        path,
        origin_mm=[70.0, -70.0, 840.0],
        calibration_text="format: ldvtool-calibration\nversion: 1\n",
        start_ns=START_NS,
        predicted_covariance=predicted,
        **kw,  # type: ignore[arg-type]
    ) as w:
        for lo in range(0, len(samples), 97):
            w.write_samples(samples.slice(lo, lo + 97))
        for lo in range(0, len(series), 50):
            w.write_twists(_rows(series, lo, lo + 50))
        ok = series.ok
        poses = integrate_twists(series.t_s[ok], series.twist[ok])
        w.write_poses(series.t_s[ok], poses)
    return predicted, poses


def _read_topic(bag: Path, topic: str) -> list[tuple[int, Any]]:
    with rosbag.open_bag(bag) as reader:
        conns = rosbag.require_topic(bag, reader, topic)
        return list(rosbag.read_messages(bag, reader, conns))


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
@pytest.mark.parametrize("seed", [0, 1])
def test_every_topic_reads_back_with_ros_conventions(
    tmp_path: Path, storage: str, seed: int
) -> None:
    """The twist in ROS's order and units (linear m/s first), the covariance row-major in
    (x, y, z, rotX, rotY, rotZ), the pose in metres on its topic and on /tf, the frames, the
    samples, the calibration text and the static transform: checked field by field on the
    messages rosbags decodes with the ROS definitions."""
    from ldvtool.core.se3 import quaternion_to_rotation

    rng = np.random.default_rng(seed)
    series = _series(rng, 400, cov=seed == 1)
    t = np.sort(rng.uniform(0, 2, 1000))
    samples = BeamSamples(
        t, rng.integers(1, 7, 1000), rng.normal(size=1000) * 50, rng.uniform(size=1000) > 0.2
    )
    bag = tmp_path / "out"
    predicted, poses = _write_bag(bag, series, samples, storage=storage)
    names = rosbag.BagNames()
    with rosbag.open_bag(bag) as reader:
        assert rosbag.bag_topics(reader) == {
            names.calibration: "std_msgs/msg/String",
            names.samples: "ldvtool_msgs/msg/BeamSamples",
            names.pose: "geometry_msgs/msg/PoseStamped",
            names.twist: "geometry_msgs/msg/TwistWithCovarianceStamped",
            "/tf": "tf2_msgs/msg/TFMessage",
            "/tf_static": "tf2_msgs/msg/TFMessage",
        }
        latched = [c for c in reader.connections if c.topic in ("/tf_static", names.calibration)]
        for c in latched:
            assert c.ext.offered_qos_profiles[0].durability.name == "TRANSIENT_LOCAL"

    ok = series.ok
    twists = _read_topic(bag, names.twist)
    assert len(twists) == int(ok.sum())
    stamps = np.array([s for s, _ in twists])
    want = START_NS + np.rint(series.t_s[ok] * 1e9).astype(np.int64)
    np.testing.assert_array_equal(stamps, want)
    for k, (_, msg) in enumerate(twists):
        row = np.flatnonzero(ok)[k]
        w, v = series.twist[row, :3], series.twist[row, 3:]
        tw = msg.twist.twist
        lin = [tw.linear.x, tw.linear.y, tw.linear.z]
        ang = [tw.angular.x, tw.angular.y, tw.angular.z]
        np.testing.assert_allclose(lin, v / 1000.0, rtol=1e-15)
        np.testing.assert_allclose(ang, w, rtol=1e-15)
        assert msg.header.frame_id == names.origin_frame
        assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == want[k]
        cov = np.asarray(msg.twist.covariance).reshape(6, 6)
        c = predicted if series.covariance is None else series.covariance[row]
        # ROS index 0..2: linear x, y, z (m/s); 3..5: angular (rad/s)
        assert cov[0, 0] == pytest.approx(c[3, 3] * 1e-6, rel=1e-12)
        assert cov[3, 3] == pytest.approx(c[0, 0], rel=1e-12)
        assert cov[0, 4] == pytest.approx(c[3, 1] * 1e-3, rel=1e-12)  # vx with wy
        assert cov[5, 2] == pytest.approx(c[2, 5] * 1e-3, rel=1e-12)  # wz with vz
        np.testing.assert_allclose(cov, cov.T)

    pose_msgs = _read_topic(bag, names.pose)
    tf_msgs = _read_topic(bag, "/tf")
    assert len(pose_msgs) == len(tf_msgs) == len(poses)
    for k in range(0, len(poses), 37):
        p = pose_msgs[k][1].pose
        assert pose_msgs[k][1].header.frame_id == names.origin_frame
        np.testing.assert_allclose(
            [p.position.x, p.position.y, p.position.z], poses[k, :3, 3] / 1000.0, rtol=1e-14
        )
        q = [p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]
        np.testing.assert_allclose(
            quaternion_to_rotation(np.array(q)), poses[k, :3, :3], atol=1e-14
        )
        (tr,) = tf_msgs[k][1].transforms
        assert (tr.header.frame_id, tr.child_frame_id) == (names.origin_frame, names.body_frame)
        assert [tr.transform.translation.x, tr.transform.rotation.w] == [
            p.position.x,
            p.orientation.w,
        ]

    (static,) = _read_topic(bag, "/tf_static")
    assert static[0] == START_NS
    (tr,) = static[1].transforms
    assert (tr.header.frame_id, tr.child_frame_id) == (names.camera_frame, names.origin_frame)
    v3 = tr.transform.translation
    np.testing.assert_allclose([v3.x, v3.y, v3.z], [0.07, -0.07, 0.84], rtol=1e-15)
    assert tr.transform.rotation.w == 1.0

    (cal,) = _read_topic(bag, names.calibration)
    assert cal[1].data.startswith("format: ldvtool-calibration")

    blocks = [m for _, m in _read_topic(bag, names.samples)]
    np.testing.assert_array_equal(np.concatenate([b.t_s for b in blocks]), samples.t_s)
    np.testing.assert_array_equal(np.concatenate([b.beam for b in blocks]), samples.beam)
    np.testing.assert_allclose(
        np.concatenate([b.velocity_m_s for b in blocks]), samples.velocity_mm_s / 1000, rtol=1e-15
    )
    np.testing.assert_array_equal(np.concatenate([b.valid for b in blocks]), samples.valid)
    assert blocks[0].start.sec * 10**9 + blocks[0].start.nanosec == START_NS


@pytest.mark.parametrize("frame", ["a", "ab", "abc", "abcd", "origin_frame_x"])
def test_fixed_layouts_are_rosbags_own_serialisation(frame: str) -> None:
    """The block serialisation gives byte for byte what rosbags serialises, for frame ids of
    every length modulo the alignment."""
    from ldvtool.io.rosbag_storage import payloads

    store = rosbag.typestore()
    t = store.types
    layouts = rosbag._fixed_layouts(rosbag.BagNames(origin_frame=frame, body_frame=frame * 2))
    rng = np.random.default_rng(3)
    stamp = t["builtin_interfaces/msg/Time"](sec=1765000000, nanosec=123)
    head = t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)
    x = rng.normal(size=43)
    V, Q = t["geometry_msgs/msg/Vector3"], t["geometry_msgs/msg/Quaternion"]
    twist = t[rosbag.TWIST_MSGTYPE](
        header=head,
        twist=t["geometry_msgs/msg/TwistWithCovariance"](
            twist=t["geometry_msgs/msg/Twist"](linear=V(*x[:3]), angular=V(*x[3:6])),
            covariance=x[6:42],
        ),
    )
    pose = t[rosbag.POSE_MSGTYPE](
        header=head,
        pose=t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](*x[:3]), orientation=Q(*x[3:7])
        ),
    )
    tf = t[rosbag.TF_MSGTYPE](
        transforms=[
            t["geometry_msgs/msg/TransformStamped"](
                header=head,
                child_frame_id=frame * 2,
                transform=t["geometry_msgs/msg/Transform"](
                    translation=V(*x[:3]), rotation=Q(*x[3:7])
                ),
            )
        ]
    )
    for key, msg, field, values in (
        ("twist", twist, None, None),
        ("pose", pose, "pose", x[:7]),
        ("tf", tf, "transform", x[:7]),
    ):
        block = layouts[key].empty(2)
        block["sec"], block["nanosec"] = 1765000000, 123
        if key == "twist":
            block["twist"], block["covariance"] = x[:6], x[6:42]
        else:
            block[field] = values
        want = bytes(store.serialize_cdr(msg, msg.__msgtype__))
        assert payloads(block)[1].tobytes() == want, key


def test_a_failed_write_leaves_no_bag_and_an_existing_one_needs_force(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    series = _series(rng, 50, cov=False)
    samples = BeamSamples(np.arange(10.0), np.ones(10), np.zeros(10))
    bag = tmp_path / "out"
    with pytest.raises(RuntimeError):
        with rosbag.BagWriter(bag, origin_mm=[0, 0, 0], calibration_text=None, start_ns=0) as w:
            w.write_twists(series)
            raise RuntimeError("stop")
    assert list(tmp_path.iterdir()) == []
    _write_bag(bag, series, samples)
    before = sorted(p.name for p in bag.iterdir())
    with pytest.raises(InputFileError, match="exists; give --force"):
        _write_bag(bag, series, samples)
    # with --force, a failure still leaves the old bag as it was
    with pytest.raises(RuntimeError):
        with rosbag.BagWriter(
            bag, origin_mm=[0, 0, 0], calibration_text=None, start_ns=0, force=True
        ):
            raise RuntimeError("stop")
    assert sorted(p.name for p in bag.iterdir()) == before
    assert [p.name for p in tmp_path.iterdir()] == ["out"]
    _write_bag(bag, series, samples, force=True)
    assert len(_read_topic(bag, "/ldvtool/twist")) == int(series.ok.sum())
    # a folder that is not a bag is never replaced
    other = tmp_path / "notes"
    other.mkdir()
    (other / "mine.txt").write_text("keep")
    with pytest.raises(InputFileError, match="is not a ROS 2 bag"):
        rosbag.check_bag_output(other, force=True)


def test_bag_names_parse_and_refuse_unknown_keys() -> None:
    from ldvtool.errors import OptionError

    names = rosbag.BagNames.parse(["twist=/rig/twist", "body_frame=target"])
    assert (names.twist, names.body_frame, names.pose) == ("/rig/twist", "target", "/ldvtool/pose")
    with pytest.raises(OptionError, match="did you mean `twist`"):
        rosbag.BagNames.parse(["twst=/x"])
    with pytest.raises(OptionError, match="expected KEY=NAME"):
        rosbag.BagNames.parse(["twist"])


@pytest.mark.parametrize("at", [0.1, 0.2, 0.3, 0.45, 0.6, 0.7, 0.8])
def test_a_damaged_chunk_is_an_error_not_other_samples(tmp_path: Path, at: float) -> None:
    """40 bytes zeroed in the compressed chunks of a bag ldvtool wrote: reading its samples
    is one error naming the bag and the topic (LZ4's checksum), never changed values."""
    from ldvtool.io.recording import RecordingReader

    rng = np.random.default_rng(5)
    n = 3000
    samples = BeamSamples(np.arange(n) / 1500.0, np.arange(n) % 6 + 1, rng.normal(size=n) * 30)
    bag = tmp_path / "rec"
    with rosbag.BagWriter(bag, origin_mm=[0, 0, 0], calibration_text=None, start_ns=START_NS) as w:
        for lo in range(0, n, 128):
            w.write_samples(samples.slice(lo, lo + 128))
    mcap = next(bag.glob("*.mcap"))
    data = bytearray(mcap.read_bytes())
    k = int(len(data) * at)
    data[k : k + 40] = bytes(40)
    mcap.write_bytes(bytes(data))
    with pytest.raises(InputFileError, match=r"rec: not a readable ROS 2 bag: the messages of "):
        RecordingReader(bag).read_all()


def test_a_bag_is_a_recording(tmp_path: Path) -> None:
    """The samples of a bag read back through the recording reader: the same rows as
    written (velocity through m/s and back), its metadata from metadata.yaml, the start time
    from the messages; a bag without the topic names the topics it has."""
    from ldvtool.errors import RecordingError
    from ldvtool.io.recording import ImportOptions, RecordingReader

    rng = np.random.default_rng(8)
    n = 3000
    t = np.arange(n) / 1500.0
    samples = BeamSamples(
        t, np.arange(n) % 6 + 1, rng.normal(size=n) * 30, rng.uniform(size=n) > 0.1
    )
    bag = tmp_path / "rec"
    md = {"mode": "time-division", "slot_rate_hz": 1500.0, "beam_ids": [1, 2, 3, 4, 5, 6]}
    with rosbag.BagWriter(
        bag, origin_mm=[0, 0, 0], calibration_text=None, start_ns=START_NS, recording_metadata=md
    ) as w:
        for lo in range(0, n, 128):
            w.write_samples(samples.slice(lo, lo + 128))
    reader = RecordingReader(bag, known_ids=range(1, 7), chunk_rows=1000)
    assert reader.kind == "bag" and reader.n_rows == n
    assert reader.metadata["slot_rate_hz"] == 1500.0
    from ldvtool.io.provenance import parse_utc_ns

    assert parse_utc_ns(reader.metadata["start_utc"]) == START_NS
    chunks = list(reader.chunks())
    assert all(len(c) <= 1000 + 128 for c in chunks)
    got = BeamSamples.concatenate(chunks)
    np.testing.assert_array_equal(got.t_s, samples.t_s)
    np.testing.assert_array_equal(got.beam, samples.beam)
    np.testing.assert_array_equal(got.valid, samples.valid)
    np.testing.assert_allclose(got.velocity_mm_s, samples.velocity_mm_s, rtol=1e-15)
    with pytest.raises(InputFileError, match=r"no topic /x; its topics are /ldvtool/beam_samples"):
        RecordingReader(bag, imported=ImportOptions(bag_topic="/x"))
    with pytest.raises(RecordingError, match=r"the recording's beams \[1, 2, 3, 4, 5, 6\] do"):
        RecordingReader(bag, known_ids=range(1, 6))
    # any bag with the sample topic, such as a bare MCAP file without metadata.yaml
    bare = next(bag.glob("*.mcap"))
    assert len(RecordingReader(bare).read_all()) == n
    # whose rows are checked as any recording's
    with pytest.raises(RecordingError, match="row 6: beam 6 is not in the calibration"):
        RecordingReader(bare, known_ids=range(1, 6)).read_all()
