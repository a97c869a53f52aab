"""The calibration file (``rig.yaml``): load, validate, migrate, save.

The format is fixed by the design contract::

    format: ldvtool-calibration
    version: 1
    units: {length: mm}
    origin: [x, y, z]            # computation origin c, mm, calibration frame
    beams:
      - id: 1
        origin: [x, y, 0.0]      # a point of the line (files store the z = 0 crossing)
        direction: [lx, ly, lz]  # unit vector from the rig towards the target
        # optional: scan, channel, fit, covariance, ...
    camera: {...}                # optional
    acquisition: {...}           # optional
    provenance: {...}            # written by the tool

Loading validates the whole file and reports every problem at once with its place
(``beams[3].direction: not a unit vector (norm 1.2)``). Saving validates what it writes, keeps
every section it does not own, records itself in ``provenance`` and writes atomically.
"""

from __future__ import annotations

import copy
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypedDict

import numpy as np
import yaml

from ldvtool.core.model import Beam, Rig
from ldvtool.errors import CalibrationError, InputFileError, OptionError
from ldvtool.io.atomic import check_writable, write_text_atomic
from ldvtool.io.files import decode_text, one_line, read_input_bytes
from ldvtool.io.keys import is_typo, key_name, unknown_key_message, unknown_keys
from ldvtool.io.provenance import provenance_entry

if TYPE_CHECKING:
    from typing_extensions import Unpack

FORMAT_NAME = "ldvtool-calibration"
#: The version this ldvtool writes.
FORMAT_VERSION = 1
#: How far from 1 a direction's norm may be before it is refused (it is normalised on load).
UNIT_TOLERANCE = 1e-3
#: Provenance keeps this many earlier records in ``provenance.history``.
HISTORY_LENGTH = 50

ACQUISITION_MODES = ("time-division", "simultaneous")
#: The top-level sections of the file (the design contract); other sections are kept as they
#: are, and named in :attr:`Calibration.warnings`.
TOP_LEVEL_KEYS = tuple("format version units origin beams camera acquisition provenance".split())
#: A beam's keys: its line, the nidaqmx source's (``scan``, ``channel``, ``ldv``), and what
#: ``calibrate`` and ``refine`` write (``fit``, ``covariance``, ``refined``).
BEAM_KEYS = ("id", "origin", "direction", "scan", "channel", "ldv", "fit", "covariance", "refined")
#: The keys of the ``acquisition`` section (its ``ldv`` and ``daq`` subsections': see
#: :mod:`ldvtool.io.daq_config`).
ACQUISITION_KEYS = ("mode", "slot_rate_hz", "sample_rate_hz", "settle_s", "ldv", "daq")
#: The keys of ldvtool's intrinsics: the ``camera`` section of a calibration file, or a
#: ``camera.yaml`` holding them at the top level.
CAMERA_KEYS = ("image_size", "matrix", "distortion", "source", "rms_reprojection_px")
#: Names a calibration file may be written under.
CALIBRATION_SUFFIXES = (".yaml", ".yml")

# Migrations from older versions: MIGRATIONS[v] turns a version-v document into version v + 1.
# Version 1 is the first published version, so there is nothing to migrate yet.
MIGRATIONS: dict[int, Callable[[dict[str, Any]], dict[str, Any]]] = {}


@dataclass
class Calibration:
    """A loaded calibration file.

    Attributes
    ----------
    rig:
        The beams and computation origin.
    document:
        The whole file as read (after migration), including the sections ldvtool does not own;
        :func:`save_calibration` writes them back unchanged.
    path:
        Where it was read from, if anywhere.
    warnings:
        What loading found and kept but ldvtool does not read, one line each with the file
        and the place (``rig.yaml: lab_notes: unknown section, kept as it is ...``).
    """

    rig: Rig
    document: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None
    warnings: list[str] = field(default_factory=list)

    @property
    def unknown_sections(self) -> list[str]:
        """The top-level sections ldvtool does not own (kept as they are when it writes)."""
        return unknown_keys(self.document, TOP_LEVEL_KEYS)

    @property
    def camera(self) -> dict[str, Any] | None:
        cam = self.document.get("camera")
        return dict(cam) if isinstance(cam, Mapping) else None

    @property
    def acquisition(self) -> dict[str, Any]:
        acq = self.document.get("acquisition")
        return dict(acq) if isinstance(acq, Mapping) else {}


