"""Pose files from trackers: one reader layer for the formats trackers write.

:func:`read_pose_trajectory` reads a tracker's poses ``T_W_M(t)`` (a marker frame M in the
tracker's world frame W, on the tracker's clock) into a
:class:`~ldvtool.core.trajectory.PoseTrajectory`, translation in mm, whatever the file's unit.
The format is told from the file (:func:`reference_format`) or given:

``tum``
    TUM trajectories (evo's format, and ldvtool's ``--pose-out x.tum``): lines
    ``t tx ty tz qx qy qz qw`` separated by spaces, translation in **metres**, ``#`` comments.
``pose-csv``
    ldvtool's pose CSV (``--pose-out x.csv``): header ``t_s,x_mm,y_mm,z_mm,qx,qy,qz,qw``.
``motive``
    OptiTrack Motive's CSV export: the first line of ``key,value`` pairs (``Format Version``,
    ``Rotation Type``, ``Length Units``, ...), then the rows ``Type``, ``Name``, ``ID``, the
    ``Rotation``/``Position`` row and the ``Frame,Time (Seconds),X,Y,Z,W,X,Y,Z`` header; one
    rigid body's columns are read (chosen by name when the file holds several). Its rotation
    must be exported as quaternions; positions are in the ``Length Units`` the header states.
    Empty cells (frames where the body was not tracked) are frames without a pose.
``columns``
    Any other CSV with named columns: which columns hold the time, the position (and its
    unit) and the rotation (a quaternion in either order, or a rotation vector in rad) is
    given by a :class:`ColumnSpec` (``--reference-columns``).
``rosbag``
    ROS 2 bags (a rosbag2 folder, or a ``.mcap``/``.db3`` file) read with ``rosbags`` (the
    extra ``ros``): ``geometry_msgs/msg/PoseStamped``, ``geometry_msgs/msg/TransformStamped``,
    ``nav_msgs/msg/Odometry`` on a topic, or ``tf2_msgs/msg/TFMessage`` on ``/tf`` (one child
    frame: ``/tf:CHILD``); times from the messages' header stamps, SI units.

Every problem is one :class:`~ldvtool.errors.InputFileError` naming the file and the line (or
message): a quaternion that is NaN or not of unit norm, times that go backwards or repeat,
columns that are unknown or missing, a unit the file does not state, a topic the bag lacks.

Twist tables (``t_s,wx_rad_s,...``) are not poses: :func:`reference_format` tells them as
``twist`` and they are read by :func:`ldvtool.io.results.read_twist_table`.
"""

from __future__ import annotations

import dataclasses
import io
import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, TypedDict

import numpy as np

from ldvtool._arrays import FloatArray
from ldvtool.core.trajectory import (
    PoseTrajectory,
    ReferenceTwists,
    SimulatedTracker,
    poses_from_parts,
    quaternion_problem,
    time_order_problem,
)
from ldvtool.errors import InputFileError, OptionError
from ldvtool.io import tables

if TYPE_CHECKING:
    from typing_extensions import Unpack

#: The pose formats :func:`read_pose_trajectory` reads.
POSE_FORMATS: tuple[str, ...] = ("tum", "pose-csv", "motive", "columns", "rosbag")
#: What ``--reference-format`` takes: ``auto`` (told from the file), a twist table, or a pose
#: format.
REFERENCE_FORMATS: tuple[str, ...] = ("auto", "twist", *POSE_FORMATS)
#: Length units by the names files give them, in mm.
LENGTH_UNITS_MM: dict[str, float] = {
    "m": 1000.0,
    "meters": 1000.0,
    "metres": 1000.0,
    "cm": 10.0,
    "centimeters": 10.0,
    "centimetres": 10.0,
    "mm": 1.0,
    "millimeters": 1.0,
    "millimetres": 1.0,
}
#: Time units of ``--reference-columns`` (``time_unit``), in s.
TIME_UNITS_S: dict[str, float] = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
#: The message types read from bags, and where their pose is.
BAG_POSE_TYPES: tuple[str, ...] = (
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/TransformStamped",
    "nav_msgs/msg/Odometry",
    "tf2_msgs/msg/TFMessage",
)
_BAG_SUFFIXES = (".mcap", ".db3")


