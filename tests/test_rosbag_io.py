"""ROS 2 bags: opening, topics, the bag writer and bags read back as recordings."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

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