class _Problems:
    def __init__(self) -> None:
        self.items: list[tuple[str, str]] = []
        self.warnings: list[tuple[str, str]] = []

    def add(self, place: str, message: str) -> None:
        self.items.append((place, message))

    def unknown_keys(self, section: Mapping[Any, Any], known: Sequence[str], place: str) -> None:
        """Every key of a section ldvtool reads must be known: each other is a problem."""
        for key in unknown_keys(section, known):
            self.add(f"{place}.{key_name(key)}", unknown_key_message(key, known))

    def kept_keys(
        self, section: Mapping[Any, Any], known: Sequence[str], place: str, what: str
    ) -> None:
        """Keys of a section ldvtool partly owns: a misspelt known key is a problem, any other
        unknown key is kept and named in a warning."""
        for key in unknown_keys(section, known):
            where = f"{place}.{key_name(key)}" if place else key_name(key)
            if is_typo(key, known):
                self.add(where, unknown_key_message(key, known, what))
            else:
                self.warnings.append(
                    (where, f"unknown {what}, kept as it is (ldvtool does not read it)")
                )


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _vector(value: Any, place: str, problems: _Problems, length: int = 3) -> np.ndarray | None:
    if not isinstance(value, (list, tuple)):
        problems.add(place, f"expected a list of {length} numbers, got {_kind(value)}")
        return None
    if len(value) != length:
        problems.add(place, f"expected {length} numbers, got {len(value)}")
        return None
    bad = [k for k, x in enumerate(value) if not _is_number(x)]
    if bad:
        problems.add(f"{place}[{bad[0]}]", f"expected a number, got {_kind(value[bad[0]])}")
        return None
    arr = np.array(value, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        problems.add(place, "contains NaN or infinite numbers")
        return None
    return arr


def _kind(value: Any) -> str:
    if value is None:
        return "nothing (null)"
    if isinstance(value, bool):
        return f"a boolean ({value})"
    if isinstance(value, str):
        shown = value if len(value) <= 30 else value[:27] + "..."
        return f"text {shown!r}"
    if isinstance(value, Mapping):
        return "a mapping"
    if isinstance(value, (list, tuple)):
        return f"a list of {len(value)}"
    if isinstance(value, float) and not math.isfinite(value):
        return f"{value}"
    return f"{type(value).__name__} {value!r}"


def _check_camera(cam: Any, problems: _Problems) -> None:
    if not isinstance(cam, Mapping):
        problems.add("camera", f"expected a mapping, got {_kind(cam)}")
        return
    problems.unknown_keys(cam, CAMERA_KEYS, "camera")
    if "image_size" in cam:
        size = cam["image_size"]
        if (
            not isinstance(size, (list, tuple))
            or len(size) != 2
            or not all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in size)
        ):
            problems.add(
                "camera.image_size", "expected [width, height] in pixels (positive integers)"
            )
    if "matrix" in cam:
        m = cam["matrix"]
        if not isinstance(m, (list, tuple)) or len(m) != 3:
            problems.add("camera.matrix", "expected a 3 x 3 list of rows")
        else:
            for r, row in enumerate(m):
                _vector(row, f"camera.matrix[{r}]", problems, 3)
    if "distortion" in cam:
        dist = cam["distortion"]
        if not isinstance(dist, (list, tuple)) or len(dist) not in (4, 5, 8, 12, 14):
            problems.add("camera.distortion", "expected 4, 5, 8, 12 or 14 OpenCV coefficients")
        else:
            _vector(dist, "camera.distortion", problems, len(dist))


def _check_ldv(ldv: Any, place: str, problems: _Problems) -> None:
    from ldvtool.io.daq_config import LDV_KEYS

    if not isinstance(ldv, Mapping):
        problems.add(place, f"expected a mapping ({', '.join(LDV_KEYS)}), got {_kind(ldv)}")
        return
    problems.unknown_keys(ldv, LDV_KEYS, place)