# -- the generic CSV's columns ---------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class ColumnSpec:
    """Which columns of a generic CSV hold the pose (``--reference-columns``).

    Attributes
    ----------
    time:
        The time column's name; its unit is ``time_unit`` (s, ms, us or ns).
    position:
        The three position columns (x, y, z), in ``unit`` (m, cm or mm).
    quaternion:
        The four quaternion columns, in the order ``quaternion_order`` (``xyzw`` or ``wxyz``)
        names them; or None with ``rotvec``.
    rotvec:
        The three rotation-vector columns (rad), or None with ``quaternion``.
    delimiter:
        What separates the fields: ``,``, ``;``, a tab, or None for runs of spaces.
    """

    time: str
    position: tuple[str, str, str]
    unit: str
    quaternion: tuple[str, str, str, str] | None = None
    quaternion_order: str = "xyzw"
    rotvec: tuple[str, str, str] | None = None
    time_unit: str = "s"
    delimiter: str | None = ","

    #: The keys of :meth:`parse`.
    KEYS = ("t", "xyz", "unit", "qxyzw", "qwxyz", "rotvec", "time_unit", "sep")
    #: The values of ``sep=`` and the delimiters they name (None: runs of spaces).
    SEPARATORS: ClassVar[dict[str, str | None]] = {
        "comma": ",",
        "semicolon": ";",
        ";": ";",
        "tab": "\t",
        "space": None,
    }

    @classmethod
    def parse(cls, text: str) -> ColumnSpec:
        """A spec from ``t=time,xyz=px:py:pz,unit=m,qxyzw=qx:qy:qz:qw`` (``qwxyz=`` for a
        quaternion scalar first, ``rotvec=rx:ry:rz`` for a rotation vector in rad; optional
        ``time_unit=ms``; ``sep=semicolon``, ``tab`` or ``space`` for a file whose fields are
        not separated by commas). :class:`OptionError` naming what is wrong."""
        from ldvtool.io.keys import unknown_key_message

        where = f"--reference-columns {text!r}"
        items: dict[str, str] = {}
        for part in text.split(","):
            key, sep, value = part.partition("=")
            key, value = key.strip(), value.strip()
            if not sep or not value:
                raise OptionError(f"{where}: expected KEY=VALUE items, got {part.strip()!r}")
            if key not in cls.KEYS:
                raise OptionError(f"{where}: {key!r}: {unknown_key_message(key, cls.KEYS)}")
            if key in items:
                raise OptionError(f"{where}: {key} given twice")
            items[key] = value

        def names(key: str, n: int) -> tuple[str, ...]:
            got = tuple(c.strip() for c in items[key].split(":"))
            if len(got) != n or not all(got):
                raise OptionError(f"{where}: {key} needs {n} column names separated by ':'")
            return got

        for key in ("t", "xyz", "unit"):
            if key not in items:
                raise OptionError(f"{where}: {key}= is missing (keys: {', '.join(cls.KEYS)})")
        rotations = [k for k in ("qxyzw", "qwxyz", "rotvec") if k in items]
        if len(rotations) != 1:
            raise OptionError(f"{where}: give one of qxyzw=, qwxyz= or rotvec=")
        unit = items["unit"].lower()
        if unit not in ("m", "cm", "mm"):
            raise OptionError(f"{where}: unit must be m, cm or mm, got {items['unit']!r}")
        time_unit = items.get("time_unit", "s").lower()
        if time_unit not in TIME_UNITS_S:
            raise OptionError(f"{where}: time_unit must be s, ms, us or ns, got {time_unit!r}")
        sep = items.get("sep", "comma").lower()
        if sep not in cls.SEPARATORS:
            raise OptionError(
                f"{where}: sep must be comma, semicolon, tab or space, got {items['sep']!r}"
            )
        rot = rotations[0]
        quaternion = names(rot, 4) if rot != "rotvec" else None
        return cls(
            time=items["t"],
            position=names("xyz", 3),  # type: ignore[arg-type]
            unit=unit,
            quaternion=quaternion,  # type: ignore[arg-type]
            quaternion_order="wxyz" if rot == "qwxyz" else "xyzw",
            rotvec=names("rotvec", 3) if rot == "rotvec" else None,  # type: ignore[arg-type]
            time_unit=time_unit,
            delimiter=cls.SEPARATORS[sep],
        )

    def columns(self) -> list[str]:
        """Every column named, time first."""
        rot = self.quaternion if self.quaternion is not None else self.rotvec
        return [self.time, *self.position, *(rot or ())]


# -- telling the format ----------------------------------------------------------------------
def _is_bag(path: Path) -> bool:
    return path.is_dir() or path.suffix.lower() in _BAG_SUFFIXES


def _first_lines(path: Path, n: int = 40) -> list[str]:
    with tables.open_csv(path) as fh:
        lines: list[str] = []
        for line in fh:
            tables.check_text(path, [line], len(lines) + 1)
            lines.append(line.strip())
            if len(lines) >= n:
                break
    return lines


