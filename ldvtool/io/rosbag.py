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
- :func:`read_messages`: the decoded messages of one topic, with their bag time stamps;
- :class:`BagSamples`: the beam samples of a bag, read as a recording.

Writing (``replay --bag``, ``measure --bag``; see ``docs/formats.md`` for every topic, frame and
field): :class:`BagWriter` builds the bag in a staging folder and renames it into place; the
conversion of ldvtool's twists and covariances to ROS's order and units is :func:`ros_twist`
and :func:`ros_covariance` (the one place it lives); topic names and frame ids are
:class:`BagNames`. What a replay and a measurement put into it is in
:mod:`ldvtool.io.rosbag_runs`, the block-at-a-time storage in :mod:`ldvtool.io.rosbag_storage`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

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
    """What reading a damaged bag raises: ``rosbags``' own errors, and anything its parsers
    hit on bytes that are not what they should be (sizes that overflow, memory for a length
    read from garbage, short structs, bad compressed data); all of them mean "this bag cannot
    be read", and become one error naming it."""
    return (Exception,)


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
            topics = ", ".join(sorted({c.topic for c in connections}))
            raise InputFileError(
                path,
                f"not a readable ROS 2 bag: the messages of {topics} cannot be read "
                f"({_one_line(exc)})",
            ) from None
        try:
            message = reader.deserialize(raw, connection.msgtype)
        except errors as exc:
            raise InputFileError(
                path,
                f"topic {connection.topic}: a {connection.msgtype} message at "
                f"{stamp_ns} ns cannot be decoded ({_one_line(exc)})",
            ) from None
        yield int(stamp_ns), message


# -- what ldvtool writes ---------------------------------------------------------------------
#: ldvtool's own message type for beam samples, defined in every bag that carries it.
SAMPLES_MSGTYPE = "ldvtool_msgs/msg/BeamSamples"
SAMPLES_MSGDEF = """\
# A block of laser Doppler beam samples, in time order: the rows of an ldvtool recording.
std_msgs/Header header          # stamp: the first sample's time; frame_id: the camera frame
builtin_interfaces/Time start   # the recording's start (UTC): sample k is at start + t_s[k]
float64[] t_s                   # sample times since start, s
int32[] beam                    # beam ids, as in the calibration file
float64[] velocity_m_s          # velocity along the beam's direction, m/s (+: away from the rig)
uint8[] valid                   # 1: valid; 0: the source flagged the sample
"""
TWIST_MSGTYPE = "geometry_msgs/msg/TwistWithCovarianceStamped"
POSE_MSGTYPE = "geometry_msgs/msg/PoseStamped"
TF_MSGTYPE = "tf2_msgs/msg/TFMessage"
CALIBRATION_MSGTYPE = "std_msgs/msg/String"
#: The storage plugins of ``--bag-storage``.
STORAGES = ("mcap", "sqlite3")


@dataclasses.dataclass(frozen=True)
class BagNames:
    """The topic names and frame ids of the bags ldvtool writes (``--bag-name KEY=NAME``).

    Frames: ``camera_frame`` is the calibration camera's (OpenCV axes, x right, y down,
    z forward); ``origin_frame`` has the same axes with its origin at the computation origin
    c, the frame of the twists (a static transform from the camera frame on ``tf_static``);
    ``body_frame`` is the moving body, which coincides with ``origin_frame`` at the first
    estimate (its pose on ``pose`` and ``tf``).
    """

    twist: str = "/ldvtool/twist"
    pose: str = "/ldvtool/pose"
    samples: str = "/ldvtool/beam_samples"
    calibration: str = "/ldvtool/calibration"
    tf: str = "/tf"
    tf_static: str = "/tf_static"
    camera_frame: str = "ldv_camera"
    origin_frame: str = "ldv_origin"
    body_frame: str = "ldv_body"

    @classmethod
    def parse(cls, items: Sequence[str]) -> BagNames:
        """Names from ``KEY=NAME`` items (``twist=/rig/twist``); :class:`OptionError` for an
        item without ``=``, an unknown key (naming the nearest) or an empty name."""
        from ldvtool.errors import OptionError
        from ldvtool.io.keys import unknown_key_message

        keys = [f.name for f in dataclasses.fields(cls)]
        given: dict[str, str] = {}
        for item in items:
            key, sep, name = item.partition("=")
            key, name = key.strip(), name.strip()
            if not sep:
                raise OptionError(
                    f"--bag-name {item!r}: expected KEY=NAME (keys: {', '.join(keys)})"
                )
            if key not in keys:
                raise OptionError(f"--bag-name {item!r}: {unknown_key_message(key, keys)}")
            if not name or any(c.isspace() for c in name):
                raise OptionError(
                    f"--bag-name {item!r}: the name must be non-empty, without spaces"
                )
            given[key] = name
        return cls(**given)