def _check_acquisition(acq: Any, problems: _Problems) -> None:
    from ldvtool.io.daq_config import DAQ_KEYS

    if not isinstance(acq, Mapping):
        problems.add("acquisition", f"expected a mapping, got {_kind(acq)}")
        return
    problems.unknown_keys(acq, ACQUISITION_KEYS, "acquisition")
    if acq.get("ldv") is not None:
        _check_ldv(acq["ldv"], "acquisition.ldv", problems)
    daq = acq.get("daq")
    if isinstance(daq, Mapping):
        problems.unknown_keys(daq, DAQ_KEYS, "acquisition.daq")
    elif daq is not None:
        problems.add("acquisition.daq", f"expected a mapping, got {_kind(daq)}")
    mode = acq.get("mode")
    if mode is not None and mode not in ACQUISITION_MODES:
        problems.add(
            "acquisition.mode", f"expected one of {', '.join(ACQUISITION_MODES)}, got {_kind(mode)}"
        )
    for key in ("slot_rate_hz", "sample_rate_hz", "settle_s"):
        value = acq.get(key)
        if value is None:
            continue
        rate = key.endswith("_hz")  # a rate of 0 would silently mean "not stated"
        if not _is_number(value) or not math.isfinite(value) or value < 0 or (rate and value == 0):
            what = "a positive number of Hz" if rate else "a non-negative number of s"
            problems.add(f"acquisition.{key}", f"expected {what}, got {_kind(value)}")


def _check_beam(entry: Any, k: int, problems: _Problems) -> Beam | None:
    place = f"beams[{k}]"
    if not isinstance(entry, Mapping):
        problems.add(place, f"expected a mapping with id, origin, direction, got {_kind(entry)}")
        return None
    problems.kept_keys(entry, BEAM_KEYS, place, "key")
    if entry.get("ldv") is not None:
        _check_ldv(entry["ldv"], f"{place}.ldv", problems)
    ok = True
    for key in ("id", "origin", "direction"):
        if key not in entry:
            problems.add(f"{place}.{key}", "missing")
            ok = False
    beam_id = entry.get("id")
    if "id" in entry and not (isinstance(beam_id, int) and not isinstance(beam_id, bool)):
        problems.add(f"{place}.id", f"expected an integer, got {_kind(beam_id)}")
        ok = False
    origin = _vector(entry["origin"], f"{place}.origin", problems) if "origin" in entry else None
    direction = None
    if "direction" in entry:
        direction = _vector(entry["direction"], f"{place}.direction", problems)
        if direction is not None:
            norm = float(np.linalg.norm(direction))
            if norm == 0.0:
                problems.add(f"{place}.direction", "is the zero vector")
                direction = None
            elif abs(norm - 1.0) > UNIT_TOLERANCE:
                problems.add(f"{place}.direction", f"not a unit vector (norm {norm:.6g})")
                direction = None
    if entry.get("covariance") is not None:
        from ldvtool.core.calibration_error import stored_covariance_problem

        problem = stored_covariance_problem(entry["covariance"])
        if problem is not None:
            problems.add(f"{place}.covariance", f"beam {beam_id}: {problem}")
    if "scan" in entry:
        scan = entry["scan"]
        if not isinstance(scan, (list, tuple)) or not scan or not all(_is_number(x) for x in scan):
            problems.add(f"{place}.scan", "expected a list of galvo command values (numbers)")
    if not ok or origin is None or direction is None:
        return None
    extra = {
        key: copy.deepcopy(v)
        for key, v in entry.items()
        if key not in ("id", "origin", "direction")
    }
    return Beam(int(beam_id), origin, direction, extra)  # type: ignore[arg-type]