def reference_format(path: str | os.PathLike[str], given: str | None = None) -> str:
    """The format of a reference file: ``given`` when it is not ``auto``/None, else told from
    the file: a bag folder or ``.mcap``/``.db3`` is ``rosbag``; ``.h5`` a ``twist`` table; a
    first line ``Format Version,...`` is ``motive``; a header with ``t_s`` and the twist
    columns is ``twist``, with ``x_mm`` ... ``qw`` ``pose-csv``; lines of eight numbers (or
    ``.tum``) are ``tum``. :class:`InputFileError` when it cannot be told."""
    p = Path(path)
    if given not in (None, "auto"):
        if given not in REFERENCE_FORMATS:
            raise OptionError(
                f"--reference-format {given!r}: expected one of {', '.join(REFERENCE_FORMATS)}"
            )
        return str(given)
    if not os.path.lexists(p):
        raise InputFileError(p, "no such file")
    if _is_bag(p):
        return "rosbag"
    if p.suffix.lower() in tables.H5_SUFFIXES:
        return "twist"
    if p.suffix.lower() == ".tum":
        return "tum"
    lines = [s for s in _first_lines(p) if s]
    if not lines:
        raise InputFileError(p, "empty file")
    if lines[0].lstrip("\ufeff").startswith("Format Version,"):
        return "motive"
    data = [s for s in lines if not s.startswith("#")]
    if data:
        names = {c.strip() for c in data[0].split(",")}
        if set(tables.TWIST_REQUIRED) <= names:
            return "twist"
        if set(tables.POSE_CSV_COLUMNS) <= names:
            return "pose-csv"
        fields = data[0].split()
        if len(fields) == 8 and all(_is_number(f) for f in fields):
            return "tum"
        # a header short of some columns: the table it is closest to, whose reader names them
        # (a .csv reference was a twist table before pose files were read)
        if names & set(tables.POSE_CSV_COLUMNS[1:]):
            return "pose-csv"
        if p.suffix.lower() in tables.CSV_SUFFIXES:
            return "twist"
    raise InputFileError(
        p,
        "cannot tell the reference's format (not a twist table, ldvtool pose CSV, TUM "
        "trajectory, Motive CSV or ROS 2 bag): give --reference-format, and for another CSV "
        "--reference-columns",
    )


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


# -- numbers from text -----------------------------------------------------------------------
def _empty_fields(delimiter: str) -> re.Pattern[str]:
    """The empty fields of lines separated by ``delimiter`` (one character)."""
    d = re.escape(delimiter)
    return re.compile(rf"(?:(?<={d})|^)(?={d}|$)", re.MULTILINE)


@dataclasses.dataclass(frozen=True)
class _Rows:
    """Data lines of a text table: their text, line numbers, the number of fields each must
    have (split at ``delimiter``; None: whitespace), and the columns read with their names."""

    path: Path
    rows: Sequence[str]
    line_nos: Sequence[int]
    width: int
    usecols: Sequence[int]
    names: Sequence[str]
    delimiter: str | None

    def numbers(self) -> FloatArray:
        """(rows, len(usecols)) numbers; an empty field is NaN. One bad line:
        :class:`InputFileError` naming its line and field (:meth:`bad_line`)."""
        text = "\n".join(self.rows)
        if self.delimiter is not None:
            text = _empty_fields(self.delimiter).sub("nan", text)
        every = list(self.usecols) == list(range(self.width))
        try:
            # every column read: loadtxt itself refuses a row of another length
            arr = np.loadtxt(
                io.StringIO(text),
                delimiter=self.delimiter,
                dtype=np.float64,
                usecols=None if every else list(self.usecols),
                ndmin=2,
                comments=None,
            )
            if arr.shape != (len(self.rows), len(self.usecols)):
                raise ValueError("fields")
            if not every and not self._widths_ok():
                raise ValueError("fields")
        except ValueError:
            raise self.bad_line() from None
        return np.asarray(arr)

    def _widths_ok(self) -> bool:
        """Every row has :attr:`width` fields (loadtxt does not check the columns it skips)."""
        if self.delimiter is None:
            return all(len(row.split()) == self.width for row in self.rows)
        d, n = self.delimiter, self.width - 1
        return all(row.count(d) == n for row in self.rows)

    def bad_line(self) -> InputFileError:
        """The error of the first line with another number of fields, or a field that is not
        a number."""
        sep = {",": "comma", ";": "semicolon", "\t": "tab", None: "space"}.get(
            self.delimiter, repr(self.delimiter)
        ) + "-separated"
        for s, ln in zip(self.rows, self.line_nos, strict=True):
            fields = s.split(self.delimiter)
            if len(fields) != self.width:
                return InputFileError(
                    self.path, f"line {ln}: expected {self.width} {sep} values, got {len(fields)}"
                )
            for c, name in zip(self.usecols, self.names, strict=True):
                text = fields[c].strip()
                if text and not _is_number(text):
                    return InputFileError(self.path, f"line {ln}: {name}: {text!r} is not a number")
        return InputFileError(self.path, f"line {self.line_nos[0]}: cannot read the rows")


def _data_lines(path: Path, first: int = 0) -> tuple[list[str], list[int], list[str]]:
    """Every line of ``path`` (from index ``first``): the non-blank, non-``#`` ones and their
    numbers, and the ``#`` lines (comments and metadata)."""
    with tables.open_csv(path) as fh:
        lines = fh.readlines()
    tables.check_text(path, lines, 1)
    data, numbers, comments = [], [], []
    for k in range(first, len(lines)):
        text = lines[k].strip()
        if not text:
            continue
        if text[0] == "#":
            comments.append(text)
        else:
            data.append(text)
            numbers.append(k + 1)
    return data, numbers, comments