def check_bag_output(path: str | os.PathLike[str], *, force: bool) -> None:
    """Before any work: refuse a bag folder that exists unless ``force``, and with ``force``
    one that is not a bag ldvtool may replace (a folder holding something other than a
    rosbag2: no ``metadata.yaml``, and not empty), or whose parent folder does not exist."""
    from ldvtool.io.atomic import check_output_folder

    bag = Path(path)
    parent = bag.resolve().parent
    if not parent.is_dir():
        raise InputFileError(bag, f"cannot write: folder {parent} does not exist")
    if not os.path.lexists(bag):
        return
    if not force:
        raise InputFileError(bag, "exists; give --force to replace it")
    check_output_folder(bag)
    if not (bag / "metadata.yaml").is_file() and any(bag.iterdir()):
        raise InputFileError(
            bag, "exists and is not a ROS 2 bag (no metadata.yaml): refusing to replace it"
        )


def start_stamp_ns(metadata: Mapping[str, Any]) -> tuple[int, str | None]:
    """The recording's start (``start_utc`` metadata, ISO 8601 UTC) in ns since the Unix epoch,
    and a warning when it states none (the stamps then count from the epoch)."""
    text = metadata.get("start_utc")
    if text is None:
        return 0, (
            "the recording states no start_utc: the bag's time stamps count from "
            "1970-01-01T00:00:00Z (the Unix epoch)"
        )
    from ldvtool.io.provenance import parse_utc_ns

    return parse_utc_ns(str(text)), None


# -- conventions: ldvtool's twist to ROS's ---------------------------------------------------
#: ROS's (vx, vy, vz, wx, wy, wz) from ldvtool's (wx, wy, wz, vx, vy, vz): indices.
ROS_ORDER = np.array([3, 4, 5, 0, 1, 2])
#: ldvtool's units (mm/s for v, rad/s for w) to ROS's (m/s, rad/s), in ROS's order.
ROS_SCALE = np.array([1e-3, 1e-3, 1e-3, 1.0, 1.0, 1.0])


def ros_twist(twist: NDArray[np.float64]) -> NDArray[np.float64]:
    """(K, 6) ldvtool twists ``(w rad/s, v mm/s)`` -> ROS ``(linear m/s, angular rad/s)``."""
    return np.asarray(twist, dtype=np.float64)[..., ROS_ORDER] * ROS_SCALE


def ros_covariance(cov: NDArray[np.float64]) -> NDArray[np.float64]:
    """(K, 6, 6) covariances in ldvtool's order and units -> (K, 36) row-major in ROS's order
    ``(x, y, z, rotX, rotY, rotZ)`` and units (m/s, rad/s)."""
    c = np.asarray(cov, dtype=np.float64)[..., ROS_ORDER, :][..., ROS_ORDER]
    c = c * ROS_SCALE[:, None] * ROS_SCALE[None, :]
    return c.reshape(*c.shape[:-2], 36)


def _fixed_layouts(names: BagNames) -> dict[str, Any]:
    """The fixed CDR layouts of the messages written at the estimate rate."""
    from ldvtool.io.rosbag_storage import FixedMessage

    stamp = [("sec", "i4", 1), ("nanosec", "u4", 1)]
    return {
        "twist": FixedMessage(
            [*stamp, ("string", names.origin_frame), ("twist", "f8", 6), ("covariance", "f8", 36)]
        ),
        "pose": FixedMessage([*stamp, ("string", names.origin_frame), ("pose", "f8", 7)]),
        "tf": FixedMessage(
            [
                ("count", 1),
                *stamp,
                ("string", names.origin_frame),
                ("string", names.body_frame),
                ("transform", "f8", 7),
            ]
        ),
    }


