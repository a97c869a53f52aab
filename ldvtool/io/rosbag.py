"""ROS 2 bags (rosbag2, MCAP or SQLite 3 storage) through ``rosbags``, a pure-Python library.

``rosbags`` is the optional extra ``ros`` (``pip install "ldvtool[ros]"``); it is imported
only inside the functions here that need it, and a missing install is one
:class:`~ldvtool.errors.LdvError` naming the extra (:func:`require_rosbags`).

Reading (shared by every command that reads bags):

- :func:`open_bag`: a bag folder (or a bare ``.mcap`` / ``.db3`` file) opened for reading, every
  type defined in the bag registered; a missing or damaged bag is one
  :class:`~ldvtool.errors.InputFileError` naming it;
- :func:`bag_topics`: its topics and their message types;
- :func:`require_topic`: the connections of one topic, or an error naming the topics the bag
  has;
- :func:`read_messages`: the decoded messages of one topic, with their bag time stamps.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from ldvtool.errors import InputFileError, LdvError

#: The ROS 2 distribution whose message definitions the bags are written with.
ROS_DISTRO = "jazzy"


def require_rosbags() -> Any:
    """The ``rosbags`` package; :class:`LdvError` naming the extra when it is not installed."""
    try:
        import rosbags
    except ImportError:
        raise LdvError(
            'ROS 2 bags need the optional package rosbags: pip install "ldvtool[ros]"'
        ) from None
    return rosbags


def typestore() -> Any:
    """The ``rosbags`` typestore of :data:`ROS_DISTRO`'s message definitions."""
    require_rosbags()
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def _bag_errors() -> tuple[type[BaseException], ...]:
    """What ``rosbags`` raises on a damaged or unreadable bag."""
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag2 import ReaderError

    return (AnyReaderError, ReaderError, OSError, ValueError, KeyError, EOFError, AssertionError)


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


@contextlib.contextmanager
def open_bag(path: str | os.PathLike[str]) -> Iterator[Any]:
    """Open the ROS 2 bag ``path`` for reading: a rosbag2 folder (with its ``metadata.yaml``)
    or one ``.mcap`` / ``.db3`` storage file.

    Yields a ``rosbags.highlevel.AnyReader`` with the message types the bag defines
    registered (so that its own types, such as ldvtool's beam samples, decode too).

    Raises
    ------
    InputFileError
        ``path`` does not exist, is not a bag, or cannot be read (``bag: not a readable ROS 2
        bag (...)``).
    LdvError
        ``rosbags`` is not installed.
    """
    require_rosbags()
    from rosbags.highlevel import AnyReader

    bag = Path(path)
    if not os.path.lexists(bag):
        raise InputFileError(bag, "no such bag folder or file")
    if bag.is_dir() and not (bag / "metadata.yaml").is_file():
        raise InputFileError(bag, "not a ROS 2 bag: the folder has no metadata.yaml")
    if bag.is_file() and bag.suffix.lower() not in (".mcap", ".db3"):
        raise InputFileError(
            bag, "not a ROS 2 bag: give its folder, or a .mcap or .db3 storage file"
        )
    errors = _bag_errors()
    reader = AnyReader([bag], default_typestore=typestore())
    try:
        reader.open()
    except errors as exc:
        raise InputFileError(bag, f"not a readable ROS 2 bag ({_one_line(exc)})") from None
    try:
        yield reader
    finally:
        with contextlib.suppress(*errors):
            reader.close()


def bag_topics(reader: Any) -> dict[str, str]:
    """The topics of the open bag ``reader`` (:func:`open_bag`) and their message types
    (``{"/ldvtool/twist": "geometry_msgs/msg/TwistWithCovarianceStamped", ...}``), sorted by
    topic."""
    return {c.topic: c.msgtype for c in sorted(reader.connections, key=lambda c: c.topic)}


def describe_topics(topics: dict[str, str]) -> str:
    """``/a (pkg/msg/A), /b (pkg/msg/B)``, or ``none`` for a bag without topics."""
    return ", ".join(f"{t} ({m})" for t, m in topics.items()) or "none"


def require_topic(
    path: str | os.PathLike[str],
    reader: Any,
    topic: str,
    msgtypes: Sequence[str] | None = None,
) -> list[Any]:
    """The connections of ``topic`` in the open bag ``reader`` (the bag ``path``).

    Parameters
    ----------
    msgtypes:
        The message types accepted on it (None: any).

    Raises
    ------
    InputFileError
        The bag has no such topic (``bag: no topic /x; its topics are /a (pkg/msg/A), ...``),
        or the topic carries another type.
    """
    connections = [c for c in reader.connections if c.topic == topic]
    if not connections:
        raise InputFileError(
            path, f"no topic {topic}; its topics are {describe_topics(bag_topics(reader))}"
        )
    if msgtypes is not None:
        wrong = sorted({c.msgtype for c in connections if c.msgtype not in msgtypes})
        if wrong:
            raise InputFileError(
                path,
                f"topic {topic} carries {', '.join(wrong)}; expected {' or '.join(msgtypes)}",
            )
    return connections


def read_messages(
    path: str | os.PathLike[str], reader: Any, connections: Sequence[Any]
) -> Iterator[tuple[int, Any]]:
    """The messages of ``connections`` (:func:`require_topic`) in bag time order, decoded:
    ``(bag time stamp in ns since the Unix epoch, message)``; :class:`InputFileError` naming
    the bag ``path`` and the topic where a message cannot be read or decoded."""
    errors = _bag_errors()
    it = reader.messages(connections=list(connections))
    while True:
        try:
            connection, stamp_ns, raw = next(it)
        except StopIteration:
            return
        except errors as exc:
            raise InputFileError(path, f"cannot read the messages ({_one_line(exc)})") from None
        try:
            message = reader.deserialize(raw, connection.msgtype)
        except errors as exc:
            raise InputFileError(
                path,
                f"topic {connection.topic}: a {connection.msgtype} message at "
                f"{stamp_ns} ns cannot be decoded ({_one_line(exc)})",
            ) from None
        yield int(stamp_ns), message