# -- building the trajectory -----------------------------------------------------------------
def _trajectory(
    path: Path,
    t_s: FloatArray,
    position_mm: FloatArray,
    rotation: FloatArray,
    where: Sequence[str],
    *,
    kind: str,
    source: str,
    fmt: str,
) -> PoseTrajectory:
    """Check the rows (time order, quaternions) and build the trajectory; ``where[k]`` names
    row k's place (``line 12``), ``kind`` is ``quaternion`` or ``rotvec``."""
    if len(t_s) < 2:
        raise InputFileError(path, f"{len(t_s)} pose(s): a trajectory needs at least two")
    problem = time_order_problem(t_s)
    if problem is not None:
        raise InputFileError(path, f"{where[problem[0]]}: {problem[1]}")
    if kind == "quaternion":
        problem = quaternion_problem(rotation)
        if problem is not None:
            raise InputFileError(path, f"{where[problem[0]]}: {problem[1]}")
        T = poses_from_parts(position_mm, quaternion_xyzw=rotation)
    else:
        bad = np.flatnonzero(np.isinf(rotation).any(axis=1))
        if len(bad):
            raise InputFileError(path, f"{where[int(bad[0])]}: the rotation vector is not finite")
        T = poses_from_parts(position_mm, rotvec_rad=rotation)
    if not np.isfinite(T[:, 0, 0]).any():
        raise InputFileError(path, "no frame has a pose")
    return PoseTrajectory(t_s, T, source=source, format=fmt)


def _lines_where(line_nos: Sequence[int]) -> list[str]:
    return [f"line {n}" for n in line_nos]


class _DataLineNames(Sequence[str]):
    """``line N`` of each data row of ``path`` (:func:`_data_lines`), found only when an error
    needs one: a long file parsed in one pass is not scanned line by line for nothing."""

    def __init__(self, path: Path, rows: int) -> None:
        self.path = path
        self.rows = rows
        self._numbers: list[int] | None = None

    def __len__(self) -> int:
        return self.rows

    def __getitem__(self, k: Any) -> Any:
        if self._numbers is None:
            self._numbers = _data_lines(self.path)[1]
        return f"line {self._numbers[k]}"


def read_tum(path: Path) -> PoseTrajectory:
    """A TUM trajectory: ``t tx ty tz qx qy qz qw`` per line, metres.

    One pass of ``numpy.loadtxt`` over the file (strict UTF-8); when it fails, the file is read
    line by line to name the first bad line."""
    import warnings

    names = ("t", "tx", "ty", "tz", "qx", "qy", "qz", "qw")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # an empty file: an error of ours below
            with open(path, encoding="utf-8-sig") as fh:
                a = np.loadtxt(fh, comments="#", dtype=np.float64, ndmin=2)
        if a.size and a.shape[1] != 8:
            raise ValueError("fields")
        where: Sequence[str] = _DataLineNames(path, len(a))
    except (ValueError, UnicodeDecodeError):
        rows, line_nos, _ = _data_lines(path)
        a = _Rows(path, rows, line_nos, 8, range(8), names, None).numbers()
        where = _lines_where(line_nos)
    except OSError as exc:
        raise InputFileError(path, f"cannot read: {exc.strerror or exc}") from None
    if not a.size:
        raise InputFileError(path, "no poses (expected lines 't tx ty tz qx qy qz qw')")
    return _trajectory(
        path, a[:, 0], a[:, 1:4] * 1000.0, a[:, 4:8], where,
        kind="quaternion", source=str(path), fmt="tum",
    )  # fmt: skip


def _csv_columns(
    path: Path, wanted: Sequence[str], hint: str, delimiter: str | None = ","
) -> tuple[FloatArray, list[int], list[str]]:
    """The columns ``wanted`` of a CSV with one header line (after ``#`` lines), and the line
    numbers of the rows; unknown or missing columns are one error naming them. ``delimiter``
    separates the fields (None: runs of spaces)."""
    with tables.open_csv(path) as fh:
        header, header_line = tables.read_csv_header(path, fh, {})
    if header is None:
        raise InputFileError(path, f"empty file: expected a header line {hint}")
    names = [c.strip() for c in header.split(delimiter)]
    tables.require_columns(
        path, wanted, names, f"line {header_line}: the header lacks column(s)",
        f" (its columns: {', '.join(names)})",
    )  # fmt: skip
    rows, line_nos, _ = _data_lines(path, header_line)
    if not rows:
        raise InputFileError(path, "no rows after the header")
    cols = [names.index(c) for c in wanted]
    table = _Rows(path, rows, line_nos, len(names), cols, wanted, delimiter)
    return table.numbers(), line_nos, names