def validate_document(
    doc: Any, *, min_beams: int = 6
) -> tuple[Rig | None, list[tuple[str, str]], list[tuple[str, str]]]:
    """Check a parsed calibration document; return the rig (None if invalid), the problems and
    the warnings (keys kept but not read), each as ``(place, message)``.

    Parameters
    ----------
    doc:
        The parsed YAML (already migrated to the current version).
    min_beams:
        Fewest beams accepted (6 for 6-DOF sensing).
    """
    problems = _Problems()
    if not isinstance(doc, Mapping):
        problems.add("", f"expected a mapping at the top level, got {_kind(doc)}")
        return None, problems.items, problems.warnings
    problems.kept_keys(doc, TOP_LEVEL_KEYS, "", "section")
    fmt = doc.get("format")
    if fmt != FORMAT_NAME:
        where = "format"
        if fmt is None:
            problems.add(where, f"missing (expected '{FORMAT_NAME}')")
        else:
            problems.add(where, f"expected '{FORMAT_NAME}', got {_kind(fmt)}")
    units = doc.get("units")
    if units is None:
        problems.add("units", "missing (expected {length: mm})")
    elif not isinstance(units, Mapping):
        problems.add("units", f"expected a mapping, got {_kind(units)}")
    elif units.get("length") != "mm":
        problems.add("units.length", f"expected 'mm', got {_kind(units.get('length'))}")
    c = None
    if "origin" not in doc:
        problems.add("origin", "missing (use [0, 0, 0] when never optimised)")
    else:
        c = _vector(doc["origin"], "origin", problems)
    beams: list[Beam] = []
    raw = doc.get("beams")
    if raw is None:
        problems.add("beams", "missing")
    elif not isinstance(raw, list):
        problems.add("beams", f"expected a list of beams, got {_kind(raw)}")
    else:
        seen: dict[int, int] = {}
        for k, entry in enumerate(raw):
            beam = _check_beam(entry, k, problems)
            if isinstance(entry, Mapping):
                bid = entry.get("id")
                if isinstance(bid, int) and not isinstance(bid, bool):
                    if bid in seen:
                        problems.add(
                            f"beams[{k}].id", f"duplicate id {bid} (also beams[{seen[bid]}])"
                        )
                        beam = None
                    else:
                        seen[bid] = k
            if beam is not None:
                beams.append(beam)
        if len(raw) < min_beams:
            problems.add("beams", f"{len(raw)} beams; 6-DOF sensing needs at least {min_beams}")
    if "camera" in doc and doc["camera"] is not None:
        _check_camera(doc["camera"], problems)
    if "acquisition" in doc and doc["acquisition"] is not None:
        _check_acquisition(doc["acquisition"], problems)
    if "provenance" in doc and not isinstance(doc["provenance"], (Mapping, type(None))):
        problems.add("provenance", f"expected a mapping, got {_kind(doc['provenance'])}")
    if problems.items or c is None:
        return None, problems.items, problems.warnings
    return Rig(tuple(beams), c), problems.items, problems.warnings


def _migrate(doc: dict[str, Any], path: str | os.PathLike[str]) -> dict[str, Any]:
    version = doc.get("version")
    if version is None:
        raise CalibrationError(path, [("version", f"missing (expected {FORMAT_VERSION})")])
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise CalibrationError(
            path, [("version", f"expected a positive integer, got {_kind(version)}")]
        )
    if version > FORMAT_VERSION:
        raise CalibrationError(
            path,
            [
                (
                    "version",
                    f"version {version} is newer than this ldvtool ({FORMAT_VERSION}) can read; "
                    "upgrade ldvtool",
                )
            ],
        )
    while version < FORMAT_VERSION:  # pragma: no cover - no older versions exist yet
        doc = MIGRATIONS[version](doc)
        version += 1
        doc["version"] = version
    return doc


class _UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML's safe loader, refusing a mapping that has the same key twice (PyYAML would keep
    the last one silently)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: dict[Any, Any] = {}
        for key_node, _value in node.value:
            key = self.construct_object(key_node, deep=True)  # type: ignore[no-untyped-call]
            try:
                first = seen.get(key)
            except TypeError:  # an unhashable key: PyYAML's own error follows
                continue
            if first is not None:
                raise yaml.constructor.ConstructorError(
                    None,
                    None,
                    f"duplicate key {key!r} (first at line {first.line + 1})",
                    key_node.start_mark,
                )
            seen[key] = key_node.start_mark
        return super().construct_mapping(node, deep=deep)