def _latched_qos() -> Any:
    """Durability transient-local, keep last 1: a late subscriber still gets the message."""
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    zero = QosTime(0, 0)
    return Qos(
        QosHistory.KEEP_LAST,
        1,
        QosReliability.RELIABLE,
        QosDurability.TRANSIENT_LOCAL,
        zero,
        zero,
        QosLiveliness.AUTOMATIC,
        zero,
        False,
    )


def samples_typestore() -> Any:
    """:func:`typestore` with ldvtool's beam-sample message type registered."""
    from rosbags.typesys import get_types_from_msg

    store = typestore()
    store.register(get_types_from_msg(SAMPLES_MSGDEF, SAMPLES_MSGTYPE))
    return store


class BagWriter:
    """Write a rosbag2 of ldvtool's results, block by block; the bag appears only on success.

    The bag is built in a staging folder beside ``path`` and renamed into place when the
    ``with`` block ends without an exception (an existing bag is replaced then, with
    ``force``, see :func:`check_bag_output`); on an exception the staging folder is removed
    and nothing is left.

    Topics (names from ``names``; see ``docs/formats.md``): the calibration's text once on a
    latched topic and the static transform camera -> origin frame, at ``start_ns``; then
    :meth:`write_samples`, :meth:`write_twists` and :meth:`write_poses` add theirs, stamped
    ``start_ns`` + sample time.

    Parameters
    ----------
    path:
        The bag folder to write.
    origin_mm:
        (3,) the computation origin c in the camera frame, mm.
    calibration_text:
        The calibration file's text (YAML), or None to leave that topic out.
    start_ns:
        The recording's start, ns since the Unix epoch (sample time 0).
    predicted_covariance:
        (6, 6) the twist covariance (rad/s, mm/s) for estimates without one of their own.
    names:
        Topic names and frame ids.
    storage:
        ``mcap`` (default) or ``sqlite3``.
    force:
        Replace an existing bag.
    recording_metadata:
        The recording's metadata (mode, rate, beam ids, ``start_utc``), kept in the bag's
        ``metadata.yaml`` (``custom_data``) so that the bag replays as the recording did.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        origin_mm: Any,
        calibration_text: str | None,
        start_ns: int,
        predicted_covariance: NDArray[np.float64] | None = None,
        names: BagNames | None = None,
        storage: str = "mcap",
        force: bool = False,
        recording_metadata: Mapping[str, Any] | None = None,
    ) -> None:
        if storage not in STORAGES:
            raise ValueError(f"storage must be one of {STORAGES}, got {storage!r}")
        self.path = Path(path)
        self.origin_mm = np.asarray(origin_mm, dtype=np.float64).reshape(3)
        self.calibration_text = calibration_text
        self.start_ns = int(start_ns)
        cov = np.full((6, 6), np.nan) if predicted_covariance is None else predicted_covariance
        self._predicted_ros = ros_covariance(np.asarray(cov, dtype=np.float64))
        self.names = names or BagNames()
        self.storage = storage
        self.force = force
        self.recording_metadata = dict(recording_metadata or {})
        self.counts = {"samples": 0, "twists": 0, "poses": 0}
        self._writer: Any = None
        self._staging: Path | None = None
        self._q_last: NDArray[np.float64] | None = None

    # opening and closing
    def __enter__(self) -> BagWriter:
        require_rosbags()
        import json
        import tempfile

        from rosbags.rosbag2 import StoragePlugin

        from ldvtool.io.rosbag_storage import bulk_writer, bulk_writer_class

        check_bag_output(self.path, force=self.force)
        parent = self.path.resolve().parent
        try:
            self._staging = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.", dir=parent))
        except OSError as exc:
            raise InputFileError(self.path, f"cannot write: {exc.strerror or exc}") from None
        try:
            plugin = StoragePlugin.MCAP if self.storage == "mcap" else StoragePlugin.SQLITE3
            cls = bulk_writer_class(self.storage)
            self._writer = cls(self._staging / self.path.name, version=9, storage_plugin=plugin)
            self._writer.open()
            self._writer.set_custom_data(
                RECORDING_METADATA_KEY, json.dumps(self.recording_metadata, sort_keys=True)
            )
            self._store = samples_typestore()
            self._open_topics()
            self._bulk = bulk_writer(self._writer)
            self._layouts = _fixed_layouts(self.names)
            self._write_static()
        except BaseException as err:
            self._discard()
            if isinstance(err, OSError):
                raise InputFileError(self.path, f"cannot write: {err.strerror or err}") from None
            raise
        return self

    def _open_topics(self) -> None:
        n, w, ts = self.names, self._writer, self._store
        latched = [_latched_qos()]
        self._conn = {
            "samples": w.add_connection(n.samples, SAMPLES_MSGTYPE, typestore=ts),
            "twist": w.add_connection(n.twist, TWIST_MSGTYPE, typestore=ts),
            "pose": w.add_connection(n.pose, POSE_MSGTYPE, typestore=ts),
            "tf": w.add_connection(n.tf, TF_MSGTYPE, typestore=ts),
            "tf_static": w.add_connection(
                n.tf_static, TF_MSGTYPE, typestore=ts, offered_qos_profiles=latched
            ),
        }
        if self.calibration_text is not None:
            self._conn["calibration"] = w.add_connection(
                n.calibration, CALIBRATION_MSGTYPE, typestore=ts, offered_qos_profiles=latched
            )

    def _write_static(self) -> None:
        ts, t = self._store, self._store.types
        sec, nsec = divmod(self.start_ns, 1_000_000_000)
        stamp = t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
        origin_m = self.origin_mm / 1000.0
        transform = t["geometry_msgs/msg/TransformStamped"](
            header=t["std_msgs/msg/Header"](stamp=stamp, frame_id=self.names.camera_frame),
            child_frame_id=self.names.origin_frame,
            transform=t["geometry_msgs/msg/Transform"](
                translation=t["geometry_msgs/msg/Vector3"](
                    x=origin_m[0], y=origin_m[1], z=origin_m[2]
                ),
                rotation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            ),
        )
        msg = t[TF_MSGTYPE](transforms=[transform])
        self._writer.write(
            self._conn["tf_static"], self.start_ns, ts.serialize_cdr(msg, TF_MSGTYPE)
        )
        if self.calibration_text is not None:
            text = t[CALIBRATION_MSGTYPE](data=self.calibration_text)
            data = ts.serialize_cdr(text, CALIBRATION_MSGTYPE)
            self._writer.write(self._conn["calibration"], self.start_ns, data)

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is not None:
            self._discard()
            return
        import shutil

        assert self._staging is not None
        try:
            self._writer.close()
            self._writer = None
            if os.path.lexists(self.path):
                check_bag_output(self.path, force=self.force)
                shutil.rmtree(self.path)
            os.replace(self._staging / self.path.name, self.path)
        except OSError as err:
            self._discard()
            raise InputFileError(self.path, f"cannot write: {err.strerror or err}") from None
        except BaseException:
            self._discard()
            raise
        shutil.rmtree(self._staging, ignore_errors=True)
        self._staging = None

    def _discard(self) -> None:
        import shutil

        if self._writer is not None:
            with contextlib.suppress(Exception):
                self._writer.abort()
            self._writer = None
        if self._staging is not None:
            shutil.rmtree(self._staging, ignore_errors=True)
            self._staging = None

    def add_metadata(self, extra: Mapping[str, Any]) -> None:
        """Metadata known at the end (a replay's reference alignment): each key in
        ``metadata.yaml``'s ``custom_data`` as ``ldvtool.KEY``, its value in JSON."""
        import json

        for key, value in extra.items():
            self._writer.set_custom_data(
                f"ldvtool.{key}", json.dumps(value, sort_keys=True, allow_nan=False)
            )

    # messages
    def stamps_ns(self, t_s: NDArray[np.float64]) -> NDArray[np.int64]:
        """(K,) bag stamps of sample times: ``start_ns`` + ``t_s``, ns (rounded)."""
        t = np.asarray(t_s, dtype=np.float64)
        stamps = self.start_ns + np.rint(t * 1e9).astype(np.int64)
        if len(stamps) and int(stamps.min()) < 0:
            raise LdvError(
                f"{self.path}: a time stamp before 1970-01-01 (the Unix epoch): the recording's "
                "start_utc and its times put a sample there"
            )
        return stamps

    def write_samples(self, samples: Any) -> None:
        """Append a block of :class:`~ldvtool.core.samples.BeamSamples` as one message."""
        n = len(samples)
        if n == 0:
            return
        t = self._store.types
        first = int(self.stamps_ns(samples.t_s[:1])[0])
        sec, nsec = divmod(first, 1_000_000_000)
        s0, n0 = divmod(self.start_ns, 1_000_000_000)
        msg = t[SAMPLES_MSGTYPE](
            header=t["std_msgs/msg/Header"](
                stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                frame_id=self.names.camera_frame,
            ),
            start=t["builtin_interfaces/msg/Time"](sec=s0, nanosec=n0),
            t_s=np.ascontiguousarray(samples.t_s, dtype=np.float64),
            beam=np.ascontiguousarray(samples.beam, dtype=np.int32),
            velocity_m_s=np.ascontiguousarray(samples.velocity_mm_s, dtype=np.float64) / 1000.0,
            valid=np.ascontiguousarray(samples.valid, dtype=np.uint8),
        )
        self._writer.write(
            self._conn["samples"], first, self._store.serialize_cdr(msg, SAMPLES_MSGTYPE)
        )
        self.counts["samples"] += n

    def write(self, series: Any) -> None:
        """:meth:`write_twists` (the twist writer's protocol of :mod:`ldvtool.core.replay`)."""
        self.write_twists(series)

    def write_twists(self, series: Any) -> None:
        """Append the estimated rows of a :class:`~ldvtool.core.samples.TwistSeries` (rows
        not estimated are left out), each with its covariance, else the predicted one."""
        from ldvtool.io.rosbag_storage import stamp_fields

        ok = np.asarray(series.ok, dtype=bool)
        if not ok.any():
            return
        t_s = series.t_s[ok]
        stamps = self.stamps_ns(t_s)
        msgs = self._layouts["twist"].empty(len(t_s))
        msgs["sec"], msgs["nanosec"] = stamp_fields(stamps)
        msgs["twist"] = ros_twist(series.twist[ok])
        if series.covariance is not None:
            msgs["covariance"] = ros_covariance(series.covariance[ok])
        else:
            msgs["covariance"] = self._predicted_ros
        self._bulk.write_many(self._conn["twist"], stamps, msgs)
        self.counts["twists"] += len(t_s)

    def write_poses(self, t_s: NDArray[np.float64], poses: NDArray[np.float64]) -> None:
        """Append poses (K,) times, s, and (K, 4, 4) poses of the body in the origin frame
        (translation mm), on the pose topic (PoseStamped) and on ``tf``."""
        from ldvtool.core.se3 import continuous_quaternions
        from ldvtool.io.rosbag_storage import stamp_fields

        if len(t_s) == 0:
            return
        stamps = self.stamps_ns(t_s)
        q = continuous_quaternions(poses[:, :3, :3], self._q_last)
        self._q_last = q[-1].copy()
        values = np.column_stack([poses[:, :3, 3] / 1000.0, q])
        sec, nsec = stamp_fields(stamps)
        pose = self._layouts["pose"].empty(len(t_s))
        pose["sec"], pose["nanosec"], pose["pose"] = sec, nsec, values
        self._bulk.write_many(self._conn["pose"], stamps, pose)
        tf = self._layouts["tf"].empty(len(t_s))
        tf["sec"], tf["nanosec"], tf["transform"] = sec, nsec, values
        self._bulk.write_many(self._conn["tf"], stamps, tf)
        self.counts["poses"] += len(t_s)


#: The key of ``metadata.yaml``'s ``custom_data`` holding the recording's metadata (JSON).
RECORDING_METADATA_KEY = "ldvtool.recording"


def _custom_metadata(bag: Path) -> dict[str, Any]:
    """The recording metadata stored in a bag folder's ``metadata.yaml`` (empty without)."""
    import json

    import yaml

    meta = bag / "metadata.yaml"
    if not meta.is_file():
        return {}
    try:
        doc = yaml.safe_load(meta.read_text(encoding="utf-8"))
        text = doc["rosbag2_bagfile_information"].get("custom_data") or {}
        value = json.loads(text[RECORDING_METADATA_KEY]) if RECORDING_METADATA_KEY in text else {}
    except (OSError, UnicodeDecodeError, yaml.YAMLError, KeyError, TypeError, AttributeError):
        raise InputFileError(bag, "metadata.yaml: not a rosbag2 metadata file") from None
    except ValueError:
        raise InputFileError(
            bag, f"metadata.yaml: custom_data {RECORDING_METADATA_KEY}: not JSON"
        ) from None
    if not isinstance(value, dict):
        raise InputFileError(
            bag, f"metadata.yaml: custom_data {RECORDING_METADATA_KEY}: not a mapping"
        )
    return value


class BagSamples:
    """The beam samples of a ROS 2 bag read as a recording (the reader behind
    :class:`ldvtool.io.recording.RecordingReader` for bags).

    Parameters
    ----------
    path:
        The bag (folder, or a ``.mcap`` / ``.db3`` file).
    topic:
        The topic of :data:`SAMPLES_MSGTYPE` messages (None: :class:`BagNames`' default).

    Attributes
    ----------
    metadata:
        The recording's metadata as ldvtool stored it in ``metadata.yaml`` (mode, rate, beam
        ids, ``start_utc``); ``start_utc`` from the first message when it is not there.
    n_rows:
        The number of samples on the topic.
    """

    metadata_place = "metadata.yaml custom_data"

    def __init__(self, path: str | os.PathLike[str], topic: str | None = None) -> None:
        from ldvtool.io.provenance import format_utc_ns

        self.path = Path(path)
        self.topic = topic or BagNames().samples
        self.where = f"on topic {self.topic}"
        self.n_rows = 0
        start_ns = None
        with open_bag(self.path) as reader:
            connections = require_topic(self.path, reader, self.topic, [SAMPLES_MSGTYPE])
            for _, msg in read_messages(self.path, reader, connections):
                self._check(msg)
                if start_ns is None:
                    start_ns = msg.start.sec * 1_000_000_000 + msg.start.nanosec
                self.n_rows += len(msg.t_s)
        self.metadata = _custom_metadata(self.path) if self.path.is_dir() else {}
        if start_ns is not None:
            self.metadata.setdefault("start_utc", format_utc_ns(start_ns))

    def _check(self, msg: Any) -> None:
        fields = ("t_s", "beam", "velocity_m_s", "valid", "start.sec", "start.nanosec")
        for field in fields:
            value = msg
            for part in field.split("."):
                value = getattr(value, part, None)
            if value is None:
                raise InputFileError(
                    self.path,
                    f"topic {self.topic}: its {SAMPLES_MSGTYPE} messages have no field {field} "
                    "(the bag's definition of the type is not ldvtool's)",
                )
        lengths = {len(msg.t_s), len(msg.beam), len(msg.velocity_m_s), len(msg.valid)}
        if len(lengths) != 1:
            raise InputFileError(
                self.path,
                f"topic {self.topic}: a message's t_s, beam, velocity_m_s and valid differ in "
                f"length ({len(msg.t_s)}, {len(msg.beam)}, {len(msg.velocity_m_s)}, "
                f"{len(msg.valid)})",
            )

    def columns(
        self, chunk_rows: int
    ) -> Iterator[tuple[NDArray[np.float64], NDArray[Any], NDArray[np.float64], NDArray[Any]]]:
        """``(t_s, beam, velocity_mm_s, valid)`` of up to about ``chunk_rows`` samples at a
        time (whole messages), in bag order."""
        parts: list[Any] = []
        rows = 0
        with open_bag(self.path) as reader:
            connections = require_topic(self.path, reader, self.topic, [SAMPLES_MSGTYPE])
            for _, msg in read_messages(self.path, reader, connections):
                self._check(msg)
                parts.append(msg)
                rows += len(msg.t_s)
                if rows >= chunk_rows:
                    yield _joined(parts)
                    parts, rows = [], 0
        if parts:
            yield _joined(parts)


def _joined(
    msgs: list[Any],
) -> tuple[NDArray[np.float64], NDArray[Any], NDArray[np.float64], NDArray[Any]]:
    """The columns of consecutive sample messages, velocity back in mm/s."""
    return (
        np.concatenate([np.asarray(m.t_s, dtype=np.float64) for m in msgs]),
        np.concatenate([np.asarray(m.beam) for m in msgs]),
        np.concatenate([np.asarray(m.velocity_m_s, dtype=np.float64) for m in msgs]) * 1000.0,
        np.concatenate([np.asarray(m.valid) for m in msgs]),
    )