def read_pose_csv(path: Path) -> PoseTrajectory:
    """ldvtool's pose CSV: ``t_s,x_mm,y_mm,z_mm,qx,qy,qz,qw``."""
    cols = tables.POSE_CSV_COLUMNS
    a, line_nos, _ = _csv_columns(path, cols, ",".join(cols))
    return _trajectory(
        path, a[:, 0], a[:, 1:4], a[:, 4:8], _lines_where(line_nos),
        kind="quaternion", source=str(path), fmt="pose-csv",
    )  # fmt: skip


def read_columns(path: Path, spec: ColumnSpec) -> PoseTrajectory:
    """A CSV with the columns that ``spec`` names."""
    wanted = spec.columns()
    a, line_nos, _ = _csv_columns(path, wanted, ",".join(wanted), spec.delimiter)
    t = a[:, 0] * TIME_UNITS_S[spec.time_unit]
    p = a[:, 1:4] * LENGTH_UNITS_MM[spec.unit]
    if spec.quaternion is not None:
        q = a[:, 4:8] if spec.quaternion_order == "xyzw" else a[:, [5, 6, 7, 4]]
        kind = "quaternion"
    else:
        q = a[:, 4:7]
        kind = "rotvec"
    return _trajectory(
        path, t, p, q, _lines_where(line_nos), kind=kind, source=str(path), fmt="columns"
    )


def read_motive(path: Path, body: str | None = None) -> PoseTrajectory:
    """OptiTrack Motive's CSV export; ``body`` the rigid body's name (needed when there are
    several)."""
    with tables.open_csv(path) as fh:
        lines = fh.readlines()
    tables.check_text(path, lines, 1)
    first = [f.strip() for f in lines[0].lstrip("\ufeff").split(",")] if lines else [""]
    if first[0] != "Format Version":
        raise InputFileError(
            path, "line 1: not a Motive CSV export (it starts with 'Format Version,...')"
        )
    settings = dict(zip(first[0::2], first[1::2], strict=False))
    rotation = settings.get("Rotation Type")
    if rotation is None:
        raise InputFileError(path, "line 1: the header states no Rotation Type")
    if rotation.lower() != "quaternion":
        raise InputFileError(
            path,
            f"line 1: Rotation Type {rotation}: only quaternions are read (export the take "
            "with Rotation Type Quaternion)",
        )
    units = settings.get("Length Units")
    if units is None:
        raise InputFileError(
            path,
            "line 1: the header states no Length Units, so the positions' unit is unknown "
            "(export with Length Units Meters or Millimeters)",
        )
    scale = LENGTH_UNITS_MM.get(units.lower())
    if scale is None:
        raise InputFileError(path, f"line 1: Length Units {units!r} is not a known unit")
    rows: dict[str, tuple[int, list[str]]] = {}
    header_at = None
    for k in range(1, min(len(lines), 20)):
        fields = [f.strip() for f in lines[k].rstrip("\r\n").split(",")]
        if len(fields) > 1 and fields[0] == "" and fields[1] in ("Type", "Name", "ID"):
            rows[fields[1]] = (k + 1, fields)
        elif len(fields) > 1 and fields[0] == "" and fields[1] == "":
            rows["kind"] = (k + 1, fields)
        elif fields[0] == "Frame":
            header_at = k
            rows["axis"] = (k + 1, fields)
            break
    for key, what in (("Type", "Type"), ("Name", "Name"), ("kind", "Rotation/Position")):
        if key not in rows:
            raise InputFileError(path, f"no {what} row before the header: not a Motive export")
    if header_at is None:
        raise InputFileError(path, "no header row 'Frame,Time (Seconds),...'")
    axis = rows["axis"][1]
    if len(axis) < 2 or not axis[1].startswith("Time"):
        raise InputFileError(path, f"line {header_at + 1}: the second column is not the time")
    width = len(axis)
    types, names, kinds = (
        rows["Type"][1] + [""] * width,
        rows["Name"][1] + [""] * width,
        rows["kind"][1] + [""] * width,
    )
    bodies = list(dict.fromkeys(names[c] for c in range(width) if types[c] == "Rigid Body"))
    if not bodies:
        raise InputFileError(path, "no rigid body in the export (export with Rigid Bodies on)")
    if body is None:
        if len(bodies) > 1:
            raise InputFileError(
                path,
                f"{len(bodies)} rigid bodies ({', '.join(bodies)}): choose one with "
                "--reference-topic NAME",
            )
        body = bodies[0]
    elif body not in bodies:
        raise InputFileError(
            path, f"no rigid body {body!r}; its rigid bodies are {', '.join(bodies)}"
        )
    cols = {}
    for c in range(width):
        if types[c] == "Rigid Body" and names[c] == body and kinds[c] in ("Rotation", "Position"):
            cols[(kinds[c], axis[c])] = c
    want = [("Position", a) for a in "XYZ"] + [("Rotation", a) for a in "XYZW"]
    missing = [f"{k} {a}" for k, a in want if (k, a) not in cols]
    if missing:
        raise InputFileError(
            path, f"rigid body {body!r} has no column(s) {', '.join(missing)} (quaternion X Y Z W)"
        )
    data, line_nos = [], []
    for k in range(header_at + 1, len(lines)):
        text = lines[k].strip()
        if text:
            data.append(text)
            line_nos.append(k + 1)
    if not data:
        raise InputFileError(path, "no frames after the header")
    usecols = [1] + [cols[w] for w in want]
    labels = ["Time"] + [f"{body} {k} {a}" for k, a in want]
    a = _Rows(path, data, line_nos, width, usecols, labels, ",").numbers()
    return _trajectory(
        path, a[:, 0], a[:, 1:4] * scale, a[:, 4:8], _lines_where(line_nos),
        kind="quaternion", source=f"{path} (rigid body {body})", fmt="motive",
    )  # fmt: skip