def load_yaml_text(
    text: str,
    path: str | os.PathLike[str],
    *,
    tags: Mapping[str, Callable[[Any, str, Any], Any]] | None = None,
) -> Any:
    """Parse YAML text safely, refusing duplicate keys at any level.

    Parameters
    ----------
    tags:
        Constructors of extra tags, by tag prefix (``tag:yaml.org,2002:opencv-``): each is
        called with the loader, the rest of the tag and the node, as PyYAML's
        multi-constructors are.

    Raises
    ------
    InputFileError
        Not valid YAML, or a key given twice, in one line with the place:
        ``line L, column C: not valid YAML: ...``.
    """
    loader: type[_UniqueKeyLoader] = _UniqueKeyLoader
    if tags:
        loader = type("_TaggedLoader", (_UniqueKeyLoader,), {})
        for prefix, construct in tags.items():
            loader.add_multi_constructor(prefix, construct)
    try:
        return yaml.load(text, Loader=loader)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark is not None else "?"
        what = one_line(exc.problem or exc.context or "invalid YAML")
        if what.startswith("duplicate key"):
            raise InputFileError(path, f"{where}: {what}") from None
        raise InputFileError(path, f"{where}: not valid YAML: {what}") from None
    except yaml.reader.ReaderError as exc:  # a character YAML does not allow: no mark, a position
        pos = min(max(int(exc.position), 0), len(text))
        line = text.count("\n", 0, pos) + 1
        column = pos - (text.rfind("\n", 0, pos) + 1) + 1
        char = exc.character
        code = char if isinstance(char, int) else ord(str(char)[:1] or " ")
        what = f"{'control ' if code < 0x20 else ''}character #x{code:04x} is not allowed in YAML"
        where = f"line {line}, column {column}"
        raise InputFileError(path, f"{where}: not valid YAML: {what}") from None
    except yaml.YAMLError as exc:
        raise InputFileError(path, f"not valid YAML: {one_line(exc)}") from None
    except (ValueError, OverflowError, RecursionError) as exc:  # odd scalars in safe_load
        raise InputFileError(path, f"not valid YAML: {one_line(exc)}") from None


def check_calibration_output(path: str | os.PathLike[str], option: str = "--output") -> Path:
    """Refuse, before any work, a calibration output that is not named .yaml/.yml
    (:class:`OptionError` naming ``option``) or cannot be written (its folder is missing, or it
    is a folder)."""
    p = Path(path)
    if p.suffix.lower() not in CALIBRATION_SUFFIXES:
        raise OptionError(
            f"{p}: {option} is a calibration file, written as YAML: give it a .yaml or .yml "
            f"name, got {p.suffix or 'no suffix'!r}"
        )
    check_writable(p)
    return p


def parse_calibration(
    text: str, path: str | os.PathLike[str] = "<text>", *, min_beams: int = 6
) -> Calibration:
    """Parse and validate calibration YAML text; raise :class:`CalibrationError` on any problem."""
    doc = load_yaml_text(text, path)
    if doc is None:
        raise CalibrationError(path, [("", "the file is empty")])
    if not isinstance(doc, dict):
        raise CalibrationError(
            path, [("", f"expected a mapping at the top level, got {_kind(doc)}")]
        )
    if doc.get("format") != FORMAT_NAME:
        # say this first: a wrong file is more likely than a broken one
        rig, problems, _ = validate_document(doc, min_beams=min_beams)
        raise CalibrationError(path, problems or [("format", f"expected '{FORMAT_NAME}'")])
    doc = _migrate(doc, path)
    rig, problems, warnings = validate_document(doc, min_beams=min_beams)
    if rig is None:
        raise CalibrationError(path, problems)
    return Calibration(
        rig=rig,
        document=doc,
        path=Path(path),
        warnings=[f"{path}: {place}: {message}" for place, message in warnings],
    )


def load_calibration(path: str | os.PathLike[str], *, min_beams: int = 6) -> Calibration:
    """Read and validate a calibration file.

    Raises
    ------
    InputFileError
        The file is missing, unreadable or not YAML (with line and column).
    CalibrationError
        The content is invalid; every problem is listed with its place.
    """
    p = Path(path)
    text = decode_text(p, read_input_bytes(p, "a calibration file"))
    return parse_calibration(text, p, min_beams=min_beams)


def load_rig(path: str | os.PathLike[str]) -> Rig:
    """The rig of a calibration file (see :func:`load_calibration`)."""
    return load_calibration(path).rig


class _FlowListDumper(yaml.SafeDumper):
    """Dumps lists of scalars in flow style (``[1.0, 2.0, 3.0]``), everything else in block."""