def read_bag_poses(path: Path, topic: str | None, epoch_ns: int | None = None) -> PoseTrajectory:
    """Poses from a ROS 2 bag's ``topic`` (``/tf:CHILD`` for one child frame of ``/tf``);
    times are the header stamps minus ``epoch_ns`` (ns), s."""
    from ldvtool.io.rosbag import (
        bag_topics,
        describe_topics,
        open_bag,
        read_messages,
        require_topic,
    )

    name, _, child = (topic or "").partition(":")
    with open_bag(path) as reader:
        if not name:
            found = {t: m for t, m in bag_topics(reader).items() if m in BAG_POSE_TYPES}
            raise InputFileError(
                path,
                "give the topic of the poses with --reference-topic; its pose topics are "
                f"{describe_topics(found)}",
            )
        connections = require_topic(path, reader, name, BAG_POSE_TYPES)
        stamps: list[int] = []
        values: list[tuple[float, ...]] = []
        children: dict[str, str] = {}
        for _, msg in read_messages(path, reader, connections):
            for frame, stamp, pose in _poses_of(msg):
                children.setdefault(frame[1], frame[0])
                if frame[1] == child or not child:
                    stamps.append(stamp)
                    values.append(pose)
    tf = connections[0].msgtype == "tf2_msgs/msg/TFMessage"
    if tf and not child:
        if len(children) != 1:
            raise InputFileError(
                path,
                f"topic {name} holds the transforms of {len(children)} child frames "
                f"({', '.join(children) or 'none'}): give --reference-topic {name}:CHILD",
            )
        child = next(iter(children))
    if tf and child not in children:
        raise InputFileError(
            path,
            f"topic {name} has no transform of child frame {child!r}; its child frames are "
            f"{', '.join(children) or 'none'}",
        )
    if not values:
        raise InputFileError(path, f"topic {name}: no messages")
    # integers until the epoch is taken off: ns since 1970 as a float keep only 0.2 us
    st = np.asarray(stamps, dtype=np.int64) - (0 if epoch_ns is None else int(epoch_ns))
    t = st.astype(np.float64) * 1e-9
    v = np.asarray(values, dtype=np.float64)
    # in the bag's order (its record times): a header stamp going back is the tracker's doing
    arrival = [f"{name}: message {k + 1}" for k in range(len(v))]
    source = f"{path} ({name}{':' + child if tf else ''})"
    return _trajectory(
        path, t, v[:, :3] * 1000.0, v[:, 3:7], arrival,
        kind="quaternion", source=source, fmt="rosbag",
    )  # fmt: skip


def _poses_of(msg: object) -> list[tuple[tuple[str, str], int, tuple[float, ...]]]:
    """((parent, child) frames, stamp ns, (x, y, z [m], qx, qy, qz, qw)) of a pose message."""

    def stamp(header: object) -> int:
        s = header.stamp  # type: ignore[attr-defined]
        return int(s.sec) * 1_000_000_000 + int(s.nanosec)

    def values(position: object, q: object) -> tuple[float, ...]:
        return (
            position.x, position.y, position.z,  # type: ignore[attr-defined]
            q.x, q.y, q.z, q.w,  # type: ignore[attr-defined]
        )  # fmt: skip

    if hasattr(msg, "transforms"):
        return [item for tr in msg.transforms for item in _poses_of(tr)]
    header = msg.header  # type: ignore[attr-defined]
    child = str(getattr(msg, "child_frame_id", ""))
    frames = (str(header.frame_id), child)
    if hasattr(msg, "transform"):
        tr = msg.transform
        return [(frames, stamp(header), values(tr.translation, tr.rotation))]
    pose = msg.pose  # type: ignore[attr-defined]
    if hasattr(pose, "pose"):  # Odometry: PoseWithCovariance
        pose = pose.pose
    return [(frames, stamp(header), values(pose.position, pose.orientation))]


class PoseOptions(TypedDict, total=False):
    """The keyword options of :func:`read_pose_trajectory` and :func:`read_reference`."""

    topic: str | None
    columns: ColumnSpec | None
    epoch_ns: int | None


def read_pose_trajectory(
    path: str | os.PathLike[str],
    format: str | None = None,
    *,
    topic: str | None = None,
    columns: ColumnSpec | None = None,
    epoch_ns: int | None = None,
) -> PoseTrajectory:
    """A tracker's poses ``T_W_M`` from ``path`` (see the module docstring).

    Whatever the file's length unit (metres in TUM and bags, the header's in Motive, the
    stated one in a generic CSV), the translations come back in mm; rotations are read from
    quaternions (checked to be of unit norm) or rotation vectors; lost frames are rows of NaN.

    Parameters
    ----------
    format:
        One of :data:`POSE_FORMATS`, or None/``auto`` to tell it from the file (``columns``
        when ``columns`` is given).
    topic:
        The bag's topic (``/tf:CHILD`` for one child frame of ``/tf``), or Motive's rigid
        body name.
    columns:
        The generic CSV's columns.
    epoch_ns:
        Subtracted from a bag's header stamps (ns since the Unix epoch) so that its times
        count from the recording's start; None: kept as they are.

    Raises
    ------
    InputFileError
        Any problem with the file (one line naming it and the place).
    OptionError
        A format that is not a pose format, or ``columns`` missing for ``columns``.
    """
    p = Path(path)
    if columns is not None and format in (None, "auto"):
        format = "columns"
    fmt = reference_format(p, format)
    if fmt not in POSE_FORMATS:
        raise OptionError(f"{p}: a {fmt} table is not a pose file")
    if fmt != "rosbag" and not p.is_file():
        raise InputFileError(p, "no such file")
    if topic is not None and fmt not in ("rosbag", "motive"):
        raise OptionError(
            f"--reference-topic applies to ROS 2 bags and Motive exports only, not to a {fmt} file"
        )
    if columns is not None and fmt != "columns":
        raise OptionError(f"--reference-columns applies to --reference-format columns, not {fmt}")
    if fmt == "tum":
        return read_tum(p)
    if fmt == "pose-csv":
        return read_pose_csv(p)
    if fmt == "motive":
        return read_motive(p, topic)
    if fmt == "columns":
        if columns is None:
            raise OptionError("--reference-format columns needs --reference-columns")
        return read_columns(p, columns)
    return read_bag_poses(p, topic, epoch_ns)


# -- a reference of any kind -----------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class LoadedReference:
    """A reference read by :func:`read_reference`.

    Attributes
    ----------
    value:
        A twist table in the rig's frame (:class:`~ldvtool.core.samples.TwistSeries`), or a
        tracker's twists in its own frame (:class:`~ldvtool.core.frame_align.TrackerReference`)
        for :func:`ldvtool.core.reference.align_reference` to align.
    metadata:
        The twist table's metadata; for poses, the fit's ``window_s`` and ``polyorder`` and
        :meth:`~ldvtool.core.trajectory.ReferenceTwists.to_dict`'s figures, so that the
        reference's filter is read alike for both.
    twists:
        For poses, the differentiated trajectory (rate, drops, gaps), else None.
    """

    value: Any
    metadata: dict[str, Any]
    twists: ReferenceTwists | None = None

    def describe(self) -> str | None:
        """One line on a pose reference (its format, rate, drops and gaps), or None."""
        if self.twists is None:
            return None
        return f"{self.twists.source}: {self.twists.format} poses, {self.twists.summary()}"


def read_reference(
    path: str | os.PathLike[str], format: str | None = None, **options: Unpack[PoseOptions]
) -> LoadedReference:
    """The reference ``--reference`` names, of any format (see :func:`reference_format`).

    A twist table is read as it is (:func:`ldvtool.io.results.read_twist_table`); poses are
    read (:func:`read_pose_trajectory`) and differentiated into their spatial twists in the
    tracker's frame (:func:`ldvtool.core.trajectory.reference_twists`), handed over as a
    ``TrackerReference`` whose ``T_R_W`` is to be estimated (a known one is put in by
    :func:`ldvtool.io.reference_frame.with_reference_frame`). ``options`` are those of
    :func:`read_pose_trajectory` (:class:`PoseOptions`).

    Raises
    ------
    OptionError
        ``topic`` or ``columns`` given for a twist table.
    InputFileError
        Any problem with the file; poses from which no twist can be estimated.
    """
    from ldvtool.core.frame_align import TrackerReference
    from ldvtool.core.trajectory import reference_twists
    from ldvtool.io.results import read_twist_table

    p = Path(path)
    topic, columns = options.get("topic"), options.get("columns")
    fmt = reference_format(p, "columns" if columns is not None and not format else format)
    if fmt == "twist":
        given = [
            name
            for name, value in (
                ("--reference-topic", topic),
                ("--reference-columns", columns),
            )
            if value is not None
        ]
        if given:
            raise OptionError(
                f"{' and '.join(given)} need{'s' if len(given) == 1 else ''} a pose "
                f"reference; {p} is a twist table (in the rig's frame already)"
            )
        table, meta = read_twist_table(p)
        return LoadedReference(table, meta)
    traj = read_pose_trajectory(p, fmt, **options)
    twists = reference_twists(traj)
    if not twists.ok.any():
        raise InputFileError(
            p,
            f"no twist can be estimated from its {len(traj)} poses: {twists.summary()} (a "
            f"twist needs poses over a {twists.window_s:g} s window)",
        )
    meta = {**twists.to_dict(), "window_s": twists.window_s, "polyorder": twists.polyorder}
    ref = TrackerReference(twists.series(), twists.window_s, twists.polyorder)
    return LoadedReference(ref, meta, twists)