def _represent_list(dumper: yaml.SafeDumper, data: list[Any]) -> yaml.Node:
    flow = all(isinstance(x, (int, float, str, bool)) or x is None for x in data) or all(
        isinstance(x, list) and all(isinstance(y, (int, float)) for y in x) for x in data
    )
    return dumper.represent_sequence(
        "tag:yaml.org,2002:seq", data, flow_style=flow and len(data) > 0
    )


_FlowListDumper.add_representer(list, _represent_list)  # type: ignore[arg-type]
_FlowListDumper.add_representer(tuple, _represent_list)  # type: ignore[arg-type]


def _plain(value: Any) -> Any:
    """numpy scalars and arrays to plain Python, recursively."""
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def _round(x: float) -> float:
    # 12 significant digits: far below any physical precision, and readable
    return float(f"{x:.12g}")


def build_document(
    rig: Rig,
    base: Mapping[str, Any] | None = None,
    *,
    command: str | None = None,
    details: Mapping[str, Any] | None = None,
    replace: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The calibration document for ``rig``, keeping every other section of ``base``.

    Parameters
    ----------
    rig:
        Beams and origin to write (beams are stored at their z = 0 crossing).
    base:
        The document being updated (from :class:`Calibration`), or None for a new file.
    command:
        The command line recorded in ``provenance`` (default: this process's).
    details:
        Extra facts for the provenance record (for example kappa before and after).
    replace:
        Other top-level sections to set (for example ``camera``).
    """
    doc: dict[str, Any] = copy.deepcopy(dict(base)) if base else {}
    out: dict[str, Any] = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "units": {"length": "mm"},
        "origin": [_round(x) for x in rig.origin_mm],
    }
    beams = []
    for beam in rig.beams:
        b = beam.canonical()
        entry: dict[str, Any] = {
            "id": b.id,
            "origin": [_round(x) for x in b.point_mm],
            "direction": [_round(x) for x in b.direction],
        }
        entry.update(_plain(dict(b.extra)))
        beams.append(entry)
    out["beams"] = beams
    for key, value in doc.items():
        if key not in out and key != "provenance":
            out[key] = value
    for key, value in (replace or {}).items():
        out[key] = _plain(value)
    old = doc.get("provenance")
    history: list[Any] = []
    if isinstance(old, Mapping):
        history = list(old.get("history") or [])
        previous = {k: v for k, v in old.items() if k != "history"}
        if previous:
            history.append(previous)
    entry_p = provenance_entry(command, _plain(details) if details else None)
    if history:
        entry_p["history"] = history[-HISTORY_LENGTH:]
    out["provenance"] = entry_p
    return _plain(out)  # type: ignore[no-any-return]


def dump_document(doc: Mapping[str, Any]) -> str:
    """YAML text of a calibration document (short lists in flow style, key order kept)."""
    header = "# ldvtool calibration file: units mm, s, mm/s, rad/s; frame: calibration camera\n"
    return header + yaml.dump(
        dict(doc), Dumper=_FlowListDumper, sort_keys=False, allow_unicode=True, width=100
    )


class DocumentChanges(TypedDict, total=False):
    """The keyword arguments of :func:`build_document` after ``rig`` and ``base``."""

    command: str | None
    details: Mapping[str, Any] | None
    replace: Mapping[str, Any] | None


def save_calibration(
    path: str | os.PathLike[str],
    rig: Rig,
    base: Mapping[str, Any] | None = None,
    **changes: Unpack[DocumentChanges],
) -> dict[str, Any]:
    """Validate and write a calibration file atomically; return the document written.

    ``rig``, ``base`` and the keyword arguments (``command``, ``details``, ``replace``) are
    those of :func:`build_document`. The text is re-parsed and validated before it replaces
    ``path``, so an invalid file is never written.
    """
    doc = build_document(rig, base, **changes)
    text = dump_document(doc)
    parse_calibration(text, path, min_beams=min(6, rig.n_beams))  # validate on write
    write_text_atomic(path, text)
    return doc


def rig_summary(rig: Rig) -> list[dict[str, Any]]:
    """Beams as plain dicts ``{id, origin, direction}`` (for ``--json`` output)."""
    return [
        {"id": b.id, "origin": b.point_mm.tolist(), "direction": b.direction.tolist()}
        for b in rig.beams
    ]