# -- the simulated tracker's settings ----------------------------------------------------------
#: The keys of :func:`parse_simulated_tracker` (``axis`` and ``direction`` as ``x:y:z``).
TRACKER_KEYS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(SimulatedTracker))


def parse_simulated_tracker(text: str, option: str = "--tracker") -> SimulatedTracker:
    """:class:`~ldvtool.core.trajectory.SimulatedTracker`'s defaults with ``key=value`` items
    changed (``rate_hz=120,offset_s=-0.005,axis=0:0:1``); :class:`OptionError` naming the item
    that is wrong (an unknown key with the nearest known one)."""
    from ldvtool.io.keys import unknown_key_message

    spec = SimulatedTracker()
    for item in (x.strip() for x in text.split(",")):
        if not item:
            continue
        key, sep, value = (part.strip() for part in item.partition("="))
        if not sep:
            raise OptionError(f"{option} {item!r}: expected KEY=VALUE ({', '.join(TRACKER_KEYS)})")
        if key not in TRACKER_KEYS:
            raise OptionError(f"{option} {item!r}: {unknown_key_message(key, TRACKER_KEYS)}")
        vector = key in ("axis", "direction")
        signed = key in ("angle_deg", "offset_s")
        try:
            numbers = [float(v) for v in value.split(":")] if vector else [float(value)]
        except ValueError:
            numbers = [float("nan")]
        fine = all(np.isfinite(numbers)) and (
            (len(numbers) == 3 and any(numbers))
            if vector
            else signed or numbers[0] > 0 or (numbers[0] == 0 and key != "rate_hz")
        )
        if not fine:
            kind = (
                "three numbers x:y:z, not all zero"
                if vector
                else "a number"
                if signed
                else "a positive number"
                if key == "rate_hz"
                else "a number >= 0"
            )
            raise OptionError(f"{option} {item!r}: expected {kind}")
        changed: dict[str, Any] = {key: tuple(numbers) if vector else numbers[0]}
        spec = dataclasses.replace(spec, **changed)
    return spec


#: Where the simulated tracker's marker frame M sits on the body, from the motion's origin c
#: at time 0 (R's axes), mm: off c, so that the example shows M cancelling out.
SIM_MARKER_MM = (40.0, 30.0, -20.0)


def write_simulated_tracker(
    path: str | os.PathLike[str],
    motion: Any,
    duration_s: float,
    tracker: SimulatedTracker,
    seed: int,
) -> PoseTrajectory:
    """Write the poses a simulated tracker reports of a marker on the body moving with
    ``motion`` (:func:`~ldvtool.core.trajectory.simulated_trajectory`, marker at
    :data:`SIM_MARKER_MM`), as a ``.tum`` (metres) or ``.csv`` (mm) pose file, atomically.

    The file's ``# key: value`` lines state the tracker's settings, the true ``T_R_W``, the
    clock offset and the provenance (a TUM reader takes them for comments). The noise is
    seeded from ``seed``.
    """
    from ldvtool.core.trajectory import simulated_trajectory
    from ldvtool.io.provenance import provenance_entry
    from ldvtool.io.results import write_pose

    rng = np.random.default_rng([seed, 240])
    traj = simulated_trajectory(
        motion, motion.origin_mm, duration_s, tracker, rng, marker_mm=SIM_MARKER_MM
    )
    metadata = {
        "tracker": tracker.to_dict(),
        "marker_mm": list(SIM_MARKER_MM),
        "provenance": provenance_entry(),
    }
    write_pose(path, traj.t_s, traj.T_W_M, metadata)
    return traj


__all__ = [
    "BAG_POSE_TYPES",
    "LENGTH_UNITS_MM",
    "POSE_FORMATS",
    "REFERENCE_FORMATS",
    "SIM_MARKER_MM",
    "TIME_UNITS_S",
    "TRACKER_KEYS",
    "ColumnSpec",
    "LoadedReference",
    "parse_simulated_tracker",
    "read_pose_trajectory",
    "read_reference",
    "reference_format",
    "write_simulated_tracker",
]
